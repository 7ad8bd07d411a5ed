"""Refinement: register a scan to the map to sub-cell accuracy, from each candidate pose.

:func:`refine_lm` (the default) runs a robust Levenberg-Marquardt fit of the scan's endpoints
on the map's distance field (:mod:`mapkit.localize.field`), bilinear with its analytic
gradient, compiled with numba, a batch of candidates per call, coarse to fine:

1. a Gaussian-blurred field with a wide Cauchy kernel (0.10 m), for the basin;
2. the fine field with a 5 cm Cauchy kernel, for accuracy;
3. the same with a free-space term: a point one cell before each endpoint must not lie
   inside an obstacle, which removes the false minima on the far face of thick walls.

Measured on the Intel lab (910 real scans, one thread; ``benchmarks/bench_localize.py``):
from starts 0.3 m / 10 deg off it converges to within 0.25 m and 5 deg for 99.3 % of scans,
0.35 ms per candidate; Open3D point-to-plane ICP (:mod:`mapkit.localize.icp`, the reference)
converged for 97.9 % at 9–13 ms per candidate and was no more accurate, so LM is the default.

Where the wall surface lies (``surface``): in a map rasterised from real scans (SLAM maps)
the endpoints fall *inside* the occupied cells, on average at their centres (``"centre"``:
unsigned field, zero at occupied cell centres, like AMCL's likelihood field); in scans
raycast in the map (mapkit's simulator) they lie on the occupied cells' faces
(``"boundary"``: signed field, zero on the face). The wrong choice costs 3–6 cm on 180 deg
scans.

Covariance (per candidate, at the optimum of the last stage)::

    H       = sum_i w_i J_i^T J_i               (IRLS Gauss-Newton Hessian, w_i = rho'(r_i)/r_i)
    sigma^2 = sum_i w_i r_i^2 / (sum_i w_i - 3)  (robust residual variance)
    cov     = sigma^2 H^-1

with ``J_i = [D_x, D_y, -D_x q_y + D_y q_x]``, ``q_i = R(yaw) p_i``: the Gauss-Newton curvature
of the fit around its optimum (Olson 2009 uses the same curvature of the correlation
response). It assumes independent residuals; on real scans the map itself is wrong by a
centimetre or two, which the pipeline adds as a floor.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from mapkit.geometry import se2_compose, se2_inverse, se2_rotate_covariance
from mapkit.localize.field import distance_field, interior_depth_fields

__all__ = [
    "DEFAULT_LM_STAGES",
    "KERNELS",
    "LMField",
    "LMStage",
    "RefineResult",
    "Surface",
    "prepare_lm",
    "refine_lm",
]

FloatArray = NDArray[np.float64]
Surface = Literal["centre", "boundary"]
CovarianceModel = Literal["scaled", "sandwich", "map"]

KERNELS: dict[str, int] = {"huber": 0, "cauchy": 1, "tukey": 2, "l2": 3}


MIN_POINTS_DEFAULT = 20
"""Fewer valid scan points than this are refused with ``ValueError``."""


def _inverse_3x3_batch(m: FloatArray) -> FloatArray:
    """Inverse of ``(K, 3, 3)`` matrices; singular ones give ``inf`` on the diagonal."""
    out = np.empty_like(m)
    for k in range(m.shape[0]):  # K hypotheses, not points
        try:
            if np.linalg.cond(m[k]) > 1e12:
                raise np.linalg.LinAlgError
            out[k] = np.linalg.inv(m[k])
        except np.linalg.LinAlgError:
            out[k] = np.diag([np.inf, np.inf, np.inf])
    return out


def _check_points(points_laser: ArrayLike, min_points: int) -> FloatArray:
    p = np.ascontiguousarray(np.asarray(points_laser, dtype=np.float64))
    if p.ndim != 2 or p.shape[1] != 2:
        raise ValueError(f"points_laser must be (N, 2), got {p.shape}")
    p = p[np.all(np.isfinite(p), axis=1)]
    if p.shape[0] < min_points:
        raise ValueError(f"scan has {p.shape[0]} valid points, at least {min_points} are needed to refine")
    return np.ascontiguousarray(p)


def _check_starts(T_map_laser_init: ArrayLike) -> tuple[FloatArray, bool]:
    T = np.asarray(T_map_laser_init, dtype=np.float64)
    single = T.ndim == 1
    T = np.atleast_2d(T)
    if T.ndim != 2 or T.shape[1] != 3 or not np.all(np.isfinite(T)):
        raise ValueError(f"T_map_laser_init must be finite (3,) or (K, 3), got {T.shape}")
    return np.ascontiguousarray(T), single


@dataclass(frozen=True)
class LMField:
    """Per-map precomputation for :func:`refine_lm` (build with :func:`prepare_lm`).

    Attributes
    ----------
    field_m : (H, W) float32
        Fine distance field, image order (row 0 = top).
    coarse_m : (H, W) float32
        Gaussian-blurred copy used by coarse stages.
    resolution_m : float
    T_map_grid : (3,) float64
        YAML origin pose (lower-left corner of the lower-left pixel).
    max_distance_m : float
    surface : {"centre", "boundary"}
        See :func:`prepare_lm`.
    """

    field_m: NDArray[np.float32]
    coarse_m: NDArray[np.float32]
    resolution_m: float
    T_map_grid: FloatArray
    max_distance_m: float
    surface: str
    _fine_up: NDArray[np.float32] = field(repr=False)
    _coarse_up: NDArray[np.float32] = field(repr=False)
    _interior_up: NDArray[np.float32] = field(repr=False)
    _pad_m: float = field(repr=False, default=0.0)


def prepare_lm(
    occupied: ArrayLike,
    resolution_m: float,
    T_map_grid: ArrayLike,
    max_distance_m: float = 1.0,
    coarse_sigma_px: float = 2.0,
    surface: Surface = "centre",
) -> LMField:
    """Build the distance fields for :func:`refine_lm`, once per map.

    Parameters
    ----------
    occupied : (H, W) bool
        Occupied cells, image order (row 0 = top of the PGM).
    resolution_m : float
    T_map_grid : (3,) or (2,)
        YAML origin ``(x_m, y_m[, yaw_rad])``.
    max_distance_m : float
        Clip of the field; also the residual of points that fall outside the grid.
    coarse_sigma_px : float
        Gaussian blur (cells) of the coarse field used by coarse stages.
    surface : {"centre", "boundary"}
        Where scan endpoints lie relative to the occupied cells. ``"centre"`` (default):
        inside them, as in maps rasterised from the scans (SLAM maps, Intel): unsigned
        field, zero at occupied cell centres. ``"boundary"``: on the occupied cell's face,
        as in scans ray-cast in the map (simulation): signed field, zero on the face.
    """
    if surface not in ("centre", "boundary"):
        raise ValueError(f"surface must be 'centre' or 'boundary', got {surface!r}")
    signed = surface == "boundary"
    origin = np.zeros(3)
    o = np.asarray(T_map_grid, dtype=np.float64).ravel()
    origin[: min(3, o.size)] = o[:3]
    occ = np.asarray(occupied, dtype=bool)
    # pad with free cells so points that leave the grid still see the distance (and its
    # gradient) to the nearest wall instead of a flat "outside" value
    pad = math.ceil(max_distance_m / resolution_m) + 1
    occ_p = np.pad(occ, pad, constant_values=False)
    fine = distance_field(occ_p, resolution_m, max_distance_m, signed=signed)
    if coarse_sigma_px > 0:
        coarse = cv2.GaussianBlur(
            fine, (0, 0), sigmaX=coarse_sigma_px, borderType=cv2.BORDER_REPLICATE
        ).astype(np.float32)
    else:
        coarse = fine.copy()
    inner = (slice(pad, pad + occ.shape[0]), slice(pad, pad + occ.shape[1]))
    return LMField(
        field_m=fine[inner],
        coarse_m=coarse[inner],
        resolution_m=float(resolution_m),
        T_map_grid=origin,
        max_distance_m=float(max_distance_m),
        surface=surface,
        _fine_up=np.ascontiguousarray(fine[::-1]),  # row index grows with grid y
        _coarse_up=np.ascontiguousarray(coarse[::-1]),
        _interior_up=np.ascontiguousarray(interior_depth_fields(occ_p, resolution_m)[:, ::-1]),
        _pad_m=pad * float(resolution_m),
    )


@dataclass(frozen=True)
class LMStage:
    """One LM stage: field (blurred ``coarse`` or fine), robust kernel and its scale,
    iteration cap, and whether the free-space term is on."""

    coarse: bool = False
    kernel: str = "cauchy"
    scale_m: float = 0.05
    max_iters: int = 30
    free_space: bool = True


DEFAULT_LM_STAGES: tuple[LMStage, ...] = (
    LMStage(coarse=True, kernel="cauchy", scale_m=0.10, max_iters=15, free_space=False),
    LMStage(coarse=False, kernel="cauchy", scale_m=0.05, max_iters=15, free_space=False),
    LMStage(coarse=False, kernel="cauchy", scale_m=0.05, max_iters=15, free_space=True),
)


@dataclass(frozen=True)
class RefineResult:
    """Refined hypotheses (K of them) and their quality / uncertainty.

    Attributes
    ----------
    T_map_laser : (K, 3) float64
        Refined ``(x_m, y_m, yaw_rad)``.
    cost : (K,) float64
        LM: mean robust cost per point of the last stage (m^2). ICP: final inlier RMSE (m).
    inlier_fraction : (K,) float64
        Share of scan points whose residual is below ``inlier_m`` (LM) / with a
        correspondence within the last max distance (ICP fitness).
    iterations : (K,) int64
        Total iterations over all stages (ICP: -1, Open3D does not report it).
    information : (K, 3, 3) float64
        Information matrix in ``(x_m, y_m, yaw_rad)`` (map frame).
    covariance : (K, 3, 3) float64
        Its inverse (``inf`` diagonal where degenerate).
    """

    T_map_laser: FloatArray
    cost: FloatArray
    inlier_fraction: FloatArray
    iterations: NDArray[np.int64]
    information: FloatArray
    covariance: FloatArray

    def __getitem__(self, k: int) -> dict[str, Any]:
        return {name: getattr(self, name)[k] for name in self.__dataclass_fields__}


def refine_lm(
    lm_field: LMField,
    points_laser: ArrayLike,
    T_map_laser_init: ArrayLike,
    stages: Sequence[LMStage] = DEFAULT_LM_STAGES,
    tol_xy_m: float = 1e-4,
    tol_yaw_rad: float = 1e-4,
    inlier_m: float = 0.1,
    lambda0: float = 1e-3,
    free_space_m: float | None = None,
    free_space_weight: float = 1.0,
    covariance_model: CovarianceModel = "scaled",
    min_points: int = MIN_POINTS_DEFAULT,
    cluster_deg: float = 16.0,
    map_wall_sigma_m: float = 0.0,
    map_surface_sigma_m: float = 0.0,
) -> RefineResult:
    """Register a scan to the distance field from each of K starts (robust LM, numba).

    Minimises ``sum_i rho(D(T * p_i))`` over ``T = (x, y, yaw)`` with additive updates.
    Covariance (per hypothesis, at the optimum of the LAST stage)::

        H       = sum_i w_i J_i^T J_i           (IRLS Gauss-Newton Hessian, w_i = rho'(r_i)/r_i)
        sigma^2 = sum_i w_i r_i^2 / (sum_i w_i - 3)   (robust residual variance)
        cov     = sigma^2 H^-1,   information = H / sigma^2

    with ``J_i = dD/dT = [D_x, D_y, -D_x q_y + D_y q_x]`` and ``q_i = R(yaw) p_i``.
    This assumes independent residuals; see the module report for the measured ratio of
    actual to predicted spread.

    Parameters
    ----------
    lm_field : LMField
        From :func:`prepare_lm`.
    points_laser : (N, 2) float
        Scan endpoints in the laser frame (no-return beams removed, see
        :func:`scan_to_points`).
    T_map_laser_init : (3,) or (K, 3) float
        Start poses.
    stages : sequence of LMStage
        Run in order, each starting from the previous result.
    tol_xy_m, tol_yaw_rad : float
        Convergence when an accepted step is smaller than both.
    inlier_m : float
        Residual threshold of ``inlier_fraction``.
    lambda0 : float
        Initial LM damping (relative to ``diag(H)``).
    free_space_m : float or None
        Free-space term (stages with ``free_space=True``): for each beam longer than
        ``2 * free_space_m`` a check point ``free_space_m`` before the endpoint must not lie
        inside an obstacle: hinge residual ``max(0, I_q - res/2)`` with ``I_q`` from
        :func:`interior_depth_fields` and the stage's robust kernel. Removes the false
        minima where endpoints sit on the far face of a wall thicker than one cell.
        None = one cell (measured best; 2 cells no longer helps); 0 disables.
    free_space_weight : float
        Weight of those residuals relative to the endpoint residuals.
    covariance_model : {"scaled", "sandwich", "map"}
        ``"scaled"``: ``sigma^2 H^-1`` (above). ``"sandwich"``: the M-estimator
        (Huber-White) form ``H^-1 B H^-1 * n / (n - 3)``, ``B = sum_i (w_i r_i)^2 J_i^T J_i``,
        which does not rely on ``sigma^2`` from down-weighted residuals. ``"map"``: the
        sandwich with the points grouped in ``cluster_deg`` sectors of the scan (neighbouring
        beams on one wall share their error: a cluster-robust meat ``sum_c s_c s_c^T``,
        ``s_c = sum_{i in c} w_i r_i J_i``) plus what the map's own error adds: every
        cluster's wall drawn off by ``map_wall_sigma_m`` (independent per cluster,
        ``sigma_w^2 sum_c a_c a_c^T``, ``a_c = sum_{i in c} w_i J_i``) and all walls thicker or
        thinner together by ``map_surface_sigma_m`` (``sigma_s^2 g g^T``, ``g = sum_c a_c``).
    cluster_deg, map_wall_sigma_m, map_surface_sigma_m : float
        The ``"map"`` model's sectors (degrees) and map error (metres).
    min_points : int
        Fewer valid points raise ``ValueError``.

    Returns
    -------
    RefineResult
        K refined hypotheses (a single ``(3,)`` start still gives K = 1).
    """
    from mapkit.localize import _refine_numba as _kernels

    pts = _check_points(points_laser, min_points)
    starts_map, _ = _check_starts(T_map_laser_init)
    if not stages:
        raise ValueError("stages must not be empty")
    T_grid_map = se2_inverse(lm_field.T_map_grid)
    cur = np.ascontiguousarray(se2_compose(T_grid_map, starts_map))
    cur[:, :2] += lm_field._pad_m  # padded grid frame
    inv_res = 1.0 / lm_field.resolution_m
    total_iters = np.zeros(cur.shape[0], dtype=np.int64)
    if free_space_m is None:
        free_space_m = lm_field.resolution_m
    rng_m = np.hypot(pts[:, 0], pts[:, 1])
    pre_ok = rng_m > 2.0 * free_space_m
    pre = np.ascontiguousarray(pts * (1.0 - free_space_m / np.maximum(rng_m, 1e-9))[:, None])
    fs_weight = float(free_space_weight) if free_space_m > 0 else 0.0
    for st in stages:
        if st.kernel not in KERNELS:
            raise ValueError(f"unknown kernel {st.kernel!r}, use one of {sorted(KERNELS)}")
        f = lm_field._coarse_up if st.coarse else lm_field._fine_up
        cur, cost, inl, iters, H, s2 = _kernels._lm_batch(
            f,
            inv_res,
            lm_field.max_distance_m,
            pts,
            pre,
            pre_ok,
            lm_field._interior_up,
            0.5 * lm_field.resolution_m,
            fs_weight if st.free_space else 0.0,
            cur,
            float(st.scale_m),
            KERNELS[st.kernel],
            int(st.max_iters),
            float(tol_xy_m),
            float(tol_yaw_rad),
            float(inlier_m),
            float(lambda0),
        )
        total_iters += iters
    s2 = np.maximum(s2, 1e-12)
    yaw0 = float(lm_field.T_map_grid[2])
    if covariance_model == "scaled":
        # R orthogonal: information rotates like a covariance
        info = se2_rotate_covariance(H / s2[:, None, None], yaw0)
        cov = _inverse_3x3_batch(info)
    elif covariance_model == "sandwich":
        last = stages[-1]
        f = lm_field._coarse_up if last.coarse else lm_field._fine_up
        each = np.arange(pts.shape[0], dtype=np.int64)  # every point its own cluster
        S, _ = _kernels._cluster_sums(f, inv_res, lm_field.max_distance_m, pts, cur, float(last.scale_m),
                                      KERNELS[last.kernel], each, pts.shape[0])  # fmt: skip
        B = np.einsum("kci,kcj->kij", S, S)
        Hinv = _inverse_3x3_batch(H)
        n = pts.shape[0]
        cov = se2_rotate_covariance(Hinv @ B @ Hinv * (n / max(n - 3, 1)), yaw0)
        info = _inverse_3x3_batch(cov)
    elif covariance_model == "map":
        last = stages[-1]
        f = lm_field._coarse_up if last.coarse else lm_field._fine_up
        # clusters: the points of each cluster_deg sector of the scan (about one wall's share)
        sector = np.floor((np.arctan2(pts[:, 1], pts[:, 0]) + math.pi) / math.radians(cluster_deg))
        cluster = np.ascontiguousarray(np.unique(sector, return_inverse=True)[1], dtype=np.int64)
        n_c = int(cluster.max()) + 1
        S, A = _kernels._cluster_sums(f, inv_res, lm_field.max_distance_m, pts, cur, float(last.scale_m),
                                      KERNELS[last.kernel], cluster, n_c)  # fmt: skip
        g = A.sum(axis=1)
        B = np.einsum("kci,kcj->kij", S, S) * (n_c / max(n_c - 3, 1))
        B += map_wall_sigma_m**2 * np.einsum("kci,kcj->kij", A, A)
        B += map_surface_sigma_m**2 * np.einsum("ki,kj->kij", g, g)
        Hinv = _inverse_3x3_batch(H)
        with np.errstate(invalid="ignore"):
            cov = se2_rotate_covariance(Hinv @ B @ Hinv, yaw0)
        info = _inverse_3x3_batch(cov)
        bad = ~np.isfinite(cov).all(axis=(1, 2))  # a direction the scan cannot fix: inf variance,
        cov[bad] = np.diag([np.inf, np.inf, np.inf])  # and the scaled information, finite and
        info[bad] = se2_rotate_covariance(H[bad] / s2[bad, None, None], yaw0)  # singular, to bound it
    else:
        raise ValueError(f"covariance_model must be 'scaled', 'sandwich' or 'map', got {covariance_model!r}")
    cur = cur.copy()
    cur[:, :2] -= lm_field._pad_m
    return RefineResult(
        T_map_laser=se2_compose(lm_field.T_map_grid, cur),
        cost=cost,
        inlier_fraction=inl,
        iterations=total_iters,
        information=info,
        covariance=cov,
    )
