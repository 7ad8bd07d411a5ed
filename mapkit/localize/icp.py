"""Refinement by Open3D point-to-plane ICP: the reference :mod:`mapkit.localize.refine` is measured against.

The target is the map's occupied boundary cells at ``z = 0`` with 2D normals from a local
PCA (Open3D's ``estimate_normals`` returns ``(0, 0, 1)`` on a flat cloud); registration is
``open3d.pipelines.registration.registration_icp`` with ``TransformationEstimationPointToPlane``
and a ``TukeyLoss`` robust kernel against unmapped obstacles, coarse to fine in the
correspondence distance, projected back to SE(2) after each stage. open3d is imported inside
the functions only (the core never imports it at module level).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from mapkit.geometry import wrap_angle
from mapkit.localize.refine import (
    MIN_POINTS_DEFAULT,
    RefineResult,
    Surface,
    _check_points,
    _check_starts,
    _inverse_3x3_batch,
)

__all__ = ["IcpTarget", "boundary_points", "prepare_icp", "refine_icp"]

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class IcpTarget:
    """Per-map target for :func:`refine_icp` (build with :func:`prepare_icp`).

    Attributes
    ----------
    points_map : (M, 2) float64
        Centres of occupied cells with a 4-neighbour that is not occupied, map frame.
    normals_map : (M, 2) float64
        Unit 2D normals (local PCA over ``normal_radius_px``), pointing to free space.
    two_sided : (M,) bool
        Points of one-cell-thin walls (never back-face culled).
    cloud : open3d.geometry.PointCloud
        The same at z = 0 (normals z = 0).
    """

    points_map: FloatArray
    normals_map: FloatArray
    two_sided: NDArray[np.bool_]
    cloud: Any


def boundary_points(
    occupied: ArrayLike, resolution_m: float, T_map_grid: ArrayLike, normal_radius_px: int = 3
) -> tuple[FloatArray, FloatArray, NDArray[np.bool_]]:
    """Occupied cells next to non-occupied ones, with 2D normals, in the map frame.

    Normals: smallest-eigenvector of the 2D scatter of boundary cells within a
    ``(2 r + 1)^2`` window (box filters, no loops), oriented along the gradient of the
    distance field (towards free space). Isolated cells fall back to that gradient.

    Returns
    -------
    points_map : (M, 2) float64
    normals_map : (M, 2) float64
    two_sided : (M,) bool
        Cells of one-cell-thin walls (free on both sides): their normal sign is arbitrary.
    """
    occ = np.asarray(occupied, dtype=bool)
    H, W = occ.shape
    o = np.zeros(3)
    oo = np.asarray(T_map_grid, dtype=np.float64).ravel()
    o[: min(3, oo.size)] = oo[:3]
    eroded = cv2.erode(occ.astype(np.uint8), np.array([[0, 1, 0], [1, 1, 1], [0, 1, 0]], np.uint8),
                       borderType=cv2.BORDER_CONSTANT, borderValue=1)
    bnd = occ & (eroded == 0)
    rows, cols = np.nonzero(bnd)
    # grid frame metric coordinates of all cells (x right, y up)
    xs = (np.arange(W, dtype=np.float64) + 0.5) * resolution_m
    ys = (H - np.arange(H, dtype=np.float64) - 0.5) * resolution_m
    X = np.broadcast_to(xs[None, :], (H, W))
    Y = np.broadcast_to(ys[:, None], (H, W))
    b = bnd.astype(np.float64)
    k = 2 * int(normal_radius_px) + 1

    def box(a: FloatArray) -> FloatArray:
        return np.asarray(cv2.boxFilter(a, cv2.CV_64F, (k, k), normalize=False,
                                        borderType=cv2.BORDER_CONSTANT), dtype=np.float64)

    # centred moments relative to each cell (numerically stable): dx = X' - X
    n = box(b)
    sx = box(b * X) - n * X
    sy = box(b * Y) - n * Y
    sxx = box(b * X * X) - 2 * X * box(b * X) + n * X * X
    syy = box(b * Y * Y) - 2 * Y * box(b * Y) + n * Y * Y
    sxy = box(b * X * Y) - X * box(b * Y) - Y * box(b * X) + n * X * Y
    nn = n[rows, cols]
    mx, my = sx[rows, cols] / nn, sy[rows, cols] / nn
    cxx = sxx[rows, cols] / nn - mx * mx
    cyy = syy[rows, cols] / nn - my * my
    cxy = sxy[rows, cols] / nn - mx * my
    # major axis angle; normal is perpendicular
    theta = 0.5 * np.arctan2(2 * cxy, cxx - cyy)
    nx, ny = -np.sin(theta), np.cos(theta)
    aniso = np.sqrt((cxx - cyy) ** 2 + 4 * cxy * cxy)  # eigenvalue gap
    # orientation / fallback: gradient of the smoothed free-space distance
    d = cv2.distanceTransform(np.where(occ, 0, 255).astype(np.uint8), cv2.DIST_L2,
                              cv2.DIST_MASK_PRECISE)
    d = cv2.GaussianBlur(d, (0, 0), 1.0)
    gcol = cv2.Sobel(d, cv2.CV_64F, 1, 0, ksize=3)
    grow = cv2.Sobel(d, cv2.CV_64F, 0, 1, ksize=3)
    gx, gy = gcol[rows, cols], -grow[rows, cols]  # grid y is up
    gn = np.hypot(gx, gy)
    weak = aniso < 1e-9
    gxn = np.where(gn > 0, gx / np.maximum(gn, 1e-300), 1.0)
    gyn = np.where(gn > 0, gy / np.maximum(gn, 1e-300), 0.0)
    nx = np.where(weak, gxn, nx)
    ny = np.where(weak, gyn, ny)
    flip = (nx * gxn + ny * gyn) < 0
    nx = np.where(flip, -nx, nx)
    ny = np.where(flip, -ny, ny)
    # two-sided (thin) walls: the cell one step against the normal is not occupied either
    br = np.clip(rows + np.rint(ny).astype(np.int64), 0, H - 1)  # grid y up = row down
    bc = np.clip(cols - np.rint(nx).astype(np.int64), 0, W - 1)
    two_sided = ~occ[br, bc]
    pts_grid = np.stack([xs[cols], ys[rows]], axis=1)
    c0, s0 = math.cos(o[2]), math.sin(o[2])
    R = np.array([[c0, -s0], [s0, c0]])
    pts_map = pts_grid @ R.T + o[:2]
    nrm_map = np.stack([nx, ny], axis=1) @ R.T
    return pts_map, nrm_map, two_sided


def prepare_icp(
    occupied: ArrayLike,
    resolution_m: float,
    T_map_grid: ArrayLike,
    normal_radius_px: int = 3,
    surface: Surface = "centre",
) -> IcpTarget:
    """Build the Open3D target cloud (boundary cells, z = 0, 2D normals) once per map.

    ``surface="boundary"`` moves each target point half a cell along its normal (onto the
    cell face, for ray-cast scans); ``"centre"`` keeps the cell centres (SLAM maps). See
    :func:`prepare_lm`.
    """
    import open3d as o3d

    if surface not in ("centre", "boundary"):
        raise ValueError(f"surface must be 'centre' or 'boundary', got {surface!r}")
    pts, nrm, two_sided = boundary_points(occupied, resolution_m, T_map_grid, normal_radius_px)
    if surface == "boundary":
        pts = pts + 0.5 * resolution_m * nrm
    if pts.shape[0] < 3:
        raise ValueError("map has fewer than 3 occupied boundary cells")
    cloud = o3d.geometry.PointCloud()
    cloud.points = o3d.utility.Vector3dVector(np.column_stack([pts, np.zeros(len(pts))]))
    cloud.normals = o3d.utility.Vector3dVector(np.column_stack([nrm, np.zeros(len(nrm))]))
    return IcpTarget(points_map=pts, normals_map=nrm, two_sided=two_sided, cloud=cloud)


def _se2_to_4x4(T: FloatArray) -> FloatArray:
    c, s = math.cos(T[2]), math.sin(T[2])
    M = np.eye(4)
    M[0, 0], M[0, 1], M[1, 0], M[1, 1] = c, -s, s, c
    M[0, 3], M[1, 3] = T[0], T[1]
    return M


def _4x4_to_se2(M: FloatArray) -> FloatArray:
    """Planar projection: yaw from the rotation's x column, drop z / roll / pitch."""
    return np.array([M[0, 3], M[1, 3], math.atan2(M[1, 0], M[0, 0])])


def refine_icp(
    target: IcpTarget,
    points_laser: ArrayLike,
    T_map_laser_init: ArrayLike,
    max_correspondence_m: Sequence[float] = (0.5, 0.2, 0.1),
    tukey_k_m: Sequence[float] | None = None,
    max_iterations: int = 15,
    crop: bool = True,
    cull_backfaces: bool = True,
    min_points: int = MIN_POINTS_DEFAULT,
) -> RefineResult:
    """Open3D point-to-plane ICP from each of K starts (reference implementation).

    Each stage runs ``registration_icp`` with ``TukeyLoss(k)``; between stages and at the
    end the 4x4 result is projected to SE(2). Covariance: Open3D's
    ``get_information_matrix_from_point_clouds`` (point-to-point, unit noise, left
    perturbation about the MAP origin, order rx ry rz tx ty tz) reduced to ``(tx, ty, rz)``,
    moved to the laser-origin parametrisation with ``A = [[1,0,-y],[0,1,x],[0,0,1]]``
    (``cov = A cov_delta A^T``) and scaled by ``sigma^2 = inlier_rmse^2 / 2``.

    Parameters
    ----------
    target : IcpTarget
    points_laser : (N, 2) float
    T_map_laser_init : (3,) or (K, 3) float
    max_correspondence_m : sequence of float
        Max correspondence distance per stage (coarse to fine).
    tukey_k_m : sequence of float or None
        Tukey scale per stage; None = twice the stage's correspondence distance
        (measured on Intel: 98.0 % vs 97.7 % within 0.25 m / 5 deg, median 1.92 vs 1.98 cm).
    max_iterations : int
        ICP iterations per stage.
    crop : bool
        Register against the target points inside the scan's bounding box (+ first
        distance) only: ``registration_icp`` rebuilds a KD-tree of its target on every
        call, so this keeps the per-call cost independent of the map size.
    cull_backfaces : bool
        Drop target points whose normal faces away from the start position (the far faces
        of walls thicker than a cell, which otherwise attract the scan); points of
        one-cell-thin walls are kept.
    min_points : int
    """
    import open3d as o3d

    reg = o3d.pipelines.registration
    pts = _check_points(points_laser, min_points)
    starts, _ = _check_starts(T_map_laser_init)
    dists = [float(d) for d in max_correspondence_m]
    ks = [2.0 * d for d in dists] if tukey_k_m is None else [float(k) for k in tukey_k_m]
    if not dists or len(ks) != len(dists):
        raise ValueError("max_correspondence_m must be non-empty and match tukey_k_m")
    src = o3d.geometry.PointCloud()
    src.points = o3d.utility.Vector3dVector(np.column_stack([pts, np.zeros(len(pts))]))
    r_scan = float(np.max(np.hypot(pts[:, 0], pts[:, 1])))
    criteria = reg.ICPConvergenceCriteria(relative_fitness=1e-6, relative_rmse=1e-6,
                                          max_iteration=int(max_iterations))
    K = starts.shape[0]
    out = np.empty((K, 3))
    cost = np.empty(K)
    inl = np.empty(K)
    info = np.zeros((K, 3, 3))
    for k in range(K):  # hypotheses, not points
        tgt = target.cloud
        if crop or cull_backfaces:
            c = starts[k, :2]
            sel = np.ones(target.points_map.shape[0], dtype=bool)
            if crop:
                sel &= np.all(np.abs(target.points_map - c) <= r_scan + dists[0] + 0.5, axis=1)
            if cull_backfaces:
                facing = np.einsum("ij,ij->i", target.points_map - c, target.normals_map) < 0
                sel &= facing | target.two_sided
            if np.count_nonzero(sel) >= 3:
                tgt = target.cloud.select_by_index(np.nonzero(sel)[0])
        T = starts[k].copy()
        for d, kk in zip(dists, ks, strict=True):
            est = reg.TransformationEstimationPointToPlane(reg.TukeyLoss(k=kk))
            res = reg.registration_icp(src, tgt, d, _se2_to_4x4(T), est, criteria)
            T = _4x4_to_se2(np.asarray(res.transformation))
        M = _se2_to_4x4(T)
        ev = reg.evaluate_registration(src, tgt, dists[-1], M)
        cost[k] = ev.inlier_rmse
        inl[k] = ev.fitness
        I6 = np.asarray(reg.get_information_matrix_from_point_clouds(src, tgt, dists[-1], M))
        I3 = I6[np.ix_([3, 4, 2], [3, 4, 2])]  # (tx, ty, rz); decoupled from rx, ry, tz at z=0
        # delta about map origin -> (x, y, yaw) about the laser: x' = x + tx - rz*y, ...
        A = np.array([[1.0, 0.0, -T[1]], [0.0, 1.0, T[0]], [0.0, 0.0, 1.0]])
        Ainv = np.linalg.inv(A)
        s2 = max(ev.inlier_rmse ** 2 / 2.0, 1e-12)
        info[k] = Ainv.T @ I3 @ Ainv / s2
        T[2] = float(wrap_angle(T[2]))
        out[k] = T
    cov = _inverse_3x3_batch(info)
    return RefineResult(
        T_map_laser=out,
        cost=cost,
        inlier_fraction=inl,
        iterations=np.full(K, -1, dtype=np.int64),
        information=info,
        covariance=cov,
    )
