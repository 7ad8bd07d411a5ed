"""Shared test helpers: where the real data lives, and small maps made on the spot."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from mapkit.geometry import Pose2D
from mapkit.occmap import FREE, OCCUPIED, UNKNOWN, OccupancyMap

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
