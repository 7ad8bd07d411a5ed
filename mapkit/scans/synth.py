"""`mapkit synth`: sample free-space poses in a map and raycast a scan at each, into a dataset.

One call of :func:`synthesize` does it all, streaming: poses are sampled up front (N x 3
floats), then scans are raycast, given their sensor effects and written into a memory-mapped
``ranges.npy`` one chunk of :data:`CHUNK_SCANS` scans at a time, so at most one chunk of rays
is in memory whatever N is. Randomness comes from one seed split into independent streams
(sampling, splits, and one stream per chunk for sensor effects), so the same map, options and
seed give a byte-identical ``ranges.npy`` whatever the thread count.

:class:`ScanMaker` is the one place where a chunk of scans is made from laser poses
(raycast, unmapped obstacles, sensor effects, the scanner's encoding); ``synthesize``,
:func:`mapkit.recordings.simulate.simulate` and training's fresh epochs
(:mod:`mapkit.train.augment`) all call its :meth:`ScanMaker.scans_at`.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from mapkit import __version__
from mapkit.errors import UsageError
from mapkit.fileio import atomic_directory, check_writable, sha256_file
from mapkit.geometry import se2_compose
from mapkit.occupancy.occmap import OccupancyMap, image_path_of
from mapkit.scans.dataset import FORMAT, FORMAT_VERSION
from mapkit.scans.effects import SensorEffects, UnmappedObstacles, apply_effects, obstacle_ranges
from mapkit.scans.raycast import Raycaster
from mapkit.scans.sampling import sample_poses, split_random, split_spatial
from mapkit.scans.scanner import ScannerModel

__all__ = [
    "CHUNK_SCANS",
    "ScanMaker",
    "SynthOptions",
    "SynthResult",
    "dataset_meta",
    "grid_sha256",
    "map_record",
    "synthesize",
]

#: Scans raycast and written per chunk (about 6 M rays at 360 beams).
CHUNK_SCANS = 16384

_STREAM_POSES, _STREAM_SPLIT, _STREAM_SPATIAL, _STREAM_EFFECTS = 0, 1, 2, 3


@dataclass(frozen=True)
class SynthOptions:
    """What to synthesize (lengths in metres)."""

    n: int = 50_000
    heading: Literal["auto", "fixed", "uniform"] = "auto"  # auto: fixed for 360° scanners, else uniform
    fixed_yaw_rad: float = 0.0
    clearance_m: float = 0.2
    unknown: Literal["occupied", "free", "no_return"] = "occupied"
    sampling: Literal["uniform", "grid"] = "uniform"
    grid_step_m: float | None = None
    val_fraction: float = 0.2
    split_block_m: float = 2.0
    effects: SensorEffects = field(default_factory=SensorEffects)
    seed: int = 0

    def __post_init__(self) -> None:
        if not isinstance(self.n, int) or self.n <= 0:
            raise UsageError(f"--n must be a positive number of scans, got {self.n}")
        if not 0.0 < self.val_fraction < 1.0:
            raise UsageError(f"the validation fraction must lie in (0, 1), got {self.val_fraction}")
        if self.clearance_m < 0:
            raise UsageError(f"clearance must be >= 0 m, got {self.clearance_m}")
        if self.split_block_m <= 0:
            raise UsageError(f"the split block size must be > 0 m, got {self.split_block_m}")
        if self.heading not in ("auto", "fixed", "uniform"):
            raise UsageError(f"heading must be auto, fixed or uniform, got {self.heading!r}")
        if self.unknown not in ("occupied", "free", "no_return"):
            raise UsageError(f"unknown must be occupied, free or no_return, got {self.unknown!r}")

    def resolved_heading(self, scanner: ScannerModel) -> Literal["fixed", "uniform"]:
        if self.heading == "auto":
            return "fixed" if scanner.is_full_circle else "uniform"
        return self.heading

    def as_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["effects"] = self.effects.as_dict()
        return d


@dataclass(frozen=True)
class SynthResult:
    path: Path
    n: int
    beams: int
    seconds: float
    rays_per_s: float
    meta: dict[str, Any]


class ScanMaker:
    """Scans of one scanner in one map, a chunk of laser poses at a time.

    :meth:`scans_at` raycasts the poses, lets unmapped obstacles that stand in every scan
    (``static_obstacles``, :func:`mapkit.recordings.simulate.simulate`'s people and boxes) hide
    the walls behind them, applies the sensor effects and encodes the result the way the
    scanner's driver does. The raycaster (its lookup table) is built once, here.

    Args:
        m: the map.
        scanner: the scanner model: beam angles, range limits, no-return encoding.
        effects: the sensor effects (default: none).
        unknown: what a ray that reaches an unknown cell measures: ``"occupied"``, a return
            there; ``"free"``, it goes on (:class:`~mapkit.scans.raycast.Raycaster`);
            ``"no_return"``, nothing: the map is unknown there because the mapping scans saw
            nothing (too far, glass, a dark surface), so a real scanner would see nothing
            either. A ray stopped by an unknown cell before any occupied one is a no return.
        threads: raycasting threads (``None``: :func:`mapkit.threads.choose_threads`).
    """

    def __init__(
        self,
        m: OccupancyMap,
        scanner: ScannerModel,
        effects: SensorEffects | None = None,
        *,
        unknown: Literal["occupied", "free", "no_return"] = "occupied",
        threads: int | None = None,
    ) -> None:
        self.map = m
        self.scanner = scanner
        self.effects = effects if effects is not None else SensorEffects()
        self.threads = threads
        self.angles_rad = scanner.angles_array()
        self.unknown = unknown
        self.caster = Raycaster(m, unknown="free" if unknown == "free" else "occupied")
        self._through_unknown = Raycaster(m, unknown="free") if unknown == "no_return" else None
        self.cast_seconds = 0.0
        """Time spent raycasting so far (effects and encoding not included), seconds."""

    def scans_at(
        self,
        T_map_laser: NDArray[np.float64],
        rng: np.random.Generator,
        *,
        static_obstacles: UnmappedObstacles | None = None,
        encode: bool = True,
    ) -> NDArray[np.float32]:
        """``(n, B)`` float32 scans taken at laser poses ``T_map_laser`` ``(n, 3)``.

        ``rng`` draws the sensor effects (untouched when they are all off).
        ``static_obstacles`` holds ``n`` scans' worth of unmapped obstacles. With ``encode``
        a no return is written as the scanner writes it (:meth:`ScannerModel.encode_no_return`,
        what a dataset or a bag stores); without it, as ``+inf`` with the range limits
        applied (what training consumes).
        """
        sc = self.scanner
        tc = time.perf_counter()
        raw = self.caster.cast(T_map_laser, self.angles_rad, sc.range_max_m, threads=self.threads)
        if self._through_unknown is not None:  # stopped by an unknown cell: no return
            past = self._through_unknown.cast(
                T_map_laser, self.angles_rad, sc.range_max_m, threads=self.threads
            )
            raw[raw < past] = np.inf
        self.cast_seconds += time.perf_counter() - tc
        if static_obstacles is not None:
            hit = obstacle_ranges(static_obstacles, T_map_laser, self.angles_rad)
            raw = np.minimum(raw, hit).astype(np.float32)
        # encode_no_return applies the range limits itself; raw scans get them from apply_effects
        if not encode or not self.effects.is_noop():
            raw = apply_effects(
                raw,
                T_map_laser,
                self.angles_rad,
                self.map,
                self.effects,
                rng,
                range_min_m=sc.range_min_m,
                range_max_m=sc.range_max_m,
                caster=self.caster,
            )
        return sc.encode_no_return(raw) if encode else raw


def _rng(seed: int, stream: int, *extra: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence(entropy=seed, spawn_key=(stream, *extra)))


def synthesize(
    m: OccupancyMap,
    scanner: ScannerModel,
    out_dir: str | Path,
    options: SynthOptions | None = None,
    *,
    region: NDArray[np.bool_] | None = None,
    force: bool = False,
    threads: int | None = None,
    progress: Callable[[int], None] | None = None,
    preview_scans: int = 6,
) -> SynthResult:
    """Write a dataset for ``scanner`` in map ``m`` to ``out_dir`` (see :mod:`mapkit.scans.dataset`).

    ``region`` optionally restricts sampling to ``(H, W)`` allowed cells. ``progress`` is
    called with the number of scans finished after each chunk.
    """
    from mapkit.scans.preview import dataset_preview_png

    check_writable(Path(out_dir), force=force)  # refuse an existing output before any work
    opts = options or SynthOptions()
    heading = opts.resolved_heading(scanner)
    t0 = time.perf_counter()
    # sample_poses restricts itself to the reachable free space (reachable_free_mask) at the
    # clearance, intersected with ``region`` when given
    poses = sample_poses(
        m,
        opts.n,
        _rng(opts.seed, _STREAM_POSES),
        clearance_m=opts.clearance_m,
        heading=heading,
        fixed_yaw_rad=opts.fixed_yaw_rad,
        region=region,
        method=opts.sampling,
        grid_step_m=opts.grid_step_m,
    )
    n = int(poses.shape[0])
    split = split_random(n, _rng(opts.seed, _STREAM_SPLIT), val_fraction=opts.val_fraction)
    split_sp = split_spatial(
        poses, m, _rng(opts.seed, _STREAM_SPATIAL), val_fraction=opts.val_fraction, block_m=opts.split_block_m
    )
    maker = ScanMaker(m, scanner, opts.effects, unknown=opts.unknown, threads=threads)
    beams = maker.angles_rad.size
    T_base_laser = scanner.T_base_laser.as_array()
    meta = dataset_meta(
        m, scanner, {**opts.as_dict(), "heading_resolved": heading}, split, split_sp,
        seed=opts.seed, block_m=opts.split_block_m,
    )  # fmt: skip
    with atomic_directory(Path(out_dir), force=force) as tmp:
        ranges = np.lib.format.open_memmap(tmp / "ranges.npy", mode="w+", dtype=np.float32, shape=(n, beams))
        for chunk, start in enumerate(range(0, n, CHUNK_SCANS)):
            stop = min(n, start + CHUNK_SCANS)
            laser = se2_compose(poses[start:stop], T_base_laser)
            ranges[start:stop] = maker.scans_at(laser, _rng(opts.seed, _STREAM_EFFECTS, chunk))
            if progress is not None:
                progress(stop)
        ranges.flush()
        preview = dataset_preview_png(m, poses, np.asarray(ranges[:preview_scans]), scanner, preview_scans)
        del ranges
        np.save(tmp / "poses.npy", poses)
        np.save(tmp / "split.npy", split)
        np.save(tmp / "split_spatial.npy", split_sp)
        if region is not None:  # training's fresh poses sample the same region
            np.save(tmp / "region.npy", np.asarray(region, dtype=bool))
        (tmp / "preview.png").write_bytes(preview)
        seconds = time.perf_counter() - t0
        rays_per_s = n * beams / max(maker.cast_seconds, 1e-9)
        meta["timing"] = {"seconds": seconds, "raycast_seconds": maker.cast_seconds, "rays_per_s": rays_per_s}
        (tmp / "meta.json").write_text(json.dumps(meta, indent=2) + "\n", encoding="utf-8")
    return SynthResult(
        path=Path(out_dir),
        n=n,
        beams=beams,
        seconds=seconds,
        rays_per_s=rays_per_s,
        meta=meta,
    )


def dataset_meta(
    m: OccupancyMap,
    scanner: ScannerModel,
    options: dict[str, Any],
    split: NDArray[np.uint8],
    split_sp: NDArray[np.uint8],
    *,
    seed: int,
    block_m: float,
) -> dict[str, Any]:
    """A dataset's ``meta.json`` (:mod:`mapkit.scans.dataset`): format, scanner, map, the
    ``options`` that made it (with ``heading_resolved``), seed and split counts; ``synthesize``
    and ``mapkit label`` (:mod:`mapkit.localize.label`) both write it."""
    return {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "tool": f"mapkit {__version__}",
        "n": int(split.shape[0]),
        "beams": scanner.beam_count,
        "scanner": scanner.as_dict(),
        "map": map_record(m),
        "options": options,
        "seed": seed,
        "splits": {
            "split.npy": {"kind": "random", "train": int((split == 0).sum()), "val": int((split == 1).sum())},
            "split_spatial.npy": {
                "kind": "spatial",
                "block_m": block_m,
                "train": int((split_sp == 0).sum()),
                "val": int((split_sp == 1).sum()),
            },
        },
        "frames": "poses.npy holds T_map_base; each scan was taken from T_map_base * scanner.T_base_laser",
    }


def map_record(m: OccupancyMap) -> dict[str, Any]:
    """A dataset's ``meta["map"]``: the map file, size, resolution, origin and checksums
    (``grid_sha256`` is what training and labelled datasets are checked against)."""
    info: dict[str, Any] = {
        "path": str(m.source_path.resolve()) if m.source_path else None,
        "size_px": [m.width_px, m.height_px],
        "resolution_m": m.resolution_m,
        "origin": [m.origin.x_m, m.origin.y_m, m.origin.yaw_rad],
        "grid_sha256": grid_sha256(m),
    }
    if m.source_path is not None:
        info["yaml_sha256"] = sha256_file(m.source_path)
        info["image_sha256"] = sha256_file(image_path_of(m.source_path))
    if "T_clean_source" in m.mapkit_meta:
        info["T_clean_source"] = list(m.mapkit_meta["T_clean_source"])
    return info


def grid_sha256(m: OccupancyMap) -> str:
    import hashlib

    h = hashlib.sha256()
    h.update(np.asarray(m.grid.shape, dtype=np.int64).tobytes())
    h.update(m.grid.tobytes())
    h.update(np.asarray([m.resolution_m, m.origin.x_m, m.origin.y_m, m.origin.yaw_rad]).tobytes())
    return h.hexdigest()
