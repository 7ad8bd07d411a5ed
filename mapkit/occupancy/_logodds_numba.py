"""Compiled kernel of :mod:`mapkit.occupancy.logodds` (numba): log-odds ray updates.

Everything here works in **cell units** in continuous image coordinates ``(u, v)`` (see
:mod:`mapkit.occupancy.occmap`): ``u`` along a row, ``v`` down the rows, cell ``(row r, col c)``
is the square ``[c, c+1) x [r, r+1)``, flattened as ``r * W + c``. A beam is traversed cell by
cell with the exact grid walk of Amanatides and Woo (every cell the segment passes through,
in order), so no cell on a beam is skipped and none off it is touched.

One scan updates a cell at most once (``stamp``): its hits first, so a cell that one beam
ends in and another grazes counts as hit in that scan, then the free cells of every beam.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit
from numpy.typing import NDArray

#: Direction components smaller than this (cells per cell travelled) are taken as exactly zero.
AXIS_EPS = 1e-12


@njit(cache=True, nogil=True, inline="always")
def _update(
    lo: NDArray[np.float32], idx: int, delta: float, l_min: float, l_max: float
) -> None:  # pragma: no cover - compiled
    v = lo[idx] + delta
    if v < l_min:
        v = l_min
    elif v > l_max:
        v = l_max
    lo[idx] = v


@njit(cache=True, nogil=True, inline="always")
def _axis(d: float, c: int, p: float) -> tuple[int, float, float]:  # pragma: no cover - compiled
    """One axis of the grid walk from ``p`` (in cell ``c``) along direction component ``d``:
    ``(step, distance between crossings, distance to the first crossing)``."""
    if d > 0.0:
        td = 1.0 / d
        return 1, td, (c + 1.0 - p) * td
    if d < 0.0:
        td = -1.0 / d
        return -1, td, (p - c) * td
    return 0, np.inf, np.inf


@njit(cache=True, nogil=True)
def integrate(  # type: ignore[no-untyped-def]
    lo,
    stamp,
    observed,
    H,
    W,
    inv_res,
    x0_m,
    y0_m,
    poses,
    ranges,
    angles,
    first_scan,
    range_min_m,
    hit_max_m,
    miss_clear_m,
    l_occ,
    l_free,
    l_min,
    l_max,
):  # pragma: no cover - compiled
    """Integrate scans into the flat log-odds grid ``lo`` (``(H * W,)`` float32) in place.

    ``poses``: ``(N, 3)`` float64 ``T_map_laser`` (finite); ``ranges``: ``(N, B)`` float32,
    ``+inf`` = no return; ``angles``: ``(B,)`` beam directions in the laser frame. The grid's
    lower-left corner is at map ``(x0_m, y0_m)``, yaw 0. A return ``range_min_m <= r <=
    hit_max_m`` frees the cells before its end cell and hits its end cell; a longer finite
    return frees every cell up to ``hit_max_m``; no return frees every cell up to
    ``miss_clear_m`` (nothing when it is 0). ``stamp`` (``(H * W,)`` int64) holds the last
    scan that updated each cell (scan ``k`` of this call is ``first_scan + k``);
    ``observed`` (``(H * W,)`` uint8) is set to 1 where a cell was updated.
    """
    n = poses.shape[0]
    nb = angles.shape[0]
    for k in range(n):
        s = first_scan + k
        x = poses[k, 0]
        y = poses[k, 1]
        yaw = poses[k, 2]
        u0 = (x - x0_m) * inv_res
        v0 = H - (y - y0_m) * inv_res
        # hits first: a cell hit in this scan is not freed by another of its beams
        for b in range(nb):
            r = ranges[k, b]
            if not (r >= range_min_m and r <= hit_max_m):
                continue
            a = yaw + angles[b]
            u1 = u0 + r * math.cos(a) * inv_res
            v1 = v0 - r * math.sin(a) * inv_res
            c = math.floor(u1)
            rr = math.floor(v1)
            if c < 0 or c >= W or rr < 0 or rr >= H:
                continue
            idx = rr * W + c
            if stamp[idx] != s:
                stamp[idx] = s
                observed[idx] = 1
                _update(lo, idx, l_occ, l_min, l_max)
        for b in range(nb):
            r = ranges[k, b]
            hit = r >= range_min_m and r <= hit_max_m
            if hit:
                length = r
            elif r > hit_max_m and r < np.inf:
                length = hit_max_m
            elif miss_clear_m > 0.0 and not (r < range_min_m):
                length = miss_clear_m  # no return (inf)
            else:
                continue  # a return below range_min, or a miss that clears nothing (NaN counts as a miss)
            a = yaw + angles[b]
            dx = math.cos(a)
            dy = -math.sin(a)  # v grows downwards
            if abs(dx) < AXIS_EPS:
                dx = 0.0
            if abs(dy) < AXIS_EPS:
                dy = 0.0
            u1 = u0 + length * dx * inv_res
            v1 = v0 + length * dy * inv_res
            cx = math.floor(u0)
            cy = math.floor(v0)
            ex = math.floor(u1)
            ey = math.floor(v1)
            sx, tdx, tmx = _axis(dx, cx, u0)
            sy, tdy, tmy = _axis(dy, cy, v0)
            # the walk from the start cell to the end cell takes exactly this many steps
            steps = abs(ex - cx) + abs(ey - cy)
            last = steps if not hit else steps - 1  # a hit's end cell is not freed
            for i in range(last + 1):
                if 0 <= cx < W and 0 <= cy < H:
                    idx = cy * W + cx
                    if stamp[idx] != s:
                        stamp[idx] = s
                        observed[idx] = 1
                        _update(lo, idx, l_free, l_min, l_max)
                if i == steps:
                    break
                if tmx < tmy:
                    cx += sx
                    tmx += tdx
                else:
                    cy += sy
                    tmy += tdy


@njit(cache=True, nogil=True)
def extent(  # type: ignore[no-untyped-def]
    poses, ranges, angles, range_min_m, hit_max_m, miss_clear_m
):  # pragma: no cover - compiled
    """``(x_min, y_min, x_max, y_max)`` metres of the laser positions and every point
    :func:`integrate` updates (end points of hits, of clipped returns and of cleared misses)."""
    x_min = np.inf
    y_min = np.inf
    x_max = -np.inf
    y_max = -np.inf
    n = poses.shape[0]
    nb = angles.shape[0]
    for k in range(n):
        x = poses[k, 0]
        y = poses[k, 1]
        x_min = min(x_min, x)
        x_max = max(x_max, x)
        y_min = min(y_min, y)
        y_max = max(y_max, y)
        for b in range(nb):
            r = ranges[k, b]
            if r >= range_min_m and r <= hit_max_m:
                length = r
            elif r > hit_max_m and r < np.inf:
                length = hit_max_m
            elif miss_clear_m > 0.0 and not (r < range_min_m):
                length = miss_clear_m
            else:
                continue
            a = poses[k, 2] + angles[b]
            px = x + length * math.cos(a)
            py = y + length * math.sin(a)
            x_min = min(x_min, px)
            x_max = max(x_max, px)
            y_min = min(y_min, py)
            y_max = max(y_max, py)
    return x_min, y_min, x_max, y_max
