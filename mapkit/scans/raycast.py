"""Exact, fast 2D raycasting in an occupancy map: what a LiDAR at a pose would measure.

What a range is
---------------
A beam leaves the sensor pose ``T_map_laser = [x_m, y_m, yaw_rad]`` (map frame) at angle
``a`` relative to the sensor heading. Its range is the distance, in metres, from the pose
to the **first point of the ray that lies in a blocking cell**, every cell taken as a
closed square: ``min {t >= 0 : pose + t * dir in a blocking cell}``. For a pose in free
space that is the distance to the boundary of the first blocking cell the ray enters, the
quantity an Amanatides & Woo cell traversal computes at the crossed cell boundary. If that
distance exceeds ``range_max_m`` (or the ray never meets a blocking cell) the range is
``+inf`` ("no return", as ROS REP 117 writes it).

* Blocking cells are the occupied cells, plus the unknown ones (neither free nor occupied,
  which includes in-between values of ``scale`` maps) when ``unknown="occupied"``.
* Cells outside the grid count as unknown: with ``unknown="occupied"`` the grid's border
  stops every ray, and a pose outside the grid gets 0.0; with ``unknown="free"`` a ray that
  leaves the grid gets ``+inf``, and a pose outside starts where its ray enters the grid.
* A pose inside (or touching) a blocking cell gets 0.0 for every beam.
* Closed squares decide the degenerate cases the same way everywhere: a ray through a cell
  corner touches both cells beside the corner (so a diagonal wall of cells that meet at
  corners does not leak), a ray running exactly along a grid line touches the cells on
  both sides of it, and a pose on a cell edge touches both cells.
* Crossings closer than ``1e-9`` cells along the ray count as one corner crossing, a pose
  closer than ``1e-9`` cells to a grid line lies on it, and direction components below
  ``1e-12`` count as zero. So beams at 0, 90, 180 degrees are exactly axis-aligned
  although ``pi`` is not a float, and a pose at ``x = 0.6`` m on a 0.05 m grid is on the
  cell edge although ``0.6 / 0.05`` is not exactly 12 in floating point.

The map origin ``T_map_grid`` may carry any yaw: poses are carried into the grid frame
first (:meth:`mapkit.occupancy.occmap.OccupancyMap.world_to_grid`).

Three implementations
---------------------
* :class:`Raycaster` builds lookup tables once per map and casts batches of poses x beams.
  Its ``numba`` backend (the default when numba is installed) leaps through open space by
  a precomputed safe distance (an exact Euclidean distance transform from each closed cell
  square to the nearest blocking square) and crosses the last cells before a wall one by
  one, computing the range at the exact cell-boundary crossing in float64. Its ``numpy``
  backend runs the same steps in lockstep over a chunk of rays; both give the same ranges.
* :func:`reference_raycast` is the slow, obviously-correct definition: it visits the grid
  line crossings of each ray in order and checks the closed cells at each, in plain
  Python float64. Tests compare the fast paths with it.
* :func:`naive_raycast` is the baseline of the benchmark: numpy fixed-step marching.
"""

from __future__ import annotations

import importlib.util
import math
from typing import TYPE_CHECKING, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from mapkit.occupancy.occmap import OccupancyMap
from mapkit.threads import choose_threads

if TYPE_CHECKING:
    from types import ModuleType

__all__ = [
    "AXIS_EPS",
    "POS_EPS",
    "TIE_EPS",
    "Backend",
    "Raycaster",
    "Unknown",
    "naive_raycast",
    "numba_available",
    "reference_raycast",
]

Unknown = Literal["occupied", "free"]
Backend = Literal["auto", "numba", "numpy"]

#: Grid line crossings closer than this along the ray (cells) are one corner crossing.
TIE_EPS = 1e-9
#: Unit-direction components smaller than this are taken as exactly zero.
AXIS_EPS = 1e-12
#: Pose coordinates closer than this to a grid line (cells) are put on it.
POS_EPS = 1e-9

_BLOCK = -1.0
_EXIT = -2.0
#: Leap only when the safe distance is at least this many cells (measured: 0.5 is fastest).
_LEAP_MIN = 0.5
#: Safety margin taken off every safe distance: absolute (cells) and relative.
_LEAP_MARGIN = 1e-4
_LEAP_MARGIN_REL = 1e-6
#: Rays per chunk of poses. The numba backend's temporaries are per pose (about 100 bytes
#: each); the numpy backend's about 450 bytes per ray of a chunk (60 MB, measured).
_CHUNK_RAYS_NUMBA = 1 << 21
_CHUNK_RAYS_NUMPY = 1 << 17


def numba_available() -> bool:
    """Whether numba can be imported (the ``auto`` backend then uses it)."""
    return importlib.util.find_spec("numba") is not None


# ================================================================= inputs


def _check_unknown(unknown: str) -> Unknown:
    if unknown not in ("occupied", "free"):
        raise ValueError(f"unknown must be 'occupied' or 'free', got {unknown!r}")
    return "occupied" if unknown == "occupied" else "free"


def _check_inputs(
    poses: ArrayLike, angles_rad: ArrayLike, range_max_m: float
) -> tuple[NDArray[np.float64], NDArray[np.float64], float]:
    p = np.asarray(poses, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"poses must have shape (N, 3) [x_m, y_m, yaw_rad], got {p.shape}")
    if not np.all(np.isfinite(p)):
        raise ValueError("poses must be finite")
    a = np.asarray(angles_rad, dtype=np.float64)
    if a.ndim != 1:
        raise ValueError(f"angles_rad must have shape (B,), got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError("angles_rad must be finite")
    r = float(range_max_m)
    if math.isnan(r) or r <= 0.0:
        raise ValueError(f"range_max_m must be > 0, got {range_max_m!r}")
    return p, a, r


def _blocking_mask(m: OccupancyMap, unknown: Unknown) -> NDArray[np.bool_]:
    """``(H, W)`` cells that stop rays."""
    mask = m.occupied_mask
    if unknown == "occupied":
        mask = mask | m.unknown_mask
    return np.asarray(mask, dtype=bool)


def _image_poses(m: OccupancyMap, poses: NDArray[np.float64]) -> tuple[NDArray[np.float64], ...]:
    """Map-frame poses ``(n, 3)`` -> image coordinates ``u, v`` (cells) and grid-frame yaw.

    Coordinates within :data:`POS_EPS` of a grid line are put on it.
    """
    uv = m.world_to_grid(poses[:, :2])
    near = np.rint(uv)
    uv = np.where(np.abs(uv - near) < POS_EPS, near, uv)
    yaw_grid = poses[:, 2] - m.origin.yaw_rad
    return (
        np.ascontiguousarray(uv[:, 0]),
        np.ascontiguousarray(uv[:, 1]),
        np.ascontiguousarray(yaw_grid),
    )


def _directions(
    yaw_grid: NDArray[np.float64], ca: NDArray[np.float64], sa: NDArray[np.float64]
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Image-frame unit directions ``(n, B)`` of every beam, as the numba kernel forms them."""
    c = np.cos(yaw_grid)[:, None]
    s = np.sin(yaw_grid)[:, None]
    dx = c * ca[None, :] - s * sa[None, :]
    dy = -(s * ca[None, :] + c * sa[None, :])
    dx[np.abs(dx) < AXIS_EPS] = 0.0
    dy[np.abs(dy) < AXIS_EPS] = 0.0
    return dx, dy


# ================================================================= tables


def _lookup_table(m: OccupancyMap, unknown: Unknown) -> NDArray[np.float32]:
    """The padded ``(H + 2, W + 2)`` float32 table the backends walk (see _raycast_numba)."""
    import cv2

    h, w = m.grid.shape
    block = np.full((h + 2, w + 2), unknown == "occupied", dtype=bool)
    block[1:-1, 1:-1] = _blocking_mask(m, unknown)
    stop = np.ones((h + 2, w + 2), dtype=np.uint8)  # blocking or exit: leaps must not pass
    stop[1:-1, 1:-1] = block[1:-1, 1:-1]
    # Distance from the closed square of a cell to the nearest stopping square: the
    # Euclidean distance between centres after growing every stopping cell by its 8
    # neighbours (|dc| - 1 and |dr| - 1 per axis, clipped at 0).
    grown = cv2.dilate(stop, np.ones((3, 3), np.uint8))
    safe = cv2.distanceTransform((grown == 0).astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    safe64 = safe.astype(np.float64)
    leap = np.maximum(safe64 * (1.0 - _LEAP_MARGIN_REL) - _LEAP_MARGIN, 0.0)
    table = leap.astype(np.float32)
    table[stop.astype(bool)] = _EXIT
    table[block] = _BLOCK
    return np.ascontiguousarray(table)


# ================================================================= numpy backend


def _numpy_start(
    A: NDArray[np.float32],
    Wp: int,
    W: int,
    H: int,
    u: NDArray[np.float64],
    v: NDArray[np.float64],
    dx: NDArray[np.float64],
    dy: NDArray[np.float64],
    rmax: float,
    free_outside: bool,
) -> tuple[NDArray[np.float64], ...]:
    """Vectorized ``_ray_general`` up to the march: ``(result, t0, cx, cy, nb)`` per ray.

    ``result`` holds the decided ranges in cells (NaN: to be marched).
    """
    n = u.size
    result = np.full(n, np.nan)
    line_x = (dx == 0.0) & (u == np.floor(u))
    line_y = (dy == 0.0) & (v == np.floor(v))
    t0 = np.zeros(n)
    qu = u.copy()
    qv = v.copy()
    if not free_outside:
        result[~((u > 0.0) & (u < W) & (v > 0.0) & (v < H))] = 0.0
    else:
        outside = ~((u >= 0.0) & (u <= W) & (v >= 0.0) & (v <= H))
        if np.any(outside):
            o = np.nonzero(outside)[0]
            uo, vo, dxo, dyo = u[o], v[o], dx[o], dy[o]
            with np.errstate(divide="ignore", invalid="ignore"):
                tx_a = (0.0 - uo) / dxo
                tx_b = (W - uo) / dxo
                ty_a = (0.0 - vo) / dyo
                ty_b = (H - vo) / dyo
            in_x = (uo >= 0.0) & (uo <= W)
            in_y = (vo >= 0.0) & (vo <= H)
            tx0 = np.where(dxo > 0.0, tx_a, np.where(dxo < 0.0, tx_b, np.where(in_x, -np.inf, np.nan)))
            tx1 = np.where(dxo > 0.0, tx_b, np.where(dxo < 0.0, tx_a, np.where(in_x, np.inf, np.nan)))
            ty0 = np.where(dyo > 0.0, ty_a, np.where(dyo < 0.0, ty_b, np.where(in_y, -np.inf, np.nan)))
            ty1 = np.where(dyo > 0.0, ty_b, np.where(dyo < 0.0, ty_a, np.where(in_y, np.inf, np.nan)))
            te = np.maximum(tx0, ty0)  # NaN (parallel to a slab, outside it) propagates
            tl = np.minimum(tx1, ty1)
            miss = np.isnan(te) | np.isnan(tl) | (tl < te - TIE_EPS) | (tl < 0.0) | (te > rmax)
            with np.errstate(invalid="ignore"):
                que = np.minimum(np.maximum(uo + te * dxo, 0.0), float(W))
                qve = np.minimum(np.maximum(vo + te * dyo, 0.0), float(H))
            # on the crossed face, and on a grid line of the other axis when the ray crosses
            # that within TIE_EPS of the entry (a corner crossing)
            x_face = tx0 >= ty0
            y_face = ty0 >= tx0
            kv = np.floor(qve + 0.5)
            ku = np.floor(que + 0.5)
            que = np.where(x_face, np.where(dxo > 0.0, 0.0, float(W)), que)
            qve = np.where(x_face & (np.abs(qve - kv) <= TIE_EPS * np.abs(dyo)), kv, qve)
            qve = np.where(y_face, np.where(dyo > 0.0, 0.0, float(H)), qve)
            que = np.where(y_face & (np.abs(que - ku) <= TIE_EPS * np.abs(dxo)), ku, que)
            result[o[miss]] = np.inf
            hitting = o[~miss]
            t0[hitting] = te[~miss]
            qu[hitting] = que[~miss]
            qv[hitting] = qve[~miss]
    todo = np.isnan(result)
    fx = np.floor(qu)
    fy = np.floor(qv)
    base = np.zeros(n, dtype=np.int64)
    base[todo] = fy[todo].astype(np.int64) * Wp + fx[todo].astype(np.int64) + Wp + 1
    on_x = todo & (qu == fx)
    on_y = todo & (qv == fy)
    touch = todo & (A[base] == _BLOCK)
    touch |= on_x & (A[np.where(on_x, base - 1, 0)] == _BLOCK)
    touch |= on_y & (A[np.where(on_y, base - Wp, 0)] == _BLOCK)
    both = on_x & on_y
    touch |= both & (A[np.where(both, base - Wp - 1, 0)] == _BLOCK)
    result[touch] = t0[touch]
    nb = np.where(line_y, -Wp, np.where(line_x, -1, 0)).astype(np.float64)
    cx = np.where(line_x, fx, np.clip(fx, 0.0, W - 1.0))
    cy = np.where(line_y, fy, np.clip(fy, 0.0, H - 1.0))
    return result, t0, cx, cy, nb


def _numpy_cast_cells(
    A: NDArray[np.float32],
    Wp: int,
    W: int,
    H: int,
    u: NDArray[np.float64],
    v: NDArray[np.float64],
    dx: NDArray[np.float64],
    dy: NDArray[np.float64],
    rmax: float,
    free_outside: bool,
) -> NDArray[np.float64]:
    """Ranges in cells ``(R,)`` of flat rays; the numba kernel's algorithm in lockstep."""
    result, t_start, cx, cy, nbf = _numpy_start(A, Wp, W, H, u, v, dx, dy, rmax, free_outside)
    ray = np.nonzero(np.isnan(result))[0]
    u, v, dx, dy = u[ray], v[ray], dx[ray], dy[ray]
    t = t_start[ray]
    nb = nbf[ray].astype(np.int64)
    pos_x, neg_x = dx > 0.0, dx < 0.0
    pos_y, neg_y = dy > 0.0, dy < 0.0
    with np.errstate(divide="ignore"):
        invx = np.where(dx != 0.0, 1.0 / dx, np.inf)
        invy = np.where(dy != 0.0, 1.0 / dy, np.inf)
    sx = np.where(pos_x, 1, np.where(neg_x, -1, 0)).astype(np.int64)
    sy = np.where(pos_y, Wp, np.where(neg_y, -Wp, 0)).astype(np.int64)
    tdx = np.where(neg_x, -invx, invx)
    tdy = np.where(neg_y, -invy, invy)
    bx = np.where(neg_x, 0.0, 1.0)
    by = np.where(neg_y, 0.0, 1.0)
    fx, fy = cx[ray], cy[ray]
    idx = fy.astype(np.int64) * Wp + fx.astype(np.int64) + Wp + 1
    tmx = (fx + bx - u) * invx
    tmy = (fy + by - v) * invy
    while ray.size:
        a = A[idx].astype(np.float64)
        has_nb = nb != 0
        a2 = A[idx + nb]
        hit = (a == _BLOCK) | (has_nb & (a2 == _BLOCK))
        gone = ~hit & np.where(has_nb, (a == _EXIT) & (a2 == _EXIT), a < 0.0)
        result[ray[hit]] = t[hit]
        result[ray[gone]] = np.inf
        go = ~(hit | gone)
        leap = go & (a >= _LEAP_MIN)
        step = go & ~leap
        # leaps
        t_leap = t + a
        with np.errstate(invalid="ignore"):
            gx = np.floor(u + t_leap * dx)
            gy = np.floor(v + t_leap * dy)
        # cell-boundary steps
        d = tmx - tmy
        step_x = step & (d < -TIE_EPS)
        step_y = step & (d > TIE_EPS)
        corner = step & ~step_x & ~step_y
        t_step = np.where(step_x, tmx, np.where(step_y, tmy, np.minimum(tmx, tmy)))
        corner_hit = corner & (
            (A[np.where(corner, idx + sx, 0)] == _BLOCK) | (A[np.where(corner, idx + sy, 0)] == _BLOCK)
        )
        result[ray[corner_hit]] = t_step[corner_hit]
        t_new = np.where(leap, t_leap, t_step)
        over = (leap | (step & ~corner_hit)) & (t_new > rmax)
        result[ray[over]] = np.inf
        keep = (leap | (step & ~corner_hit)) & ~over
        # update the survivors
        leap_k = leap[keep]
        sx_k, sy_k = sx[keep], sy[keep]
        gx_k, gy_k = gx[keep], gy[keep]
        u, v, dx, dy = u[keep], v[keep], dx[keep], dy[keep]
        invx, invy, tdx, tdy = invx[keep], invy[keep], tdx[keep], tdy[keep]
        bx, by, nb = bx[keep], by[keep], nb[keep]
        step_xk = (step_x | corner)[keep]
        step_yk = (step_y | corner)[keep]
        idx_leap = np.where(leap_k, gy_k, 0.0).astype(np.int64) * Wp + np.where(leap_k, gx_k, 0.0).astype(
            np.int64
        )
        idx_step = idx[keep] + np.where(step_xk, sx_k, 0) + np.where(step_yk, sy_k, 0)
        idx = np.where(leap_k, idx_leap + Wp + 1, idx_step)
        tmx_k, tmy_k = tmx[keep], tmy[keep]
        with np.errstate(invalid="ignore"):
            tmx = np.where(leap_k, (gx_k + bx - u) * invx, np.where(step_xk, tmx_k + tdx, tmx_k))
            tmy = np.where(leap_k, (gy_k + by - v) * invy, np.where(step_yk, tmy_k + tdy, tmy_k))
        t = t_new[keep]
        sx, sy = sx_k, sy_k
        ray = ray[keep]
    return result


# ================================================================= raycaster


class Raycaster:
    """Exact 2D raycasting in an occupancy map, built once per map.

    The constructor prepares a padded ``(H + 2, W + 2)`` float32 lookup table (blocking
    cells, and for free cells the safe leap distance); :meth:`cast` then casts any number
    of poses x beams against it. See the module docstring for what a range is.

    How the numba backend is fast: poses run in parallel (``prange``), and all beams of a
    pose share its trigonometry and its first leap; within a pose two beams are traversed
    at once, step by step, so that their dependency chains overlap; one table read per
    step serves both the wall test and the leap length; the padding keeps every step
    inside the table without a bounds test. On the 2-core development machine it casts
    the issue's workload (apartment, 50,000 poses x 360 beams) at about 18 M rays/s per
    thread (``benchmarks/bench_raycast.py`` measures it).

    Args:
        m: the map; its grid, resolution and origin (any yaw) are used.
        unknown: whether unknown cells, and cells outside the grid, block rays
            (``"occupied"``, the default) or let them through (``"free"``).
        backend: ``"numba"`` (compiled, parallel), ``"numpy"`` (no compiler needed, same
            ranges, slower) or ``"auto"`` (numba when it can be imported).

    Raises:
        ValueError: an unknown ``unknown`` or ``backend`` value.
        ImportError: ``backend="numba"`` without numba installed.

    ``table``: the :attr:`lookup_table` of the same map and ``unknown``, built before (a map
    index, :mod:`mapkit.localize.index`), instead of building it here.
    """

    def __init__(
        self,
        m: OccupancyMap,
        *,
        unknown: Unknown = "occupied",
        backend: Backend = "auto",
        table: NDArray[np.float32] | None = None,
    ) -> None:
        self.unknown: Unknown = _check_unknown(unknown)
        if backend not in ("auto", "numba", "numpy"):
            raise ValueError(f"backend must be 'auto', 'numba' or 'numpy', got {backend!r}")
        if backend == "auto":
            backend = "numba" if numba_available() else "numpy"
        self.backend: Literal["numba", "numpy"] = "numba" if backend == "numba" else "numpy"
        self._kernels: ModuleType | None = None
        if self.backend == "numba":
            from mapkit.scans import _raycast_numba

            self._kernels = _raycast_numba
        self.map = m
        want = (m.height_px + 2, m.width_px + 2)
        if table is not None and (table.shape != want or table.dtype != np.float32):
            raise ValueError(f"raycaster: a lookup table {table.dtype} {table.shape} is not of this map")
        self._table = _lookup_table(m, self.unknown) if table is None else table
        self._flat = self._table.ravel()

    @property
    def lookup_table(self) -> NDArray[np.float32]:
        """Read-only ``(H + 2, W + 2)`` float32: -1 blocking, -2 free outside, else the safe leap (cells)."""
        view = self._table.view()
        view.setflags(write=False)
        return view

    def cast(
        self,
        poses: ArrayLike,
        angles_rad: ArrayLike,
        range_max_m: float,
        *,
        threads: int | None = None,
    ) -> NDArray[np.float32]:
        """Ranges of every beam from every pose.

        Args:
            poses: ``(N, 3)`` sensor poses ``T_map_laser`` ``[x_m, y_m, yaw_rad]`` in the
                map frame.
            angles_rad: ``(B,)`` beam angles relative to the sensor heading, radians.
            range_max_m: largest range reported, metres (> 0; ``inf`` allowed).
            threads: worker threads of the numba backend; ``None`` lets
                :func:`mapkit.threads.choose_threads` pick from the free cores.

        Returns:
            ``(N, B)`` float32 ranges in metres; ``+inf`` where no blocking cell lies within
            ``range_max_m``; 0.0 from a pose inside or touching a blocking cell.

        Raises:
            ValueError: wrong shapes, non-finite poses or angles, ``range_max_m <= 0``.
        """
        p, ang, range_max = _check_inputs(poses, angles_rad, range_max_m)
        n, nbeams = p.shape[0], ang.shape[0]
        out = np.empty((n, nbeams), dtype=np.float32)
        if n == 0 or nbeams == 0:
            return out
        m = self.map
        res = float(m.resolution_m)
        # generous in cells: the exact cut is made in metres (r <= range_max_m)
        rmax_cells = range_max / res * (1.0 + 1e-9) + 1e-6
        ca = np.ascontiguousarray(np.cos(ang))
        sa = np.ascontiguousarray(np.sin(ang))
        free_outside = self.unknown == "free"
        hp, wp = self._table.shape
        h, w = hp - 2, wp - 2
        if self._kernels is not None:
            import numba

            # NUMBA_NUM_THREADS (the pool size) is set at runtime, so mypy cannot see it
            pool = int(numba.config.NUMBA_NUM_THREADS)  # type: ignore[attr-defined]
            want = min(choose_threads(threads), pool)
            chunk = max(1, _CHUNK_RAYS_NUMBA // nbeams)
            if want == 1:  # nothing scheduled on the thread pool: cheaper for small batches
                for i0 in range(0, n, chunk):
                    u, v, yaw = _image_poses(m, p[i0 : i0 + chunk])
                    self._kernels.cast_kernel_serial(
                        self._flat, wp, w, h, u, v, yaw, ca, sa, res, range_max,
                        rmax_cells, _LEAP_MIN, free_outside, out[i0 : i0 + chunk],
                    )  # fmt: skip
                return out
            previous = numba.get_num_threads()
            numba.set_num_threads(want)
            try:
                for i0 in range(0, n, chunk):
                    u, v, yaw = _image_poses(m, p[i0 : i0 + chunk])
                    self._kernels.cast_kernel(
                        self._flat, wp, w, h, u, v, yaw, ca, sa, res, range_max,
                        rmax_cells, _LEAP_MIN, free_outside, out[i0 : i0 + chunk],
                    )  # fmt: skip
            finally:
                numba.set_num_threads(previous)
            return out
        chunk = max(1, _CHUNK_RAYS_NUMPY // nbeams)
        for i0 in range(0, n, chunk):
            u, v, yaw = _image_poses(m, p[i0 : i0 + chunk])
            dx, dy = _directions(yaw, ca, sa)
            uu = np.repeat(u, nbeams)
            vv = np.repeat(v, nbeams)
            t = _numpy_cast_cells(
                self._flat, wp, w, h, uu, vv, dx.ravel(), dy.ravel(), rmax_cells, free_outside
            )
            r = t * res
            r[r > range_max] = np.inf
            out[i0 : i0 + chunk] = r.reshape(-1, nbeams)
        return out


# ================================================================= reference


def _reference_ray(
    block: NDArray[np.bool_],
    free_outside: bool,
    u: float,
    v: float,
    du: float,
    dv: float,
    rmax: float,
) -> float:
    """First contact (cells along the ray) of ``(u, v) + t (du, dv)`` with a closed blocking cell.

    Walks the grid line crossings of the ray in order of ``t``; at ``t = 0`` and at each
    crossing it checks every cell whose closed square holds the point. Between two
    crossings the ray stays inside one cell, whose square it touched at the earlier one.
    """
    h, w = block.shape

    def blocked(col: int, row: int) -> bool:
        if 0 <= col < w and 0 <= row < h:
            return bool(block[row, col])
        return not free_outside  # outside the grid is unknown

    def touches(qu: float, qv: float, on_x: bool, on_y: bool) -> bool:
        cols = (int(qu) - 1, int(qu)) if on_x else (math.floor(qu),)
        rows = (int(qv) - 1, int(qv)) if on_y else (math.floor(qv),)
        return any(blocked(c, r) for r in rows for c in cols)

    # where the ray is inside the closed box [0, w] x [0, h]: after it, nothing blocks if
    # the outside is free (and if it is not, the box edge stops the ray there)
    t_in, t_out = 0.0, math.inf
    for p0, d, size in ((u, du, w), (v, dv, h)):
        if d == 0.0:
            if not 0.0 <= p0 <= size:
                t_in, t_out = math.inf, -math.inf
            continue
        ta, tb = (0.0 - p0) / d, (size - p0) / d
        t_in, t_out = max(t_in, min(ta, tb)), min(t_out, max(ta, tb))
    if free_outside and t_out < t_in - TIE_EPS:  # misses the box (a touch at a corner counts)
        return math.inf

    on_x, on_y = u == math.floor(u), v == math.floor(v)
    line_x, line_y = du == 0.0 and on_x, dv == 0.0 and on_y
    sx = 1 if du > 0.0 else -1
    sy = 1 if dv > 0.0 else -1
    kx = math.floor(u) + 1 if du > 0.0 else math.ceil(u) - 1  # next grid lines ahead
    ky = math.floor(v) + 1 if dv > 0.0 else math.ceil(v) - 1
    t, qu, qv = 0.0, u, v
    while True:
        if touches(qu, qv, on_x, on_y):
            return t
        tx = (kx - u) / du if du != 0.0 else math.inf
        ty = (ky - v) / dv if dv != 0.0 else math.inf
        t_next = min(tx, ty)
        if t_next > rmax or (free_outside and t_next > t_out + TIE_EPS):
            return math.inf
        t = t_next
        if abs(tx - ty) <= TIE_EPS:  # through a corner
            qu, qv, on_x, on_y = float(kx), float(ky), True, True
            kx += sx
            ky += sy
        elif tx < ty:
            qu, qv, on_x, on_y = float(kx), v + t * dv, True, line_y
            kx += sx
        else:
            qu, qv, on_x, on_y = u + t * du, float(ky), line_x, True
            ky += sy


def reference_raycast(
    m: OccupancyMap,
    poses: ArrayLike,
    angles_rad: ArrayLike,
    range_max_m: float,
    *,
    unknown: Unknown = "occupied",
) -> NDArray[np.float64]:
    """The exact ranges, slowly: a plain-Python float64 walk over grid line crossings.

    Same arguments and result as :meth:`Raycaster.cast` (``(N, 3)`` map-frame poses,
    ``(B,)`` beam angles, metres) but float64, one ray at a time, about a microsecond per
    crossed cell: for tests on a few thousand rays, not for datasets.
    """
    unk = _check_unknown(unknown)
    p, ang, range_max = _check_inputs(poses, angles_rad, range_max_m)
    block = _blocking_mask(m, unk)
    res = float(m.resolution_m)
    out = np.empty((p.shape[0], ang.shape[0]), dtype=np.float64)
    uv = m.world_to_grid(p[:, :2])
    for i in range(p.shape[0]):
        u, v = float(uv[i, 0]), float(uv[i, 1])
        u = float(round(u)) if abs(u - round(u)) < POS_EPS else u  # on the grid line
        v = float(round(v)) if abs(v - round(v)) < POS_EPS else v
        heading = float(p[i, 2]) - m.origin.yaw_rad
        for j in range(ang.shape[0]):
            theta = heading + float(ang[j])
            du, dv = math.cos(theta), -math.sin(theta)
            du = 0.0 if abs(du) < AXIS_EPS else du
            dv = 0.0 if abs(dv) < AXIS_EPS else dv
            t = _reference_ray(block, unk == "free", u, v, du, dv, range_max / res * (1.0 + 1e-9))
            r = t * res
            out[i, j] = r if r <= range_max else math.inf
    return out


# ================================================================= naive baseline


def naive_raycast(
    m: OccupancyMap,
    poses: ArrayLike,
    angles_rad: ArrayLike,
    range_max_m: float,
    *,
    step_m: float | None = None,
    unknown: Unknown = "occupied",
) -> NDArray[np.float32]:
    """The benchmark's baseline: vectorized numpy marching with a fixed step.

    Samples each ray at ``t_k = k * step_m`` (``k = 0, 1, ...``, ``t_k <= range_max_m``)
    and returns the first ``t_k`` whose point lies in a blocking cell (the cell is the
    ``floor`` of the image coordinates, computed in float32; outside the grid counts as
    unknown), ``+inf`` if none does. So it never undershoots the exact range (but for
    float32 rounding, about a micrometre), overshoots it by less than one step wherever
    the ray's path through the first wall is longer than a step (about ``step_m / 2`` on
    average: centimetres), and can miss a wall corner it clips by less than a step. Rays
    are processed in chunks of 65,536, samples in blocks of 24: temporaries stay below
    about 20 MB.

    Args:
        step_m: the marching step, metres; half the map resolution by default.
        Others as :meth:`Raycaster.cast`.

    Returns:
        ``(N, B)`` float32 ranges in metres.
    """
    unk = _check_unknown(unknown)
    p, ang, range_max = _check_inputs(poses, angles_rad, range_max_m)
    res = float(m.resolution_m)
    step = res / 2.0 if step_m is None else float(step_m)
    if not (math.isfinite(step) and step > 0.0):
        raise ValueError(f"step_m must be a finite number > 0, got {step_m!r}")
    n, nbeams = p.shape[0], ang.shape[0]
    out = np.full((n, nbeams), np.inf, dtype=np.float32)
    if n == 0 or nbeams == 0:
        return out
    h, w = m.grid.shape
    lut = np.full((h + 2, w + 2), unk == "occupied", dtype=bool)
    lut[1:-1, 1:-1] = _blocking_mask(m, unk)
    # beyond the farthest grid corner a sample can no longer be the first in a blocking cell
    corners = m.grid_to_world(np.array([[0.0, 0.0], [w, 0.0], [0.0, h], [w, h]]))
    far_m = float(np.max(np.linalg.norm(p[:, None, :2] - corners[None, :, :], axis=-1)))
    n_samples = math.ceil(far_m / step) + 2
    if math.isfinite(range_max):
        n_samples = min(n_samples, math.floor(range_max / step) + 1)
    block_k = 24  # samples per vectorized block
    chunk_rays = 1 << 16
    chunk_poses = max(1, chunk_rays // nbeams)
    ca, sa = np.cos(ang), np.sin(ang)
    lut_flat = lut.ravel()
    wp = w + 2
    for i0 in range(0, n, chunk_poses):
        u0, v0, yaw = _image_poses(m, p[i0 : i0 + chunk_poses])
        dx, dy = _directions(yaw, ca, sa)
        ru = np.repeat(u0, nbeams)
        rv = np.repeat(v0, nbeams)
        rdx = (dx.ravel() * (step / res)).astype(np.float32)  # cells per sample
        rdy = (dy.ravel() * (step / res)).astype(np.float32)
        ru = ru.astype(np.float32)
        rv = rv.astype(np.float32)
        res_k = np.full(ru.size, -1, dtype=np.int64)
        active = np.arange(ru.size)
        for k0 in range(0, n_samples, block_k):
            if active.size == 0:
                break
            k = np.arange(k0, min(k0 + block_k, n_samples), dtype=np.float32)
            pu = ru[:, None] + k[None, :] * rdx[:, None]  # (rays, samples) image coordinates
            pv = rv[:, None] + k[None, :] * rdy[:, None]
            np.floor(pu, out=pu)
            np.floor(pv, out=pv)
            np.clip(pu, -1, w, out=pu)  # beyond the padding is outside all the same
            np.clip(pv, -1, h, out=pv)
            pv *= wp
            pv += pu
            pv += wp + 1
            inside = lut_flat[pv.astype(np.int32)]
            any_hit = inside.any(axis=1)
            first = np.argmax(inside, axis=1)
            res_k[active[any_hit]] = k0 + first[any_hit]
            keep = ~any_hit
            active, ru, rv, rdx, rdy = active[keep], ru[keep], rv[keep], rdx[keep], rdy[keep]
        ranges = np.where(res_k >= 0, res_k * step, np.inf)
        out[i0 : i0 + chunk_poses] = ranges.reshape(-1, nbeams)
    return out
