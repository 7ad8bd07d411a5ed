"""Shared test helpers: where the real data lives, and small maps made on the spot."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from mapkit.geometry import Pose2D
from mapkit.occupancy.occmap import FREE, OCCUPIED, UNKNOWN, OccupancyMap

SHARED_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


def shared_path(*parts: str) -> Path:
    """A path under ../shared/data; skips the test with a reason when it is absent."""
    p = SHARED_DATA.joinpath(*parts)
    if not p.exists():
        pytest.skip(f"real data not present: {p} (../shared/data is absent in a user's clone)")
    return p


def fill_world_rect(
    m: OccupancyMap, g: np.ndarray, x0: float, y0: float, x1: float, y1: float, v: int
) -> None:
    """Fill the world rectangle [x0, x1] x [y0, y1] (m, map frame, origin yaw 0) of grid ``g`` with ``v``."""
    uv = np.round(m.world_to_grid(np.array([[x0, y1], [x1, y0]]))).astype(int)
    (c0, r0), (c1, r1) = uv
    g[r0:r1, c0:c1] = v


def cell_value(m: OccupancyMap, x: float, y: float) -> int:
    """The grid value at map-frame point ``(x, y)``."""
    r, c = m.world_to_cell(np.array([x, y]))
    return int(m.grid[int(r), int(c)])


def three_room_building(*, background: int = UNKNOWN, exterior_door_m: float = 0.8) -> OccupancyMap:
    """Three rooms in a 10 x 9 m building (walls 0.1 m), 0.05 m/px, origin (-3, 0.5), for cleaning tests.

    Room A (north-west) and room B (east) share a 0.8 m doorway at x = 5.0, y 6.0..6.8;
    A reaches room C (south-west) through a 0.8 m wide, 1.5 m long corridor with thin walls
    (x 2.0..2.8); B has a door of ``exterior_door_m`` in its east wall (x = 9.95, from
    y = 5.0) with a leak fan outside (2.5 m long, widening to about 3 m); A has a 1.5 m
    window in its north wall (x 1.5..3.0) with a 0.3 m wide, 2 m long spike outside. Cells
    outside the building are ``background``.
    """
    import cv2

    m = OccupancyMap(
        grid=np.full((260, 320), background, np.int8), resolution_m=0.05, origin=Pose2D(-3.0, 0.5, 0.0)
    )
    g = m.grid.copy()
    fill_world_rect(m, g, 0, 2, 10, 11, OCCUPIED)
    fill_world_rect(m, g, 0.1, 5.0, 4.95, 10.9, FREE)  # room A
    fill_world_rect(m, g, 5.05, 2.1, 9.9, 10.9, FREE)  # room B
    fill_world_rect(m, g, 0.1, 2.1, 4.95, 3.5, FREE)  # room C
    fill_world_rect(m, g, 2.0, 3.5, 2.8, 5.0, FREE)  # corridor A-C
    fill_world_rect(m, g, 0.1, 3.6, 1.9, 4.9, UNKNOWN)  # unmapped space beside the corridor
    fill_world_rect(m, g, 2.9, 3.6, 4.95, 4.9, UNKNOWN)
    fill_world_rect(m, g, 4.95, 6.0, 5.05, 6.8, FREE)  # doorway A-B
    top = 5.0 + exterior_door_m
    fill_world_rect(m, g, 9.9, 5.0, 10.0, top, FREE)  # exterior door
    fill_world_rect(m, g, 1.5, 10.9, 3.0, 11.0, FREE)  # window
    fill_world_rect(m, g, 2.1, 11.0, 2.4, 13.0, FREE)  # spike
    fan = m.world_to_grid(np.array([[10.0, 5.0], [10.0, top], [12.5, top + 1.1], [12.5, 3.9]]))
    cv2.fillPoly(g, [np.round(fan - 0.5).astype(np.int32)], int(FREE))
    return m.with_grid(g)


def box_map(
    width_px: int = 40,
    height_px: int = 30,
    resolution_m: float = 0.1,
    origin: Pose2D | None = None,
) -> OccupancyMap:
    """A room: unknown outside, a one-cell wall ring, free inside."""
    grid = np.full((height_px, width_px), UNKNOWN, dtype=np.int8)
    grid[2:-2, 2:-2] = OCCUPIED
    grid[3:-3, 3:-3] = FREE
    return OccupancyMap(grid=grid, resolution_m=resolution_m, origin=origin or Pose2D())
