"""Global correlative scan matching by branch and bound.

Searches (x, y, yaw) over a whole occupancy map for the poses that best explain
one 2D LiDAR scan on a likelihood field of the occupied cells (Olson 2009;
Hess et al. 2016, Cartographer's ``FastCorrelativeScanMatcher2D::MatchFullSubmap``).

Depends only on numpy, numba, OpenCV and the standard library.

Conventions
-----------
* Occupancy inputs are ``(H, W)`` images. By default (``row0_is_top=True``) row 0
  is the TOP of the image (map_server / PGM convention) and ``origin_xy_m`` is the
  world position of the image's lower-left corner: the centre of pixel
  ``(row, col)`` is at ``x = ox + (col + 0.5) res``, ``y = oy + (H - row - 0.5) res``.
  Internally every grid is flipped so that row index ``iy`` grows with world y:
  cell ``(iy, ix)`` has its centre at ``(ox + (ix + 0.5) r, oy + (iy + 0.5) r)``.
* Candidate poses are the centres of the *search grid* cells (resolution
  ``SearchParams.search_resolution_m``; the search grid shares the map's
  lower-left corner) at yaws ``yaw_a`` of a uniform yaw grid. A pose is a
  candidate only if its cell is *allowed* (by default: contains a free map cell).
* The score of a pose is the mean, over the scan points, of the quantized
  likelihood field (uint8, 0..255) at the search-grid cell containing the point,
  divided by 255, so scores are in [0, 1]. Points falling outside the map score 0.
  Scores are computed in integer arithmetic, so branch and bound and the
  exhaustive reference produce bit-identical scores, and ties are broken by the
  smallest key ``(a * Hs + iy) * Ws + ix`` (yaw index first, then row, column).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, replace
from typing import Any

import cv2
import numpy as np
from numba import njit

__all__ = [
    "DEFAULT_SIGMA_M",
    "MatchResult",
    "SearchMap",
    "SearchParams",
    "TooFewPoints",
    "angular_step_rad",
    "build_search_map",
    "decimate_points",
    "likelihood_field",
    "match_bnb",
    "match_exhaustive",
    "max_pyramid",
    "scan_endpoints",
]

#: Default standard deviation of the likelihood field (metres), chosen by measurement on Intel.
DEFAULT_SIGMA_M = 0.10

_FIELD_MAX = 255  # quantization of the likelihood field (uint8)


# --------------------------------------------------------------------------- field + pyramids
def likelihood_field(
    occupied: np.ndarray, resolution_m: float, sigma_m: float = DEFAULT_SIGMA_M
) -> np.ndarray:
    """Gaussian likelihood field of the occupied cells.

    Parameters
    ----------
    occupied : (H, W) bool
        True where a cell is occupied.
    resolution_m : float
        Cell size in metres.
    sigma_m : float
        Standard deviation of the Gaussian (metres).

    Returns
    -------
    (H, W) float32 in [0, 1]
        ``exp(-d^2 / (2 sigma^2))`` with ``d`` the Euclidean distance (metres) from the
        cell centre to the centre of the nearest occupied cell (0 on occupied cells).
        All zeros if nothing is occupied.
    """
    occ = np.asarray(occupied, dtype=bool)
    if occ.ndim != 2:
        raise ValueError("occupied must be a 2-D array")
    if resolution_m <= 0 or sigma_m <= 0:
        raise ValueError("resolution_m and sigma_m must be positive")
    if not occ.any():
        return np.zeros(occ.shape, np.float32)
    inv = np.where(occ, 0, 255).astype(np.uint8)
    dist_cells = cv2.distanceTransform(inv, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    d_m = dist_cells.astype(np.float64) * resolution_m
    return np.exp(-(d_m * d_m) / (2.0 * sigma_m * sigma_m)).astype(np.float32)


def max_pyramid(grid: np.ndarray, n_levels: int, low_pad: int = 0, high_pad: int = 0) -> np.ndarray:
    """Multi-resolution max grids (Cartographer's PrecomputationGrid2D stack).

    Parameters
    ----------
    grid : (H, W) numeric or bool
        Base grid; values outside it count as 0.
    n_levels : int
        Number of levels ``L``; level ``d`` (``0 <= d < L``) has window width ``2**d``.
    low_pad, high_pad : int
        Extra rows/columns kept before / after the grid (windows starting off the grid).

    Returns
    -------
    (L, H + low_pad + high_pad, W + low_pad + high_pad) same dtype as ``grid`` (bool -> uint8)
        ``out[d, y + low_pad, x + low_pad] = max(grid[y:y + 2**d, x:x + 2**d])`` for
        ``-low_pad <= y < H + high_pad`` (same for x), the window clipped to the grid,
        0 if the clipped window is empty. Computed by separable doubling in numpy.
    """
    g = np.asarray(grid)
    if g.dtype == bool:
        g = g.astype(np.uint8)
    if g.ndim != 2 or n_levels < 1 or low_pad < 0 or high_pad < 0:
        raise ValueError("bad arguments to max_pyramid")
    h, w = g.shape
    ext = (1 << (n_levels - 1)) - 1
    p = np.zeros((h + low_pad + ext, w + low_pad + ext), g.dtype)
    p[low_pad : low_pad + h, low_pad : low_pad + w] = g
    out = np.zeros((n_levels, h + low_pad + high_pad, w + low_pad + high_pad), g.dtype)
    cur = p
    out[0, : h + low_pad, : w + low_pad] = cur[: h + low_pad, : w + low_pad]
    for d in range(1, n_levels):
        s = 1 << (d - 1)
        nxt = cur.copy()
        nxt[:, :-s] = np.maximum(cur[:, :-s], cur[:, s:])
        nxt[:-s, :] = np.maximum(nxt[:-s, :], nxt[s:, :])
        cur = nxt
        out[d, : h + low_pad, : w + low_pad] = cur[: h + low_pad, : w + low_pad]
    return out


# --------------------------------------------------------------------------- parameters
class TooFewPoints(ValueError):
    """A scan with too few points for the search, before or after the voxel decimation; the
    message is the scan's not-localized reason."""


@dataclass(frozen=True)
class SearchParams:
    """Parameters of the global search (defaults chosen by measurement on Intel).

    Attributes
    ----------
    search_resolution_m : float or None
        Linear step = cell size of the search grid. ``None``: the map resolution.
        Must be an integer multiple of the map resolution (rounded). Default 0.1 m.
    sigma_m : float
        Likelihood-field standard deviation (metres).
    coarse_field : str
        How the field is built on a coarser search grid: ``"max"`` (max-pool of the
        fine field over each search cell) or ``"edt"`` (field of the block-OR of the
        occupied mask at the search resolution).
    branch_and_bound_depth : int
        Number of pyramid levels (Cartographer's meaning): top nodes cover
        ``2**(depth-1)`` x ``2**(depth-1)`` search cells. 6 by default: the same answers as 5
        and faster at every size measured (one thread, 2026-12-24: Intel 12.3 -> 10.8 ms a
        scan, CSAIL 17.0 -> 16.3, generated maps of 1,636 / 6,546 / 26,182 m² 24.9 -> 18.7,
        103 -> 69, 555 -> 226 ms); 7 and 8 are slower again (their coarse bounds prune little).
    angular_step_rad : float or None
        Yaw step; ``None``: ``acos(1 - res^2 / (2 r^2))`` with ``res`` the search
        resolution and ``r`` the ``range_percentile``-th percentile of the point
        ranges (100 = largest finite range, Cartographer), clipped to
        ``[min_range_for_step_m, max_range_for_step_m]``. With the defaults (cap 3 m)
        any scan reaching 3 m gets 1.91 deg at 0.1 m (189 yaws); the uncapped
        Cartographer rule gives ~0.2-0.6 deg on Intel, 4x slower, no better.
    range_percentile, min_range_for_step_m, max_range_for_step_m : float
        See ``angular_step_rad``.
    yaw_center_rad, yaw_window_rad : float
        Searched yaws: the whole circle if ``yaw_window_rad >= 2 pi`` (default), else
        ``center + k * step`` for ``|k * step| <= window / 2``.
    voxel_m : float or None
        Scan decimation: keep the first point (beam order) of each ``voxel_m`` square
        of the laser frame. ``None`` or 0: no decimation.
    min_points : int
        Scans with fewer (finite) points, before or after decimation, raise ValueError.
    top_k : int
        Number of hypotheses returned (at most).
    bucket_xy_m, bucket_yaw_rad : float
        Bucket size for "distinct places" (square of ``bucket_xy_m`` in the search
        grid, yaw sectors of the yaw grid).
    n_buckets_kept : int
        Number of best buckets found exactly before suppression; the effective
        ``N`` is ``max(n_buckets_kept, top_k)``.
    nms_xy_m, nms_yaw_rad : float
        Greedy suppression among the N bucket winners: a winner is dropped if an
        already kept (better) one is within ``nms_xy_m`` in position AND
        ``nms_yaw_rad`` in yaw. 0 disables suppression.
    min_score : float
        Leaves scoring below this are never reported (also used for pruning).
    min_relative_score : float
        Bucket winners scoring below ``min_relative_score * best score`` are not
        reported (exact, and a strong extra pruning bound). 0 disables.
    max_pyramid_mb : float
        Memory budget of the padded score pyramid. With enough budget the pyramid is
        padded by ``P = max(Hs, Ws) + 2**(depth-1)`` cells on every side, so that
        every point offset can be clamped to ``[-P, P]`` without changing any score and
        the kernel needs no bounds checks; otherwise a bounds-checked path is used
        (same results, slower).
    """

    search_resolution_m: float | None = 0.1
    sigma_m: float = DEFAULT_SIGMA_M
    coarse_field: str = "max"
    branch_and_bound_depth: int = 6
    angular_step_rad: float | None = None
    range_percentile: float = 100.0
    min_range_for_step_m: float = 1.0
    max_range_for_step_m: float = 3.0
    yaw_center_rad: float = 0.0
    yaw_window_rad: float = 2.0 * math.pi
    voxel_m: float | None = 0.15
    min_points: int = 10
    top_k: int = 8
    bucket_xy_m: float = 1.0
    bucket_yaw_rad: float = math.pi / 6.0
    n_buckets_kept: int = 8
    nms_xy_m: float = 1.0
    nms_yaw_rad: float = math.pi / 6.0
    min_score: float = 0.0
    min_relative_score: float = 0.85
    max_pyramid_mb: float = 400.0

    def with_(self, **kw: Any) -> SearchParams:
        """Return a copy with some fields replaced."""
        return replace(self, **kw)


# --------------------------------------------------------------------------- per-map precomputation
@dataclass(frozen=True)
class SearchMap:
    """Everything precomputed once per map (see :func:`build_search_map`).

    Attributes
    ----------
    field_u8 : (Hs, Ws) uint8
        Quantized likelihood field on the search grid, row index growing with y.
    pyramid : (L, Hs + 2 P + 2**(L-1), Ws + 2 P + 2**(L-1)) uint8
        Max grids of ``field_u8`` (see :func:`max_pyramid`) with padding ``P = pad``
        before and ``P + 2**(L-1)`` after the grid: ``pyramid[d, y + P, x + P]`` =
        max of the field over ``[y, y + 2**d) x [x, x + 2**d)``.
    allowed_pyramid : (L, Hs, Ws) uint8
        Max grids of the allowed-candidate mask (no padding).
    resolution_m : float
        Search-grid cell size.
    origin_xy_m : (2,) float
        World position of the lower-left corner of the grid.
    params : SearchParams
        The parameters the map was built with (field / grid related ones matter).
    pad : int
        Padding of ``pyramid``.
    pad_clamps : bool
        True if ``pad >= max(Hs, Ws) + 2**(L-1)`` (offsets may be clamped exactly).
    build_time_s : float
        Wall time of the precomputation.
    """

    field_u8: np.ndarray
    pyramid: np.ndarray
    allowed_pyramid: np.ndarray
    resolution_m: float
    origin_xy_m: np.ndarray
    params: SearchParams
    pad: int
    pad_clamps: bool
    build_time_s: float = 0.0

    @property
    def shape(self) -> tuple[int, int]:
        return self.field_u8.shape

    @property
    def n_levels(self) -> int:
        return int(self.pyramid.shape[0])

    def cell_center_xy_m(self, iy: np.ndarray, ix: np.ndarray) -> np.ndarray:
        """World (x, y) of search cells ``(iy, ix)`` -> (..., 2) metres."""
        r = self.resolution_m
        return np.stack(
            [
                self.origin_xy_m[0] + (np.asarray(ix) + 0.5) * r,
                self.origin_xy_m[1] + (np.asarray(iy) + 0.5) * r,
            ],
            axis=-1,
        )


def _block_reduce_max(a: np.ndarray, f: int) -> np.ndarray:
    """Max over f x f blocks (high side zero-padded)."""
    if f == 1:
        return a.copy()
    h, w = a.shape
    hp, wp = -(-h // f) * f, -(-w // f) * f
    p = np.zeros((hp, wp), a.dtype)
    p[:h, :w] = a
    return np.asarray(p.reshape(hp // f, f, wp // f, f).max(axis=(1, 3)))


def build_search_map(
    occupied: np.ndarray,
    allowed: np.ndarray,
    resolution_m: float,
    origin_xy_m: tuple[float, float] | np.ndarray,
    params: SearchParams | None = None,
    row0_is_top: bool = True,
) -> SearchMap:
    """Precompute the field and pyramids for one map (do it once per map).

    Parameters
    ----------
    occupied : (H, W) bool
        Occupied map cells.
    allowed : (H, W) bool
        Map cells where a candidate pose may lie (normally the free cells). A search
        cell is allowed if any of its map cells is.
    resolution_m : float
        Map cell size.
    origin_xy_m : (2,)
        World position of the map's lower-left corner (map_server ``origin[:2]``).
    params : SearchParams, optional
        ``search_resolution_m``, ``sigma_m``, ``coarse_field`` and
        ``branch_and_bound_depth`` are used here.
    row0_is_top : bool
        True for map_server/PGM images (row 0 = top = largest y).
    """
    t0 = time.perf_counter()
    p = params or SearchParams()
    occ = np.asarray(occupied, bool)
    alw = np.asarray(allowed, bool)
    if occ.shape != alw.shape or occ.ndim != 2:
        raise ValueError("occupied and allowed must be (H, W) arrays of the same shape")
    if row0_is_top:
        occ, alw = occ[::-1], alw[::-1]
    res_s = resolution_m if p.search_resolution_m is None else p.search_resolution_m
    f = max(1, round(res_s / resolution_m))
    res_s = f * resolution_m
    if p.coarse_field == "max":
        fld = _block_reduce_max(likelihood_field(occ, resolution_m, p.sigma_m), f)
    elif p.coarse_field == "edt":
        fld = likelihood_field(_block_reduce_max(occ, f), res_s, p.sigma_m)
    else:
        raise ValueError(f"unknown coarse_field {p.coarse_field!r}")
    alw_s = _block_reduce_max(alw, f)
    field_u8 = np.ascontiguousarray(np.rint(fld * _FIELD_MAX).astype(np.uint8))
    n_levels = int(p.branch_and_bound_depth)
    if n_levels < 1:
        raise ValueError("branch_and_bound_depth must be >= 1")
    hs, ws = field_u8.shape
    pad_req = max(hs, ws) + (1 << (n_levels - 1))
    pad_min = (1 << (n_levels - 1)) - 1
    budget = p.max_pyramid_mb * 2**20 / n_levels - (hs + ws) * (1 << n_levels)  # cells per level
    # largest pad within budget: (hs + 2 P) (ws + 2 P) <= budget
    pad_fit = (
        int((-(hs + ws) + math.sqrt((hs + ws) ** 2 - 4 * (hs * ws - budget))) / 4) if budget > hs * ws else 0
    )
    pad = max(pad_min, min(pad_req, pad_fit))
    pyr = np.ascontiguousarray(max_pyramid(field_u8, n_levels, pad, pad + (1 << (n_levels - 1))))
    apyr = np.ascontiguousarray(max_pyramid(alw_s.astype(np.uint8), n_levels, 0))
    return SearchMap(
        field_u8,
        pyr,
        apyr,
        float(res_s),
        np.asarray(origin_xy_m, float)[:2].copy(),
        p,
        int(pad),
        bool(pad >= pad_req),
        time.perf_counter() - t0,
    )


# --------------------------------------------------------------------------- scan helpers
def scan_endpoints(
    range_m: np.ndarray, angle_rad: np.ndarray, min_range_m: float = 0.0, max_range_m: float = np.inf
) -> np.ndarray:
    """Beam endpoints ``(M, 2)`` in the laser frame (metres) of the beams with a return.

    A beam is kept if its range is finite and ``min_range_m < range < max_range_m``.
    """
    r = np.asarray(range_m, float)
    a = np.asarray(angle_rad, float)
    ok = np.isfinite(r) & (r > min_range_m) & (r < max_range_m)
    return np.stack([r[ok] * np.cos(a[ok]), r[ok] * np.sin(a[ok])], axis=1)


def decimate_points(points_laser_m: np.ndarray, voxel_m: float | None) -> np.ndarray:
    """Voxel filter: keep the first point (input order) of each ``voxel_m`` square.

    Returns ``(M', 2)``, the kept points in their input order. ``voxel_m`` None/0:
    unchanged copy.
    """
    pts = np.asarray(points_laser_m, float)
    if not voxel_m or len(pts) == 0:
        return pts.copy()
    keys = np.floor(pts / voxel_m).astype(np.int64)
    _, first = np.unique(keys, axis=0, return_index=True)
    return pts[np.sort(first)]


def angular_step_rad(points_laser_m: np.ndarray, resolution_m: float, params: SearchParams) -> float:
    """Yaw step: ``params.angular_step_rad`` or Cartographer's ``acos(1 - res^2/(2 r^2))``."""
    if params.angular_step_rad is not None:
        return float(params.angular_step_rad)
    rng = np.hypot(points_laser_m[:, 0], points_laser_m[:, 1])
    r = float(np.percentile(rng, params.range_percentile)) if len(rng) else 1.0
    r = min(max(r, params.min_range_for_step_m), params.max_range_for_step_m)
    return float(math.acos(1.0 - resolution_m * resolution_m / (2.0 * r * r)))


def _yaw_grid(step_rad: float, p: SearchParams) -> tuple[np.ndarray, bool]:
    if p.yaw_window_rad >= 2.0 * math.pi - 1e-12:
        n = math.ceil(2.0 * math.pi / step_rad - 1e-9)
        yaws = p.yaw_center_rad - math.pi + np.arange(n) * (2.0 * math.pi / n)
        return yaws, True
    k = math.floor(0.5 * p.yaw_window_rad / step_rad + 1e-9)
    return p.yaw_center_rad + np.arange(-k, k + 1) * step_rad, False


# --------------------------------------------------------------------------- compiled kernels
@njit(cache=True, nogil=True)
def _score_checked(pyr, d, iy0, ix0, dr, dc, a, pad):  # type: ignore[no-untyped-def]
    """Sum of pyr[d] at the points of yaw `a` for node origin (iy0, ix0), bounds-checked."""
    hp = pyr.shape[1]
    wp = pyr.shape[2]
    s = 0
    for i in range(dr.shape[1]):
        y = iy0 + dr[a, i] + pad
        x = ix0 + dc[a, i] + pad
        if y >= 0 and y < hp and x >= 0 and x < wp:
            s += pyr[d, y, x]
    return s


@njit(cache=True, nogil=True)
def _score_flat(g, base, off, a):  # type: ignore[no-untyped-def]
    s = 0
    for i in range(off.shape[1]):
        s += g[base + off[a, i]]
    return s


@njit(cache=True, nogil=True)
def _score4_flat(g, b0, b1, b2, b3, off, a, out):  # type: ignore[no-untyped-def]
    """Scores of four nodes (flat bases b0..b3) at once: one pass over the offsets."""
    s0 = 0
    s1 = 0
    s2 = 0
    s3 = 0
    for i in range(off.shape[1]):
        o = off[a, i]
        s0 += g[b0 + o]
        s1 += g[b1 + o]
        s2 += g[b2 + o]
        s3 += g[b3 + o]
    out[0] = s0
    out[1] = s1
    out[2] = s2
    out[3] = s3


@njit(cache=True, nogil=True)
def _better(s1, k1, s2, k2):  # type: ignore[no-untyped-def]
    return s1 > s2 or (s1 == s2 and k1 < k2)


@njit(cache=True, nogil=True)
def _offer(s, key, bucket, ks, kk, kb, count, n_keep):  # type: ignore[no-untyped-def]
    """Offer leaf (s, key) of `bucket` to the sorted top-N bucket list; returns the new count."""
    pos = -1
    for i in range(count):
        if kb[i] == bucket:
            pos = i
            break
    if pos >= 0:
        if not _better(s, key, ks[pos], kk[pos]):
            return count
    elif count < n_keep:
        pos = count
        count += 1
    else:
        pos = count - 1
        if not _better(s, key, ks[pos], kk[pos]):
            return count
    ks[pos] = s
    kk[pos] = key
    kb[pos] = bucket
    while pos > 0 and _better(ks[pos], kk[pos], ks[pos - 1], kk[pos - 1]):
        ks[pos], ks[pos - 1] = ks[pos - 1], ks[pos]
        kk[pos], kk[pos - 1] = kk[pos - 1], kk[pos]
        kb[pos], kb[pos - 1] = kb[pos - 1], kb[pos]
        pos -= 1
    return count


@njit(cache=True, nogil=True)
def _threshold(min_s, rel, ks, count, n_keep):  # type: ignore[no-untyped-def]
    """Pruning threshold (float): nodes with bound < it cannot change the result."""
    thr = float(min_s)
    if count == n_keep and ks[count - 1] > thr:
        thr = float(ks[count - 1])
    if count > 0 and rel * ks[0] > thr:
        thr = rel * ks[0]
    return thr


@njit(cache=True, nogil=True)
def _bucket_of(a, iy, ix, n_angles, nb_yaw, bcells, nbx, nby):  # type: ignore[no-untyped-def]
    return ((a * nb_yaw) // n_angles * nby + iy // bcells) * nbx + ix // bcells


@njit(cache=True, nogil=True)
def _bnb_kernel(pyr, apyr, pad, flat, off, dr, dc, n_keep, min_s, rel, bcells, nb_yaw, ks, kk, kb):  # type: ignore[no-untyped-def]
    """Branch and bound over (x, y) for all yaws; fills the top-N bucket list.

    Prunes nodes whose bound is below the N-th bucket winner so far, ``min_s`` or
    ``rel`` times the best leaf so far. Returns (count, n_nodes). `flat`: use the
    unchecked flat path with offsets `off` (exact when all offsets fit in +-pad or
    were clamped with a clamping pad), else the bounds-checked path with `dr`, `dc`.
    """
    n_levels = pyr.shape[0]
    wp = pyr.shape[2]
    g = pyr.reshape(n_levels, pyr.shape[1] * wp)
    hs = apyr.shape[1]
    ws = apyr.shape[2]
    n_angles = dr.shape[0]
    nbx = (ws + bcells - 1) // bcells
    nby = (hs + bcells - 1) // bcells
    top = n_levels - 1
    step = 1 << top
    # initial candidates at the top level, all yaws (Cartographer's ordering)
    ny0 = (hs + step - 1) // step
    nx0 = (ws + step - 1) // step
    n_init_max = n_angles * ny0 * nx0
    ia = np.empty(n_init_max, np.int64)
    iyy = np.empty(n_init_max, np.int64)
    ixx = np.empty(n_init_max, np.int64)
    ib = np.empty(n_init_max, np.int64)
    n_init = 0
    for a in range(n_angles):
        for by in range(ny0):
            for bx in range(nx0):
                y0 = by * step
                x0 = bx * step
                if apyr[top, y0, x0] == 0:
                    continue
                ia[n_init] = a
                iyy[n_init] = y0
                ixx[n_init] = x0
                if flat:
                    ib[n_init] = _score_flat(g[top], (y0 + pad) * wp + x0 + pad, off, a)
                else:
                    ib[n_init] = _score_checked(pyr, top, y0, x0, dr, dc, a, pad)
                n_init += 1
    n_nodes = n_init
    order = np.argsort(-ib[:n_init], kind="mergesort")  # best first, ties in generation order
    cap = n_init + 4 * n_levels + 8
    st_d = np.empty(cap, np.int64)
    st_a = np.empty(cap, np.int64)
    st_y = np.empty(cap, np.int64)
    st_x = np.empty(cap, np.int64)
    st_b = np.empty(cap, np.int64)
    sp = 0
    for j in range(n_init - 1, -1, -1):  # push worst first, so that the best is popped first
        o = order[j]
        st_d[sp] = top
        st_a[sp] = ia[o]
        st_y[sp] = iyy[o]
        st_x[sp] = ixx[o]
        st_b[sp] = ib[o]
        sp += 1
    count = 0
    s4 = np.empty(4, np.int64)
    cb = np.empty(4, np.int64)
    cy = np.empty(4, np.int64)
    cx = np.empty(4, np.int64)
    while sp > 0:
        sp -= 1
        d = st_d[sp]
        a = st_a[sp]
        y0 = st_y[sp]
        x0 = st_x[sp]
        thr = _threshold(min_s, rel, ks, count, n_keep)
        if st_b[sp] < thr:
            continue
        if d == 0:  # only when the pyramid has a single level
            key = (a * hs + y0) * ws + x0
            count = _offer(
                st_b[sp],
                key,
                _bucket_of(a, y0, x0, n_angles, nb_yaw, bcells, nbx, nby),
                ks,
                kk,
                kb,
                count,
                n_keep,
            )
            continue
        half = 1 << (d - 1)
        if flat:
            b0 = (y0 + pad) * wp + x0 + pad
            _score4_flat(g[d - 1], b0, b0 + half, b0 + half * wp, b0 + half * wp + half, off, a, s4)
        else:
            for q in range(4):
                s4[q] = _score_checked(pyr, d - 1, y0 + (q >> 1) * half, x0 + (q & 1) * half, dr, dc, a, pad)
        nc = 0
        for q in range(4):
            yy = y0 + (q >> 1) * half
            xx = x0 + (q & 1) * half
            if yy >= hs or xx >= ws or apyr[d - 1, yy, xx] == 0:
                continue
            n_nodes += 1
            b = s4[q]
            if b < thr:
                continue
            k = nc  # insertion keeps cb descending, equal bounds in generation order
            while k > 0 and cb[k - 1] < b:
                cb[k] = cb[k - 1]
                cy[k] = cy[k - 1]
                cx[k] = cx[k - 1]
                k -= 1
            cb[k] = b
            cy[k] = yy
            cx[k] = xx
            nc += 1
        if d == 1:  # children are leaves: exact scores, offer them best first
            for k in range(nc):
                thr = _threshold(min_s, rel, ks, count, n_keep)
                if cb[k] < thr:
                    continue
                key = (a * hs + cy[k]) * ws + cx[k]
                count = _offer(
                    cb[k],
                    key,
                    _bucket_of(a, cy[k], cx[k], n_angles, nb_yaw, bcells, nbx, nby),
                    ks,
                    kk,
                    kb,
                    count,
                    n_keep,
                )
        else:
            for k in range(nc - 1, -1, -1):  # push worst first
                st_d[sp] = d - 1
                st_a[sp] = a
                st_y[sp] = cy[k]
                st_x[sp] = cx[k]
                st_b[sp] = cb[k]
                sp += 1
    return count, n_nodes


@njit(cache=True, nogil=True)
def _exhaustive_kernel(pyr, apyr, pad, dr, dc, min_s, bcells, nb_yaw, best_s, best_k):  # type: ignore[no-untyped-def]
    """Score every allowed (yaw, iy, ix) at level 0 (bounds-checked); per-bucket best (score, key)."""
    hs = apyr.shape[1]
    ws = apyr.shape[2]
    n_angles = dr.shape[0]
    nbx = (ws + bcells - 1) // bcells
    nby = (hs + bcells - 1) // bcells
    n_eval = 0
    for a in range(n_angles):
        for y in range(hs):
            for x in range(ws):
                if apyr[0, y, x] == 0:
                    continue
                s = _score_checked(pyr, 0, y, x, dr, dc, a, pad)
                n_eval += 1
                if s < min_s:
                    continue
                key = (a * hs + y) * ws + x
                b = _bucket_of(a, y, x, n_angles, nb_yaw, bcells, nbx, nby)
                if best_s[b] < 0 or _better(s, key, best_s[b], best_k[b]):
                    best_s[b] = s
                    best_k[b] = key
    return n_eval


# --------------------------------------------------------------------------- public matching API
@dataclass(frozen=True)
class MatchResult:
    """Result of a global search.

    Attributes
    ----------
    poses_xyyaw : (K', 3) float64
        Hypotheses ``[x_m, y_m, yaw_rad]`` (laser pose in the map frame), best first,
        ``K' <= top_k``; yaw in the searched grid (not wrapped).
    scores : (K',) float64
        Their scores in [0, 1] (mean quantized field over the used points).
    bucket_scores_int, bucket_keys : (N',) int64
        The exact top-N bucket winners before suppression (integer score sums and
        keys ``(a * Hs + iy) * Ws + ix``), best first — for verification.
    angular_step_rad : float
        Yaw step used.
    n_points : int
        Number of scan points used (after decimation).
    n_nodes : int
        Number of node / leaf scores evaluated.
    time_s : float
        Wall time of the call.
    """

    poses_xyyaw: np.ndarray
    scores: np.ndarray
    bucket_scores_int: np.ndarray
    bucket_keys: np.ndarray
    angular_step_rad: float
    n_points: int
    n_nodes: int
    time_s: float


def _prepare(smap: SearchMap, points_laser_m: np.ndarray, params: SearchParams | None):  # type: ignore[no-untyped-def]
    p = params or smap.params
    if p.top_k < 1:
        raise ValueError("top_k must be >= 1")
    pts = np.asarray(points_laser_m, float)
    if pts.ndim != 2 or pts.shape[1] != 2:
        raise ValueError("points_laser_m must be (M, 2)")
    pts = pts[np.isfinite(pts).all(axis=1)]
    if len(pts) < p.min_points:
        raise TooFewPoints(f"too few returns ({len(pts)} < {p.min_points})")
    step = angular_step_rad(pts, smap.resolution_m, p)
    n_returns, spread_m = len(pts), float(np.ptp(pts, axis=0).max())
    pts = decimate_points(pts, p.voxel_m)
    if len(pts) < p.min_points:
        raise TooFewPoints(
            f"too few distinct returns ({n_returns} returns within {spread_m:.2f} m make {len(pts)} "
            f"points on a {p.voxel_m:g} m grid < {p.min_points})"
        )
    yaws, full = _yaw_grid(step, p)
    c, s = np.cos(yaws)[:, None], np.sin(yaws)[:, None]
    qx = c * pts[None, :, 0] - s * pts[None, :, 1]
    qy = s * pts[None, :, 0] + c * pts[None, :, 1]
    inv = 1.0 / smap.resolution_m
    dc = np.ascontiguousarray(np.floor(qx * inv + 0.5).astype(np.int64))
    dr = np.ascontiguousarray(np.floor(qy * inv + 0.5).astype(np.int64))
    bcells = max(1, round(p.bucket_xy_m / smap.resolution_m))
    if full:
        nb_yaw = max(1, round(2.0 * math.pi / p.bucket_yaw_rad))
    else:
        nb_yaw = max(1, math.ceil(p.yaw_window_rad / p.bucket_yaw_rad - 1e-9))
    nb_yaw = min(nb_yaw, len(yaws))
    min_s = math.ceil(p.min_score * _FIELD_MAX * len(pts) - 1e-9) if p.min_score > 0 else 0
    n_keep = max(int(p.n_buckets_kept), int(p.top_k))
    return p, pts, step, yaws, full, dr, dc, bcells, nb_yaw, min_s, n_keep


def _flat_offsets(smap: SearchMap, dr: np.ndarray, dc: np.ndarray) -> tuple[bool, np.ndarray]:
    P = smap.pad
    fits = max(int(np.abs(dr).max()), int(np.abs(dc).max())) <= P
    if not (fits or smap.pad_clamps):
        return False, np.zeros((1, 1), np.int64)
    wp = smap.pyramid.shape[2]
    off = np.clip(dr, -P, P) * wp + np.clip(dc, -P, P)
    return True, np.ascontiguousarray(off)


def _finish(smap, p, pts, step, yaws, full, ks, kk, n_nodes, t0) -> MatchResult:  # type: ignore[no-untyped-def]
    if len(ks):
        ok = ks >= float(p.min_relative_score) * float(ks[0])
        ks, kk = ks[ok], kk[ok]
    hs, ws = smap.shape
    a = kk // (hs * ws)
    iy = (kk // ws) % hs
    ix = kk % ws
    xy = smap.cell_center_xy_m(iy, ix).reshape(-1, 2)
    yaw = yaws[a] if len(kk) else np.zeros(0)
    keep: list[int] = []
    for i in range(len(kk)):
        if len(keep) >= p.top_k:
            break
        ok = True
        if p.nms_xy_m > 0 and p.nms_yaw_rad > 0:
            for j in keep:
                dyaw = yaw[i] - yaw[j]
                if full:
                    dyaw = (dyaw + math.pi) % (2.0 * math.pi) - math.pi
                if (np.hypot(*(xy[i] - xy[j])) <= p.nms_xy_m) and abs(dyaw) <= p.nms_yaw_rad:
                    ok = False
                    break
        if ok:
            keep.append(i)
    idx = np.asarray(keep, np.int64)
    poses = np.column_stack([xy[idx], yaw[idx]]) if len(idx) else np.zeros((0, 3))
    scores = ks[idx].astype(np.float64) / (_FIELD_MAX * len(pts))
    return MatchResult(
        poses, scores, ks.copy(), kk.copy(), step, len(pts), int(n_nodes), time.perf_counter() - t0
    )


def match_bnb(smap: SearchMap, points_laser_m: np.ndarray, params: SearchParams | None = None) -> MatchResult:
    """Global branch-and-bound search for the top-K distinct poses of one scan.

    Parameters
    ----------
    smap : SearchMap
        From :func:`build_search_map` (built once per map).
    points_laser_m : (M, 2) float
        Scan endpoints in the laser frame (metres), beams without a return excluded.
        Non-finite rows are dropped.
    params : SearchParams, optional
        Per-scan parameters (default: ``smap.params``). Grid-related fields
        (resolution, sigma, depth) always come from ``smap``.

    Returns
    -------
    MatchResult
        Exactly the same as :func:`match_exhaustive` (see there for the definition).

    Raises
    ------
    ValueError
        If fewer than ``min_points`` points remain.
    """
    t0 = time.perf_counter()
    p, pts, step, yaws, full, dr, dc, bcells, nb_yaw, min_s, n_keep = _prepare(smap, points_laser_m, params)
    ks = np.zeros(n_keep, np.int64)
    kk = np.zeros(n_keep, np.int64)
    kb = np.zeros(n_keep, np.int64)
    flat, off = _flat_offsets(smap, dr, dc)
    count, n_nodes = _bnb_kernel(
        smap.pyramid,
        smap.allowed_pyramid,
        smap.pad,
        flat,
        off,
        dr,
        dc,
        n_keep,
        min_s,
        float(p.min_relative_score),
        bcells,
        nb_yaw,
        ks,
        kk,
        kb,
    )
    return _finish(smap, p, pts, step, yaws, full, ks[:count], kk[:count], n_nodes, t0)


def match_exhaustive(
    smap: SearchMap, points_laser_m: np.ndarray, params: SearchParams | None = None
) -> MatchResult:
    """Reference: score every allowed (x, y, yaw) at the finest level, no pruning.

    Definition of the result (shared exactly with :func:`match_bnb`):

    1. Candidates: every allowed search-cell centre x every yaw of the yaw grid.
       Score = integer sum of the uint8 field at the points' cells (reported as
       sum / (255 M)). Candidates are totally ordered by (score desc, key asc),
       key = ``(a * Hs + iy) * Ws + ix``.
    2. Buckets: squares of ``b = round(bucket_xy_m / res)`` search cells
       (``iy // b, ix // b``) x yaw sectors (``a * n_sectors // n_angles``,
       ``n_sectors = round(2 pi / bucket_yaw_rad)``). A bucket's winner is its best
       candidate; candidates below ``min_score`` are ignored.
    3. Winners scoring below ``min_relative_score`` x the global best are dropped;
       of the rest the N = ``max(n_buckets_kept, top_k)`` best are kept
       (``bucket_scores_int`` / ``bucket_keys``).
    4. Greedy suppression in that order: a winner is dropped if an already
       accepted one is within ``nms_xy_m`` (Euclidean) AND ``nms_yaw_rad``
       (wrapped); the first ``top_k`` accepted are returned.

    The first hypothesis is therefore always the global best pose of the grid.
    """
    t0 = time.perf_counter()
    p, pts, step, yaws, full, dr, dc, bcells, nb_yaw, min_s, n_keep = _prepare(smap, points_laser_m, params)
    hs, ws = smap.shape
    nbx, nby = -(-ws // bcells), -(-hs // bcells)
    best_s = np.full(nb_yaw * nby * nbx, -1, np.int64)
    best_k = np.zeros(nb_yaw * nby * nbx, np.int64)
    n_eval = _exhaustive_kernel(
        smap.pyramid, smap.allowed_pyramid, smap.pad, dr, dc, min_s, bcells, nb_yaw, best_s, best_k
    )
    valid = np.flatnonzero(best_s >= 0)
    if len(valid):
        valid = valid[best_s[valid] >= float(p.min_relative_score) * float(best_s[valid].max())]
    order = np.lexsort((best_k[valid], -best_s[valid]))[:n_keep]
    sel = valid[order]
    return _finish(smap, p, pts, step, yaws, full, best_s[sel], best_k[sel], n_eval, t0)
