"""remove_noise and remove_leaks: synthetic maps with a known answer, real maps as smoke tests."""

from __future__ import annotations

import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from numpy.typing import NDArray

from mapkit.errors import UsageError
from mapkit.geometry import Pose2D
from mapkit.occupancy.denoise import remove_leaks, remove_noise
from mapkit.occupancy.occmap import FREE, OCCUPIED, UNKNOWN, OccupancyMap, load_map
from mapkit.occupancy.steps import to_trinary
from tests.conftest import cell_value, fill_world_rect, three_room_building

SHARED_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"

RES = 0.05
ORIGIN = Pose2D(-3.0, 0.5, 0.0)


# ----------------------------------------------------------------- helpers


def _blank(width_px: int = 320, height_px: int = 260, value: int = UNKNOWN, res: float = RES) -> OccupancyMap:
    return OccupancyMap(grid=np.full((height_px, width_px), value, np.int8), resolution_m=res, origin=ORIGIN)


def apartment(background: int = UNKNOWN) -> OccupancyMap:
    """The shared three-room building (tests/conftest.py) with ``background`` outside."""
    return three_room_building(background=background)


def _world_mask(m: OccupancyMap, x0: float, y0: float, x1: float, y1: float) -> NDArray[np.bool_]:
    mask = np.zeros(m.grid.shape, dtype=np.int8)
    fill_world_rect(m, mask, x0, y0, x1, y1, 1)
    return mask.astype(bool)


# ============================================================ remove_noise


def _room(res: float = RES) -> tuple[OccupancyMap, NDArray[np.int8]]:
    """A 6 x 5 m free room with 0.1 m walls inside a 7 x 6 m unknown map."""
    n = round(1 / res)
    m = _blank(round(7 * n), round(6 * n), res=res)
    g = m.grid.copy()
    g[n // 2 : -n // 2, n // 2 : -n // 2] = OCCUPIED
    w = max(1, round(0.1 / res))
    g[n // 2 + w : -n // 2 - w, n // 2 + w : -n // 2 - w] = FREE
    return m, g


def test_salt_single_cells_in_free_space_become_free() -> None:
    m, g = _room()
    g[40, 40] = UNKNOWN
    g[40, 60] = OCCUPIED  # a one-cell obstacle (a leg): kept by default
    g[60, 40:42] = UNKNOWN  # two cells: not salt, but a hole
    out, rep = remove_noise(m.with_grid(g), speck_area_m2=0.0, hole_area_m2=0.0)
    assert out.grid[40, 40] == FREE and out.grid[40, 60] == OCCUPIED
    assert (out.grid[60, 40:42] == UNKNOWN).all()
    assert rep.name == "denoise" and rep.details["salt_px"] == 1 and rep.pixels_changed == 1
    out, rep = remove_noise(m.with_grid(g), speck_area_m2=0.0, hole_area_m2=0.0, keep_free_specks=False)
    assert out.grid[40, 40] == FREE and out.grid[40, 60] == FREE
    assert rep.details["salt_px"] == 2 and rep.pixels_changed == 2


def test_salt_can_be_switched_off() -> None:
    m, g = _room()
    g[40, 40] = UNKNOWN
    out, rep = remove_noise(m.with_grid(g), speck_area_m2=0.0, hole_area_m2=0.0, salt=False)
    assert out.grid[40, 40] == UNKNOWN and rep.pixels_changed == 0


def test_specks_in_free_space_are_obstacles_and_stay_by_default() -> None:
    m, g = _room()
    g[50:52, 50:52] = OCCUPIED  # 0.01 m² speck in free space: a leg
    g[70, 70] = OCCUPIED  # one cell: a thin pole
    g[5:7, 5:7] = OCCUPIED  # outside the room, in unknown space: noise
    out, rep = remove_noise(m.with_grid(g), hole_area_m2=0.0)
    assert (out.grid[50:52, 50:52] == OCCUPIED).all() and out.grid[70, 70] == OCCUPIED
    assert (out.grid[5:7, 5:7] == UNKNOWN).all()
    assert rep.details["specks"] == 1 and rep.details["speck_px"] == 4 and rep.details["salt_px"] == 0


def test_specks_are_removed_but_walls_and_dotted_walls_stay() -> None:
    m, g = _room()
    g[50:52, 50:52] = OCCUPIED  # 0.01 m² speck in free space
    g[80:83, 50:53] = OCCUPIED  # 0.0225 m²: larger than the default 0.02 m²
    g[50:52, 8:10] = OCCUPIED  # small blob one cell from the west wall: part of the wall
    g[30, 100:200:2] = OCCUPIED  # a dotted wall: one-cell dots, one-cell gaps
    out, rep = remove_noise(m.with_grid(g), hole_area_m2=0.0, salt=False, keep_free_specks=False)
    assert (out.grid[50:52, 50:52] == FREE).all()
    assert (out.grid[80:83, 50:53] == OCCUPIED).all()
    assert (out.grid[50:52, 8:10] == OCCUPIED).all()
    assert (out.grid[30, 100:200:2] == OCCUPIED).all()
    assert (out.occupied_mask == (g == OCCUPIED) & ~_box(g.shape, 50, 52, 50, 52)).all()
    assert rep.details["specks"] == 1 and rep.details["speck_px"] == 4


def _box(shape: tuple[int, ...], r0: int, r1: int, c0: int, c1: int) -> NDArray[np.bool_]:
    b = np.zeros(shape, dtype=bool)
    b[r0:r1, c0:c1] = True
    return b


def test_speck_in_unknown_space_becomes_unknown() -> None:
    m, g = _room()
    g[5:7, 5:7] = OCCUPIED  # outside the room, in unknown space
    out, _ = remove_noise(m.with_grid(g), hole_area_m2=0.0)
    assert (out.grid[5:7, 5:7] == UNKNOWN).all()


def test_speck_area_is_in_square_metres_at_any_resolution() -> None:
    for res in (0.05, 0.025):
        m, g = _room(res)
        k = round(0.1 / res)  # a 0.1 x 0.1 m blob = 0.01 m²
        g[40 : 40 + k, 40 : 40 + k] = OCCUPIED
        g[90 : 90 + 2 * k, 40 : 40 + 2 * k] = OCCUPIED  # 0.04 m²
        out, _ = remove_noise(
            m.with_grid(g), speck_area_m2=0.02, hole_area_m2=0.0, salt=False, keep_free_specks=False
        )
        assert (out.grid[40 : 40 + k, 40 : 40 + k] == FREE).all(), res
        assert (out.grid[90 : 90 + 2 * k, 40 : 40 + 2 * k] == OCCUPIED).all(), res


def test_small_holes_fill_large_holes_and_pillars_stay() -> None:
    m, g = _room()
    g[40:45, 40:45] = UNKNOWN  # 0.0625 m² hole in free space
    g[40:50, 80:90] = UNKNOWN  # 0.25 m² hole
    g[70:78, 40:48] = OCCUPIED  # a pillar: wall ring with an unknown core (0.09 m²)
    g[71:77, 41:47] = UNKNOWN
    g[70:74, 70:74] = UNKNOWN  # shadow behind an obstacle: half free, half occupied
    g[70:74, 74:76] = OCCUPIED
    out, rep = remove_noise(m.with_grid(g), speck_area_m2=0.0, salt=False)
    assert (out.grid[40:45, 40:45] == FREE).all()
    assert (out.grid[40:50, 80:90] == UNKNOWN).all()
    assert (out.grid[71:77, 41:47] == UNKNOWN).all()
    assert (out.grid[70:78, 40:48][out.grid[70:78, 40:48] != UNKNOWN] == OCCUPIED).all()
    assert (out.grid[70:74, 70:74] == FREE).all() and (out.grid[70:74, 74:76] == OCCUPIED).all()
    assert rep.details["holes"] == 2 and rep.details["hole_px"] == 25 + 16


def test_unknown_touching_the_image_edge_is_not_a_hole() -> None:
    g = np.full((40, 40), FREE, np.int8)
    g[0:3, 10:13] = UNKNOWN
    m = OccupancyMap(grid=g, resolution_m=RES)
    out, _ = remove_noise(m, speck_area_m2=0.0, salt=False)
    assert (out.grid[0:3, 10:13] == UNKNOWN).all()


def test_small_free_islands_in_unknown_become_unknown() -> None:
    m, g = _room()
    g[3:7, 3:7] = FREE  # 0.04 m² island outside the room
    g[2:10, 120:135] = FREE  # 0.3 m²
    out, rep = remove_noise(m.with_grid(g))
    assert (out.grid[3:7, 3:7] == UNKNOWN).all()
    assert (out.grid[2:10, 120:135] == FREE).all()
    assert rep.details["islands"] == 1 and rep.details["island_px"] == 16


def test_remove_noise_keeps_the_frame_and_checks_its_input() -> None:
    m, g = _room()
    out, rep = remove_noise(m.with_grid(g))
    assert out.grid.shape == m.grid.shape and out.origin == m.origin and out.resolution_m == m.resolution_m
    assert rep.pixels_changed == 0
    with pytest.raises(UsageError, match="trinary"):
        remove_noise(m.with_grid(np.full(g.shape, 50, np.int8), mode="scale"))
    with pytest.raises(UsageError, match="speck_area_m2"):
        remove_noise(m, speck_area_m2=-1.0)


# ============================================================ remove_leaks


def test_leaks_fan_and_spike_become_unknown_rooms_stay() -> None:
    m = apartment()
    out, rep = remove_leaks(m)
    outside = ~_world_mask(m, 0, 2, 10, 11)
    assert not (out.free_mask & outside).any(), "fan or spike left outside the building"
    inside_free = m.free_mask & ~outside
    assert (out.free_mask[inside_free]).mean() > 0.995
    for x, y in [(2.5, 8.0), (7.5, 6.0), (2.5, 2.8), (2.4, 4.2), (2.4, 4.95), (2.4, 3.55), (5.0, 6.4)]:
        assert cell_value(out, x, y) == FREE, (x, y)
    assert (out.grid[m.occupied_mask] == OCCUPIED).all()
    assert rep.name == "leaks"
    assert rep.details["regions_kept"] == 1
    fan_and_spike = float(np.count_nonzero(m.free_mask & outside)) * m.cell_area_m2
    assert rep.details["area_removed_m2"] == pytest.approx(fan_and_spike, abs=0.1)
    assert rep.details["spikes_m2"] > 0 and rep.details["fans_m2"] > 4.0
    assert rep.details["background_m2"] == 0.0


def test_leaks_drop_the_walls_seen_only_through_a_leak() -> None:
    m = apartment()
    g = m.grid.copy()
    fill_world_rect(m, g, 12.4, 3.9, 12.5, 6.9, OCCUPIED)  # hits at the far end of the fan
    fill_world_rect(m, g, 12.6, 8.0, 12.7, 8.5, OCCUPIED)  # a wall piece never next to kept free space
    out, rep = remove_leaks(m.with_grid(g))
    assert not (out.occupied_mask & ~_world_mask(m, 0, 2, 10, 11)).any()
    assert (out.grid[m.occupied_mask] == OCCUPIED).all()  # the building's walls stay
    assert rep.details["stray_occupied_m2"] == pytest.approx((60 + 10) * 2 * RES * RES)


def test_leaks_after_the_door_is_closed_drop_the_fan_as_a_region() -> None:
    m = apartment()
    g = m.grid.copy()
    fill_world_rect(m, g, 9.9, 5.0, 10.0, 5.8, OCCUPIED)
    out, rep = remove_leaks(m.with_grid(g))
    assert not (out.free_mask & ~_world_mask(m, 0, 2, 10, 11)).any()
    assert rep.details["regions_removed"] >= 1 and rep.details["regions_m2"] > 4.0


def _two_rooms(second_room_m: float, walled: bool) -> OccupancyMap:
    """A 5 x 5 m room and a separate square room (walled or bounded by unknown) 2 m east."""
    m = _blank(260, 160)
    g = m.grid.copy()
    fill_world_rect(m, g, 0, 2, 5, 7, OCCUPIED)
    fill_world_rect(m, g, 0.1, 2.1, 4.9, 6.9, FREE)
    s = second_room_m
    if walled:
        fill_world_rect(m, g, 7, 2, 7.2 + s, 2.2 + s, OCCUPIED)
    fill_world_rect(m, g, 7.1, 2.1, 7.1 + s, 2.1 + s, FREE)
    return m.with_grid(g)


def test_leaks_keep_separate_walled_rooms_above_the_area_threshold() -> None:
    big = _two_rooms(2.5, walled=True)  # 6.25 m²
    out, rep = remove_leaks(big)
    assert cell_value(out, 8.0, 3.0) == FREE and rep.details["regions_kept"] == 2
    small = _two_rooms(1.5, walled=True)  # 2.25 m²
    assert cell_value(remove_leaks(small)[0], 8.0, 3.0) == UNKNOWN
    assert cell_value(remove_leaks(small, min_region_area_m2=2.0)[0], 8.0, 3.0) == FREE
    assert cell_value(remove_leaks(small, keep_regions=2)[0], 8.0, 3.0) == FREE
    open_blob = _two_rooms(2.5, walled=False)  # free space bounded by unknown
    assert cell_value(remove_leaks(open_blob)[0], 8.0, 3.0) == UNKNOWN
    out1, rep1 = remove_leaks(big, keep_regions=1)
    assert cell_value(out1, 8.0, 3.0) == UNKNOWN and cell_value(out1, 2.0, 4.0) == FREE
    assert rep1.details["regions_kept"] == 1 and rep1.details["regions_removed"] == 1


def test_leaks_background_read_as_free_becomes_unknown() -> None:
    # a map whose grey background map_server read as free: everything outside is free; the
    # background is found with 2 m discs, so it needs room around the building
    a = apartment(background=FREE)
    pad = 100
    m = OccupancyMap(
        grid=np.pad(a.grid, pad, constant_values=FREE),
        resolution_m=RES,
        origin=Pose2D(ORIGIN.x_m - pad * RES, ORIGIN.y_m - pad * RES, 0.0),
    )
    assert cell_value(m, 2.5, 8.0) == FREE and cell_value(m, 0.05, 8.0) == OCCUPIED
    out, rep = remove_leaks(m)
    assert rep.details["background_m2"] > 100
    for x, y in [(-2.5, 1.0), (12.5, 13.0), (-2.0, 8.0), (12.0, 1.0), (5.0, 13.2), (-7.0, 15.0)]:
        assert cell_value(out, x, y) == UNKNOWN, (x, y)
    for x, y in [(2.5, 8.0), (7.5, 6.0), (2.5, 2.8), (2.4, 4.2)]:
        assert cell_value(out, x, y) == FREE, (x, y)
    inside = _world_mask(m, 0, 2, 10, 11)
    assert out.free_mask[inside & m.free_mask].mean() > 0.99


def test_leaks_background_also_found_inside_a_rotation_canvas() -> None:
    # the same map after a rotation: a blank (unknown) canvas around the tilted image
    a = apartment(background=FREE)
    pad = 100
    g = np.pad(a.grid, pad, constant_values=FREE)
    h, w = g.shape
    canvas = np.zeros((h, w), np.uint8)
    box = cv2.boxPoints(((w / 2, h / 2), (w * 0.85, h * 0.85), 12.0))
    cv2.fillConvexPoly(canvas, np.round(box).astype(np.int32), 1)
    g[canvas == 0] = UNKNOWN
    origin = Pose2D(ORIGIN.x_m - pad * RES, ORIGIN.y_m - pad * RES, 0.0)
    m = OccupancyMap(grid=g, resolution_m=RES, origin=origin)
    out, rep = remove_leaks(m)
    assert rep.details["background_m2"] > 100
    for x, y in [(-2.5, 1.0), (12.5, 13.0), (-2.0, 8.0), (12.0, 1.0), (5.0, 13.2)]:
        assert cell_value(out, x, y) == UNKNOWN, (x, y)
    inside = _world_mask(m, 0, 2, 10, 11)
    assert out.free_mask[inside & m.free_mask].mean() > 0.99


def test_leaks_never_eat_a_map_without_walls() -> None:
    # free space bounded only by unknown (no wall evidence): only spikes and stray regions go
    m = _blank(200, 200)
    g = m.grid.copy()
    fill_world_rect(m, g, -2, 3, 4, 9, FREE)
    fill_world_rect(m, g, 4, 5.8, 6, 6.0, FREE)  # 0.2 m spike
    out, rep = remove_leaks(m.with_grid(g))
    assert cell_value(out, 1.0, 6.0) == FREE and cell_value(out, 5.5, 5.9) == UNKNOWN
    assert out.free_mask.sum() > 0.98 * (g == FREE).sum()
    assert rep.details["fans"] == 0


def test_leaks_check_their_input() -> None:
    m = apartment()
    with pytest.raises(UsageError, match="leak_width_m"):
        remove_leaks(m, leak_width_m=0.0)
    with pytest.raises(UsageError, match="keep_regions"):
        remove_leaks(m, keep_regions=0)
    with pytest.raises(UsageError, match="trinary"):
        remove_leaks(m.with_grid(m.grid, mode="raw"))
    _empty, rep = remove_leaks(_blank(50, 50))
    assert rep.pixels_changed == 0 and rep.details["regions_kept"] == 0


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 10_000), width=st.floats(0.2, 1.5))
def test_leaks_only_turn_cells_into_unknown(seed: int, width: float) -> None:
    rng = np.random.default_rng(seed)
    g = rng.choice(np.array([UNKNOWN, FREE, FREE, FREE, OCCUPIED], np.int8), size=(60, 70))
    g = cv2.medianBlur((g + 1).astype(np.uint8), 3).astype(np.int8) - 1  # blobs, not noise
    g[~np.isin(g, (UNKNOWN, FREE, OCCUPIED))] = FREE
    m = OccupancyMap(grid=g, resolution_m=0.05)
    out, rep = remove_leaks(m, leak_width_m=width)
    changed = out.grid != m.grid
    assert (out.grid[changed] == UNKNOWN).all()
    assert rep.pixels_changed == int(changed.sum())
    # an occupied cell only goes when no kept free cell is near it
    gone = changed & (m.grid == OCCUPIED)
    if gone.any() and out.free_mask.any():
        r, c = np.nonzero(out.free_mask)
        gr, gc = np.nonzero(gone)
        d = np.hypot(gr[:, None] - r[None, :], gc[:, None] - c[None, :]).min(axis=1)
        assert (d > width / 0.05 - 1e-6).all()
    out2, _ = remove_noise(out)
    assert out2.grid.shape == g.shape


# ============================================================ real maps


def _real(*parts: str) -> OccupancyMap:
    p = SHARED_DATA.joinpath(*parts)
    if not p.exists():
        pytest.skip(f"real data not present: {p} (../shared/data is absent in a user's clone)")
    return to_trinary(load_map(p))


def test_real_intel_leaks_outside_go_inside_stays() -> None:
    m = _real("intel", "intel_map.yaml")
    t0 = time.perf_counter()
    clean, _ = remove_noise(m)
    out, rep = remove_leaks(clean)
    assert time.perf_counter() - t0 < 10
    inside = np.zeros(m.grid.shape, dtype=bool)
    inside[150:745, 205:800] = True  # the building (rows, cols of the image)
    outside_before = np.count_nonzero(clean.free_mask & ~inside)
    assert outside_before > 5000  # the spikes through the windows
    assert np.count_nonzero(out.free_mask & ~inside) < 0.05 * outside_before
    assert np.count_nonzero(out.free_mask & inside) > 0.95 * np.count_nonzero(m.free_mask & inside)
    assert rep.details["regions_kept"] >= 1 and rep.details["area_removed_m2"] > 10


def test_real_hbrs_fans_outside_the_doors_go() -> None:
    m = _real("maps", "hbrs_brsu_c069", "map.yaml")
    clean, _ = remove_noise(m)
    out, _rep = remove_leaks(clean)
    east = np.zeros(m.grid.shape, dtype=bool)
    east[:, 285:] = True  # the two fans east of the building
    assert np.count_nonzero(clean.free_mask & east) > 8000
    assert np.count_nonzero(out.free_mask & east) < 200
    west = ~east
    assert np.count_nonzero(out.free_mask & west) > 0.95 * np.count_nonzero(m.free_mask & west)


def test_real_mac_background_read_as_free_goes() -> None:
    m = _real("maps", "olin_mac_2022", "mac_1st_floor_final.yaml")
    assert m.free_mask.mean() > 0.9  # free_thresh 0.25 reads the grey background as free
    out, rep = remove_leaks(m)
    assert rep.details["background_m2"] > 500
    assert out.free_mask.sum() < 0.35 * m.free_mask.sum()
    for rc in [(790, 339), (400, 250), (1200, 500)]:  # in the corridors
        assert out.grid[rc] == FREE, rc
    for rc in [(1650, 100), (50, 800), (10, 10)]:  # far outside
        assert out.grid[rc] == UNKNOWN, rc


def test_real_willow_without_walls_keeps_its_free_space() -> None:
    # willow's walls are grey (unknown in trinary): no fan detection, spikes only
    m = _real("maps", "turtlebot_willow", "willow-2010-02-18-0.10.yaml")
    out, rep = remove_leaks(m)
    assert rep.details["wall_evidence"] < 0.1 and rep.details["fans"] == 0
    assert out.free_mask.sum() > 0.9 * m.free_mask.sum()


def test_real_intel_keeps_the_legs_it_sees_from_free_space() -> None:
    """The Intel lab's chair and table legs are one-to-four-cell specks in free space; the
    localizer needs them, so the default keeps every one, and only the opt-out removes them."""
    m = _real("intel", "intel_map.yaml")
    kept, rep = remove_noise(m)
    removed, rep_off = remove_noise(m, keep_free_specks=False)
    legs = m.occupied_mask & removed.free_mask  # what the old rule turned into free space
    n_legs, _ = cv2.connectedComponents(legs.astype(np.uint8), connectivity=8)
    assert n_legs - 1 > 100  # 141 legs and poles
    assert kept.occupied_mask[legs].all()
    assert (
        rep_off.details["speck_px"] + rep_off.details["salt_px"]
        > rep.details["speck_px"] + rep.details["salt_px"]
    )
