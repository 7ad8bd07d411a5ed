"""The angle at which a beam meets the map's wall: what a sensor profile's no-return table needs.

A real scanner returns less from surfaces it sees at a grazing angle (and from far and dark
ones). :class:`IncidenceField` holds the map's wall normals, one unit vector per cell, from
the gradient of the occupied cells blurred over a few cells (OpenCV: a Gaussian blur, then
Sobel), so a straight wall of a rasterised map has one normal along its length, not the
staircase of its pixels. :meth:`IncidenceField.incidence_rad` looks the normal up at each
beam's end point and returns the angle between the beam and the wall's normal: 0 head-on,
pi/2 grazing. A beam with no return, or whose end has no wall nearby, gets 0.

Used the same way by :mod:`mapkit.scans.effects` (to draw no-returns from a profile's
table) and by the fitting of the profile (:mod:`mapkit.localize.fitsensor`, to measure the
table on real scans), so both see the same angles.
"""

from __future__ import annotations

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from mapkit.occupancy.occmap import OccupancyMap

__all__ = ["IncidenceField"]

#: Gaussian blur of the occupied cells before the gradient, in cells.
BLUR_SIGMA_CELLS = 1.5


class IncidenceField:
    """Wall normals of a map (``(H, W, 2)`` unit vectors in the map frame, 0 where no wall is near).

    Args:
        m: the map; its occupied cells are the walls.
    """

    def __init__(self, m: OccupancyMap) -> None:
        occ = np.asarray(m.occupied_mask, dtype=np.float32)
        k = int(2 * round(3 * BLUR_SIGMA_CELLS) + 1)
        blur = cv2.GaussianBlur(occ, (k, k), BLUR_SIGMA_CELLS)
        # image rows grow downwards, the map's y upwards: d/dy_map = -d/drow
        gx = cv2.Sobel(blur, cv2.CV_32F, 1, 0, ksize=3)
        gy = -cv2.Sobel(blur, cv2.CV_32F, 0, 1, ksize=3)
        norm = np.hypot(gx, gy)
        ok = norm > 1e-3
        n = np.zeros((*occ.shape, 2), dtype=np.float32)
        n[ok, 0] = gx[ok] / norm[ok]
        n[ok, 1] = gy[ok] / norm[ok]
        self.map = m
        self.normals = n
        """``(H, W, 2)`` unit normals in the map frame (x, y), rotated by the map's origin yaw
        into the world frame by :meth:`normal_at`; 0 where no wall is within a few cells."""

    def normal_at(self, xy_m: ArrayLike) -> NDArray[np.float64]:
        """``(..., 2)`` world-frame unit normals at world points ``(..., 2)`` (0 off the map or far
        from walls)."""
        xy = np.asarray(xy_m, dtype=np.float64)
        flat = xy.reshape(-1, 2)
        rows, cols = self.map.world_to_cell(flat)
        h, w = self.normals.shape[:2]
        inside = (rows >= 0) & (rows < h) & (cols >= 0) & (cols < w)
        out = np.zeros_like(flat)
        out[inside] = self.normals[rows[inside], cols[inside]]
        yaw = self.map.origin.yaw_rad
        if yaw != 0.0:
            c, s = np.cos(yaw), np.sin(yaw)
            out = np.stack([c * out[:, 0] - s * out[:, 1], s * out[:, 0] + c * out[:, 1]], axis=1)
        return out.reshape(xy.shape)

    def incidence_rad(
        self, T_map_laser: ArrayLike, angles_rad: ArrayLike, ranges_m: ArrayLike
    ) -> NDArray[np.float64]:
        """``(N, B)`` angle of incidence of each beam on the wall it ends at, radians in [0, pi/2].

        Args:
            T_map_laser: ``(N, 3)`` laser poses.
            angles_rad: ``(B,)`` beam angles in the laser frame.
            ranges_m: ``(N, B)`` where each beam ends (``+inf``: no return, incidence 0).
        """
        p = np.asarray(T_map_laser, dtype=np.float64).reshape(-1, 3)
        a = np.asarray(angles_rad, dtype=np.float64).reshape(-1)
        r = np.asarray(ranges_m, dtype=np.float64)
        heading = p[:, 2:3] + a[None, :]
        dx, dy = np.cos(heading), np.sin(heading)
        finite = np.isfinite(r)
        rr = np.where(finite, r, 0.0)
        end = np.stack([p[:, 0:1] + rr * dx, p[:, 1:2] + rr * dy], axis=-1)
        n = self.normal_at(end)
        cos = np.abs(n[..., 0] * dx + n[..., 1] * dy)
        has = finite & (np.hypot(n[..., 0], n[..., 1]) > 0.5)
        out: NDArray[np.float64] = np.where(has, np.arccos(np.clip(cos, 0.0, 1.0)), 0.0)
        return out
