"""Compiled kernels of :mod:`mapkit.scans.raycast` (numba); imported only by the numba backend.

Everything here works in **cell units** in continuous image coordinates ``(u, v)`` (see
:mod:`mapkit.occupancy.occmap`): ``u`` along a row, ``v`` down the rows, cell ``(col c, row r)`` is
the square ``[c, c+1] x [r, r+1]``. A ray is ``p(t) = (u, v) + t * (dx, dy)`` with a unit
direction, so ``t`` is the distance travelled in cells. The lookup table ``A`` is the grid
padded by one cell on every side, flattened row by row (width ``Wp = W + 2``); the cell
``(c, r)`` of the unpadded grid (``-1 <= c <= W``, ``-1 <= r <= H``) sits at
``A[(r + 1) * Wp + c + 1]``. Its values:

* ``BLOCK`` (-1): the cell stops rays (occupied, unknown when unknown counts as occupied,
  and the padding when the outside of the grid does);
* ``EXIT`` (-2): padding when the outside of the grid is free: a ray that gets there has
  left the grid for good and gets no return;
* ``a >= 0``: a free cell from any point of which a ray may travel ``a`` cells in any
  direction without touching a blocking or exit cell (the Euclidean distance from the
  closed square to the nearest such square, less a small safety margin).

:mod:`mapkit.scans.raycast` documents what the range is; the numpy backend there runs the same
algorithm in lockstep, step for step, and the tests compare both with an independent
reference.
"""

from __future__ import annotations

import math
import warnings

import numpy as np
from numba import njit, prange
from numba.core.errors import NumbaPerformanceWarning

# cast_kernel_serial is compiled with the parallel pipeline on purpose, without a prange:
# numba warns that nothing was parallelized, which is the point (see its docstring)
warnings.filterwarnings(
    "ignore",
    message=r"(?s).*no transformation for parallel execution.*_raycast_numba\.py",
    category=NumbaPerformanceWarning,
)

# Copies of mapkit.scans.raycast's constants (tests check they agree). They live here because
# numba freezes globals into its on-disk cache, which only this file's changes invalidate.
BLOCK = -1.0
EXIT = -2.0
#: Two line crossings closer than this (cells) are one crossing of a cell corner.
TIE_EPS = 1e-9
#: Direction components smaller than this are taken as exactly zero.
AXIS_EPS = 1e-12


@njit(cache=True, fastmath=False, nogil=True, inline="always")
def _direction(c: float, s: float, ca: float, sa: float) -> tuple[float, float]:
    """Image-frame unit direction of heading ``h + a`` from ``cos/sin h`` and ``cos/sin a``."""
    dx = c * ca - s * sa
    dy = -(s * ca + c * sa)  # v grows downwards
    if abs(dx) < AXIS_EPS:
        dx = 0.0
    if abs(dy) < AXIS_EPS:
        dy = 0.0
    return dx, dy


@njit(cache=True, fastmath=False, nogil=True, inline="always")
def _setup(Wp, u, v, dx, dy, fx, fy):  # type: ignore[no-untyped-def]
    """Per-ray constants of the traversal, and its state in cell ``(fx, fy)``.

    Returns ``(sx, sy, invx, invy, tdx, tdy, bx, by, idx, tmx, tmy)``: index steps per
    crossed vertical / horizontal cell boundary, ``1 / dx`` and ``1 / dy``, the ``t``
    between two such boundaries, the offsets (0 or 1) of the boundary ahead, the table
    index of the cell, and the ``t`` of the next vertical / horizontal boundary crossing.
    """
    if dx > 0.0:
        sx = 1
        invx = 1.0 / dx
        tdx = invx
        bx = 1.0
    elif dx < 0.0:
        sx = -1
        invx = 1.0 / dx
        tdx = -invx
        bx = 0.0
    else:
        sx = 0
        invx = np.inf
        tdx = np.inf
        bx = 1.0  # (fx + 1 - u) > 0, so tmx = +inf
    if dy > 0.0:
        sy = Wp
        invy = 1.0 / dy
        tdy = invy
        by = 1.0
    elif dy < 0.0:
        sy = -Wp
        invy = 1.0 / dy
        tdy = -invy
        by = 0.0
    else:
        sy = 0
        invy = np.inf
        tdy = np.inf
        by = 1.0
    idx = int(fy) * Wp + int(fx) + Wp + 1
    tmx = (fx + bx - u) * invx
    tmy = (fy + by - v) * invy
    return sx, sy, invx, invy, tdx, tdy, bx, by, idx, tmx, tmy


@njit(cache=True, fastmath=False, nogil=True, inline="always")
def _advance(A, Wp, u, v, dx, dy, sx, sy, invx, invy, tdx, tdy, bx, by, nb, t, idx, tmx, tmy, rmax, leapmin):  # type: ignore[no-untyped-def]
    """One step of the traversal: a leap, one cell boundary crossing, or the end.

    Leaps through open space by the cell's safe distance; near walls crosses cells one by
    one (Amanatides & Woo), ``t`` at each crossing computed from the crossed boundary.
    ``nb`` is the index offset of the cell across the grid line a ray runs exactly along
    (``-1`` or ``-Wp``), else 0. Returns ``(done, t, idx, tmx, tmy)``; when ``done``, ``t``
    is the first contact with a blocking cell, or ``inf`` if the ray left the grid
    (``EXIT``) or passed ``rmax``.
    """
    a = A[idx]
    if nb != 0:
        a2 = A[idx + nb]
        if a == BLOCK or a2 == BLOCK:
            return True, t, idx, tmx, tmy
        if a == EXIT and a2 == EXIT:
            return True, np.inf, idx, tmx, tmy
    elif a < 0.0:
        return True, (t if a == BLOCK else np.inf), idx, tmx, tmy
    if a >= leapmin:
        t += a
        if t > rmax:
            return True, np.inf, idx, tmx, tmy
        fx = math.floor(u + t * dx)
        fy = math.floor(v + t * dy)
        idx = int(fy) * Wp + int(fx) + Wp + 1
        tmx = (fx + bx - u) * invx
        tmy = (fy + by - v) * invy
        return False, t, idx, tmx, tmy
    d = tmx - tmy
    if d < -TIE_EPS:
        t = tmx
        tmx += tdx
        idx += sx
    elif d > TIE_EPS:
        t = tmy
        tmy += tdy
        idx += sy
    else:  # through a cell corner: the two side cells are touched too
        t = min(tmx, tmy)
        if A[idx + sx] == BLOCK or A[idx + sy] == BLOCK:
            return True, t, idx, tmx, tmy
        tmx += tdx
        tmy += tdy
        idx += sx + sy
    if t > rmax:
        return True, np.inf, idx, tmx, tmy
    return False, t, idx, tmx, tmy


@njit(cache=True, fastmath=False, nogil=True)
def _march(A, Wp, u, v, dx, dy, fx, fy, t, nb, rmax, leapmin):  # type: ignore[no-untyped-def]
    """Follow one ray from cell ``(fx, fy)`` (whole numbers as floats), where it is at ``t``.

    Returns ``t`` of the first contact with a blocking cell, or ``inf`` (see _advance).
    """
    sx, sy, invx, invy, tdx, tdy, bx, by, idx, tmx, tmy = _setup(Wp, u, v, dx, dy, fx, fy)
    while True:
        done, t, idx, tmx, tmy = _advance(
            A, Wp, u, v, dx, dy, sx, sy, invx, invy, tdx, tdy, bx, by, nb, t, idx, tmx, tmy, rmax, leapmin
        )
        if done:
            return t


@njit(cache=True, fastmath=False, nogil=True)
def _ray_general(A, Wp, W, H, u, v, dx, dy, rmax, leapmin, free_outside):  # type: ignore[no-untyped-def]
    """One ray from any pose: on grid lines, outside the grid, along grid lines."""
    line_x = dx == 0.0 and u == math.floor(u)
    line_y = dy == 0.0 and v == math.floor(v)
    if not free_outside:
        if not (u > 0.0 and u < W and v > 0.0 and v < H):
            return 0.0  # in (or touching) the outside, which blocks
        t0 = 0.0
        qu = u
        qv = v
    elif u >= 0.0 and u <= W and v >= 0.0 and v <= H:
        t0 = 0.0
        qu = u
        qv = v
    else:  # outside a free outside: start where the ray enters the grid, if it does
        if dx > 0.0:
            tx0 = (0.0 - u) / dx
            tx1 = (W - u) / dx
        elif dx < 0.0:
            tx0 = (W - u) / dx
            tx1 = (0.0 - u) / dx
        elif u >= 0.0 and u <= W:
            tx0 = -np.inf
            tx1 = np.inf
        else:
            return np.inf
        if dy > 0.0:
            ty0 = (0.0 - v) / dy
            ty1 = (H - v) / dy
        elif dy < 0.0:
            ty0 = (H - v) / dy
            ty1 = (0.0 - v) / dy
        elif v >= 0.0 and v <= H:
            ty0 = -np.inf
            ty1 = np.inf
        else:
            return np.inf
        t0 = max(tx0, ty0)
        t1 = min(tx1, ty1)
        if t1 < t0 - TIE_EPS or t1 < 0.0 or t0 > rmax:  # a touch at a corner counts
            return np.inf
        qu = min(max(u + t0 * dx, 0.0), float(W))
        qv = min(max(v + t0 * dy, 0.0), float(H))
        # the entry point is on the crossed face, and on a grid line of the other axis when
        # the ray crosses that within TIE_EPS of t0 (a corner crossing, as in _march)
        if tx0 >= ty0:
            qu = 0.0 if dx > 0.0 else float(W)
            k = math.floor(qv + 0.5)
            if abs(qv - k) <= TIE_EPS * abs(dy):
                qv = k
        if ty0 >= tx0:
            qv = 0.0 if dy > 0.0 else float(H)
            k = math.floor(qu + 0.5)
            if abs(qu - k) <= TIE_EPS * abs(dx):
                qu = k
    # every cell whose closed square holds the start point
    fx = math.floor(qu)
    fy = math.floor(qv)
    base = int(fy) * Wp + int(fx) + Wp + 1
    on_x = qu == fx
    on_y = qv == fy
    if A[base] == BLOCK:
        return t0
    if on_x and A[base - 1] == BLOCK:
        return t0
    if on_y and A[base - Wp] == BLOCK:
        return t0
    if on_x and on_y and A[base - Wp - 1] == BLOCK:
        return t0
    if line_x:
        nb = -1
        cx = fx
    else:
        nb = 0
        cx = min(max(fx, 0.0), W - 1.0)
    if line_y:
        nb = -Wp
        cy = fy
    else:
        cy = min(max(fy, 0.0), H - 1.0)
    return _march(A, Wp, u, v, dx, dy, cx, cy, t0, nb, rmax, leapmin)


@njit(cache=True, fastmath=False, nogil=True, inline="always")
def _to_metres(t: float, res: float, range_max_m: float) -> float:
    r = t * res
    return r if r <= range_max_m else np.inf


@njit(cache=True, fastmath=False, nogil=True, inline="always")
def _lane_start(Wp, u, v, c, s, ca, sa, j, t0):  # type: ignore[no-untyped-def]
    """A beam ``j`` of a pose strictly inside a cell, after the pose's shared first leap ``t0``."""
    dx, dy = _direction(c, s, ca[j], sa[j])
    fx = math.floor(u + t0 * dx)
    fy = math.floor(v + t0 * dy)
    sx, sy, invx, invy, tdx, tdy, bx, by, idx, tmx, tmy = _setup(Wp, u, v, dx, dy, fx, fy)
    return dx, dy, sx, sy, invx, invy, tdx, tdy, bx, by, idx, tmx, tmy


@njit(cache=True, fastmath=False, nogil=True, inline="always")
def _cast_pose_interior(A, Wp, u, v, c, s, ca, sa, res, range_max_m, rmax, leapmin, row):  # type: ignore[no-untyped-def]
    """All beams of a pose strictly inside a cell (not on a grid line) into ``row`` (B,).

    Two beams are traversed at once, interleaved step by step, and a lane that finishes
    takes the next beam: the two dependency chains (load, leap, floor, load...) overlap,
    which measured about 1.3x faster than one beam at a time (3 or 4 lanes were no
    faster). Every beam shares the pose's first leap.
    """
    nbeams = ca.shape[0]
    a0 = A[math.floor(v) * Wp + math.floor(u) + Wp + 1]
    if a0 == BLOCK:
        for j in range(nbeams):
            row[j] = 0.0
        return
    t0 = a0 if a0 >= leapmin else 0.0
    ja = 0
    jb = min(1, nbeams - 1)
    act_a = nbeams > 0
    act_b = nbeams > 1
    jn = 2
    dxa, dya, sxa, sya, ixa, iya, txa, tya, bxa, bya, idxa, tmxa, tmya = _lane_start(
        Wp, u, v, c, s, ca, sa, ja, t0
    )
    dxb, dyb, sxb, syb, ixb, iyb, txb, tyb, bxb, byb, idxb, tmxb, tmyb = _lane_start(
        Wp, u, v, c, s, ca, sa, jb, t0
    )
    ta = t0
    tb = t0
    while act_a or act_b:
        if act_a:
            done, ta, idxa, tmxa, tmya = _advance(
                A,
                Wp,
                u,
                v,
                dxa,
                dya,
                sxa,
                sya,
                ixa,
                iya,
                txa,
                tya,
                bxa,
                bya,
                0,
                ta,
                idxa,
                tmxa,
                tmya,
                rmax,
                leapmin,
            )
            if done:
                row[ja] = _to_metres(ta, res, range_max_m)
                if jn < nbeams:
                    ja = jn
                    jn += 1
                    dxa, dya, sxa, sya, ixa, iya, txa, tya, bxa, bya, idxa, tmxa, tmya = _lane_start(
                        Wp, u, v, c, s, ca, sa, ja, t0
                    )
                    ta = t0
                else:
                    act_a = False
        if act_b:
            done, tb, idxb, tmxb, tmyb = _advance(
                A,
                Wp,
                u,
                v,
                dxb,
                dyb,
                sxb,
                syb,
                ixb,
                iyb,
                txb,
                tyb,
                bxb,
                byb,
                0,
                tb,
                idxb,
                tmxb,
                tmyb,
                rmax,
                leapmin,
            )
            if done:
                row[jb] = _to_metres(tb, res, range_max_m)
                if jn < nbeams:
                    jb = jn
                    jn += 1
                    dxb, dyb, sxb, syb, ixb, iyb, txb, tyb, bxb, byb, idxb, tmxb, tmyb = _lane_start(
                        Wp, u, v, c, s, ca, sa, jb, t0
                    )
                    tb = t0
                else:
                    act_b = False


@njit(cache=True, fastmath=False, nogil=True, inline="always")
def _cast_pose(A, Wp, W, H, u, v, yaw, ca, sa, res, range_max_m, rmax, leapmin, free_outside, out_row):  # type: ignore[no-untyped-def]
    """All beams of one pose into ``out_row`` (B,)."""
    nbeams = ca.shape[0]
    c = math.cos(yaw)
    s = math.sin(yaw)
    if u > 0.0 and u < W and v > 0.0 and v < H and u != math.floor(u) and v != math.floor(v):
        _cast_pose_interior(A, Wp, u, v, c, s, ca, sa, res, range_max_m, rmax, leapmin, out_row)
    else:
        for j in range(nbeams):
            dx, dy = _direction(c, s, ca[j], sa[j])
            t = _ray_general(A, Wp, W, H, u, v, dx, dy, rmax, leapmin, free_outside)
            out_row[j] = _to_metres(t, res, range_max_m)


@njit(parallel=True, cache=True, fastmath=False)
def cast_kernel(A, Wp, W, H, us, vs, yaws, ca, sa, res, range_max_m, rmax, leapmin, free_outside, out):  # type: ignore[no-untyped-def]
    """Ranges ``out[i, j]`` (metres, float32) for poses ``i`` and beams ``j``.

    ``us, vs`` (N,) image coordinates of the poses (cells), ``yaws`` (N,) headings in the
    grid frame (rad), ``ca, sa`` (B,) cos/sin of the beam angles; ``rmax`` is the range
    limit in cells (slightly generous; the exact cut is ``range_max_m``). Parallel over
    poses (a pose's beams share its first leap and trigonometry, and 360 beams are work
    enough to schedule).
    """
    for i in prange(us.shape[0]):
        _cast_pose(
            A, Wp, W, H, us[i], vs[i], yaws[i], ca, sa, res, range_max_m, rmax, leapmin, free_outside, out[i]
        )


@njit(parallel=True, cache=True, fastmath=False, nogil=True)
def cast_kernel_serial(A, Wp, W, H, us, vs, yaws, ca, sa, res, range_max_m, rmax, leapmin, free_outside, out):  # type: ignore[no-untyped-def]
    """:func:`cast_kernel` on the calling thread only: no work is ever scheduled on numba's
    thread pool, so it suits one thread per process (per-scan scoring, workers) and costs
    no scheduling on small batches.

    A plain ``range`` loop, compiled with ``parallel=True`` all the same: numba's parallel
    pipeline (its passes drop array aliases that the inlined helpers create: a third fewer
    reference-count calls in the compiled code, 50 against 73) makes this loop 1.75x
    faster on one thread than the default pipeline does (50,000 scans of 360 beams on an
    unseen apartment: 1.29 s against 2.25 s, the same ranges bit for bit; measured
    2026-12-24, numba 0.68, AMD EPYC). With no ``prange`` there is no parallel region:
    numba starts its (idle) threading layer when the kernel loads from the cache, and a
    process forked after it still casts on one thread (``tests/test_raycast.py``)."""
    for i in range(us.shape[0]):
        _cast_pose(
            A, Wp, W, H, us[i], vs[i], yaws[i], ca, sa, res, range_max_m, rmax, leapmin, free_outside, out[i]
        )
