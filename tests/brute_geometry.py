"""Slow, obviously-correct geometry references shared by the sampling and effects tests.

Nothing here uses mapkit's distance transform or its pixel conversion: grid coordinates are
worked out from the origin by hand, and distances are brute-force minima over cell squares.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from mapkit.occupancy.occmap import OccupancyMap


def to_image_coords(m: OccupancyMap, points_xy: NDArray[np.float64]) -> NDArray[np.float64]:
    """Map-frame points ``(K, 2)`` -> continuous image ``(u, v)``, written out from the docs."""
    p = np.asarray(points_xy, dtype=np.float64) - [m.origin.x_m, m.origin.y_m]
    c, s = np.cos(m.origin.yaw_rad), np.sin(m.origin.yaw_rad)
    xg = c * p[:, 0] + s * p[:, 1]
    yg = -s * p[:, 0] + c * p[:, 1]
    return np.column_stack([xg / m.resolution_m, m.height_px - yg / m.resolution_m])


def boundary_obstacle_cells(m: OccupancyMap) -> tuple[NDArray[np.intp], NDArray[np.intp]]:
    """``(rows, cols)`` (image indices, may be -1 or H / W) of non-free cells next to a free one.

    The image is surrounded by a ring of obstacle cells standing for everything outside. The
    point of the obstacle set nearest to a free point always lies on one of these cells.
    """
    free = np.pad(m.free_mask, 1, constant_values=False)
    obstacle = ~free
    near_free = np.zeros_like(free)
    near_free[1:, :] |= free[:-1, :]
    near_free[:-1, :] |= free[1:, :]
    near_free[:, 1:] |= free[:, :-1]
    near_free[:, :-1] |= free[:, 1:]
    rr, cc = np.nonzero(obstacle & near_free)
    return rr - 1, cc - 1


def brute_clearance_m(m: OccupancyMap, points_xy: NDArray[np.float64]) -> NDArray[np.float64]:
    """``(K,)`` exact distance (m) from each point to the nearest non-free cell square; 0 inside one."""
    uv = to_image_coords(m, points_xy)
    rows, cols = boundary_obstacle_cells(m)
    out = np.empty(uv.shape[0])
    for s in range(0, uv.shape[0], 256):
        u = uv[s : s + 256, 0:1]
        v = uv[s : s + 256, 1:2]
        dx = np.maximum(np.maximum(cols - u, u - (cols + 1)), 0.0)
        dy = np.maximum(np.maximum(rows - v, v - (rows + 1)), 0.0)
        out[s : s + 256] = np.hypot(dx, dy).min(axis=1) * m.resolution_m
    # points inside a non-free (or outside) cell have clearance 0
    r = np.floor(uv[:, 1]).astype(int)
    c = np.floor(uv[:, 0]).astype(int)
    inside = (r >= 0) & (r < m.height_px) & (c >= 0) & (c < m.width_px)
    free = np.zeros(uv.shape[0], dtype=bool)
    free[inside] = m.free_mask[r[inside], c[inside]]
    out[~free] = 0.0
    return out
