"""A map from a recording with known poses: ``mapkit map-from-bag``.

For robots whose poses come from an accurate source (motion capture, a total station, a
SLAM run's optimized trajectory), the map is what the scans saw from there:

1. **Scans** of the LaserScan topic (:func:`mapkit.recordings.laserscans.read_scans`): the
   beams in the laser frame, no returns as ``+inf``.
2. **Poses of the laser**, ``T_frame_laser``, as ``evaluate`` finds the ground truth
   (:func:`mapkit.recordings.trajectories.read_ground_truth`): a pose topic named like ground
   truth in ``gt_frame``, or the only one, else the ``/tf`` chain ``gt_frame -> laser``; or
   the ``pose_topic`` given. A topic that gives the robot base's pose is composed with the
   fixed mount ``T_base_laser`` from ``/tf_static`` there, so the poses are those of the
   laser, where the beams start.
3. **Association by time** (:meth:`~mapkit.recordings.trajectories.Trajectory2D.at`, the rule of
   :func:`mapkit.evaluate.groundtruth.associate`, which the core cannot import): each scan's
   pose is interpolated between the two pose samples around its stamp (x, y linearly, yaw
   along the shorter arc) when both lie within ``max_dt``, or taken from a sample with its
   exact stamp; scans without one are left out and counted.
4. **Log-odds integration** (:mod:`mapkit.occupancy.logodds`), thresholded into a trinary
   map_server map **in the poses' frame** (``gt_frame``, ``map`` by default): the map's
   origin is a pose in that frame, so the recording's poses are already poses in the map.

:func:`map_from_bag_file` also writes the map: the output is checked before the bag is read
(refused when it exists, unless ``force``, and always when it is the bag itself), the grid's
size before it is allocated, and the image and YAML are written atomically, image first.
The YAML's ``mapkit:`` key records where the map came from.
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from mapkit.errors import UsageError
from mapkit.occupancy.logodds import LogOddsGrid, LogOddsOptions, integrate_scans, plan_grid
from mapkit.occupancy.occmap import OccupancyMap
from mapkit.progress import bar_to
from mapkit.recordings.bagfile import BagError

__all__ = [
    "MapFromBagOptions",
    "MapFromBagResult",
    "map_from_bag",
    "map_from_bag_file",
]


@dataclass(frozen=True)
class MapFromBagOptions:
    """Which scans and poses of a recording make the map, and how (:class:`LogOddsOptions`).

    ``pose_topic`` ``None``: the ground truth as ``evaluate`` finds it (``/tf`` or ``tf``: the
    transform tree). ``gt_frame``: the frame the poses are in, and the map will be.
    ``max_dt_s``: how far a scan may lie from the pose samples it is interpolated between.
    ``limit``: only the first this many scans (``None``: all).
    """

    scan_topic: str | None = None
    pose_topic: str | None = None
    gt_frame: str = "map"
    base_frame: str = "base_link"
    max_dt_s: float = 0.05
    limit: int | None = None
    logodds: LogOddsOptions = field(default_factory=LogOddsOptions)

    def __post_init__(self) -> None:
        if (
            isinstance(self.max_dt_s, bool)
            or not isinstance(self.max_dt_s, (int, float))
            or not (math.isfinite(self.max_dt_s) and self.max_dt_s >= 0)
        ):
            raise UsageError(f"--max-dt must be a finite number of seconds >= 0, got {self.max_dt_s!r}")
        if self.limit is not None and (
            isinstance(self.limit, bool) or not isinstance(self.limit, int) or self.limit < 1
        ):
            raise UsageError(f"the scan limit must be a whole number >= 1, got {self.limit!r}")


@dataclass(frozen=True, eq=False)
class MapFromBagResult:
    """The map and how it was made.

    ``T_map_laser`` is ``(N, 3)``, one row per scan read, NaN where the scan had no pose
    (those scans were left out).
    """

    map: OccupancyMap
    grid: LogOddsGrid
    scan_topic: str
    pose_source: str
    frame_id: str
    n_scans: int
    n_used: int
    T_map_laser: NDArray[np.float64] = field(repr=False)
    seconds: float
    yaml_path: Path | None = None
    image_path: Path | None = None


def map_from_bag(
    bag: str | os.PathLike[str],
    options: MapFromBagOptions | None = None,
    *,
    progress: bool = False,
    info: Callable[[str], None] | None = None,
) -> MapFromBagResult:
    """Read ``bag``, associate every scan with its laser pose, and integrate them into a map
    (module docstring). ``progress`` shows tqdm bars on stderr; ``info`` gets one line for
    each thing used (scans, poses, grid).

    Raises :class:`~mapkit.recordings.bagfile.BagError` for a bag without scans or poses, or
    whose poses cover none of its scans, and :class:`UsageError` for a grid too fine for
    memory (before it is allocated).
    """
    from tqdm import tqdm

    from mapkit.recordings.laserscans import read_scans
    from mapkit.recordings.trajectories import read_ground_truth

    opts = options or MapFromBagOptions()
    tell = info or (lambda _m: None)
    p = Path(bag).expanduser()
    t0 = time.perf_counter()
    scans = read_scans(p, opts.scan_topic, base_frame=opts.base_frame, progress=progress)
    if len(scans) == 0:
        raise BagError(f"{p}: the topic {scans.topic} holds no scans")
    sc = scans.scanner
    tell(
        f"scans   {len(scans)} on {scans.topic} ({sc.beam_count} beams over "
        f"{math.degrees(sc.fov_rad):.0f} deg, {sc.range_min_m:g}-{sc.range_max_m:g} m) "
        f"in frame {scans.frame_id}"
    )
    try:
        traj = read_ground_truth(
            p,
            topic=opts.pose_topic,
            gt_frame=opts.gt_frame,
            scan_topic=scans.topic,
            target_frame=scans.frame_id,
            base_frame=opts.base_frame,
            progress=progress,
        )
    except BagError as err:
        hint = "" if opts.pose_topic is not None else " (name the poses with --pose-topic)"
        raise BagError(f"no poses to map with: {err}{hint}") from None
    tell(f"poses   {traj.source}")
    n_read = len(scans) if opts.limit is None else min(len(scans), opts.limit)
    T_map_laser = traj.at(scans.stamp_ns[:n_read], round(opts.max_dt_s * 1e9))
    valid = np.isfinite(T_map_laser).all(axis=1)
    n_used = int(valid.sum())
    if n_used == 0:
        raise BagError(
            f"{p}: no scan on {scans.topic} has a pose within --max-dt {opts.max_dt_s:g} s ({traj.source})"
        )
    if n_used < n_read:
        tell(f"        {n_read - n_used} of {n_read} scans have no pose within {opts.max_dt_s:g} s: left out")
    ranges = scans.ranges_m[:n_read][valid]
    poses = T_map_laser[valid]
    lo_opts = opts.logodds
    plan = plan_grid(ranges, sc.angles_array(), sc.range_min_m, sc.range_max_m, poses, lo_opts)
    tell(
        f"grid    {plan.width_px} x {plan.height_px} px of {plan.resolution_m:g} m, lower-left corner "
        f"({plan.x0_m:.3f}, {plan.y0_m:.3f}) m in frame {traj.frame_id}"
    )
    with tqdm(total=n_used, unit="scan", desc="integrate", disable=not progress, leave=False) as bar:
        grid = integrate_scans(
            ranges,
            sc.angles_array(),
            sc.range_min_m,
            sc.range_max_m,
            poses,
            lo_opts,
            plan=plan,
            progress=bar_to(bar),
        )
    meta: dict[str, Any] = {
        "made_by": "mapkit map-from-bag",
        "recording": str(bag),
        "scan_topic": scans.topic,
        "poses": traj.source,
        "frame_id": traj.frame_id,
        "scans_used": n_used,
        "scans_read": n_read,
        "max_dt_s": float(opts.max_dt_s),
        "log_odds": lo_opts.as_dict(),
    }
    m = grid.to_map(mapkit_meta=meta)
    return MapFromBagResult(
        map=m,
        grid=grid,
        scan_topic=scans.topic,
        pose_source=traj.source,
        frame_id=traj.frame_id,
        n_scans=len(scans),
        n_used=n_used,
        T_map_laser=T_map_laser,
        seconds=time.perf_counter() - t0,
    )


def map_from_bag_file(
    bag: str | os.PathLike[str],
    yaml_path: str | os.PathLike[str],
    options: MapFromBagOptions | None = None,
    *,
    force: bool = False,
    progress: bool = False,
    info: Callable[[str], None] | None = None,
) -> MapFromBagResult:
    """:func:`map_from_bag`, written as ``yaml_path`` + a PGM beside it (map_server trinary).

    The outputs are checked first: refused when they exist and ``force`` is not set, and
    always when one of them is the bag; nothing is written when anything fails.
    """
    from dataclasses import replace

    from mapkit.fileio import check_writable
    from mapkit.occupancy.occmap import save_map

    p = Path(bag).expanduser()
    out = Path(yaml_path)
    if out.suffix not in (".yaml", ".yml"):
        raise UsageError(f"{out}: the map YAML needs a .yaml suffix")
    image = out.with_suffix(".pgm")
    if not p.exists():
        raise BagError(f"{p}: no such file or directory")
    for target in (out, image):
        if target.exists() and target.resolve() == p.resolve():
            raise UsageError(f"{target}: is the recording itself; choose another output")
        check_writable(target, force=force)
    res = map_from_bag(p, options, progress=progress, info=info)
    y, i = save_map(res.map, out, image_format="pgm", force=force)
    return replace(res, yaml_path=y, image_path=i)
