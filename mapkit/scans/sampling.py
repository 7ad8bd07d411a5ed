"""Free-space pose sampling with a wall clearance, and train/validation splits.

Clearance
---------
A point's *clearance* is its exact Euclidean distance, in metres, to the nearest cell that is
not free: occupied **and unknown** cells count as obstacles, and so does everything outside
the image. Cells are closed squares, so the distance is point-to-square, not
point-to-cell-centre.

Two measures of it are used:

* **Cell clearance** (:func:`reachable_free_mask`): ``cv2.distanceTransform`` (``DIST_L2``,
  ``DIST_MASK_PRECISE``, exact Euclidean) gives, for every free cell, the distance ``d`` from
  its centre to the nearest obstacle cell's *centre*; the cell's clearance is ``d - 0.5``
  cells. This is exact where the nearest obstacle lies straight along a row or column (every
  wall of a generated apartment) and overestimates by at most ``(sqrt(2) - 1) / 2 = 0.21``
  cells where it lies diagonally.
* **Exact point clearance** (:func:`clearance_ok`): for a continuous point the distance
  transform gives bounds; points whose bounds do not decide the test get the exact
  point-to-square distance to every obstacle cell in a window around them (the window holds
  every cell that could be nearer than the clearance asked for). Every pose
  :func:`sample_poses` returns passes this exact test, so none sits inside or grazes a wall.

Sampling
--------
:func:`sample_poses` draws cells of the allowed mask uniformly, then a uniform position inside
each cell, and rejects (and redraws, in vectorized rounds) the points whose exact clearance is
below ``clearance_m``. The result is uniform over ``{p : cell(p) allowed, clearance(p) >=
clearance_m}``: the allowed set is the union of mask cells minus the slivers closer than the
clearance. Compared with the ideal set ``{clearance(p) >= clearance_m}`` it leaves out the
points of cells whose centre is too close, which all have a clearance below ``clearance_m``
plus 0.71 cells. Along walls that run along rows or columns that is a sliver under half a
cell wide, and nothing at all when ``clearance_m`` in cells has a fractional part of at most
one half (0.2 m at 0.05 m cells, say).

Reachability: a robot that keeps ``clearance_m`` from walls can move between two cells when
they are 4-connected in the mask of cells with that clearance (its configuration space), so
:func:`reachable_free_mask` keeps the 4-connected components of that mask that the robot can
be in: the one holding ``seed_xy`` if given, else every component of at least
``min_region_area_m2``.

Splits
------
:func:`split_random` is the paper's random split; :func:`split_spatial` holds out whole
``block_m`` x ``block_m`` blocks of the map so that no validation pose has a training pose in
its block. Both return ``(N,)`` uint8 arrays of :data:`SPLIT_TRAIN` / :data:`SPLIT_VAL`.

Everything is deterministic for the state of the ``numpy.random.Generator`` passed in.
"""

from __future__ import annotations

import math
import numbers
import weakref
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from mapkit.errors import UsageError
from mapkit.geometry import wrap_angle
from mapkit.occupancy.occmap import OccupancyMap, imread_unchanged

__all__ = [
    "SPLIT_TRAIN",
    "SPLIT_VAL",
    "cell_clearance_m",
    "clearance_ok",
    "reachable_free_mask",
    "region_mask_from_image",
    "region_mask_from_polygon",
    "sample_poses",
    "spatial_block_ids",
    "split_random",
    "split_spatial",
]

SPLIT_TRAIN = 0
SPLIT_VAL = 1

Heading = Literal["fixed", "uniform"]
Method = Literal["uniform", "grid"]

_SQRT_HALF = math.sqrt(0.5)
#: Slack, in cells, for float32 distance-transform values in the bound tests.
_EPS_PX = 1e-3
#: Most (points x window cells) handled at once by the exact clearance test.
_EXACT_CHUNK = 1 << 22
#: Largest lattice :func:`sample_poses` builds for grid sampling.
_MAX_LATTICE = 5_000_000
#: Rejection sampling gives up after this many rounds.
_MAX_ROUNDS = 200


# ============================================================ clearance field


@dataclass(frozen=True)
class _Field:
    """The obstacle mask and its distance transform, padded by one obstacle cell all round.

    ``obstacle[r + 1, c + 1]`` is cell ``(r, c)``; ``dist_px`` is the distance in cells from a
    cell centre to the nearest obstacle cell centre (0 on obstacles).
    """

    obstacle: NDArray[np.bool_]  # (H + 2, W + 2)
    dist_px: NDArray[np.float32]  # (H + 2, W + 2)


_FIELDS: weakref.WeakKeyDictionary[OccupancyMap, _Field] = weakref.WeakKeyDictionary()


def _field(m: OccupancyMap) -> _Field:
    """The (cached) clearance field of a map; maps are immutable, so the cache is safe."""
    f = _FIELDS.get(m)
    if f is None:
        import cv2

        obstacle = np.pad(~m.free_mask, 1, constant_values=True)
        dist = cv2.distanceTransform((~obstacle).astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
        obstacle.setflags(write=False)
        dist_px: NDArray[np.float32] = np.asarray(dist, dtype=np.float32)
        dist_px.setflags(write=False)
        f = _Field(obstacle=obstacle, dist_px=dist_px)
        _FIELDS[m] = f
    return f


def cell_clearance_m(m: OccupancyMap) -> NDArray[np.float64]:
    """``(H, W)`` clearance of each cell centre, metres; ``0`` on cells that are not free.

    ``(d - 0.5) * resolution_m`` with ``d`` the distance transform from the centre to the
    nearest non-free cell centre (see the module docstring for how exact that is).
    """
    f = _field(m)
    d = f.dist_px[1:-1, 1:-1].astype(np.float64)
    return np.where(d > 0, (d - 0.5) * m.resolution_m, 0.0)


def clearance_ok(m: OccupancyMap, points_xy: ArrayLike, clearance_m: ArrayLike) -> NDArray[np.bool_]:
    """Whether each point has at least ``clearance_m`` of exact clearance (and more than 0).

    Args:
        m: the map; occupied, unknown and out-of-image cells are obstacles.
        points_xy: ``(K, 2)`` points in the map frame, metres.
        clearance_m: scalar or ``(K,)`` required clearance per point, metres (``>= 0``).

    Returns:
        ``(K,)`` bool: the point lies in a free cell and its distance to the nearest obstacle
        cell square is ``>= clearance_m`` and ``> 0``. The test is exact (point-to-square
        distances), using the distance transform only to skip points it decides anyway.
    """
    pts = np.asarray(points_xy, dtype=np.float64).reshape(-1, 2)
    k = pts.shape[0]
    clr_px = np.broadcast_to(np.asarray(clearance_m, dtype=np.float64) / m.resolution_m, (k,))
    if k == 0:
        return np.zeros(0, dtype=np.bool_)
    f = _field(m)
    h, w = m.height_px, m.width_px
    uv = m.world_to_grid(pts)
    u, v = uv[:, 0], uv[:, 1]
    finite = np.isfinite(u) & np.isfinite(v)
    u = np.where(finite, u, -10.0)
    v = np.where(finite, v, -10.0)
    c = np.floor(u).astype(np.intp)
    r = np.floor(v).astype(np.intp)
    inside = finite & (r >= 0) & (r < h) & (c >= 0) & (c < w)
    rp = np.clip(r + 1, 0, h + 1)
    cp = np.clip(c + 1, 0, w + 1)
    free_cell = inside & ~f.obstacle[rp, cp]
    d_c = f.dist_px[rp, cp].astype(np.float64)
    off = np.hypot(u - (c + 0.5), v - (r + 0.5))
    lower = d_c - _SQRT_HALF - off  # clearance(p) >= this (cells)
    upper = d_c - 0.5 + off  # clearance(p) <= this
    ok = free_cell & (lower >= clr_px + _EPS_PX) & (lower > _EPS_PX)
    undecided = free_cell & ~ok & (upper >= clr_px - _EPS_PX)
    idx = np.flatnonzero(undecided)
    if idx.size:
        ok[idx] = _exact_clearance_ok(f, u[idx], v[idx], r[idx], c[idx], clr_px[idx], h, w)
    return ok


def _window_offsets(reach_px: float) -> tuple[NDArray[np.intp], NDArray[np.intp]]:
    """Cell offsets ``(di, dj)`` whose cell can be nearer than ``reach_px`` to a point in cell (0, 0)."""
    n = math.ceil(reach_px + _EPS_PX) + 1
    di, dj = np.mgrid[-n : n + 1, -n : n + 1]
    gap = np.hypot(np.maximum(np.abs(di) - 1, 0), np.maximum(np.abs(dj) - 1, 0))
    keep = (gap < reach_px + _EPS_PX) & ((di != 0) | (dj != 0))
    return di[keep].astype(np.intp), dj[keep].astype(np.intp)


def _exact_clearance_ok(
    f: _Field,
    u: NDArray[np.float64],
    v: NDArray[np.float64],
    r: NDArray[np.intp],
    c: NDArray[np.intp],
    clr_px: NDArray[np.float64],
    h: int,
    w: int,
) -> NDArray[np.bool_]:
    """Exact test for points in free cells ``(r, c)`` at image coordinates ``(u, v)``.

    The distance from each point to every obstacle square in its window is computed; a cell
    outside the window is at least ``clr_px`` away, so the minimum over the window decides.
    Indices beyond the image clip onto the obstacle padding, which is right: outside is an
    obstacle, and the distance uses the true (unclipped) cell position.
    """
    di, dj = _window_offsets(float(clr_px.max()))
    out = np.empty(u.shape[0], dtype=np.bool_)
    step = max(1, _EXACT_CHUNK // max(1, di.size))
    for s in range(0, u.shape[0], step):
        sl = slice(s, s + step)
        rr = r[sl, None] + di[None, :]  # (k, M) obstacle-candidate rows
        cc = c[sl, None] + dj[None, :]
        occ = f.obstacle[np.clip(rr + 1, 0, h + 1), np.clip(cc + 1, 0, w + 1)]
        uu = u[sl, None]
        vv = v[sl, None]
        dx = np.maximum(np.maximum(cc - uu, uu - (cc + 1)), 0.0)
        dy = np.maximum(np.maximum(rr - vv, vv - (rr + 1)), 0.0)
        dist = np.where(occ, np.hypot(dx, dy), np.inf).min(axis=1)
        out[sl] = (dist >= clr_px[sl]) & (dist > 0)
    return out


# ============================================================== regions


def _real(v: object) -> float | None:
    """``float(v)`` for a finite Python or numpy real number that is not a bool, else None."""
    if isinstance(v, bool):
        return None
    if not isinstance(v, numbers.Real):
        return None
    f = float(v)
    return f if math.isfinite(f) else None


def _whole(v: object) -> int | None:
    """``int(v)`` for a Python or numpy integer that is not a bool, else None."""
    if isinstance(v, bool):
        return None
    if not isinstance(v, numbers.Integral):
        return None
    return int(v)


def _check_clearance(clearance_m: object) -> float:
    c = _real(clearance_m)
    if c is None or c < 0:
        raise UsageError(f"clearance_m must be a number >= 0 (metres), got {clearance_m!r}")
    return c


def _map_name(m: OccupancyMap) -> str:
    return m.source_path.name if m.source_path is not None else "the map"


def _components(mask: NDArray[np.bool_]) -> tuple[int, NDArray[np.int32]]:
    """4-connected components: ``(count + 1, labels)`` with label 0 the background."""
    import cv2

    n, labels = cv2.connectedComponents(mask.astype(np.uint8), connectivity=4, ltype=cv2.CV_32S)
    return int(n), np.asarray(labels, dtype=np.int32)


def _clearance_mask(m: OccupancyMap, clearance_m: float) -> NDArray[np.bool_]:
    f = _field(m)
    d = f.dist_px[1:-1, 1:-1]
    return np.asarray((d > 0) & (d - 0.5 >= clearance_m / m.resolution_m - _EPS_PX))


def reachable_free_mask(
    m: OccupancyMap,
    *,
    clearance_m: float,
    seed_xy: tuple[float, float] | None = None,
    min_region_area_m2: float = 1.0,
) -> NDArray[np.bool_]:
    """``(H, W)`` cells whose centre is free with ``clearance_m`` and that the robot can reach.

    A cell qualifies when its cell clearance (:func:`cell_clearance_m`: distance-transform
    distance from its centre to the nearest occupied, unknown or out-of-image cell centre,
    minus half a cell) is at least ``clearance_m``. Of those cells (4-connected), the result
    keeps:

    * with ``seed_xy`` (map frame, metres): the component holding the seed's cell. A seed in
      a free cell that is too close to a wall snaps to the nearest qualifying cell of its own
      free region (the 4-connected free cells around it).
    * without: every component of at least ``min_region_area_m2`` square metres, which drops
      specks of free space such as cleaning left-overs and gaps inside walls.

    The mask may be empty (:func:`sample_poses` then says why).

    Raises:
        UsageError: a bad argument, or ``seed_xy`` not in a free cell of the map, or no cell
            with the clearance in the seed's free region.
    """
    clr = _check_clearance(clearance_m)
    area = _real(min_region_area_m2)
    if area is None or area < 0:
        raise UsageError(f"min_region_area_m2 must be a number >= 0, got {min_region_area_m2!r}")
    mask = _clearance_mask(m, clr)
    n_labels, labels = _components(mask)
    if seed_xy is None:
        if n_labels <= 1:
            return np.zeros(mask.shape, dtype=np.bool_)
        counts = np.bincount(labels.ravel(), minlength=n_labels)
        keep = counts * m.cell_area_m2 >= area - 1e-12
        keep[0] = False
        return np.asarray(keep[labels])
    sx, sy = _seed(seed_xy)
    rows, cols = m.world_to_cell(np.array([sx, sy]))
    r0, c0 = int(rows), int(cols)
    free = m.free_mask
    if not (0 <= r0 < m.height_px and 0 <= c0 < m.width_px) or not free[r0, c0]:
        raise UsageError(f"seed_xy ({sx:g}, {sy:g}) m is not in a free cell of {_map_name(m)}")
    if not mask[r0, c0]:
        _, free_labels = _components(free)
        candidates = mask & (free_labels == free_labels[r0, c0])
        rr, cc = np.nonzero(candidates)
        if rr.size == 0:
            raise UsageError(
                f"seed_xy ({sx:g}, {sy:g}) m: no cell of its free region in {_map_name(m)} "
                f"has {clr:.2f} m clearance"
            )
        i = int(np.argmin((rr - r0) ** 2 + (cc - c0) ** 2))
        r0, c0 = int(rr[i]), int(cc[i])
    return np.asarray(labels == labels[r0, c0])


def _seed(seed_xy: object) -> tuple[float, float]:
    bad = UsageError(f"seed_xy must be two finite numbers (x_m, y_m), got {seed_xy!r}")
    try:
        sx, sy = (float(v) for v in seed_xy)  # type: ignore[attr-defined]
    except (TypeError, ValueError):
        raise bad from None
    if not (math.isfinite(sx) and math.isfinite(sy)):
        raise bad
    return sx, sy


def region_mask_from_polygon(m: OccupancyMap, polygon_xy: Sequence[tuple[float, float]]) -> NDArray[np.bool_]:
    """``(H, W)`` cells whose centre lies inside a polygon given in map-frame metres.

    The vertices go through :meth:`OccupancyMap.world_to_grid`; a cell is inside when its
    centre is, by the even-odd rule (so the polygon may be concave; it is closed
    automatically). This is an exact scanline test on the cell centres rather than
    ``cv2.fillPoly``, whose sub-pixel mode rounds the polygon's vertical extent to whole rows
    and so fills cells whose centre is outside.

    Raises:
        UsageError: fewer than 3 vertices, or a vertex that is not two finite numbers.
    """
    try:
        pts = np.asarray(polygon_xy, dtype=np.float64)
    except (TypeError, ValueError):
        raise UsageError(
            f"a region polygon must be a list of (x_m, y_m) vertices, got {polygon_xy!r}"
        ) from None
    if pts.ndim != 2 or pts.shape[1] != 2 or pts.shape[0] < 3:
        raise UsageError(f"a region polygon needs at least 3 (x_m, y_m) vertices, got shape {pts.shape}")
    if not np.all(np.isfinite(pts)):
        raise UsageError("a region polygon's vertices must be finite numbers")
    uv = m.world_to_grid(pts)
    mask = np.zeros((m.height_px, m.width_px), dtype=np.bool_)
    r0 = max(0, math.floor(uv[:, 1].min() - 0.5))
    r1 = min(m.height_px, math.ceil(uv[:, 1].max() + 0.5))
    c0 = max(0, math.floor(uv[:, 0].min() - 0.5))
    c1 = min(m.width_px, math.ceil(uv[:, 0].max() + 0.5))
    if r0 >= r1 or c0 >= c1:
        return mask
    cv = np.arange(r0, r1) + 0.5  # centre rows
    cu = np.arange(c0, c1) + 0.5  # centre columns
    inside = np.zeros((r1 - r0, c1 - c0), dtype=np.bool_)
    for (au, av), (bu, bv) in zip(uv, np.roll(uv, -1, axis=0), strict=True):
        crosses = (av > cv) != (bv > cv)  # (rows,) the edge spans this row of centres
        if not crosses.any():
            continue
        u_at = au + (cv[crosses] - av) * (bu - au) / (bv - av)
        inside[crosses] ^= cu[None, :] < u_at[:, None]
    mask[r0:r1, c0:c1] = inside
    return mask


def region_mask_from_image(m: OccupancyMap, path: str | Path) -> NDArray[np.bool_]:
    """``(H, W)`` allowed cells from an image the size of the map: non-zero pixels are allowed.

    The image (PNG, PGM, ... anything OpenCV reads) is in the map image's order (row 0 at the
    top); for colour images a pixel is allowed when any colour channel is non-zero (alpha is
    ignored).

    Raises:
        UsageError: the file is missing or unreadable, or its size differs from the map's.
    """
    p = Path(path)
    if not p.is_file():
        raise UsageError(f"region mask {p}: no such file")
    img = imread_unchanged(p)
    if img is None:
        raise UsageError(f"region mask {p}: not an image OpenCV can read")
    a = np.asarray(img)
    if a.ndim == 3:
        a = a[..., : min(3, a.shape[2])].max(axis=2)
    if a.shape != (m.height_px, m.width_px):
        raise UsageError(
            f"region mask {p} is {a.shape[1]} x {a.shape[0]} px, but the map is "
            f"{m.width_px} x {m.height_px} px (W x H)"
        )
    return np.asarray(a != 0)


# ============================================================== sampling


def _check_n(n: object) -> int:
    k = _whole(n)
    if k is None or k <= 0:
        raise UsageError(f"the number of poses must be a whole number > 0, got {n!r}")
    return k


def _check_rng(rng: object) -> np.random.Generator:
    if not isinstance(rng, np.random.Generator):
        raise UsageError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
    return rng


def _allowed_mask(
    m: OccupancyMap,
    clr: float,
    region: NDArray[np.bool_] | None,
    seed_xy: tuple[float, float] | None,
    min_region_area_m2: float,
) -> NDArray[np.bool_]:
    """The cells to sample from, or a :class:`UsageError` saying why there are none."""
    name = _map_name(m)
    if region is not None:
        region = np.asarray(region)
        if region.shape != (m.height_px, m.width_px):
            raise UsageError(
                f"region mask has shape {region.shape}, the map is {m.height_px} x {m.width_px} cells (H x W)"
            )
        region = region.astype(np.bool_)
    reach = reachable_free_mask(m, clearance_m=clr, seed_xy=seed_xy, min_region_area_m2=min_region_area_m2)
    allowed = reach if region is None else reach & region
    if allowed.any():
        return allowed
    # say why, the map's own reasons first (a caller may pass the reachable mask as region)
    if not m.free_mask.any():
        raise UsageError(f"no free space in {name}")
    clearance = cell_clearance_m(m)
    if not _clearance_mask(m, clr).any():
        best = float(clearance[m.free_mask].max())
        raise UsageError(
            f"no free space with {clr:.2f} m clearance in {name} (largest clearance {best:.2f} m)"
        )
    if not reach.any():
        n_labels, labels = _components(_clearance_mask(m, clr))
        counts = np.bincount(labels.ravel(), minlength=n_labels)[1:]
        raise UsageError(
            f"no reachable free region of at least {min_region_area_m2:g} m² with {clr:.2f} m clearance "
            f"in {name} (largest {counts.max() * m.cell_area_m2:.2f} m²)"
        )
    # reach is not empty, so a region emptied it
    free = m.free_mask if region is None else m.free_mask & region
    if not free.any():
        raise UsageError(f"the region holds no free cell of {name}")
    best = float(clearance[free].max())
    raise UsageError(
        f"the region leaves no reachable free space with {clr:.2f} m clearance in {name} "
        f"(largest clearance inside it {best:.2f} m)"
    )


def _headings(rng: np.random.Generator, k: int, heading: str, fixed_yaw_rad: float) -> NDArray[np.float64]:
    if heading == "fixed":
        return np.full(k, float(wrap_angle(fixed_yaw_rad)), dtype=np.float64)
    return wrap_angle(rng.uniform(0.0, 2.0 * np.pi, size=k))


def sample_poses(
    m: OccupancyMap,
    n: int,
    rng: np.random.Generator,
    *,
    clearance_m: float = 0.2,
    heading: Heading = "uniform",
    fixed_yaw_rad: float = 0.0,
    region: NDArray[np.bool_] | None = None,
    method: Method = "uniform",
    grid_step_m: float | None = None,
    seed_xy: tuple[float, float] | None = None,
    min_region_area_m2: float = 1.0,
) -> NDArray[np.float64]:
    """Poses in the reachable free space of ``m``, at least ``clearance_m`` from any non-free cell.

    Args:
        m: the map; occupied, unknown and out-of-image cells are obstacles.
        n: number of poses (> 0).
        rng: the only source of randomness; the same state gives the same poses.
        clearance_m: minimum exact clearance of every pose, metres (>= 0; with 0 a pose still
            never lies on a cell edge of an obstacle).
        heading: ``"fixed"``: every yaw is ``fixed_yaw_rad`` (the paper's canonical
            orientation); ``"uniform"``: yaw ~ U[0, 2 pi), stored wrapped to [-pi, pi).
        fixed_yaw_rad: the yaw for ``heading="fixed"``, radians.
        region: optional ``(H, W)`` mask of allowed cells (see
            :func:`region_mask_from_polygon`, :func:`region_mask_from_image`), intersected
            with :func:`reachable_free_mask`.
        method: ``"uniform"``: uniform in the allowed space (module docstring). ``"grid"``: a
            square lattice aligned with the map frame axes, points at
            ``((i + 0.5) * step, (j + 0.5) * step)``, keeping the points in allowed cells with
            the exact clearance. If it has more than ``n`` points, ``n`` of them are picked
            at random (without replacement, in lattice order: by y, then x); if fewer, all
            are returned, so the result can have **fewer than n rows**.
        grid_step_m: lattice step in metres; ``None`` picks ``sqrt(allowed area / n)`` so
            the lattice has about ``n`` points.
        seed_xy, min_region_area_m2: passed to :func:`reachable_free_mask`.

    Returns:
        ``(N, 3)`` float64 ``[x_m, y_m, yaw_rad]`` in the map frame; ``N = n`` except for
        grid sampling as described.

    Raises:
        UsageError: ``n <= 0``, a bad option, no free space at the clearance ("no free space
            with 0.50 m clearance in MAP (largest clearance 0.31 m)"), or a region that
            leaves nothing.
    """
    n = _check_n(n)
    rng = _check_rng(rng)
    clr = _check_clearance(clearance_m)
    if heading not in ("fixed", "uniform"):
        raise UsageError(f"heading must be 'fixed' or 'uniform', got {heading!r}")
    if method not in ("uniform", "grid"):
        raise UsageError(f"sampling method must be 'uniform' or 'grid', got {method!r}")
    if _real(fixed_yaw_rad) is None:
        raise UsageError(f"fixed_yaw_rad must be a finite number (radians), got {fixed_yaw_rad!r}")
    if grid_step_m is not None and ((_real(grid_step_m) or 0.0) <= 0):
        raise UsageError(f"grid_step_m must be a number > 0 (metres), got {grid_step_m!r}")
    allowed = _allowed_mask(m, clr, region, seed_xy, min_region_area_m2)
    if method == "grid":
        xy = _grid_points(m, n, rng, clr, allowed, grid_step_m)
    else:
        xy = _uniform_points(m, n, rng, clr, allowed)
    yaw = _headings(rng, xy.shape[0], heading, float(fixed_yaw_rad))
    return np.column_stack([xy, yaw]).astype(np.float64)


def _uniform_points(
    m: OccupancyMap, n: int, rng: np.random.Generator, clr: float, allowed: NDArray[np.bool_]
) -> NDArray[np.float64]:
    """``(n, 2)`` map-frame points uniform over the allowed cells, minus points too near a wall."""
    rows, cols = np.nonzero(allowed)
    k = rows.size
    chunks: list[NDArray[np.float64]] = []
    have = 0
    drawn = 0
    rate = 0.9  # first guess of the acceptance rate
    for _ in range(_MAX_ROUNDS):
        need = n - have
        batch = min(4_000_000, math.ceil(need / max(rate, 0.01) * 1.1) + 64)
        pick = rng.integers(0, k, size=batch)
        frac = rng.random((batch, 2))
        uv = np.column_stack([cols[pick] + frac[:, 0], rows[pick] + frac[:, 1]])
        xy = m.grid_to_world(uv)
        good = xy[clearance_ok(m, xy, clr)]
        drawn += batch
        chunks.append(good[:need])
        have += min(need, good.shape[0])
        if have >= n:
            return np.concatenate(chunks, axis=0)
        rate = max(have / drawn, 1e-3)
        if have == 0 and drawn >= 200_000:
            break
    best = float(cell_clearance_m(m)[allowed].max())
    raise UsageError(
        f"no free space with {clr:.2f} m clearance in {_map_name(m)} (largest clearance {best:.2f} m; "
        f"found {have} of {n} poses in {drawn} draws)"
    )


def _grid_points(
    m: OccupancyMap,
    n: int,
    rng: np.random.Generator,
    clr: float,
    allowed: NDArray[np.bool_],
    grid_step_m: float | None,
) -> NDArray[np.float64]:
    """Lattice points (map frame, step ``grid_step_m``) in allowed cells with the clearance."""
    rows, cols = np.nonzero(allowed)
    # map-frame bounding box of the allowed cells (their corners)
    corners = np.concatenate(
        [m.grid_to_world(np.column_stack([cols + a, rows + b])) for a in (0, 1) for b in (0, 1)], axis=0
    )
    lo = corners.min(axis=0)
    hi = corners.max(axis=0)
    step = float(grid_step_m) if grid_step_m is not None else math.sqrt(rows.size * m.cell_area_m2 / n)
    i0, i1 = math.floor(lo[0] / step - 0.5), math.ceil(hi[0] / step - 0.5)
    j0, j1 = math.floor(lo[1] / step - 0.5), math.ceil(hi[1] / step - 0.5)
    count = (i1 - i0 + 1) * (j1 - j0 + 1)
    if count > _MAX_LATTICE:
        raise UsageError(
            f"grid_step_m={step:g} m gives a lattice of {count} points over {_map_name(m)}; "
            f"use a step of at least {step * math.sqrt(count / _MAX_LATTICE):.3g} m"
        )
    jj, ii = np.mgrid[j0 : j1 + 1, i0 : i1 + 1]
    xy = np.column_stack([(ii.ravel() + 0.5) * step, (jj.ravel() + 0.5) * step])
    r, c = m.world_to_cell(xy)
    inside = m.in_bounds(r, c)
    keep = np.zeros(xy.shape[0], dtype=np.bool_)
    keep[inside] = allowed[r[inside], c[inside]]
    xy = xy[keep]
    xy = xy[clearance_ok(m, xy, clr)]
    if xy.shape[0] == 0:
        raise UsageError(
            f"no grid point of step {step:g} m lies in free space with {clr:.2f} m clearance in "
            f"{_map_name(m)}; use a smaller grid_step_m"
        )
    if xy.shape[0] > n:
        chosen = np.sort(rng.choice(xy.shape[0], size=n, replace=False))
        xy = xy[chosen]
    return xy


# ================================================================ splits


def _check_fraction(val_fraction: object) -> float:
    f = _real(val_fraction)
    if f is None or not 0.0 <= f <= 1.0:
        raise UsageError(f"val_fraction must be a number in [0, 1], got {val_fraction!r}")
    return f


def split_random(n: int, rng: np.random.Generator, *, val_fraction: float = 0.2) -> NDArray[np.uint8]:
    """The paper's random split: ``(n,)`` uint8, :data:`SPLIT_VAL` for exactly ``round(n * val_fraction)``.

    ``round`` is Python's (half to even). The validation samples are a uniformly random
    subset, deterministic for the generator state.

    Raises:
        UsageError: ``n`` not a whole number >= 0, ``val_fraction`` outside [0, 1].
    """
    count = _whole(n)
    if count is None or count < 0:
        raise UsageError(f"the number of samples must be a whole number >= 0, got {n!r}")
    n = count
    f = _check_fraction(val_fraction)
    rng = _check_rng(rng)
    out = np.full(n, SPLIT_TRAIN, dtype=np.uint8)
    out[rng.permutation(n)[: round(n * f)]] = SPLIT_VAL
    return out


def split_spatial(
    poses: NDArray[np.float64],
    m: OccupancyMap,
    rng: np.random.Generator,
    *,
    val_fraction: float = 0.2,
    block_m: float = 2.0,
) -> NDArray[np.uint8]:
    """A spatially disjoint split: whole ``block_m`` x ``block_m`` blocks go to validation.

    The map frame is tiled in square blocks aligned with its axes, starting at the lower-left
    corner of the map image's bounding box in the map frame; a pose belongs to the block
    holding its ``(x_m, y_m)``. Blocks are visited in a random order and each one is put in
    validation when that brings the validation count closer to ``val_fraction * N``, so
    training and validation never share a block.

    How close the fraction gets: the shortfall from the target is at most half the sample
    count of any block left in training (a block is skipped only if taking it would
    overshoot by more than it falls short), and the overshoot at most half the last block
    taken; with many small blocks that is a fraction of a percent. If the greedy pass leaves
    validation (or training) empty although ``0 < val_fraction < 1`` and the poses span two
    or more blocks, the block whose size is nearest the target is moved, so both sides are
    non-empty. ``val_fraction`` 0 or 1 puts everything in train or val.

    Args:
        poses: ``(N, 3)`` (or ``(N, 2)``) poses in the map frame, metres.
        m: the map the poses are in (its extent anchors the blocks).
        rng: the only source of randomness.

    Returns:
        ``(N,)`` uint8 of :data:`SPLIT_TRAIN` / :data:`SPLIT_VAL`.

    Raises:
        UsageError: bad poses, ``val_fraction`` outside [0, 1], ``block_m <= 0``.
    """
    f = _check_fraction(val_fraction)
    rng = _check_rng(rng)
    if (_real(block_m) or 0.0) <= 0:
        raise UsageError(f"block_m must be a number > 0 (metres), got {block_m!r}")
    p = np.asarray(poses, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] not in (2, 3):
        raise UsageError(f"poses must be an (N, 3) array of [x_m, y_m, yaw_rad], got shape {p.shape}")
    if not np.all(np.isfinite(p[:, :2])):
        raise UsageError("poses must have finite positions")
    block_ids = spatial_block_ids(p[:, :2], m, block_m)
    blocks, inverse, counts = np.unique(block_ids, return_inverse=True, return_counts=True)
    inverse = inverse.reshape(-1)
    n = p.shape[0]
    target = f * n
    in_val = np.zeros(blocks.size, dtype=np.bool_)
    if f >= 1.0:
        in_val[:] = True
    elif f > 0.0 and n:
        total = 0
        for b in rng.permutation(blocks.size):
            c = int(counts[b])
            if abs(total + c - target) < abs(total - target):
                in_val[b] = True
                total += c
        if blocks.size >= 2:
            if not in_val.any():
                in_val[int(np.argmin(np.abs(counts - target)))] = True
            elif in_val.all():
                in_val[int(np.argmin(np.abs(counts - (n - target))))] = False
    return np.where(in_val[inverse], SPLIT_VAL, SPLIT_TRAIN).astype(np.uint8)


def spatial_block_ids(points_xy: ArrayLike, m: OccupancyMap, block_m: float) -> NDArray[np.int64]:
    """``(N,)`` block index of each map-frame point for :func:`split_spatial`.

    Blocks are ``block_m`` squares aligned with the map frame, counted from the lower-left
    corner of the map image's bounding box; the index is ``row * 2**31 + column``.
    """
    pts = np.asarray(points_xy, dtype=np.float64).reshape(-1, 2)
    h, w = m.height_px, m.width_px
    corners = m.grid_to_world(np.array([[0.0, 0.0], [w, 0.0], [0.0, h], [w, h]]))
    lo = corners.min(axis=0)
    ij = np.floor((pts - lo) / block_m).astype(np.int64)
    return np.asarray(ij[:, 1] * (1 << 31) + ij[:, 0], dtype=np.int64)
