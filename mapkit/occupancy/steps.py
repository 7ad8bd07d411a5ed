"""What every map-cleaning step returns besides the new map, and the common starting point."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from mapkit.occupancy.occmap import (
    DEFAULT_FREE_THRESH,
    DEFAULT_OCCUPIED_THRESH,
    FREE,
    OCCUPIED,
    UNKNOWN,
    OccupancyMap,
    classify_occupancy,
)

__all__ = ["StepReport", "Thresholds", "auto_thresholds", "changed_pixels", "reclassify", "to_trinary"]


@dataclass(frozen=True)
class StepReport:
    """One cleaning step: its name, how many pixels it changed and step-specific details.

    ``details`` holds plain JSON-able values (numbers, strings, lists, dicts).
    """

    name: str
    pixels_changed: int
    details: dict[str, Any] = field(default_factory=dict)

    def as_dict(self) -> dict[str, Any]:
        return {"name": self.name, "pixels_changed": int(self.pixels_changed), **self.details}


def changed_pixels(before: OccupancyMap, after: OccupancyMap) -> int:
    """Number of cells whose value differs (the grids must have the same shape)."""
    return int(np.count_nonzero(before.grid != after.grid))


def to_trinary(m: OccupancyMap) -> OccupancyMap:
    """The map as a trinary grid (-1 / 0 / 100) with map_saver's default thresholds.

    Cleaning works on the three classes only; in-between ``scale`` values become unknown,
    ``raw`` percentages are classified with the map's own thresholds.
    """
    grid = np.full(m.grid.shape, UNKNOWN, dtype=np.int8)
    grid[m.free_mask] = FREE
    grid[m.occupied_mask] = OCCUPIED
    return m.with_grid(
        grid, mode="trinary", occupied_thresh=DEFAULT_OCCUPIED_THRESH, free_thresh=DEFAULT_FREE_THRESH
    )


@dataclass(frozen=True)
class Thresholds:
    """Occupancy thresholds chosen for cleaning, and why."""

    occupied_thresh: float
    free_thresh: float
    reason: str

    def as_dict(self) -> dict[str, Any]:
        return {
            "occupied_thresh": self.occupied_thresh,
            "free_thresh": self.free_thresh,
            "reason": self.reason,
        }


#: A background grey is "unknown" when it covers at least this share of the image ...
_BACKGROUND_MIN_SHARE = 0.2
#: ... and its occupancy probability lies in this band (grey levels about 166..230).
_BACKGROUND_P_BAND = (0.098, 0.35)
#: Pixels this much more occupied than the background are wall evidence.
_WALL_MARGIN_P = 0.1


def auto_thresholds(m: OccupancyMap) -> Thresholds:
    """Thresholds that read the map's image as its author meant, for cleaning.

    SLAM maps show unknown space as one flat grey background (map_saver's 205, 204, 216...).
    Some YAML files set thresholds under which that background reads as *free* (Olin's maps:
    ``free_thresh: 0.25``; f1tenth's levine), and probabilistic maps draw walls in greys that
    ``occupied_thresh: 0.65`` reads as unknown (Willow Garage). When the image has such a
    background (the most common level, covering at least 20 % of the pixels, a mid grey), the
    background and anything darker is never free, and anything clearly darker than the
    background (by 0.1 in occupancy) is a wall. The YAML thresholds are kept otherwise, and
    always when the map carries no per-pixel occupancy (``occupancy_p``).
    """
    occ_t, free_t = m.occupied_thresh, m.free_thresh
    p = m.occupancy_p
    if p is None:
        return Thresholds(occ_t, free_t, "the map's own thresholds (no image levels to inspect)")
    finite = p[np.isfinite(p)]
    if finite.size == 0:
        return Thresholds(occ_t, free_t, "the map's own thresholds")
    levels, counts = np.unique(finite, return_counts=True)
    i = int(np.argmax(counts))
    p_bg = float(levels[i])
    share = counts[i] / p.size
    lo, hi = _BACKGROUND_P_BAND
    if share < _BACKGROUND_MIN_SHARE or not lo <= p_bg <= hi:
        return Thresholds(occ_t, free_t, "the map's own thresholds (no unknown-grey background found)")
    grey = round((1.0 - p_bg) * 255)
    # thresholds half a grey level away from the background, so no level sits on one
    new_free = min(free_t, p_bg - 0.5 / 255)
    new_occ = min(occ_t, p_bg + _WALL_MARGIN_P)
    if (new_free, new_occ) == (free_t, occ_t):
        return Thresholds(
            occ_t, free_t, f"the map's own thresholds (they read the grey {grey} background as unknown)"
        )
    return Thresholds(
        float(new_occ),
        float(new_free),
        f"auto: the grey {grey} background ({share:.0%} of the image) is unknown, darker greys are walls",
    )


def reclassify(m: OccupancyMap, thresholds: Thresholds) -> OccupancyMap:
    """The map's image read again with other thresholds (needs ``occupancy_p``), as a trinary map."""
    if m.occupancy_p is None:
        raise ValueError("reclassify needs the per-pixel occupancy of a map loaded from an image")
    grid = classify_occupancy(
        m.occupancy_p.astype(np.float64),
        None,
        mode="trinary",
        occupied_thresh=thresholds.occupied_thresh,
        free_thresh=thresholds.free_thresh,
    )
    grid[~np.isfinite(m.occupancy_p)] = UNKNOWN
    return m.with_grid(
        grid, mode="trinary", occupied_thresh=DEFAULT_OCCUPIED_THRESH, free_thresh=DEFAULT_FREE_THRESH
    )
