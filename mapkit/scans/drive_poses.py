"""Poses where robots drive: along the free space's skeleton, facing along its corridors.

Uniform poses (:func:`mapkit.scans.sampling.sample_poses`) put the robot anywhere: half a
metre from a wall facing it, in the corner of a room. Real recordings are driven: robots keep
to the middle of corridors and doorways, and face along them. Scans taken there see more of
the building, so they are easier than uniform ones in some ways (long corridors in view) and
harder in others (the corridor's look-alikes). :func:`sample_drive_poses` draws such poses
from the map alone, for calibrating the confident rule on scans that look like a robot's
(:mod:`mapkit.localize.calibrate`):

1. **Where.** The *skeleton* of the reachable free space (its one-cell-wide centre lines,
   ``skimage.morphology.skeletonize``). Skeleton cells are drawn uniformly (so each metre of
   corridor or room centre line is equally likely), then moved by a lateral offset
   ``N(0, lateral_m)`` (robots do not drive on the exact centre line) and kept where the
   exact clearance still holds.
2. **Facing.** The orientation of the walls around a point is the structure tensor of the
   clearance's gradient, smoothed over ``window_m``: in a corridor the gradient points across
   it, so the corridor runs at right angles to its dominant orientation, and the tensor's
   *coherence* ``(l1 - l2) / (l1 + l2)`` is near 1; in an open room it is near 0. A pose faces
   along the local corridor (either way, plus ``N(0, heading_sigma_rad)``) with probability
   equal to the coherence, and has a uniform heading otherwise.

Deterministic: the same map, options and generator state give the same poses.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from mapkit.errors import UsageError
from mapkit.geometry import wrap_angle
from mapkit.occupancy.occmap import OccupancyMap
from mapkit.scans import sampling

__all__ = ["corridor_axes", "sample_drive_poses", "skeleton_mask"]

#: Rejection rounds before giving up (each draws all the poses still missing, and more).
_MAX_ROUNDS = 100


def _clearance_px(m: OccupancyMap) -> NDArray[np.float32]:
    """``(H, W)`` distance transform of the free cells (cells; 0 off the free space)."""
    return sampling._field(m).dist_px[1:-1, 1:-1]


def skeleton_mask(m: OccupancyMap, *, clearance_m: float = 0.2) -> NDArray[np.bool_]:
    """``(H, W)`` the skeleton of the reachable free space with the clearance (step 1): its
    one-cell-wide centre lines, by scikit-image's thinning (``skimage.morphology.skeletonize``).

    Raises:
        UsageError: no reachable free space with the clearance (as :func:`sample_poses`).
    """
    from skimage.morphology import skeletonize

    allowed = sampling._allowed_mask(m, sampling._check_clearance(clearance_m), None, None, 1.0)
    return np.asarray(skeletonize(allowed), dtype=np.bool_)  # type: ignore[no-untyped-call]


def corridor_axes(
    m: OccupancyMap, *, window_m: float = 1.0
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """``(axis_yaw_rad (H, W), coherence (H, W))``: the map-frame direction along the walls
    around each cell (defined up to a half turn) and how clearly there is one, in [0, 1]
    (step 2)."""
    import cv2

    d = _clearance_px(m).astype(np.float32)
    gx = cv2.Sobel(d, cv2.CV_32F, 1, 0, ksize=3)  # along the columns (image u)
    gy = cv2.Sobel(d, cv2.CV_32F, 0, 1, ksize=3)  # down the rows (image v)
    sigma = max(window_m / m.resolution_m, 1.0)
    jxx = cv2.GaussianBlur(gx * gx, (0, 0), sigma).astype(np.float64)
    jyy = cv2.GaussianBlur(gy * gy, (0, 0), sigma).astype(np.float64)
    jxy = cv2.GaussianBlur(gx * gy, (0, 0), sigma).astype(np.float64)
    grad_angle_img = 0.5 * np.arctan2(2.0 * jxy, jxx - jyy)  # dominant gradient, image frame
    along_img = grad_angle_img + 0.5 * math.pi
    # image frame (u right, v down) -> map frame: v is -y, then the origin's yaw
    axis = wrap_angle(-along_img + m.origin.yaw_rad)
    coherence = np.hypot(jxx - jyy, 2.0 * jxy) / np.maximum(jxx + jyy, 1e-12)
    return np.asarray(axis), np.clip(coherence, 0.0, 1.0)


def sample_drive_poses(
    m: OccupancyMap,
    n: int,
    rng: np.random.Generator,
    *,
    clearance_m: float = 0.2,
    lateral_m: float = 0.15,
    window_m: float = 1.0,
    heading_sigma_rad: float = math.radians(10.0),
) -> NDArray[np.float64]:
    """``(n, 3)`` base poses ``[x_m, y_m, yaw_rad]`` (map frame) where a robot drives (module
    docstring), every one with ``clearance_m`` of exact clearance.

    Raises:
        UsageError: a bad argument, or no reachable free space with the clearance.
    """
    n = sampling._check_n(n)
    rng = sampling._check_rng(rng)
    for name, v in (
        ("lateral_m", lateral_m),
        ("window_m", window_m),
        ("heading_sigma_rad", heading_sigma_rad),
    ):
        if sampling._real(v) is None or v < 0:
            raise UsageError(f"{name} must be a finite number >= 0, got {v!r}")
    clr = sampling._check_clearance(clearance_m)
    ridge = skeleton_mask(m, clearance_m=clr)
    rows, cols = np.nonzero(ridge)
    if rows.size == 0:  # a free space too narrow for a ridge at the clearance: its cells, then
        rows, cols = np.nonzero(sampling._allowed_mask(m, clr, None, None, 1.0))
    axis, coherence = corridor_axes(m, window_m=window_m)
    out: list[NDArray[np.float64]] = []
    have = 0
    for _ in range(_MAX_ROUNDS):
        k = 2 * (n - have) + 16
        pick = rng.integers(0, rows.size, size=k)
        r, c = rows[pick], cols[pick]
        xy = m.cell_centers_world(r, c) + rng.normal(0.0, lateral_m, size=(k, 2))
        along = rng.random(k) < coherence[r, c]
        yaw = np.where(
            along,
            axis[r, c] + math.pi * rng.integers(0, 2, size=k) + rng.normal(0.0, heading_sigma_rad, size=k),
            rng.uniform(0.0, 2.0 * math.pi, size=k),
        )
        good = sampling.clearance_ok(m, xy, clr)
        take = np.column_stack([xy, wrap_angle(yaw)])[good][: n - have]
        out.append(take)
        have += take.shape[0]
        if have >= n:
            return np.concatenate(out, axis=0)
    raise UsageError(
        f"found only {have} of {n} drive poses with {clr:.2f} m clearance in {sampling._map_name(m)}"
    )
