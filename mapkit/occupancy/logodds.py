"""Occupancy mapping with known poses: log-odds ray updates from scans at their laser poses.

Every scan is cast into the grid from its laser pose ``T_map_laser``: the cells a beam passes
through are seen free, the cell it ends in is seen occupied. Each observation adds a constant
to the cell's log-odds ``l = log(p / (1 - p))`` (the standard inverse sensor model of Thrun,
Burgard and Fox, *Probabilistic Robotics*, ch. 9), starting from ``l = 0`` (``p = 0.5``,
unknown):

* ``l_occ = +0.85`` (``p = 0.70``) for the end cell of a return, ``l_free = -0.40`` (``p =
  0.40``) for every cell before it; the sum is clamped to ``[l_min, l_max] = [-2.0, +3.5]``
  (``p`` in ``[0.12, 0.97]``) so that a wall that was once a person's legs, or a door that
  opened, can change its mind within a few scans;
* **one update per cell per scan**: the hits of a scan go first, so a wall cell that one beam
  ends in and a neighbouring beam grazes counts as hit in that scan; a cell that many beams
  of one scan cross (near the robot) counts once. Scans therefore weigh alike, however
  densely their beams fall;
* a return longer than ``max_range_m`` (default: the scanner's ``range_max``) frees the cells
  up to ``max_range_m`` and hits nothing;
* **a beam with no return** frees its cells up to ``miss_clear_m`` metres, and by default
  (``miss_clear_m = 0``) **nothing at all**: a miss may be glass, a black surface, a dropout
  or open space, and clearing up to ``range_max`` (80 m for the Intel recording) would carve
  free space through walls the scanner did not see. Give a distance when the misses of a
  recording are open space (``mapkit map-from-bag --miss-clear 5``).

The result is thresholded like map_server reads a map: occupied where ``p >
occupied_thresh`` (0.65: one hit more than misses), free where ``p < free_thresh`` (0.196:
four free looks more than hits), else unknown (never seen, or seen both ways about equally).

The grid is axis-aligned in the poses' frame (origin yaw 0), its lower-left corner on a
multiple of the resolution, covering the laser positions and every cell a beam updates plus
``margin_m``. :func:`plan_grid` refuses a grid of more than ``max_cells`` cells, or one whose
arrays would not fit in the memory available now, before anything is allocated.

Numpy here; the ray walk is the compiled kernel in :mod:`mapkit.occupancy._logodds_numba`
(one pass over the scans in order: deterministic).
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from mapkit.errors import UsageError
from mapkit.geometry import Pose2D
from mapkit.occupancy.occmap import (
    DEFAULT_FREE_THRESH,
    DEFAULT_OCCUPIED_THRESH,
    FREE,
    OCCUPIED,
    UNKNOWN,
    OccupancyMap,
)

__all__ = [
    "BYTES_PER_CELL",
    "GridPlan",
    "LogOddsGrid",
    "LogOddsOptions",
    "integrate_scans",
    "logit",
    "occupied_within",
    "plan_grid",
    "trinary_from_log_odds",
]

#: Memory a cell needs while a map is made and written: log-odds (4), scan stamp (8),
#: observed flag (1), the trinary grid (1) and its image and encoding buffers (2), rounded up.
BYTES_PER_CELL = 16

#: Scans per kernel call (the progress bar advances this often).
_CHUNK_SCANS = 256


def logit(p: float) -> float:
    """``log(p / (1 - p))`` for ``0 < p < 1``."""
    return math.log(p / (1.0 - p))


@dataclass(frozen=True)
class LogOddsOptions:
    """How scans become a map (see the module docstring; lengths in metres).

    ``max_range_m`` ``None``: the scanner's ``range_max``. ``miss_clear_m`` 0: beams without a
    return clear nothing. ``max_cells``: the largest grid :func:`plan_grid` accepts.
    """

    resolution_m: float = 0.05
    l_occ: float = 0.85
    l_free: float = -0.4
    l_min: float = -2.0
    l_max: float = 3.5
    occupied_thresh: float = DEFAULT_OCCUPIED_THRESH
    free_thresh: float = DEFAULT_FREE_THRESH
    max_range_m: float | None = None
    miss_clear_m: float = 0.0
    margin_m: float = 0.5
    max_cells: int = 200_000_000

    def __post_init__(self) -> None:
        def finite(name: str, v: object) -> float:
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise UsageError(f"{name} must be a finite number, got {v!r}")
            return float(v)

        if not finite("the resolution (m)", self.resolution_m) > 0:
            raise UsageError(f"the resolution must be > 0 m, got {self.resolution_m!r}")
        if not finite("l_occ", self.l_occ) > 0:
            raise UsageError(f"l_occ must be > 0 (a hit raises the log-odds), got {self.l_occ!r}")
        if not finite("l_free", self.l_free) < 0:
            raise UsageError(f"l_free must be < 0 (a free look lowers the log-odds), got {self.l_free!r}")
        if not finite("l_min", self.l_min) < 0 < finite("l_max", self.l_max):
            raise UsageError(f"the clamp needs l_min < 0 < l_max, got [{self.l_min!r}, {self.l_max!r}]")
        occ = finite("occupied_thresh", self.occupied_thresh)
        free = finite("free_thresh", self.free_thresh)
        if not 0.0 < free < occ < 1.0:
            raise UsageError(f"thresholds need 0 < free < occupied < 1, got free {free}, occupied {occ}")
        if self.max_range_m is not None and not finite("the maximum range (m)", self.max_range_m) > 0:
            raise UsageError(f"the maximum range must be > 0 m, got {self.max_range_m!r}")
        if not finite("the miss clearing range (m)", self.miss_clear_m) >= 0:
            raise UsageError(f"the miss clearing range must be >= 0 m, got {self.miss_clear_m!r}")
        if not finite("the margin (m)", self.margin_m) >= 0:
            raise UsageError(f"the margin must be >= 0 m, got {self.margin_m!r}")
        if isinstance(self.max_cells, bool) or not isinstance(self.max_cells, int) or self.max_cells < 1:
            raise UsageError(f"max_cells must be a whole number >= 1, got {self.max_cells!r}")

    def as_dict(self) -> dict[str, Any]:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}


@dataclass(frozen=True)
class GridPlan:
    """The grid :func:`integrate_scans` fills: ``height_px x width_px`` cells of
    ``resolution_m``, lower-left corner at ``(x0_m, y0_m)`` in the poses' frame (yaw 0)."""

    x0_m: float
    y0_m: float
    width_px: int
    height_px: int
    resolution_m: float

    @property
    def cells(self) -> int:
        return self.width_px * self.height_px

    @property
    def origin(self) -> Pose2D:
        return Pose2D(self.x0_m, self.y0_m, 0.0)


@dataclass(frozen=True, eq=False)
class LogOddsGrid:
    """A log-odds occupancy grid in image order (row 0 at the top, as :class:`OccupancyMap`).

    Attributes:
        log_odds: ``(H, W)`` float32 ``log(p / (1 - p))``, 0 where never seen.
        observed: ``(H, W)`` bool, cells some beam updated.
        plan: the grid's size and place.
        n_scans: scans integrated.
        options: what they were integrated with.
    """

    log_odds: NDArray[np.float32] = field(repr=False)
    observed: NDArray[np.bool_] = field(repr=False)
    plan: GridPlan
    n_scans: int
    options: LogOddsOptions

    def probability(self) -> NDArray[np.float32]:
        """``(H, W)`` float32 occupancy probability ``p = 1 / (1 + exp(-l))``."""
        return np.asarray(1.0 / (1.0 + np.exp(-self.log_odds)), dtype=np.float32)

    def to_map(self, **map_fields: Any) -> OccupancyMap:
        """The trinary map (:func:`trinary_from_log_odds` with the options' thresholds), its
        YAML thresholds the same; ``map_fields`` go to :class:`OccupancyMap` (``mapkit_meta``)."""
        o = self.options
        grid = trinary_from_log_odds(self.log_odds, o.occupied_thresh, o.free_thresh)
        return OccupancyMap(
            grid=grid,
            resolution_m=self.plan.resolution_m,
            origin=self.plan.origin,
            occupied_thresh=o.occupied_thresh,
            free_thresh=o.free_thresh,
            mode="trinary",
            **map_fields,
        )


def trinary_from_log_odds(
    log_odds: ArrayLike,
    occupied_thresh: float = DEFAULT_OCCUPIED_THRESH,
    free_thresh: float = DEFAULT_FREE_THRESH,
) -> NDArray[np.int8]:
    """``(H, W)`` log-odds -> int8 OccupancyGrid values: 100 where ``p > occupied_thresh``,
    0 where ``p < free_thresh``, -1 elsewhere (map_server's trinary reading)."""
    lo = np.asarray(log_odds, dtype=np.float32)
    grid = np.full(lo.shape, UNKNOWN, dtype=np.int8)
    grid[lo < np.float32(logit(free_thresh))] = FREE
    grid[lo > np.float32(logit(occupied_thresh))] = OCCUPIED
    return grid


def _available_bytes() -> int | None:
    """Memory available to a new allocation now (``MemAvailable``), ``None`` where unknown."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        return int(os.sysconf("SC_AVPHYS_PAGES")) * int(os.sysconf("SC_PAGE_SIZE"))
    except (ValueError, OSError, AttributeError):
        return None


def _check_inputs(
    ranges_m: ArrayLike, angles_rad: ArrayLike, T_map_laser: ArrayLike
) -> tuple[NDArray[np.float32], NDArray[np.float64], NDArray[np.float64]]:
    angles = np.ascontiguousarray(angles_rad, dtype=np.float64)
    if angles.ndim != 1 or angles.size == 0 or not np.isfinite(angles).all():
        raise UsageError(f"beam angles must be a finite non-empty (B,) array, got shape {angles.shape}")
    ranges = np.ascontiguousarray(ranges_m, dtype=np.float32)
    poses = np.ascontiguousarray(T_map_laser, dtype=np.float64)
    if ranges.ndim != 2 or ranges.shape[1] != angles.size:
        raise UsageError(f"ranges must have shape (N, {angles.size}), got {ranges.shape}")
    if poses.shape != (ranges.shape[0], 3):
        raise UsageError(f"T_map_laser must have shape ({ranges.shape[0]}, 3), got {poses.shape}")
    if not np.isfinite(poses).all():
        raise UsageError("T_map_laser must be finite (leave out the scans without a pose)")
    if np.isnan(ranges).any():
        ranges = np.where(np.isnan(ranges), np.float32(np.inf), ranges)
    return ranges, angles, poses


def _hit_max(range_max_m: float, options: LogOddsOptions) -> float:
    return (
        min(float(range_max_m), options.max_range_m)
        if options.max_range_m is not None
        else float(range_max_m)
    )


def plan_grid(
    ranges_m: ArrayLike,
    angles_rad: ArrayLike,
    range_min_m: float,
    range_max_m: float,
    T_map_laser: ArrayLike,
    options: LogOddsOptions | None = None,
) -> GridPlan:
    """The grid that holds every laser position and every cell the scans update, plus
    ``margin_m`` (arguments as :func:`integrate_scans`).

    Raises :class:`UsageError` (before any grid is allocated) when there is nothing to map,
    when the grid would have more than ``max_cells`` cells, or when its arrays
    (:data:`BYTES_PER_CELL` a cell) would not fit in the memory available now; the message
    names the coarsest resolution that would fit.
    """
    from mapkit.occupancy import _logodds_numba as kernels

    o = options or LogOddsOptions()
    ranges, angles, poses = _check_inputs(ranges_m, angles_rad, T_map_laser)
    if poses.shape[0] == 0:
        raise UsageError("no scans with a pose to map")
    x_min, y_min, x_max, y_max = kernels.extent(
        poses, ranges, angles, float(range_min_m), _hit_max(range_max_m, o), float(o.miss_clear_m)
    )
    res = o.resolution_m

    def size(r: float) -> tuple[float, float, float, float]:
        """``(x0, y0, width_px, height_px)`` at resolution ``r`` (sizes as floats: a silly
        resolution must not make a silly integer either)."""
        x0 = round(math.floor((x_min - o.margin_m) / r) * r, 9)  # no -20.400000000000002 in the YAML
        y0 = round(math.floor((y_min - o.margin_m) / r) * r, 9)
        w = max(1.0, math.ceil((x_max + o.margin_m - x0) / r - 1e-9))
        h = max(1.0, math.ceil((y_max + o.margin_m - y0) / r - 1e-9))
        return x0, y0, w, h

    x0, y0, w_f, h_f = size(res)
    cells = w_f * h_f
    available = _available_bytes()
    limit = float(o.max_cells)
    why = f"at most {o.max_cells:.3g} cells"
    if available is not None and available / BYTES_PER_CELL < limit:
        limit = available / BYTES_PER_CELL
        why = f"{available / 2**30:.1f} GiB of memory available, {BYTES_PER_CELL} bytes a cell"
    if cells > limit:
        width_m, height_m = x_max - x_min + 2 * o.margin_m, y_max - y_min + 2 * o.margin_m
        # the coarser resolution that fits, in whole millimetres (the extent moves with it)
        fits = math.ceil(1000 * math.sqrt(width_m * height_m / limit)) / 1000
        while math.prod(size(fits)[2:]) > limit:
            fits = math.ceil(1000 * fits * 1.01) / 1000
        raise UsageError(
            f"a {res:g} m grid over the {width_m:.1f} x {height_m:.1f} m the scans cover is "
            f"{cells:.3g} cells (~{cells * BYTES_PER_CELL / 2**30:.3g} GiB), too fine for {why}: "
            f"use a resolution of {fits:g} m or coarser"
        )
    return GridPlan(float(x0), float(y0), int(w_f), int(h_f), float(res))


def integrate_scans(
    ranges_m: ArrayLike,
    angles_rad: ArrayLike,
    range_min_m: float,
    range_max_m: float,
    T_map_laser: ArrayLike,
    options: LogOddsOptions | None = None,
    *,
    plan: GridPlan | None = None,
    progress: Callable[[int], None] | None = None,
) -> LogOddsGrid:
    """Log-odds grid of scans at known laser poses (see the module docstring).

    Args:
        ranges_m: ``(N, B)`` metres, ``+inf`` (or NaN) = no return.
        angles_rad: ``(B,)`` beam directions in the laser frame.
        range_min_m, range_max_m: the scanner's range limits (returns below ``range_min_m``
            are ignored).
        T_map_laser: ``(N, 3)`` finite ``[x_m, y_m, yaw_rad]`` laser poses in the map frame.
        options: the sensor model, thresholds and grid (:class:`LogOddsOptions`).
        plan: the grid (default: :func:`plan_grid`, which refuses one too large for memory).
        progress: called with the number of scans integrated so far.
    """
    from mapkit.occupancy import _logodds_numba as kernels

    o = options or LogOddsOptions()
    ranges, angles, poses = _check_inputs(ranges_m, angles_rad, T_map_laser)
    if plan is None:
        plan = plan_grid(ranges, angles, range_min_m, range_max_m, poses, o)
    H, W = plan.height_px, plan.width_px
    lo = np.zeros(H * W, dtype=np.float32)
    stamp = np.full(H * W, -1, dtype=np.int64)
    observed = np.zeros(H * W, dtype=np.uint8)
    n = poses.shape[0]
    hit_max = _hit_max(range_max_m, o)
    for start in range(0, n, _CHUNK_SCANS):
        stop = min(n, start + _CHUNK_SCANS)
        kernels.integrate(
            lo, stamp, observed, H, W, 1.0 / plan.resolution_m, plan.x0_m, plan.y0_m,
            poses[start:stop], ranges[start:stop], angles, start,
            float(range_min_m), hit_max, float(o.miss_clear_m),
            float(o.l_occ), float(o.l_free), float(o.l_min), float(o.l_max),
        )  # fmt: skip
        if progress is not None:
            progress(stop)
    del stamp
    return LogOddsGrid(lo.reshape(H, W), observed.reshape(H, W).astype(bool), plan, n, o)


def occupied_within(
    a: OccupancyMap, b: OccupancyMap, *, cells: int = 1, where: NDArray[np.bool_] | None = None
) -> float:
    """The share of ``a``'s occupied cells that lie within ``cells`` cells of an occupied cell
    of ``b`` (``1``: the cell of ``b`` holding the centre, or one of its 8 neighbours).

    Each occupied cell of ``a`` (only those in the ``(H_a, W_a)`` mask ``where``, when given)
    is taken at its centre in the map frame, into the cell of ``b`` holding that point; a
    centre outside ``b`` counts as not within. Both maps must be in the same frame (any
    resolutions and origins). ``nan`` when ``a`` has no such cell.
    """
    import cv2

    if isinstance(cells, bool) or not isinstance(cells, int) or cells < 0:
        raise UsageError(f"cells must be a whole number >= 0, got {cells!r}")
    occ_a = a.occupied_mask
    if where is not None:
        if where.shape != occ_a.shape:
            raise UsageError(f"the mask must have shape {occ_a.shape}, got {where.shape}")
        occ_a = occ_a & where
    rows, cols = np.nonzero(occ_a)
    if rows.size == 0:
        return math.nan
    near_b = b.occupied_mask.astype(np.uint8)
    if cells > 0:
        near_b = np.asarray(cv2.dilate(near_b, np.ones((2 * cells + 1, 2 * cells + 1), np.uint8)), np.uint8)
    r_b, c_b = b.world_to_cell(a.cell_centers_world(rows, cols))
    inside = b.in_bounds(r_b, c_b)
    hit = np.zeros(rows.size, dtype=bool)
    hit[inside] = near_b[r_b[inside], c_b[inside]] > 0
    return float(hit.mean())
