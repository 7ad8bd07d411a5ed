"""`mapkit simulate`: drive a robot through a map and record a bag, to evaluate without a robot.

:func:`simulate` does it in four steps, all deterministic for the seed:

1. **Route**: the robot's configuration space is the free space with ``clearance_m`` to any
   occupied or unknown cell (:func:`mapkit.scans.sampling.reachable_free_mask`, 4-connected); it
   starts on a random cell of the largest region (or at ``start_xy``). From there it picks
   waypoints at a geodesic distance of :data:`WAYPOINT_RANGE_M` (breadth-first search over
   that space), preferring the one whose route leaves most nearly in the direction the
   robot already drives, and joins them by their grid paths.
2. **Smoothing**: the joined grid path is pulled taut and smooth by an elastic band
   (repeated Laplacian smoothing in which a point that would come closer than the clearance,
   checked exactly with :func:`mapkit.scans.sampling.clearance_ok`, stays where it was).
3. **Timing**: the robot drives the route at ``speed_m_s``, slowing down in tight turns so
   that the lateral acceleration stays below ``max_lateral_accel_m_s2``; it is sampled at
   ``rate_hz``. The heading follows the direction of motion, smoothed, so turns are smooth.
   Every sampled position is checked exactly against the clearance.
4. **Scans**: :meth:`mapkit.scans.synth.ScanMaker.scans_at` (as in ``mapkit synth``) raycasts
   from ``T_map_base * T_base_laser`` for the scanner model, with optional unmapped people and
   boxes standing in the map for the whole run (``people``, ``boxes``: placed in free space
   near the route, never on it) and the sensor effects of
   :class:`mapkit.scans.effects.SensorEffects` (noise, dropouts, spurious returns, quantization,
   and per-scan random obstacles with ``obstacle_fraction``), then written by
   :func:`mapkit.recordings.writer.write_recording`: ``/scan``, ``/ground_truth`` (the base
   pose in the map frame), ``/tf`` and ``/tf_static``.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from mapkit import __version__
from mapkit.errors import UsageError
from mapkit.geometry import se2_compose, wrap_angle
from mapkit.occupancy.occmap import OccupancyMap
from mapkit.scans.effects import (
    BOX_SIDE_RANGE_M,
    PERSON_RADIUS_RANGE_M,
    SensorEffects,
    UnmappedObstacles,
)
from mapkit.scans.sampling import clearance_ok, reachable_free_mask
from mapkit.scans.scanner import ScannerModel

__all__ = ["PlannedTrajectory", "SimulateOptions", "SimulateResult", "plan_trajectory", "simulate"]

#: Geodesic distance of the next waypoint from the current one, metres.
WAYPOINT_RANGE_M = (3.0, 12.0)
#: Candidate waypoints drawn per leg; the one leaving closest to the current heading wins.
WAYPOINT_CANDIDATES = 6
#: Scans raycast per chunk (one random stream per chunk for the sensor effects).
CHUNK_SCANS = 1024
#: Elastic band: iterations and step (0..1) of the Laplacian smoothing.
BAND_ITERATIONS = 200
BAND_STEP = 0.5
#: Smoothing of curvature, heading and speed along the route (Gaussian sigma, metres).
SMOOTH_SIGMA_M = 0.25
#: The slowest the robot drives in a turn, as a fraction of ``speed_m_s``.
MIN_SPEED_FRACTION = 0.2
#: The free region must reach this far from the start (geodesic distance), metres.
MIN_EXTENT_M = 1.0
#: Most attempts at a route long enough for the drive (each longer than the last).
ROUTE_ROUNDS = 6
#: Placement attempts per static obstacle.
PLACE_ATTEMPTS = 64
#: Default start of the recording: 2023-11-14 22:13:20 UTC, integer nanoseconds.
DEFAULT_START_NS = 1_700_000_000_000_000_000

_STREAM_ROUTE, _STREAM_OBSTACLES, _STREAM_EFFECTS = 0, 1, 2

Progress = Callable[[str, int, int], None]


@dataclass(frozen=True)
class SimulateOptions:
    """What to simulate (lengths in metres, times in seconds unless named ``_ns``).

    ``n_scans`` wins over ``duration_s`` when given. ``people`` and ``boxes`` are static
    unmapped obstacles for the whole run; ``effects`` are the per-scan sensor effects of
    ``mapkit synth`` (its ``obstacle_fraction`` adds random obstacles to single scans).
    """

    duration_s: float = 60.0
    n_scans: int | None = None
    rate_hz: float = 10.0
    speed_m_s: float = 0.5
    max_lateral_accel_m_s2: float = 0.5
    clearance_m: float = 0.3
    unknown: Literal["occupied", "free"] = "occupied"
    start_xy: tuple[float, float] | None = None
    people: int = 0
    boxes: int = 0
    effects: SensorEffects = field(default_factory=SensorEffects)
    start_ns: int = DEFAULT_START_NS
    seed: int = 0

    def __post_init__(self) -> None:
        def positive(name: str, v: object) -> None:
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
                raise UsageError(f"{name} must be a positive number, got {v!r}")

        positive("duration (s)", self.duration_s)
        positive("rate (Hz)", self.rate_hz)
        positive("speed (m/s)", self.speed_m_s)
        positive("max lateral acceleration (m/s²)", self.max_lateral_accel_m_s2)
        positive("clearance (m)", self.clearance_m)
        if self.n_scans is not None and (
            isinstance(self.n_scans, bool) or not isinstance(self.n_scans, int) or self.n_scans < 1
        ):
            raise UsageError(f"the number of scans must be a positive whole number, got {self.n_scans!r}")
        if self.rate_hz > 1000:
            raise UsageError(f"rate must be at most 1000 Hz, got {self.rate_hz:g}")
        for name in ("people", "boxes"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or not 0 <= v <= 200:
                raise UsageError(f"{name} must be a whole number in 0..200, got {v!r}")
        if self.unknown not in ("occupied", "free"):
            raise UsageError(f"unknown must be occupied or free, got {self.unknown!r}")
        if not isinstance(self.effects, SensorEffects):
            raise UsageError("effects must be a SensorEffects")
        if isinstance(self.start_ns, bool) or not isinstance(self.start_ns, int) or self.start_ns < 0:
            raise UsageError(f"start_ns must be a whole number of nanoseconds >= 0, got {self.start_ns!r}")
        if self.n > 10_000_000:
            raise UsageError(f"{self.n} scans is too many for one recording (at most 10,000,000)")

    @property
    def n(self) -> int:
        """Number of scans: ``n_scans``, else ``round(duration_s * rate_hz)`` (at least 1)."""
        if self.n_scans is not None:
            return self.n_scans
        return max(1, round(self.duration_s * self.rate_hz))

    @property
    def period_ns(self) -> int:
        """Time between scans, integer nanoseconds."""
        return round(1e9 / self.rate_hz)

    def as_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["effects"] = self.effects.as_dict()
        return d


@dataclass(frozen=True, eq=False)
class PlannedTrajectory:
    """A sampled drive: ``T_map_base[k]`` at ``stamp_ns[k]`` (``(N, 3)``, ``(N,)`` int64)."""

    stamp_ns: NDArray[np.int64] = field(repr=False)
    T_map_base: NDArray[np.float64] = field(repr=False)
    length_m: float
    """Distance driven between the first and the last sample."""


@dataclass(frozen=True)
class SimulateResult:
    path: Path
    n: int
    beams: int
    duration_s: float
    length_m: float
    seconds: float
    obstacles_placed: int
    obstacles_unplaced: int
    trajectory: PlannedTrajectory = field(repr=False)


def _rng(seed: int, stream: int, *extra: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence(entropy=seed, spawn_key=(stream, *extra)))


# ============================================================ route on the grid


def _bfs(mask: NDArray[np.bool_], start: tuple[int, int], max_levels: int) -> NDArray[np.int32]:
    """``(H, W)`` 4-connected breadth-first levels from ``start`` inside ``mask``; -1 unreached.

    Grows one ring per iteration with a dilation, in the window around the ring only.
    """
    import cv2

    h, w = mask.shape
    level = np.full((h, w), -1, dtype=np.int32)
    r, c = start
    level[r, c] = 0
    frontier = np.zeros((h, w), dtype=np.uint8)
    frontier[r, c] = 1
    r0, r1, c0, c1 = r, r + 1, c, c + 1
    cross = cv2.getStructuringElement(cv2.MORPH_CROSS, (3, 3))
    for k in range(1, max_levels + 1):
        r0, r1, c0, c1 = max(r0 - 1, 0), min(r1 + 1, h), max(c0 - 1, 0), min(c1 + 1, w)
        win = (slice(r0, r1), slice(c0, c1))
        grown = cv2.dilate(frontier[win], cross) > 0
        new = grown & mask[win] & (level[win] < 0)
        frontier[win] = 0
        if not new.any():
            break
        level[win][new] = k
        frontier[win][new] = 1
        rows, cols = np.nonzero(new)
        r0, r1 = r0 + int(rows.min()), r0 + int(rows.max()) + 1
        c0, c1 = c0 + int(cols.min()), c0 + int(cols.max()) + 1
    return level


def _backtrack(level: NDArray[np.int32], goal: tuple[int, int], start: tuple[int, int]) -> NDArray[np.intp]:
    """``(L + 1, 2)`` cells ``(row, col)`` from ``start`` to ``goal`` down the BFS levels.

    Of the neighbours one level lower, the one nearest the straight line to the start is
    taken (the nearest to the start itself), which keeps staircases close to diagonals.
    """
    h, w = level.shape
    r, c = goal
    cells = [(r, c)]
    k = int(level[r, c])
    sr, sc = start
    while k > 0:
        best: tuple[int, int] | None = None
        best_d = math.inf
        for dr, dc in ((1, 0), (-1, 0), (0, 1), (0, -1)):
            rr, cc = r + dr, c + dc
            if 0 <= rr < h and 0 <= cc < w and level[rr, cc] == k - 1:
                d = (rr - sr) ** 2 + (cc - sc) ** 2
                if d < best_d:
                    best, best_d = (rr, cc), d
        if best is None:  # cannot happen for BFS levels
            break
        r, c = best
        cells.append(best)
        k -= 1
    return np.asarray(cells[::-1], dtype=np.intp)


def _region(
    m: OccupancyMap, clearance_m: float, margin_m: float, start_xy: tuple[float, float] | None
) -> NDArray[np.bool_]:
    """``(H, W)`` cells the route may use: the 4-connected region with ``clearance_m +
    margin_m`` that holds ``start_xy``, else the largest one. Errors name ``clearance_m``."""
    import cv2

    where = m.source_path.name if m.source_path is not None else "the map"
    nowhere = UsageError(f"no free space with {clearance_m:g} m clearance in {where}: nowhere to drive")
    if start_xy is not None:
        try:
            reachable_free_mask(m, clearance_m=clearance_m, seed_xy=start_xy)  # the user's words
            return reachable_free_mask(m, clearance_m=clearance_m + margin_m, seed_xy=start_xy)
        except UsageError as err:
            text = (
                str(err)
                .removeprefix("seed_xy ")
                .replace(f"{clearance_m + margin_m:.2f} m", f"{clearance_m:g} m")
            )
            raise UsageError(f"start {text}") from None
    mask = reachable_free_mask(m, clearance_m=clearance_m + margin_m, min_region_area_m2=0.0)
    n, labels = cv2.connectedComponents(mask.astype(np.uint8), connectivity=4, ltype=cv2.CV_32S)
    if n <= 1:
        raise nowhere
    counts = np.bincount(labels.ravel())
    counts[0] = 0
    return np.asarray(labels == int(np.argmax(counts)))


def _direction(
    points: NDArray[np.float64], at_start: bool, reach_m: float = 1.0
) -> NDArray[np.float64] | None:
    """Unit direction of the first (or last) ``reach_m`` of a polyline; ``None`` if it has no length."""
    pts = points if at_start else points[::-1]
    d = np.linalg.norm(pts - pts[0], axis=1)
    far = np.flatnonzero(d >= reach_m)
    v = pts[far[0] if far.size else -1] - pts[0]
    n = float(np.hypot(*v))
    if n == 0:
        return None
    return np.asarray(v / n * (1.0 if at_start else -1.0), dtype=np.float64)


def _grid_route(
    m: OccupancyMap,
    mask: NDArray[np.bool_],
    rng: np.random.Generator,
    length_m: float,
    start_xy: tuple[float, float] | None,
    clearance_m: float,
) -> NDArray[np.float64]:
    """``(K, 2)`` cell centres (map frame) of a 4-connected route of at least ``length_m`` in ``mask``."""
    res = m.resolution_m
    rows, cols = np.nonzero(mask)
    if start_xy is not None:
        sr, sc = m.world_to_cell(np.asarray(start_xy, dtype=np.float64))
        d = (rows - int(sr)) ** 2 + (cols - int(sc)) ** 2
        i = int(np.argmin(d))
    else:
        i = int(rng.integers(rows.size))
    cur = (int(rows[i]), int(cols[i]))
    lo_px = WAYPOINT_RANGE_M[0] / res
    hi_px = max(WAYPOINT_RANGE_M[1] / res, lo_px + 1)
    legs: list[NDArray[np.float64]] = [m.cell_centers_world(np.array([cur[0]]), np.array([cur[1]]))]
    total = 0.0
    heading: NDArray[np.float64] | None = None
    while total < length_m:
        level = _bfs(mask, cur, math.ceil(hi_px))
        top = int(level.max())
        if top <= 0 or (heading is None and len(legs) == 1 and top * res < MIN_EXTENT_M):
            raise UsageError(
                f"the free space with {clearance_m:g} m clearance around the start reaches only "
                f"{top * res:.2f} m: too small to drive in (lower the clearance or start elsewhere)"
            )
        lo = min(int(lo_px), max(1, top // 2))
        cand_r, cand_c = np.nonzero(level >= lo)
        pick = rng.choice(cand_r.size, size=min(WAYPOINT_CANDIDATES, cand_r.size), replace=False)
        routes = []
        for j in np.sort(pick):
            cells = _backtrack(level, (int(cand_r[j]), int(cand_c[j])), cur)
            pts = m.cell_centers_world(cells[:, 0], cells[:, 1])
            d0 = _direction(pts, at_start=True)
            routes.append((0.0 if heading is None or d0 is None else float(heading @ d0), pts))
        best = max(routes, key=lambda sr: sr[0])[1]  # the first of equals: deterministic
        legs.append(best[1:])
        total += res * (best.shape[0] - 1)
        heading = _direction(best, at_start=False)
        r, c = m.world_to_cell(best[-1])
        cur = (int(r), int(c))
    return np.concatenate(legs)


# ============================================================ smoothing and timing


def _band(
    m: OccupancyMap, pts: NDArray[np.float64], clearance_m: float, iterations: int = BAND_ITERATIONS
) -> NDArray[np.float64]:
    """Elastic band: Laplacian smoothing, ends fixed, no point moved closer than ``clearance_m``."""
    p = pts.copy()
    if p.shape[0] < 3:
        return p
    for _ in range(iterations):
        target = p[1:-1] + BAND_STEP * (0.5 * (p[:-2] + p[2:]) - p[1:-1])
        ok = clearance_ok(m, target, clearance_m)
        p[1:-1][ok] = target[ok]
    return p


def _resample(pts: NDArray[np.float64], step_m: float) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Points every ``step_m`` of arc length along a polyline, and their arc lengths ``s``."""
    seg = np.hypot(*np.diff(pts, axis=0).T)
    keep = np.concatenate([[True], seg > 1e-12])
    pts = pts[keep]
    s = np.concatenate([[0.0], np.cumsum(seg[seg > 1e-12])])
    at = np.arange(0.0, s[-1] + 1e-12, step_m)
    if at.size == 0 or at[-1] < s[-1]:
        at = np.append(at, s[-1])
    return np.column_stack([np.interp(at, s, pts[:, 0]), np.interp(at, s, pts[:, 1])]), at


def _gauss(x: NDArray[np.float64], sigma: float) -> NDArray[np.float64]:
    """Gaussian smoothing of a 1D signal (sigma in samples), edges held at their values."""
    if sigma <= 0 or x.size < 2:
        return x.copy()
    r = max(1, math.ceil(3 * sigma))
    k = np.exp(-0.5 * (np.arange(-r, r + 1) / sigma) ** 2)
    k /= k.sum()
    padded = np.concatenate([np.full(r, x[0]), x, np.full(r, x[-1])])
    return np.convolve(padded, k, mode="valid")


def _timed(
    route: NDArray[np.float64], step_m: float, opts: SimulateOptions
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """Along the resampled route: arc length ``s``, time ``t(s)`` and smoothed heading ``yaw(s)``."""
    xy, s = _resample(route, step_m)
    d = np.diff(xy, axis=0)
    yaw_seg = np.unwrap(np.arctan2(d[:, 1], d[:, 0])) if d.shape[0] else np.zeros(1)
    yaw_pts = np.concatenate([[yaw_seg[0]], 0.5 * (yaw_seg[:-1] + yaw_seg[1:]), [yaw_seg[-1]]])
    sigma = SMOOTH_SIGMA_M / step_m
    yaw = _gauss(yaw_pts, sigma)
    curvature = np.abs(np.gradient(yaw, s)) if s.size > 1 else np.zeros(1)
    v_max = opts.speed_m_s
    with np.errstate(divide="ignore"):
        v = np.minimum(v_max, np.sqrt(opts.max_lateral_accel_m_s2 / curvature))
    v = np.maximum(_gauss(np.maximum(v, MIN_SPEED_FRACTION * v_max), sigma), MIN_SPEED_FRACTION * v_max)
    ds = np.diff(s)
    t = np.concatenate([[0.0], np.cumsum(ds / (0.5 * (v[:-1] + v[1:])))])
    return np.column_stack([xy, yaw]), s, t


def plan_trajectory(m: OccupancyMap, opts: SimulateOptions, rng: np.random.Generator) -> PlannedTrajectory:
    """The robot's drive (steps 1-3 of the module docstring): ``opts.n`` base poses.

    Every position has at least ``opts.clearance_m`` of exact clearance. Raises
    :class:`UsageError` when the map has no free space at that clearance to drive in.
    """
    res = m.resolution_m
    n = opts.n
    need_s = (n - 1) / opts.rate_hz
    for margin_cells in (0.2, 0.5, 1.0):
        clr = opts.clearance_m + margin_cells * res
        mask = _region(m, opts.clearance_m, (margin_cells + 0.5) * res, opts.start_xy)
        want_m = 1.6 * opts.speed_m_s * need_s + 1.0
        for _ in range(ROUTE_ROUNDS):
            raw = _grid_route(m, mask, rng, want_m, opts.start_xy, opts.clearance_m)
            band = _band(m, raw, clr)
            path, _s, t = _timed(band, res, opts)
            if t[-1] >= need_s:
                break
            # too short once smoothed (U-turns fold up, turns are slow): plan a longer one
            want_m = min(
                want_m * min(3.0, max(1.3, 1.2 * need_s / max(t[-1], 1e-9))),
                20.0 * opts.speed_m_s * need_s + 20.0,
            )
        t_k = np.arange(n, dtype=np.float64) / opts.rate_hz
        x = np.interp(t_k, t, path[:, 0])
        y = np.interp(t_k, t, path[:, 1])
        yaw = wrap_angle(np.interp(t_k, t, path[:, 2]))
        xy = np.column_stack([x, y])
        if bool(clearance_ok(m, xy, opts.clearance_m).all()):
            stamps = opts.start_ns + opts.period_ns * np.arange(n, dtype=np.int64)
            length = float(np.hypot(*np.diff(xy, axis=0).T).sum()) if n > 1 else 0.0
            return PlannedTrajectory(stamps, np.column_stack([xy, yaw]), length)
    raise UsageError(  # the margins above make this unreachable in practice
        f"could not plan a route that keeps {opts.clearance_m:g} m clearance; try a smaller clearance"
    )


# ============================================================ obstacles standing in the map


def _static_obstacles(
    m: OccupancyMap,
    sensor_xy: NDArray[np.float64],
    people: int,
    boxes: int,
    effects: SensorEffects,
    rng: np.random.Generator,
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64], NDArray[np.float64], int]:
    """People ``(P, 2)`` centres and ``(P,)`` radii, boxes ``(Q, 3)`` poses and ``(Q, 2)`` half sides.

    Each stands in free space (its bounding disc clear of occupied and unknown cells), within
    ``effects.obstacle_radius_m`` of some sensor position and farther than its bounding
    radius plus ``effects.robot_radius_m`` from every one (``sensor_xy``: ``(N, 2)``, base
    and laser positions), so the robot never drives into it. Returns also how many found no
    spot in :data:`PLACE_ATTEMPTS` tries (they are left out).
    """
    radius = rng.uniform(*PERSON_RADIUS_RANGE_M, size=people)
    half = 0.5 * rng.uniform(*BOX_SIDE_RANGE_M, size=(boxes, 2))
    box_yaw = rng.uniform(-np.pi, np.pi, size=boxes)
    bound = np.concatenate([radius, np.hypot(half[:, 0], half[:, 1])])
    centre = np.full((bound.size, 2), np.nan)
    free_r, free_c = np.nonzero(m.free_mask)
    pending = np.arange(bound.size)
    step = max(1, sensor_xy.shape[0] // 4000)  # nearest-sensor test on a subsample first
    coarse = sensor_xy[::step]
    for _ in range(PLACE_ATTEMPTS):
        if pending.size == 0 or free_r.size == 0:
            break
        k = rng.integers(free_r.size, size=pending.size)
        jitter = rng.random((pending.size, 2))
        uv = np.column_stack([free_c[k] + jitter[:, 0], free_r[k] + jitter[:, 1]])
        xy = m.grid_to_world(uv)
        ok = clearance_ok(m, xy, bound[pending])
        near = np.full(pending.size, np.inf)
        for i in np.flatnonzero(ok):
            near[i] = float(np.min(np.hypot(*(coarse - xy[i]).T)))
        ok &= near <= effects.obstacle_radius_m
        for i in np.flatnonzero(ok):  # the exact test against every sensor position
            near[i] = float(np.min(np.hypot(*(sensor_xy - xy[i]).T)))
        ok &= near > bound[pending] + effects.robot_radius_m
        centre[pending[ok]] = xy[ok]
        pending = pending[~ok]
    placed = ~np.isnan(centre[:, 0])
    p_ok, b_ok = placed[:people], placed[people:]
    box_pose = np.column_stack([centre[people:], box_yaw])[b_ok]
    return centre[:people][p_ok], radius[p_ok], box_pose, half[b_ok], int((~placed).sum())


def _obstacle_set(
    n: int,
    people_xy: NDArray[np.float64],
    people_r: NDArray[np.float64],
    box_pose: NDArray[np.float64],
    box_half: NDArray[np.float64],
) -> UnmappedObstacles:
    """The same obstacles in each of ``n`` scans (read-only broadcast views)."""

    def rep(a: NDArray[Any]) -> NDArray[Any]:
        return np.broadcast_to(a, (n, *a.shape))

    return UnmappedObstacles(
        affected=np.ones(n, dtype=np.bool_),
        circle_xy_m=rep(people_xy.reshape(-1, 2)),
        circle_radius_m=rep(people_r),
        circle_valid=np.ones((n, people_r.size), dtype=np.bool_),
        box_pose=rep(box_pose.reshape(-1, 3)),
        box_half_m=rep(box_half.reshape(-1, 2)),
        box_valid=np.ones((n, box_half.shape[0]), dtype=np.bool_),
    )


# ============================================================ the recording


def simulate(
    m: OccupancyMap,
    scanner: ScannerModel,
    out_path: str | Path,
    options: SimulateOptions | None = None,
    *,
    force: bool = False,
    threads: int | None = None,
    progress: Progress | None = None,
) -> SimulateResult:
    """Drive through ``m`` and record a bare MCAP file at ``out_path`` (see the module docstring).

    The beams are the scanner's as a LaserScan stores them
    (:func:`mapkit.recordings.writer.laserscan_geometry`), so the model read back from the file casts
    the same rays. ``progress(stage, done, total)`` is called with stage ``"raycast"`` and
    ``"write"`` as scans are done. The output is refused when it exists and ``force`` is
    not set (checked before any work); missing parent directories are created.
    """
    from mapkit.fileio import check_writable, make_parent_dirs
    from mapkit.recordings.writer import RecordingFrames, laserscan_geometry, write_recording
    from mapkit.scans.synth import ScanMaker

    opts = options or SimulateOptions()
    out = Path(out_path)
    if out.suffix != ".mcap":
        raise UsageError(f"{out}: a recording is a bare MCAP file; name it *.mcap")
    check_writable(out, force=force)
    t0 = time.perf_counter()
    model = laserscan_geometry(scanner)
    traj = plan_trajectory(m, opts, _rng(opts.seed, _STREAM_ROUTE))
    n = traj.T_map_base.shape[0]
    laser = se2_compose(traj.T_map_base, model.T_base_laser.as_array())
    placed = unplaced = 0
    statics: tuple[NDArray[np.float64], ...] | None = None
    if opts.people or opts.boxes:
        sensors = np.concatenate([traj.T_map_base[:, :2], laser[:, :2]])
        *found, unplaced = _static_obstacles(
            m, sensors, opts.people, opts.boxes, opts.effects, _rng(opts.seed, _STREAM_OBSTACLES)
        )
        placed = int(found[1].size + found[3].shape[0])
        if placed:
            statics = tuple(found)
    maker = ScanMaker(m, model, opts.effects, unknown=opts.unknown, threads=threads)
    ranges = np.empty((n, model.beam_count), dtype=np.float32)
    for chunk, start in enumerate(range(0, n, CHUNK_SCANS)):
        stop = min(n, start + CHUNK_SCANS)
        ranges[start:stop] = maker.scans_at(
            laser[start:stop],
            _rng(opts.seed, _STREAM_EFFECTS, chunk),
            static_obstacles=_obstacle_set(stop - start, *statics) if statics is not None else None,
        )
        if progress is not None:
            progress("raycast", stop, n)
    make_parent_dirs(out)  # -o runs/a.mcap: runs/ appears once there is something to write

    def wrote(done: int) -> None:
        if progress is not None:
            progress("write", done, n)

    about = {
        "tool": f"mapkit {__version__}",
        "map": {
            "path": str(m.source_path) if m.source_path is not None else None,
            "size_px": [m.width_px, m.height_px],
            "resolution_m": m.resolution_m,
            "origin": list(m.origin.as_array()),
        },
        "scanner": model.as_dict(),
        "options": opts.as_dict(),
        "frames": "/ground_truth is T_map_base; the laser is at T_map_base * T_base_laser (/tf_static)",
    }
    write_recording(
        out,
        custom_data={"mapkit.recordings.simulate": json.dumps(about, sort_keys=True)},
        ground_truth_map=m,  # states the map frame of /ground_truth (mapkit.map_frame)
        stamp_ns=traj.stamp_ns,
        ranges_m=ranges,
        T_map_base=traj.T_map_base,
        scanner=model,
        frames=RecordingFrames(),
        scan_period_s=1.0 / opts.rate_hz,
        force=force,
        progress=wrote,
    )
    return SimulateResult(
        path=out,
        n=n,
        beams=model.beam_count,
        duration_s=(int(traj.stamp_ns[-1]) - int(traj.stamp_ns[0])) / 1e9,
        length_m=traj.length_m,
        seconds=time.perf_counter() - t0,
        obstacles_placed=placed,
        obstacles_unplaced=unplaced,
        trajectory=traj,
    )
