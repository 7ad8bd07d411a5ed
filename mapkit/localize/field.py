"""Distance fields of a map's occupied cells, the refinement's view of the map.

Built once per map with OpenCV's exact Euclidean distance transform (``DIST_MASK_PRECISE``);
grids are in image order (row 0 is the top of the PGM), like :class:`~mapkit.occupancy.occmap.OccupancyMap`.
"""

from __future__ import annotations

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = ["distance_field", "interior_depth_fields"]


def distance_field(
    occupied: ArrayLike,
    resolution_m: float,
    max_distance_m: float,
    signed: bool = False,
) -> NDArray[np.float32]:
    """Metric distance from each cell centre to the nearest occupied cell centre.

    Parameters
    ----------
    occupied : (H, W) bool
        Occupied cells (any grid order; the output has the same order).
    resolution_m : float
        Cell size.
    max_distance_m : float
        The result is clipped to ``[0, max_distance_m]`` (``[-max, max]`` when signed).
    signed : bool
        If True, return a signed field whose zero level is the occupied/free cell *boundary*
        (half a cell from the occupied centres): ``d_free - res/2`` outside occupied cells,
        ``-(d_occ - res/2)`` inside (``d_occ`` = distance to the nearest non-occupied cell).
        Suits ray-cast (boundary) endpoints; the unsigned field suits SLAM maps whose
        occupied cells contain the endpoints. Default False (measured better on Intel).

    Returns
    -------
    (H, W) float32
        Distances in metres (exact Euclidean, ``cv2.DIST_MASK_PRECISE``).
    """
    occ = np.asarray(occupied, dtype=bool)
    if occ.ndim != 2:
        raise ValueError(f"occupied must be (H, W), got {occ.shape}")
    if not resolution_m > 0 or not max_distance_m > 0:
        raise ValueError("resolution_m and max_distance_m must be > 0")
    if not occ.any():
        d = np.full(occ.shape, max_distance_m, dtype=np.float32)
        return d
    free_u8 = np.where(occ, 0, 255).astype(np.uint8)
    d_out = cv2.distanceTransform(free_u8, cv2.DIST_L2, cv2.DIST_MASK_PRECISE) * resolution_m
    if not signed:
        return np.asarray(np.minimum(d_out, max_distance_m), dtype=np.float32)
    if occ.all():
        return np.full(occ.shape, -max_distance_m, dtype=np.float32)
    occ_u8 = np.where(occ, 255, 0).astype(np.uint8)
    d_in = cv2.distanceTransform(occ_u8, cv2.DIST_L2, cv2.DIST_MASK_PRECISE) * resolution_m
    half = 0.5 * resolution_m
    sdf = np.where(occ, -(d_in - half), d_out - half)
    return np.clip(sdf, -max_distance_m, max_distance_m).astype(np.float32)


def interior_depth_fields(occupied: ArrayLike, resolution_m: float) -> NDArray[np.float32]:
    """Depth inside obstacles as seen by beams from each of the 4 direction quadrants.

    For quadrant ``q`` (beam direction signs ``(+,+), (-,+), (-,-), (+,-)`` in the grid
    frame, x right / y up) the front faces are the occupied-cell faces whose outward normal
    is ``(-sx, 0)`` or ``(0, -sy)``. The field is the distance (m) from each occupied cell
    centre to the nearest free cell in front of such a face, and 0 on free cells: a beam
    point inside an obstacle has a value > res/2 that grows away from the face the beam
    entered through (its gradient leads back out of that face, not through the far one).

    Parameters
    ----------
    occupied : (H, W) bool, image order (row 0 = top)
    resolution_m : float

    Returns
    -------
    (4, H, W) float32, image order.
    """
    occ = np.asarray(occupied, dtype=bool)
    H, W = occ.shape
    out = np.zeros((4, H, W), dtype=np.float32)
    if not occ.any() or occ.all():
        return out
    free = ~occ

    def shifted(a: NDArray[np.bool_], dr: int, dc: int) -> NDArray[np.bool_]:
        """``b[r, c] = a[r + dr, c + dc]`` (False outside)."""
        b = np.zeros_like(a)
        rs = slice(max(0, -dr), H - max(0, dr))
        cs = slice(max(0, -dc), W - max(0, dc))
        rd = slice(max(0, dr), H - max(0, -dr))
        cd = slice(max(0, dc), W - max(0, -dc))
        b[rs, cs] = a[rd, cd]
        return b

    for q, (sx, sy) in enumerate(((1, 1), (-1, 1), (-1, -1), (1, -1))):
        # free cell F whose neighbour along the beam (+sx in x, +sy in y) is occupied:
        # that neighbour's face towards F has outward normal (-sx, 0) / (0, -sy).
        # image rows grow downwards: +y in the grid frame is row - 1.
        front = free & (shifted(occ, 0, sx) | shifted(occ, -sy, 0))
        src = np.where(front, 0, 255).astype(np.uint8)
        d = cv2.distanceTransform(src, cv2.DIST_L2, cv2.DIST_MASK_PRECISE) * resolution_m
        out[q] = np.where(occ, d, 0.0)
    return out
