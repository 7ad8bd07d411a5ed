"""The section-4 apartment generator and the maps bundled with mapkit."""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from numpy.typing import NDArray

from mapkit.errors import OutputExistsError, UsageError
from mapkit.occupancy.generate import (
    BUNDLED,
    BUNDLED_SIZE_M,
    CORRIDOR_MIN_ROOMS,
    DOOR_MARGIN_M,
    MIN_ROOM_SIDE_M,
    ApartmentLayout,
    Rect,
    apartment_layout,
    bundled_map_path,
    generate_apartment,
    rasterize_layout,
    write_bundled_maps,
)
from mapkit.occupancy.occmap import FREE, OCCUPIED, OccupancyMap, load_map


def n_components(mask: NDArray[np.bool_]) -> int:
    """4-connected components of a mask (cv2 counts the background as label 0)."""
    n, _ = cv2.connectedComponents(mask.astype(np.uint8), connectivity=4)
    return int(n) - 1


def cells(m: OccupancyMap, r: Rect) -> tuple[slice, slice]:
    """Image (rows, cols) slices of a map-frame rectangle whose edges lie on cell edges."""
    res = m.resolution_m
    h = m.height_px
    return (
        slice(h - round(r.y1_m / res), h - round(r.y0_m / res)),
        slice(round(r.x0_m / res), round(r.x1_m / res)),
    )


def check_apartment(m: OccupancyMap, layout: ApartmentLayout, rooms: int, door_width_m: float) -> None:
    """Everything a generated apartment promises, for any arguments."""
    grid = m.grid
    assert set(np.unique(grid).tolist()) <= {FREE, OCCUPIED}
    # outer boundary closed: the whole outer wall ring is occupied
    t = round(layout.wall_thickness_m / m.resolution_m)
    assert t >= 1
    for ring in (grid[:t, :], grid[-t:, :], grid[:, :t], grid[:, -t:]):
        assert np.all(ring == OCCUPIED)
    free = m.free_mask
    assert n_components(free) == 1, "every room must be reachable from every other"
    assert len(layout.rooms) == rooms
    assert (layout.corridor is not None) == (rooms >= CORRIDOR_MIN_ROOMS)
    assert len(layout.doors) == len(layout.spaces) - 1  # a tree: no door more than needed
    # closing the doors leaves exactly one free component per space, equal to its floor
    closed = free.copy()
    for d in layout.doors:
        assert np.all(free[cells(m, d.opening)]), "a door opening must be free"
        closed[cells(m, d.opening)] = False
    assert n_components(closed) == len(layout.spaces)
    assert int(closed.sum()) == sum(round(s.floor.area_m2 / m.cell_area_m2) for s in layout.spaces)
    for s in layout.spaces:
        assert np.all(free[cells(m, s.floor)])
        if s.kind == "room":
            assert min(s.floor.width_m, s.floor.height_m) >= MIN_ROOM_SIDE_M - 1e-9
    margin_m = max(m.resolution_m, round(DOOR_MARGIN_M / m.resolution_m) * m.resolution_m) - 1e-9
    for d in layout.doors:
        assert d.width_m >= door_width_m - 1e-9
        o = d.opening
        assert max(o.width_m, o.height_m) >= door_width_m - 1e-9
        for i in d.spaces:  # the opening stays clear of both rooms' corners
            f = layout.spaces[i].floor
            if o.width_m > o.height_m:  # in a wall along x
                assert f.x0_m + margin_m <= o.x0_m and o.x1_m <= f.x1_m - margin_m
            else:
                assert f.y0_m + margin_m <= o.y0_m and o.y1_m <= f.y1_m - margin_m


# ====================================================================== shape


def test_default_apartment_is_240_by_320_px() -> None:
    m = generate_apartment()
    assert (m.width_px, m.height_px) == (240, 320)
    assert m.grid.shape == (320, 240)
    assert m.resolution_m == 0.05
    assert m.origin.as_array().tolist() == [0.0, 0.0, 0.0]
    assert m.mode == "trinary"
    assert m.mapkit_meta["generate"]["rooms"] == 5


def test_size_is_width_x_then_height_y() -> None:
    m = generate_apartment(4, size_m=(20.0, 10.0), resolution_m=0.1)
    assert (m.width_px, m.height_px) == (200, 100)
    assert m.width_m == pytest.approx(20.0)
    layout = apartment_layout(4, size_m=(20.0, 10.0), resolution_m=0.1)
    assert layout.corridor is not None
    # the corridor runs along the longer side, here x
    assert layout.corridor.floor.width_m > layout.corridor.floor.height_m


# ======================================================== the promised properties


@pytest.mark.parametrize("rooms", range(1, 12))
def test_every_room_count_that_fits_gives_a_valid_apartment(rooms: int) -> None:
    for seed in range(3):
        layout = apartment_layout(rooms, seed=seed)
        m = generate_apartment(rooms, seed=seed)
        assert np.array_equal(m.grid, rasterize_layout(layout).grid)
        check_apartment(m, layout, rooms, 0.9)


def test_same_seed_gives_identical_bytes_and_other_seeds_differ() -> None:
    a = generate_apartment(6, seed=42)
    b = generate_apartment(6, seed=42)
    assert a.grid.tobytes() == b.grid.tobytes()
    others = {generate_apartment(6, seed=s).grid.tobytes() for s in range(8)}
    assert len(others) == 8


def test_seed_sign_matters_and_numpy_integers_are_accepted() -> None:
    assert generate_apartment(5, seed=-3).grid.tobytes() != generate_apartment(5, seed=3).grid.tobytes()
    a = generate_apartment(np.int64(5), seed=np.int32(3))  # type: ignore[arg-type]
    assert a.grid.tobytes() == generate_apartment(5, seed=3).grid.tobytes()


def test_rooms_vary_slightly_in_size() -> None:
    layout = apartment_layout(7, seed=0)
    areas = sorted(r.floor.area_m2 for r in layout.rooms)
    assert len(set(areas)) > 1
    band = [r.floor.height_m for r in layout.rooms if r.floor.width_m < 8.0]  # rooms along the corridor
    assert max(band) / min(band) < 1.8  # slightly, not wildly


def test_a_robot_as_wide_as_a_door_reaches_every_room() -> None:
    for door_width_m in (0.8, 0.9, 1.2):
        m = generate_apartment(7, seed=1, door_width_m=door_width_m)
        k = math.ceil(door_width_m / m.resolution_m - 1e-9)
        # cells where a k x k cell robot fits; still one region if every door lets it pass
        fits = cv2.erode(m.free_mask.astype(np.uint8), np.ones((k, k), np.uint8), borderValue=0)
        assert n_components(fits.astype(bool)) == 1
        too_big = cv2.erode(m.free_mask.astype(np.uint8), np.ones((k + 2, k + 2), np.uint8), borderValue=0)
        assert n_components(too_big.astype(bool)) > 1  # ... and the doors are what limits it


def test_wall_thickness_in_metres() -> None:
    m = generate_apartment(2, seed=0, wall_thickness_m=0.3)
    assert np.all(m.grid[:6, :] == OCCUPIED)
    assert np.any(m.grid[6, :] == FREE)
    layout = apartment_layout(2, seed=0, wall_thickness_m=0.3)
    (door,) = layout.doors
    assert min(door.opening.width_m, door.opening.height_m) == pytest.approx(0.3)


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    rooms=st.integers(1, 9),
    seed=st.integers(-(2**40), 2**40),
    width_m=st.floats(5.0, 25.0),
    height_m=st.floats(5.0, 25.0),
    resolution_m=st.sampled_from([0.025, 0.05, 0.1]),
    wall_thickness_m=st.floats(0.05, 0.3),
    door_width_m=st.floats(0.6, 1.2),
)
def test_any_arguments_give_a_valid_apartment_or_a_usage_error(
    rooms: int,
    seed: int,
    width_m: float,
    height_m: float,
    resolution_m: float,
    wall_thickness_m: float,
    door_width_m: float,
) -> None:
    kw = dict(
        size_m=(width_m, height_m),
        seed=seed,
        resolution_m=resolution_m,
        wall_thickness_m=wall_thickness_m,
        door_width_m=door_width_m,
    )
    try:
        layout = apartment_layout(rooms, **kw)  # type: ignore[arg-type]
    except UsageError as err:
        assert "\n" not in str(err)
        return
    m = generate_apartment(rooms, **kw)  # type: ignore[arg-type]
    assert (m.width_px, m.height_px) == (round(width_m / resolution_m), round(height_m / resolution_m))
    check_apartment(m, layout, rooms, door_width_m)


# ================================================================ bad arguments


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"rooms": 0}, r"rooms must be a whole number >= 1, got 0"),
        ({"rooms": -3}, r"rooms must be a whole number >= 1"),
        ({"rooms": 2.5}, r"rooms must be a whole number"),
        ({"rooms": True}, r"rooms must be a whole number"),
        ({"rooms": 1000}, r"rooms must be at most 40"),
        ({"rooms": 30}, r"too many rooms: 30 do not fit a 12 x 16 m apartment .*at most 11 do"),
        (
            {"rooms": 4, "size_m": (5.0, 5.0)},
            r"too many rooms: 4 do not fit a 5 x 5 m apartment .*at most 1 does",
        ),
        ({"size_m": (0.0, 16.0)}, r"size_m must be two numbers > 0"),
        ({"size_m": (12.0, -1.0)}, r"size_m must be two numbers > 0"),
        ({"size_m": (12.0,)}, r"size_m must be two numbers > 0"),
        ({"size_m": (math.inf, 16.0)}, r"size_m must be two numbers > 0"),
        ({"rooms": 1, "size_m": (1.5, 1.5)}, r"1.5 x 1.5 m apartment .* is too small"),
        ({"resolution_m": 0.0}, r"resolution_m must be a number > 0, got 0.0"),
        ({"resolution_m": -0.05}, r"resolution_m must be a number > 0"),
        ({"resolution_m": math.nan}, r"resolution_m must be a number > 0"),
        ({"resolution_m": 1e-4}, r"would be 120000 x 160000 px; use a coarser resolution"),
        ({"wall_thickness_m": 0.0}, r"wall_thickness_m must be a number > 0"),
        ({"door_width_m": 0.0}, r"door_width_m must be a number > 0"),
        ({"rooms": 2, "door_width_m": 13.0}, r"door_width_m=13 m does not fit a 12 x 16 m apartment"),
        (
            {"rooms": 3, "door_width_m": 5.0},
            r"3 do not fit a 12 x 16 m apartment with 5 m doors, at most 1 does",
        ),
        ({"seed": 1.5}, r"seed must be a whole number, got 1.5"),
        ({"seed": "0"}, r"seed must be a whole number"),
    ],
)
def test_bad_arguments_raise_one_clear_usage_error(kwargs: dict[str, object], match: str) -> None:
    rooms = kwargs.pop("rooms", 5)
    with pytest.raises(UsageError, match=match) as info:
        generate_apartment(rooms, **kwargs)  # type: ignore[arg-type]
    assert "\n" not in str(info.value)


def test_one_room_needs_no_door_room_for_a_wide_door() -> None:
    m = generate_apartment(1, size_m=(3.0, 3.0), door_width_m=5.0)
    assert n_components(m.free_mask) == 1
    assert apartment_layout(1, size_m=(3.0, 3.0)).doors == ()


# ================================================================ bundled maps


@pytest.mark.parametrize("name", sorted(BUNDLED))
def test_bundled_map_is_what_the_generator_makes(name: str, tmp_path: Path) -> None:
    rooms, seed = BUNDLED[name]
    path = bundled_map_path(name)
    assert path.name == f"{name}.yaml"
    on_disk = load_map(path)
    fresh = generate_apartment(rooms, size_m=BUNDLED_SIZE_M, seed=seed)
    assert on_disk.grid.tobytes() == fresh.grid.tobytes()
    assert on_disk.resolution_m == fresh.resolution_m
    assert on_disk.origin == fresh.origin
    assert dict(on_disk.mapkit_meta) == dict(fresh.mapkit_meta)
    # byte for byte: the image file in maps/ is the one the generator writes
    write_bundled_maps(tmp_path)
    assert (tmp_path / f"{name}.pgm").read_bytes() == path.with_suffix(".pgm").read_bytes()


def test_bundled_maps_have_the_documented_rooms() -> None:
    assert BUNDLED["apartment"][0] >= 4  # several rooms and a corridor
    assert BUNDLED["apartment_3rooms"][0] == 3
    assert BUNDLED["apartment_7rooms"][0] == 7
    for name, (rooms, seed) in BUNDLED.items():
        m = load_map(bundled_map_path(name))
        assert (m.width_px, m.height_px) == (240, 320)
        check_apartment(m, apartment_layout(rooms, size_m=BUNDLED_SIZE_M, seed=seed), rooms, 0.9)


def test_default_bundled_map_is_the_apartment() -> None:
    assert bundled_map_path() == bundled_map_path("apartment")


def test_unknown_bundled_map_lists_the_names() -> None:
    with pytest.raises(UsageError, match=r"no bundled map named 'office'; available: apartment, "):
        bundled_map_path("office")


def test_write_bundled_maps_refuses_to_overwrite(tmp_path: Path) -> None:
    write_bundled_maps(tmp_path)
    with pytest.raises(OutputExistsError):
        write_bundled_maps(tmp_path)
    assert len(write_bundled_maps(tmp_path, force=True)) == len(BUNDLED)
