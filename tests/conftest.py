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
