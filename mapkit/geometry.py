"""SE(2) geometry on numpy arrays, plus a small frozen :class:`Pose2D` for single poses.

Conventions
-----------
* A pose array has shape ``(..., 3)`` holding ``[x_m, y_m, yaw_rad]``; every function
  broadcasts over the leading dimensions.
* ``T_a_b`` is the pose of frame ``b`` expressed in frame ``a``: it carries coordinates of
  a point from frame ``b`` into frame ``a``, ``p_a = T_a_b * p_b``, and composes as
  ``T_a_c = compose(T_a_b, T_b_c)``.
* Angles are radians, wrapped to ``[-pi, pi)`` by the functions that produce them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = [
    "Pose2D",
    "se2_compose",
    "se2_from_matrix",
    "se2_inverse",
    "se2_rotate_covariance",
    "se2_to_matrix",
    "se2_transform_points",
    "wrap_angle",
]

FloatArray = NDArray[np.float64]


def wrap_angle(angle_rad: ArrayLike) -> FloatArray:
    """Wrap angles to ``[-pi, pi)``. Shape is preserved."""
    a = np.asarray(angle_rad, dtype=np.float64)
    return np.asarray((a + np.pi) % (2.0 * np.pi) - np.pi, dtype=np.float64)


def _as_poses(poses: ArrayLike) -> FloatArray:
    p = np.asarray(poses, dtype=np.float64)
    if p.shape[-1:] != (3,):
        raise ValueError(f"pose arrays need a last dimension of 3 (x_m, y_m, yaw_rad), got {p.shape}")
    return p


def se2_compose(T_a_b: ArrayLike, T_b_c: ArrayLike) -> FloatArray:
    """Compose poses: ``T_a_c = T_a_b * T_b_c``. Shapes ``(..., 3)`` broadcast together."""
    ab = _as_poses(T_a_b)
    bc = _as_poses(T_b_c)
    c = np.cos(ab[..., 2])
    s = np.sin(ab[..., 2])
    x = ab[..., 0] + c * bc[..., 0] - s * bc[..., 1]
    y = ab[..., 1] + s * bc[..., 0] + c * bc[..., 1]
    yaw = wrap_angle(ab[..., 2] + bc[..., 2])
    return np.stack(np.broadcast_arrays(x, y, yaw), axis=-1)


def se2_rotate_covariance(cov: ArrayLike, yaw_rad: float) -> FloatArray:
    """Pose covariances ``(..., 3, 3)`` (x, y, yaw) carried into a frame turned by ``yaw_rad``:
    ``A cov A^T`` with ``A = diag(R(yaw), 1)`` (a translation changes nothing)."""
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    A = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return np.asarray(A @ np.asarray(cov, dtype=np.float64) @ A.T, dtype=np.float64)


def se2_inverse(T_a_b: ArrayLike) -> FloatArray:
    """Invert poses: ``T_b_a = T_a_b^-1``. Shape ``(..., 3)``."""
    ab = _as_poses(T_a_b)
    c = np.cos(ab[..., 2])
    s = np.sin(ab[..., 2])
    x = -(c * ab[..., 0] + s * ab[..., 1])
    y = -(-s * ab[..., 0] + c * ab[..., 1])
    return np.stack([x, y, wrap_angle(-ab[..., 2])], axis=-1)


def se2_transform_points(T_a_b: ArrayLike, points_b: ArrayLike) -> FloatArray:
    """Carry points from frame ``b`` into frame ``a``.

    ``T_a_b`` has shape ``(..., 3)`` and ``points_b`` shape ``(..., 2)``; they broadcast,
    so one pose can move ``(N, 2)`` points or ``(N, 3)`` poses can move ``(N, 2)`` points.
    Returns ``(..., 2)`` points in frame ``a``.
    """
    ab = _as_poses(T_a_b)
    pts = np.asarray(points_b, dtype=np.float64)
    if pts.shape[-1:] != (2,):
        raise ValueError(f"point arrays need a last dimension of 2 (x_m, y_m), got {pts.shape}")
    c = np.cos(ab[..., 2])
    s = np.sin(ab[..., 2])
    x = ab[..., 0] + c * pts[..., 0] - s * pts[..., 1]
    y = ab[..., 1] + s * pts[..., 0] + c * pts[..., 1]
    return np.stack(np.broadcast_arrays(x, y), axis=-1)


def se2_to_matrix(T_a_b: ArrayLike) -> FloatArray:
    """Homogeneous 3x3 matrices of poses: ``(..., 3) -> (..., 3, 3)``."""
    ab = _as_poses(T_a_b)
    c = np.cos(ab[..., 2])
    s = np.sin(ab[..., 2])
    m = np.zeros((*ab.shape[:-1], 3, 3))
    m[..., 0, 0] = c
    m[..., 0, 1] = -s
    m[..., 1, 0] = s
    m[..., 1, 1] = c
    m[..., 0, 2] = ab[..., 0]
    m[..., 1, 2] = ab[..., 1]
    m[..., 2, 2] = 1.0
    return m


def se2_from_matrix(matrix: ArrayLike) -> FloatArray:
    """Poses of homogeneous (or 2x3 affine) matrices: ``(..., 2|3, 3) -> (..., 3)``."""
    m = np.asarray(matrix, dtype=np.float64)
    if m.shape[-1] != 3 or m.shape[-2] not in (2, 3):
        raise ValueError(f"expected (..., 3, 3) or (..., 2, 3) matrices, got {m.shape}")
    yaw = np.arctan2(m[..., 1, 0], m[..., 0, 0])
    return np.stack([m[..., 0, 2], m[..., 1, 2], wrap_angle(yaw)], axis=-1)


@dataclass(frozen=True)
class Pose2D:
    """One SE(2) pose ``T_a_b``: frame ``b`` at ``(x_m, y_m)`` with heading ``yaw_rad`` in ``a``."""

    x_m: float = 0.0
    y_m: float = 0.0
    yaw_rad: float = 0.0

    @classmethod
    def from_array(cls, pose: ArrayLike) -> Pose2D:
        p = np.asarray(pose, dtype=np.float64).reshape(-1)
        if p.shape != (3,):
            raise ValueError(f"a Pose2D needs 3 numbers (x_m, y_m, yaw_rad), got {p.shape}")
        return cls(float(p[0]), float(p[1]), float(p[2]))

    @classmethod
    def identity(cls) -> Pose2D:
        return cls(0.0, 0.0, 0.0)

    def as_array(self) -> FloatArray:
        """``[x_m, y_m, yaw_rad]`` as a ``(3,)`` float64 array."""
        return np.array([self.x_m, self.y_m, self.yaw_rad], dtype=np.float64)

    def compose(self, other: Pose2D) -> Pose2D:
        """``self * other`` (``T_a_c`` from ``T_a_b`` and ``T_b_c``)."""
        return Pose2D.from_array(se2_compose(self.as_array(), other.as_array()))

    def __matmul__(self, other: Pose2D) -> Pose2D:
        return self.compose(other)

    def inverse(self) -> Pose2D:
        return Pose2D.from_array(se2_inverse(self.as_array()))

    def transform_points(self, points: ArrayLike) -> FloatArray:
        """Carry ``(..., 2)`` points from frame ``b`` into frame ``a``."""
        return se2_transform_points(self.as_array(), points)

    @property
    def yaw_deg(self) -> float:
        return math.degrees(self.yaw_rad)
