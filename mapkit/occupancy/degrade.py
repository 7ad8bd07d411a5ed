"""Make a clean map look like a SLAM map, with known truth, to test and demonstrate cleaning.

GMapping maps are tilted, speckled, and grow fans of free space where the laser looked out
through windows and open doors. :func:`slam_like` adds each of these to a clean map (for
example a generated apartment), so that ``mapkit clean`` can be checked against what it must
undo: the tilt it must find is ``tilt_deg``.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
from numpy.typing import NDArray

from mapkit.errors import UsageError
from mapkit.occupancy.occmap import FREE, OCCUPIED, UNKNOWN, OccupancyMap

__all__ = ["slam_like"]

_CLASS_UNKNOWN, _CLASS_FREE, _CLASS_OCC = 0, 1, 2


def _classes(m: OccupancyMap) -> NDArray[np.uint8]:
    c = np.full(m.grid.shape, _CLASS_UNKNOWN, dtype=np.uint8)
    c[m.free_mask] = _CLASS_FREE
    c[m.occupied_mask] = _CLASS_OCC
    return c


def _add_window_fans(
    classes: NDArray[np.uint8], n: int, resolution_m: float, rng: np.random.Generator
) -> NDArray[np.uint8]:
    """Cut ``n`` windows into walls that face the unknown exterior and let free fans out."""
    out = classes.copy()
    exterior = (classes == _CLASS_UNKNOWN).astype(np.uint8)
    free = (classes == _CLASS_FREE).astype(np.uint8)
    k = np.ones((3, 3), np.uint8)
    wall_px = max(2, round(0.3 / resolution_m))
    near_ext = cv2.dilate(exterior, k, iterations=wall_px) > 0
    near_free = cv2.dilate(free, k, iterations=wall_px) > 0
    outer_wall = (classes == _CLASS_OCC) & near_ext & near_free
    rows, cols = np.nonzero(outer_wall)
    if rows.size == 0 or n == 0:
        return out
    h, w = classes.shape
    window_px = round(rng.uniform(0.6, 1.0) / resolution_m)
    for idx in rng.choice(rows.size, size=min(n, rows.size), replace=False):
        r, c = int(rows[idx]), int(cols[idx])
        # outward direction: from the free side to the exterior side, averaged locally
        r0, r1 = max(0, r - wall_px), min(h, r + wall_px + 1)
        c0, c1 = max(0, c - wall_px), min(w, c + wall_px + 1)
        er, ec = np.nonzero(exterior[r0:r1, c0:c1])
        fr, fc = np.nonzero(free[r0:r1, c0:c1])
        if er.size == 0 or fr.size == 0:
            continue
        d = np.array([ec.mean() - fc.mean(), er.mean() - fr.mean()])
        d /= max(np.linalg.norm(d), 1e-9)
        side = np.array([-d[1], d[0]])
        centre = np.array([c, r], dtype=np.float64)
        half = window_px / 2
        # the window itself: free through the wall
        a = centre - side * half - d * wall_px
        b = centre + side * half - d * wall_px
        cv2.fillConvexPoly(
            out,
            np.round([a, b, b + d * 2 * wall_px, a + d * 2 * wall_px]).astype(np.int32),
            _CLASS_FREE,
        )
        # the fan outside, widening with distance, ending on the unknown exterior
        length = rng.uniform(1.5, 3.5) / resolution_m
        spread = rng.uniform(0.4, 0.9)
        tip_l = centre + d * length + side * (half + length * spread)
        tip_r = centre + d * length - side * (half + length * spread)
        fan = np.zeros_like(out)
        cv2.fillConvexPoly(
            fan, np.round([centre + side * half, tip_l, tip_r, centre - side * half]).astype(np.int32), 1
        )
        out[(fan > 0) & (classes == _CLASS_UNKNOWN)] = _CLASS_FREE
    return out


def slam_like(
    m: OccupancyMap,
    *,
    tilt_deg: float = 4.0,
    speckle_per_m2: float = 0.3,
    salt_per_m2: float = 0.5,
    window_fans: int = 2,
    margin_m: float = 3.0,
    seed: int = 0,
) -> OccupancyMap:
    """A copy of ``m`` as a SLAM system might have mapped it.

    Adds ``window_fans`` fans of free space leaking out through cut windows, occupied
    specks (``speckle_per_m2`` per m² of free space) and unknown salt pixels in free space,
    pads ``margin_m`` of unknown around, and rotates the content by ``tilt_deg``
    counter-clockwise in the map frame (origin yaw stays as in ``m``; nearest-neighbour
    resampling, so thin walls may break up, as they do in real maps). Deterministic for a seed.
    """
    if not abs(tilt_deg) <= 45:
        raise UsageError(f"tilt_deg must lie in [-45, 45], got {tilt_deg}")
    if speckle_per_m2 < 0 or salt_per_m2 < 0 or window_fans < 0 or margin_m < 0:
        raise UsageError("speckle, salt, window fans and margin must be >= 0")
    rng = np.random.default_rng(seed)
    pad = round(margin_m / m.resolution_m)
    classes = np.pad(_classes(m), pad, constant_values=_CLASS_UNKNOWN)
    classes = _add_window_fans(classes, window_fans, m.resolution_m, rng)

    free_r, free_c = np.nonzero(classes == _CLASS_FREE)
    free_area_m2 = free_r.size * m.cell_area_m2
    for density, value in ((speckle_per_m2, _CLASS_OCC), (salt_per_m2, _CLASS_UNKNOWN)):
        count = min(free_r.size, round(density * free_area_m2))
        pick = rng.choice(free_r.size, size=count, replace=False)
        classes[free_r[pick], free_c[pick]] = value

    h, w = classes.shape
    theta = math.radians(tilt_deg)
    new_w = math.ceil(abs(w * math.cos(theta)) + abs(h * math.sin(theta)))
    new_h = math.ceil(abs(w * math.sin(theta)) + abs(h * math.cos(theta)))
    rot = cv2.getRotationMatrix2D((w / 2, h / 2), tilt_deg, 1.0)
    rot[0, 2] += (new_w - w) / 2
    rot[1, 2] += (new_h - h) / 2
    rotated = cv2.warpAffine(
        classes, rot, (new_w, new_h), flags=cv2.INTER_NEAREST, borderValue=_CLASS_UNKNOWN
    )
    grid = np.full(rotated.shape, UNKNOWN, dtype=np.int8)
    grid[rotated == _CLASS_FREE] = FREE
    grid[rotated == _CLASS_OCC] = OCCUPIED
    return OccupancyMap(grid=grid, resolution_m=m.resolution_m, origin=m.origin, mode="trinary")
