"""close_segments and close_doorways: synthetic apartments with known doors, real maps as smoke tests."""

from __future__ import annotations

import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from numpy.typing import NDArray

from mapkit.errors import UsageError
from mapkit.geometry import Pose2D
from mapkit.occupancy.denoise import remove_leaks, remove_noise
from mapkit.occupancy.doors import Door, close_doorways, close_segments
from mapkit.occupancy.occmap import FREE, OCCUPIED, UNKNOWN, OccupancyMap, load_map
from mapkit.occupancy.steps import to_trinary
from tests.conftest import cell_value, fill_world_rect, three_room_building

SHARED_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"

RES = 0.05
ORIGIN = Pose2D(-3.0, 0.5, 0.0)


# ----------------------------------------------------------------- helpers


def _blank(
    width_px: int = 320, height_px: int = 260, value: int = UNKNOWN, origin: Pose2D = ORIGIN
) -> OccupancyMap:
    return OccupancyMap(grid=np.full((height_px, width_px), value, np.int8), resolution_m=RES, origin=origin)


def apartment(*, exterior_door_m: float = 0.8) -> OccupancyMap:
    """The shared three-room building (tests/conftest.py) with an exterior door this wide."""
    return three_room_building(exterior_door_m=exterior_door_m)


def _ends(d: Door) -> NDArray[np.float64]:
    """The door's end points sorted, ``(2, 2)``."""
    p = np.array([[d.x1_m, d.y1_m], [d.x2_m, d.y2_m]])
    return p[np.lexsort((p[:, 0], p[:, 1]))]


# ============================================================ close_segments


def test_close_segments_draws_where_the_world_coordinates_say() -> None:
    m = _blank(200, 160, FREE, origin=Pose2D(1.5, -2.0, 0.4))
    seg = (3.0, 0.0, 6.5, 2.2)
    out, rep, doors = close_segments(m, [seg])
    t = np.linspace(0.0, 1.0, 200)[:, None]
    pts = (1 - t) * np.array(seg[:2]) + t * np.array(seg[2:])
    rows, cols = out.world_to_cell(pts)
    assert (out.grid[rows, cols] == OCCUPIED).all()
    # nothing drawn more than one cell away from the segment
    occ_r, occ_c = np.nonzero(out.occupied_mask)
    centres = out.cell_centers_world(occ_r, occ_c)
    a, b = np.array(seg[:2]), np.array(seg[2:])
    d = b - a
    s = np.clip(((centres - a) @ d) / (d @ d), 0, 1)
    dist = np.linalg.norm(centres - (a + s[:, None] * d), axis=1)
    assert dist.max() < 1.5 * RES * np.sqrt(2)
    # one-cell lines are 4-connected: no diagonal step a ray could slip through
    n, _ = cv2.connectedComponents(out.occupied_mask.astype(np.uint8), connectivity=4)
    assert n == 2
    assert rep.name == "close_explicit" and rep.details == {"segments": 1, "thickness_px": 1}
    assert rep.pixels_changed == int(out.occupied_mask.sum())
    (d,) = doors
    assert (d.x1_m, d.y1_m, d.x2_m, d.y2_m, d.kind) == (3.0, 0.0, 6.5, 2.2, "explicit")
    assert d.width_m == pytest.approx(np.hypot(3.5, 2.2))
    assert d.as_dict() == {
        "x1_m": 3.0,
        "y1_m": 0.0,
        "x2_m": 6.5,
        "y2_m": 2.2,
        "width_m": round(d.width_m, 4),
        "kind": "explicit",
    }


def test_close_segments_thickness_is_in_metres() -> None:
    m = _blank(100, 100, FREE, origin=Pose2D())
    out, rep, _ = close_segments(m, [(1.0, 2.5, 4.0, 2.5)], thickness_m=0.25)
    assert rep.details["thickness_px"] == 5
    for y, expected in [(2.5, OCCUPIED), (2.41, OCCUPIED), (2.59, OCCUPIED), (2.7, FREE), (2.3, FREE)]:
        assert cell_value(out, 2.5, y) == expected, y
    assert cell_value(out, 0.8, 2.5) == FREE


def test_close_segments_checks_its_input() -> None:
    m = _blank(100, 100, FREE, origin=Pose2D())
    with pytest.raises(UsageError, match="outside the map"):
        close_segments(m, [(20.0, 20.0, 21.0, 21.0)])
    with pytest.raises(UsageError, match="4 finite numbers"):
        close_segments(m, [(1.0, 2.0, 3.0)])  # type: ignore[list-item]
    with pytest.raises(UsageError, match="4 finite numbers"):
        close_segments(m, [(1.0, 2.0, float("nan"), 3.0)])
    with pytest.raises(UsageError, match="thickness_m"):
        close_segments(m, [(1.0, 1.0, 2.0, 2.0)], thickness_m=0.0)
    with pytest.raises(UsageError, match="trinary"):
        close_segments(m.with_grid(m.grid, mode="scale"), [(1.0, 1.0, 2.0, 2.0)])
    _out, rep, doors = close_segments(m, [])
    assert rep.pixels_changed == 0 and doors == []


# ============================================================ close_doorways


def test_exterior_doorway_is_closed_and_reported_in_world_coordinates() -> None:
    m = apartment()
    out, rep, doors = close_doorways(m)
    assert rep.name == "close_doorways"
    assert rep.details["doors"] == 1 and rep.details["exterior"] == 1 and rep.details["interior"] == 0
    (d,) = doors
    assert d.kind == "auto"
    assert d.width_m == pytest.approx(0.8, abs=RES)
    np.testing.assert_allclose(_ends(d), [[9.95, 5.0], [9.95, 5.8]], atol=RES)
    for y in np.arange(5.025, 5.8, RES):
        assert cell_value(out, 9.925, y) == OCCUPIED and cell_value(out, 9.975, y) == OCCUPIED, y
    # everything else is as it was: the doorway between rooms, the corridor, the 1.5 m window
    changed = out.grid != m.grid
    assert rep.pixels_changed == int(changed.sum()) == 2 * 16
    for x, y in [(5.0, 6.4), (2.4, 4.95), (2.4, 3.55), (2.4, 4.2), (2.25, 10.95), (1.6, 10.95)]:
        assert cell_value(out, x, y) == FREE, (x, y)


def test_interior_doorways_are_closed_on_request_but_corridors_stay_open() -> None:
    m = apartment()
    out, rep, doors = close_doorways(m, interior=True)
    assert rep.details["doors"] == 2 and rep.details["interior"] == 1
    inner = [d for d in doors if abs(d.x1_m - 5.0) < 0.2]
    assert len(inner) == 1
    np.testing.assert_allclose(_ends(inner[0]), [[5.0, 6.0], [5.0, 6.8]], atol=RES)
    assert cell_value(out, 5.0, 6.4) == OCCUPIED
    # the 0.8 m corridor is narrower than a door but is not one: its mouths stay open
    for x, y in [(2.4, 4.95), (2.4, 3.55), (2.1, 4.2), (2.7, 4.2)]:
        assert cell_value(out, x, y) == FREE, (x, y)
    n, _ = cv2.connectedComponents((out.grid == FREE).astype(np.uint8), connectivity=4)
    assert n - 1 == 3  # rooms A+C (with the corridor and the spike), room B, the fan


def test_gaps_wider_than_a_door_stay_open() -> None:
    m = apartment(exterior_door_m=1.5)
    _out, rep, doors = close_doorways(m)
    assert doors == [] and rep.pixels_changed == 0
    _, _, doors_wide = close_doorways(m, door_width_m=1.6)  # now the 1.5 m window closes too
    assert sorted(round(d.width_m, 2) for d in doors_wide) == [1.5, 1.5]


def test_cracks_are_closed_but_not_listed_as_doors() -> None:
    m = apartment()
    g = m.grid.copy()
    fill_world_rect(m, g, 0.0, 8.0, 0.1, 8.05, FREE)  # a one-cell crack in A's west wall
    out, rep, doors = close_doorways(m.with_grid(g))
    assert cell_value(out, 0.05, 8.025) == OCCUPIED
    assert rep.details["cracks"] == 1 and len(doors) == 1


def test_a_wall_stub_next_to_a_corridor_is_not_a_door() -> None:
    # two parallel walls 0.8 m apart (a corridor along x) and a cross wall with a gap of the
    # corridor's width where the corridor meets it: not to be closed
    m = _blank(200, 120, origin=Pose2D())
    g = m.grid.copy()
    fill_world_rect(m, g, 0.5, 1.0, 9.5, 5.0, OCCUPIED)
    fill_world_rect(m, g, 0.6, 1.1, 4.0, 4.9, FREE)  # room west
    fill_world_rect(m, g, 4.0, 2.6, 8.0, 3.4, FREE)  # corridor 0.8 m wide, 4 m long
    fill_world_rect(m, g, 8.0, 1.1, 9.4, 4.9, FREE)  # room east
    for interior in (False, True):
        _out, rep, doors = close_doorways(m.with_grid(g), interior=interior)
        assert doors == [] and rep.pixels_changed == 0, interior


def test_close_doorways_checks_its_input() -> None:
    m = apartment()
    with pytest.raises(UsageError, match="door_width_m"):
        close_doorways(m, door_width_m=-1.0)
    with pytest.raises(UsageError, match="trinary"):
        close_doorways(m.with_grid(m.grid, mode="raw"))
    _out, rep, doors = close_doorways(_blank(50, 50))
    assert doors == [] and rep.pixels_changed == 0


def test_closing_the_door_makes_the_fan_a_region_that_leaks_drop() -> None:
    m = apartment()
    closed, _, _ = close_doorways(m)
    out, _rep = remove_leaks(closed)
    outside = np.ones(m.grid.shape, dtype=bool)
    fill_world_rect(m, outside.view(np.int8), 0, 2, 10, 11, 0)
    assert not (out.free_mask & outside).any()
    assert cell_value(out, 7.5, 6.0) == FREE and cell_value(out, 2.5, 8.0) == FREE


# ============================================================ real maps


def _real(*parts: str) -> OccupancyMap:
    p = SHARED_DATA.joinpath(*parts)
    if not p.exists():
        pytest.skip(f"real data not present: {p} (../shared/data is absent in a user's clone)")
    return to_trinary(load_map(p))


@pytest.mark.parametrize(
    ("parts", "min_doors"),
    [
        (("maps", "hbrs_brsu_c069", "map.yaml"), 2),
        (("intel", "intel_map.yaml"), 10),
        (("maps", "racecar_basement", "basement_fixed.map.yaml"), 10),
    ],
)
def test_real_maps_close_exterior_gaps_only(parts: tuple[str, ...], min_doors: int) -> None:
    m, _ = remove_noise(_real(*parts))
    t0 = time.perf_counter()
    out, rep, doors = close_doorways(m)
    assert time.perf_counter() - t0 < 5
    assert len(doors) >= min_doors
    assert all(d.kind == "auto" and 0.25 - 1e-9 <= d.width_m <= 1.0 + 1e-9 for d in doors)
    changed = out.grid != m.grid
    assert (out.grid[changed] == OCCUPIED).all()
    # closing is a thin line per doorway: ~1 % of the free cells (HBRS: 11 doors, 1.01 %, one of
    # them between a kept speck (a post) and the wall of an exterior opening)
    assert changed.sum() < 0.015 * m.free_mask.sum()
    assert rep.details["interior"] == 0


def test_real_hbrs_doors_cut_off_the_fans() -> None:
    m, _ = remove_noise(_real("maps", "hbrs_brsu_c069", "map.yaml"))
    closed, _, doors = close_doorways(m)
    # both fans leave through doors in the east wall, near x = -1.9 m
    east_doors = [d for d in doors if d.x1_m > -2.5 and abs(d.x1_m - d.x2_m) < 1e-9]
    assert len(east_doors) >= 2
    out, _rep = remove_leaks(closed)
    east = np.zeros(m.grid.shape, dtype=bool)
    east[:, 285:] = True
    assert np.count_nonzero(out.free_mask & east) < 200
    assert np.count_nonzero(out.free_mask & ~east) > 0.95 * np.count_nonzero(m.free_mask & ~east)
