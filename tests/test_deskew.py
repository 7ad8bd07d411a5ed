"""Wall angles (two independent methods), deskew and its frame link, thicken, crop.

Synthetic maps are drawn here with known wall angles; the real maps in ../shared/data are
used when present (the tests skip otherwise, as in a user's fresh clone).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pytest
from numpy.typing import NDArray

from mapkit.errors import UsageError
from mapkit.geometry import Pose2D
from mapkit.occupancy.deskew import (
    TiltMeasurement,
    WallAngles,
    crop_to_content,
    deskew,
    estimate_wall_angles,
    measure_tilt,
    thicken_walls,
    walls_from_occupied,
)
from mapkit.occupancy.occmap import FREE, OCCUPIED, UNKNOWN, OccupancyMap, load_map
from mapkit.occupancy.steps import StepReport, to_trinary

SHARED_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


def fold(angle_deg: float) -> float:
    """Angle modulo 90 degrees in [-45, 45)."""
    return (angle_deg + 45.0) % 90.0 - 45.0


# ================================================================ synthetic maps

SHIFT = 8  # OpenCV fixed-point bits: wall ends are drawn at sub-pixel positions


def floor_plan(
    angle_deg: float,
    *,
    yaw_rad: float = 0.0,
    size_px: int = 400,
    resolution_m: float = 0.05,
    thickness_px: int = 1,
    line_type: int = cv2.LINE_4,
) -> OccupancyMap:
    """A 13 x 10 m building whose walls run at ``angle_deg`` in the MAP frame.

    Free inside, unknown outside, walls ``thickness_px`` thick: the outline, a long inner
    wall with a doorway and a cross wall. The origin is ``[1.0, -2.0, yaw_rad]``, so the
    walls run at ``angle_deg - yaw`` in the image (grid frame, y up).
    """
    a = math.radians(angle_deg) - yaw_rad
    c, s = math.cos(a), math.sin(a)
    center = size_px / 2.0

    def to_image(p: tuple[float, float]) -> NDArray[np.float64]:
        # building frame (x right, y up, px) -> rotated by a in the grid frame -> image (v down)
        x, y = p
        return np.array([center + c * x - s * y, center - (s * x + c * y)])

    def fixed(p: tuple[float, float]) -> tuple[int, int]:
        q = np.round(to_image(p) * (1 << SHIFT)).astype(int)
        return int(q[0]), int(q[1])

    grid = np.full((size_px, size_px), UNKNOWN, np.int8)
    outline = [(-130.0, -100.0), (130.0, -100.0), (130.0, 100.0), (-130.0, 100.0)]
    poly = np.array([fixed(p) for p in outline], dtype=np.int32)
    cv2.fillPoly(grid, [poly], FREE, shift=SHIFT)
    walls = [(outline[i], outline[(i + 1) % 4]) for i in range(4)]
    walls += [((-130.0, 0.0), (-15.0, 0.0)), ((15.0, 0.0), (130.0, 0.0)), ((0.0, -100.0), (0.0, 100.0))]
    for p, q in walls:
        cv2.line(grid, fixed(p), fixed(q), OCCUPIED, thickness_px, line_type, shift=SHIFT)
    return OccupancyMap(grid=grid, resolution_m=resolution_m, origin=Pose2D(1.0, -2.0, yaw_rad))


def closed_room(angle_deg: float, *, yaw_rad: float = 0.0) -> OccupancyMap:
    """A rotated room whose 1-px wall ring is 4-connected: no 8-connected path leaves it."""
    a = math.radians(angle_deg) - yaw_rad
    rot = np.array([[math.cos(a), math.sin(a)], [-math.sin(a), math.cos(a)]])  # image rows down
    corners = np.array([[-70.0, -50.0], [70.0, -50.0], [70.0, 50.0], [-70.0, 50.0]]) @ rot.T + 100.0
    filled = np.zeros((200, 200), np.uint8)
    cv2.fillPoly(filled, [np.round(corners * (1 << SHIFT)).astype(np.int32)], 1, shift=SHIFT)
    # the cells of the room with a neighbour outside it (8-neighbourhood) form a 4-connected ring
    inner = cv2.erode(filled, np.ones((3, 3), np.uint8), borderType=cv2.BORDER_CONSTANT, borderValue=0)
    grid = np.full(filled.shape, UNKNOWN, np.int8)
    grid[filled.astype(bool)] = OCCUPIED
    grid[inner.astype(bool)] = FREE
    return OccupancyMap(grid=grid, resolution_m=0.05, origin=Pose2D(-3.0, 4.0, yaw_rad))


def two_wings(angle_a_deg: float, angle_b_deg: float) -> OccupancyMap:
    """Two separate rectangular wings whose walls run at the two angles (map frame)."""
    left = floor_plan(angle_a_deg, size_px=360)
    right = floor_plan(angle_b_deg, size_px=360)
    grid = np.concatenate([left.grid, right.grid[:, 20:]], axis=1)
    return OccupancyMap(grid=grid, resolution_m=0.05)


def leaks_out(m: OccupancyMap) -> bool:
    """Whether the free cell at the room's centre reaches the image edge through non-occupied
    cells with 8-connectivity (what a ray can do slipping between diagonal wall cells)."""
    _, labels = cv2.connectedComponents((~m.occupied_mask).astype(np.uint8), connectivity=8)
    rows, cols = np.nonzero(m.free_mask)
    inside = labels[int(np.median(rows)), int(np.median(cols))]
    edge = np.concatenate([labels[0], labels[-1], labels[:, 0], labels[:, -1]])
    return bool((edge == inside).any())


def landing(
    source: OccupancyMap, cleaned: OccupancyMap, T_clean_source: Pose2D, cells: NDArray[np.bool_]
) -> tuple[NDArray[np.intp], NDArray[np.intp]]:
    """Cleaned ``(rows, cols)`` under the centres of the source ``cells``, via the frame link."""
    rows, cols = np.nonzero(cells)
    p_clean = T_clean_source.transform_points(source.cell_centers_world(rows, cols))
    r, c = cleaned.world_to_cell(p_clean)
    assert cleaned.in_bounds(r, c).all(), "source content fell outside the cleaned grid"
    return r, c


def occupied_within_a_cell(m: OccupancyMap) -> NDArray[np.bool_]:
    return np.asarray(cv2.dilate(m.occupied_mask.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool))


# ================================================================ the helper itself


def test_floor_plan_draws_walls_counter_clockwise_in_the_map_frame() -> None:
    # The sign check does not trust the helper: take the long bottom wall's cells, fit a line
    # to their map-frame centres (grid_to_world, the one conversion) and read its angle.
    m = floor_plan(7.3, yaw_rad=0.4, thickness_px=1)
    rows, cols = np.nonzero(m.occupied_mask)
    xy = m.cell_centers_world(rows, cols)
    # the outline's "bottom" wall: the occupied cells furthest along the building's -y
    a = math.radians(7.3)
    normal = np.array([-math.sin(a), math.cos(a)])
    h = xy @ normal
    bottom = xy[h < h.min() + 0.1]
    vx, vy, _, _ = cv2.fitLine(bottom.astype(np.float32), cv2.DIST_L2, 0, 0.01, 0.01).ravel()
    assert fold(math.degrees(math.atan2(vy, vx))) == pytest.approx(7.3, abs=0.1)


# ================================================================ method A


@pytest.mark.parametrize("angle_deg", [7.3, -7.3, 2.4, 30.0, 40.0, -23.0])
@pytest.mark.parametrize("yaw_rad", [0.0, 0.4])
@pytest.mark.parametrize(("thickness_px", "line_type"), [(1, cv2.LINE_4), (1, cv2.LINE_8), (3, cv2.LINE_8)])
def test_estimate_recovers_a_known_angle(
    angle_deg: float, yaw_rad: float, thickness_px: int, line_type: int
) -> None:
    m = floor_plan(angle_deg, yaw_rad=yaw_rad, thickness_px=thickness_px, line_type=line_type)
    a = estimate_wall_angles(m)
    assert abs(fold(a.dominant_deg - angle_deg)) < 0.1
    assert -45.0 <= a.dominant_deg < 45.0
    assert a.secondary_deg is None
    assert a.dominant_share > 0.5


def test_estimate_sign_follows_the_map_frame() -> None:
    # counter-clockwise walls (+7.3 deg, y up) are +7.3, not -7.3 (the image's v axis points down)
    assert estimate_wall_angles(floor_plan(7.3)).dominant_deg == pytest.approx(7.3, abs=0.1)
    assert estimate_wall_angles(floor_plan(-7.3)).dominant_deg == pytest.approx(-7.3, abs=0.1)


def test_estimate_includes_the_origin_yaw() -> None:
    # the same picture under two origin yaws: the map-frame angle moves with the yaw
    m = floor_plan(10.0)
    turned = m.with_grid(m.grid, origin=Pose2D(0.0, 0.0, math.radians(3.0)))
    assert estimate_wall_angles(turned).dominant_deg == pytest.approx(13.0, abs=0.1)
    upside_down = m.with_grid(m.grid, origin=Pose2D(0.0, 0.0, 3.14))
    expected = fold(10.0 + math.degrees(3.14))
    assert estimate_wall_angles(upside_down).dominant_deg == pytest.approx(expected, abs=0.1)


def test_estimate_reports_a_second_wing() -> None:
    a = estimate_wall_angles(two_wings(5.0, 20.0))
    assert {round(a.dominant_deg), round(a.secondary_deg or 0.0)} == {5, 20}
    assert a.secondary_share > 0.2
    assert a.dominant_share >= a.secondary_share


def test_estimate_without_walls() -> None:
    empty = OccupancyMap(grid=np.full((50, 60), UNKNOWN, np.int8), resolution_m=0.05)
    assert estimate_wall_angles(empty) == WallAngles(0.0, None, 0.0, 0.0)


def test_walls_from_free_border_when_occupied_cells_are_only_specks() -> None:
    # a free building in unknown space with no wall cells at all: the border is the wall
    m = floor_plan(12.0)
    bare = m.with_grid(np.where(m.grid == OCCUPIED, UNKNOWN, m.grid).astype(np.int8))
    assert walls_from_occupied(m)
    assert not walls_from_occupied(bare)
    assert estimate_wall_angles(bare).dominant_deg == pytest.approx(12.0, abs=0.1)
    assert measure_tilt(bare).offset_deg == pytest.approx(12.0, abs=0.2)


# ================================================================ method B


@pytest.mark.parametrize("angle_deg", [7.3, -7.3, 23.0])
@pytest.mark.parametrize("yaw_rad", [0.0, 0.4])
def test_measure_tilt_of_a_known_angle(angle_deg: float, yaw_rad: float) -> None:
    t = measure_tilt(floor_plan(angle_deg, yaw_rad=yaw_rad))
    assert t.n_segments >= 7  # 4 outer walls, 2 inner halves, 1 cross wall
    assert t.offset_deg == pytest.approx(angle_deg, abs=0.1)
    assert t.residual_deg == pytest.approx(abs(angle_deg), abs=0.1)
    assert t.max_long_wall_deg >= t.residual_deg
    assert t.family_share == 1.0
    assert len(t.segments_deg) == t.n_segments == len(t.segments_length_m)
    assert all(abs(fold(d - angle_deg)) < 0.3 for d in t.segments_deg)


def test_measure_tilt_min_length() -> None:
    m = floor_plan(5.0)  # walls of 5 to 13 m
    assert measure_tilt(m, min_length_m=20.0).n_segments == 0
    assert math.isnan(measure_tilt(m, min_length_m=20.0).residual_deg)
    assert all(length >= 4.0 for length in measure_tilt(m, min_length_m=4.0).segments_length_m)
    with pytest.raises(UsageError, match="min_length_m"):
        measure_tilt(m, min_length_m=0.0)


# ================================================================ deskew


@pytest.mark.parametrize("angle_deg", [7.3, -23.0, 40.0])
@pytest.mark.parametrize("yaw_rad", [0.0, 0.4, 3.14])
def test_deskew_aligns_the_walls(angle_deg: float, yaw_rad: float) -> None:
    m = floor_plan(angle_deg, yaw_rad=yaw_rad)
    cleaned, T, rep = deskew(m)
    assert cleaned.origin.yaw_rad == 0.0
    assert T.x_m == 0.0 and T.y_m == 0.0
    # the smallest rotation that aligns the walls modulo 90 degrees, whatever the origin yaw
    assert math.degrees(T.yaw_rad) == pytest.approx(-angle_deg, abs=0.1)
    assert rep.details["deskew_deg"] == pytest.approx(-math.degrees(T.yaw_rad))
    after = measure_tilt(cleaned)
    assert abs(after.offset_deg) < 0.1
    assert after.residual_deg < 0.1
    assert abs(estimate_wall_angles(cleaned).dominant_deg) < 0.1


@pytest.mark.parametrize(
    ("angle_deg", "yaw_rad"), [(7.3, 0.0), (7.3, 0.4), (-23.0, 3.14), (0.0, 3.14), (30.0, -1.2)]
)
def test_frame_link_carries_source_cells_onto_cleaned_cells(angle_deg: float, yaw_rad: float) -> None:
    m = floor_plan(angle_deg, yaw_rad=yaw_rad, thickness_px=1)
    cleaned, T, _ = deskew(m)
    r, c = landing(m, cleaned, T, m.occupied_mask)
    assert occupied_within_a_cell(cleaned)[r, c].all()
    assert cleaned.occupied_mask[r, c].mean() > 0.99
    r, c = landing(m, cleaned, T, m.free_mask)
    assert cleaned.free_mask[r, c].mean() > 0.98
    # and back: every cleaned occupied cell lies within a cell of a source occupied cell
    rows, cols = np.nonzero(cleaned.occupied_mask)
    p_source = T.inverse().transform_points(cleaned.cell_centers_world(rows, cols))
    sr, sc = m.world_to_cell(p_source)
    assert occupied_within_a_cell(m)[sr, sc].all()


def test_upside_down_source_is_drawn_upright() -> None:
    # origin yaw 3.14 (basement_fixed): the picture is upside down in the map frame
    m = floor_plan(1.0, yaw_rad=3.14)
    cleaned, T, rep = deskew(m)
    assert abs(math.degrees(T.yaw_rad)) < 2.0  # the small residual, not 180 degrees
    assert rep.details["image_rotation_deg"] == pytest.approx(180.0, abs=2.0)
    # the building's inner doorway wall runs left-right; the cross wall is in the middle, and
    # what was at the top of the source picture is at the bottom of the cleaned one
    top_row_src = np.flatnonzero(m.occupied_mask.any(axis=1))[0]
    top_cells = np.zeros(m.grid.shape, bool)
    top_cells[top_row_src] = m.occupied_mask[top_row_src]
    r, _ = landing(m, cleaned, T, top_cells)
    assert r.mean() > 0.5 * cleaned.height_px


@pytest.mark.parametrize("angle_deg", [0.0, 5.0, 22.5, 31.0, 44.9, 45.0])
@pytest.mark.parametrize("removed_deg", [None, 13.0, -44.3])
def test_thin_walls_stay_closed(angle_deg: float, removed_deg: float | None) -> None:
    room = closed_room(angle_deg)
    assert not leaks_out(room)
    cleaned, _, _ = deskew(room, removed_deg)
    assert not leaks_out(cleaned)


def test_identity_when_nothing_to_rotate() -> None:
    m = floor_plan(0.0)
    cleaned, T, rep = deskew(m)
    assert (T.x_m, T.y_m, T.yaw_rad) == (0.0, 0.0, 0.0)
    assert np.array_equal(cleaned.grid, m.grid)
    assert cleaned.origin == m.origin
    assert rep == StepReport(
        "deskew",
        0,
        {
            "deskew_deg": 0.0,
            "secondary_wall_deg": None,
            "dominant_share": rep.details["dominant_share"],
            "image_rotation_deg": 0.0,
            "resampled_cells": 0,
        },
    )
    cleaned, T, rep = deskew(m, 0.0)
    assert (T.x_m, T.y_m, T.yaw_rad) == (0.0, 0.0, 0.0)
    assert np.array_equal(cleaned.grid, m.grid) and rep.pixels_changed == 0


def test_quarter_turn_is_lossless() -> None:
    # a source whose origin yaw is exactly 90 degrees and walls on its image axes
    m = floor_plan(0.0).with_grid(floor_plan(0.0).grid, origin=Pose2D(2.0, 3.0, math.pi / 2))
    cleaned, T, rep = deskew(m)
    assert T.yaw_rad == 0.0
    assert np.array_equal(cleaned.grid, np.rot90(m.grid))
    assert rep.pixels_changed == 0
    r, c = landing(m, cleaned, T, m.occupied_mask)
    assert cleaned.occupied_mask[r, c].all()


def test_forced_angle_is_taken_modulo_90() -> None:
    m = floor_plan(23.0)
    a, T_a, _ = deskew(m, 23.0)
    b, T_b, rep = deskew(m, 113.0)
    assert T_a == T_b and np.array_equal(a.grid, b.grid)
    assert rep.details["dominant_share"] is None and rep.details["secondary_wall_deg"] is None
    with pytest.raises(UsageError, match="finite"):
        deskew(m, math.nan)


def test_deskew_report_counts_resampled_class_changes() -> None:
    m = floor_plan(7.3, thickness_px=1)
    cleaned, _, rep = deskew(m)
    assert rep.name == "deskew"
    assert rep.details["resampled_cells"] == cleaned.width_px * cleaned.height_px
    # 1-px walls come out about 1.5 px thick: the changes are around the walls, a minority
    assert 0 < rep.pixels_changed < 2 * np.count_nonzero(m.occupied_mask)
    assert rep.as_dict()["deskew_deg"] == pytest.approx(7.3, abs=0.1)


def test_deskew_reports_the_second_wing_in_the_clean_frame() -> None:
    _, _, rep = deskew(two_wings(5.0, 20.0))
    dominant = rep.details["deskew_deg"]
    other = 20.0 if round(dominant) == 5 else 5.0
    assert rep.details["secondary_wall_deg"] == pytest.approx(fold(other - dominant), abs=0.2)


def test_deskew_output_covers_the_known_cells_only() -> None:
    m = floor_plan(30.0, size_px=500)  # building 260 x 200 px in a 500 px image
    cleaned, _, _ = deskew(m)
    assert cleaned.width_px <= 260 + 6 and cleaned.height_px <= 200 + 6
    assert cleaned.mode == "trinary" and set(np.unique(cleaned.grid)) <= {UNKNOWN, FREE, OCCUPIED}


# ================================================================ thicken, crop


def test_thicken_grows_walls_by_the_thickness_on_each_side() -> None:
    grid = np.zeros((40, 40), np.int8)
    grid[20, 5:35] = OCCUPIED
    m = OccupancyMap(grid=grid, resolution_m=0.05)
    thick, rep = thicken_walls(m, 0.1)  # 2 cells each side
    assert rep.name == "thicken" and rep.details["radius_px"] == 2
    assert thick.occupied_mask[:, 20].sum() == 5
    assert thick.occupied_mask[18:23, 5:35].all()
    assert rep.pixels_changed == np.count_nonzero(thick.occupied_mask) - 30
    same, rep0 = thicken_walls(m, 0.0)
    assert same is m and rep0.pixels_changed == 0
    with pytest.raises(UsageError, match="thickness_m"):
        thicken_walls(m, -0.1)


@pytest.mark.parametrize("yaw_rad", [0.0, 0.4, 3.14])
def test_crop_keeps_world_positions(yaw_rad: float) -> None:
    grid = np.full((60, 80), UNKNOWN, np.int8)
    grid[20:30, 10:50] = FREE
    grid[19, 10:50] = OCCUPIED
    m = OccupancyMap(grid=grid, resolution_m=0.05, origin=Pose2D(1.5, -2.0, yaw_rad))
    cropped, rep = crop_to_content(m, margin_m=0.1)  # 2 cells
    top, bottom, left, right = rep.details["cropped_px"]
    assert (top, bottom, left, right) == (17, 60 - 32, 8, 80 - 52)
    assert cropped.grid.shape == (32 - 17, 52 - 8)
    assert rep.pixels_changed == 60 * 80 - cropped.grid.size
    assert cropped.origin.yaw_rad == yaw_rad
    rows, cols = np.nonzero(np.ones(cropped.grid.shape, bool))
    np.testing.assert_allclose(
        cropped.cell_centers_world(rows, cols), m.cell_centers_world(rows + top, cols + left), atol=1e-9
    )
    assert np.array_equal(cropped.grid, m.grid[top : 60 - bottom, left : 80 - right])


def test_crop_margin_is_clamped_and_empty_maps_stay() -> None:
    grid = np.full((30, 30), UNKNOWN, np.int8)
    grid[0:5, 25:30] = FREE
    m = OccupancyMap(grid=grid, resolution_m=0.1)
    cropped, rep = crop_to_content(m, margin_m=1.0)
    assert rep.details["cropped_px"] == [0, 30 - 15, 15, 0]
    assert cropped.grid.shape == (15, 15)
    empty = OccupancyMap(grid=np.full((10, 10), UNKNOWN, np.int8), resolution_m=0.1)
    same, rep = crop_to_content(empty)
    assert same is empty and rep.details["cropped_px"] == [0, 0, 0, 0]
    with pytest.raises(UsageError, match="margin_m"):
        crop_to_content(m, margin_m=-1.0)


# ================================================================ real maps

REAL_MAPS = [
    "maps/turtlebot_willow/willow-2010-02-18-0.10.yaml",
    "intel/intel_map.yaml",
    "maps/racecar_basement/basement_fixed.map.yaml",
    "maps/olin_mac_2022/mac_1st_floor_final.yaml",
    "maps/olin_mac_2022/mac_1st_floor_9_23.yaml",
    "maps/olin_mac_2022/ac112_to_lot_a.yaml",
    "maps/olin_mac_2022/gauntlet.yaml",
    "maps/hbrs_brsu_c069/map.yaml",
    "maps/f1tenth_levine/levine.yaml",
    "maps/olin_ac109_2017/ac109_1.yaml",
    "maps/olin_ac109_2017/ac109_2.yaml",
    "maps/olin_ac109_2017/ac109_3.yaml",
    "maps/olin_ac109_2017/ac109_4.yaml",
]

#: Maps whose walls no single rotation can bring within 0.5 deg (median, method B).
IRREGULAR = {
    # ragged walls that wander by +-2 deg along a room (method B's long walls after deskew
    # run from -1.9 to +2.3 deg, see the lines it fits): the median stays above 1 deg
    "maps/hbrs_brsu_c069/map.yaml": 1.5,
}
NOT_RECTILINEAR = {
    "maps/olin_ac109_2017/ac109_2.yaml": (
        "not rectilinear: a distorted room with walls at -14, +2 and +6 deg; method A's "
        "strongest direction (-14 deg) is not the one of method B's longest walls (+6.6 deg)"
    ),
}


@dataclass(frozen=True)
class RealResult:
    source: OccupancyMap
    angles: WallAngles
    before: TiltMeasurement
    cleaned: OccupancyMap
    T_clean_source: Pose2D
    report: StepReport
    after: TiltMeasurement


def _shared_map(rel: str) -> Path:
    if not SHARED_DATA.is_dir():
        pytest.skip("../shared/data not present")
    path = SHARED_DATA / rel
    if not path.exists():
        pytest.skip(f"../shared/data/{rel} not present")
    return path


@functools.cache
def _real(rel: str) -> RealResult:
    m = to_trinary(load_map(_shared_map(rel)))
    cleaned, T, rep = deskew(m)
    return RealResult(m, estimate_wall_angles(m), measure_tilt(m), cleaned, T, rep, measure_tilt(cleaned))


def real(rel: str) -> RealResult:
    _shared_map(rel)  # skip before touching the cache
    return _real(rel)


@pytest.mark.parametrize(
    "rel",
    [
        pytest.param(r, marks=pytest.mark.xfail(reason=NOT_RECTILINEAR[r], strict=True))
        if r in NOT_RECTILINEAR
        else r
        for r in REAL_MAPS
    ],
)
def test_real_map_walls_on_the_axes_after_deskew(rel: str) -> None:
    r = real(rel)
    assert r.after.n_segments > 0
    assert r.after.residual_deg < IRREGULAR.get(rel, 0.5)
    assert abs(r.after.offset_deg) < 0.3  # method B's view of method A's error
    assert r.cleaned.origin.yaw_rad == 0.0


@pytest.mark.parametrize("rel", REAL_MAPS)
def test_real_map_frame_link(rel: str) -> None:
    r = real(rel)
    rows, cols = landing(r.source, r.cleaned, r.T_clean_source, r.source.occupied_mask)
    assert occupied_within_a_cell(r.cleaned)[rows, cols].all()
    assert r.cleaned.occupied_mask[rows, cols].mean() > 0.99
    assert abs(math.degrees(r.T_clean_source.yaw_rad)) <= 45.0


def test_willow_is_23_degrees_off() -> None:
    r = real("maps/turtlebot_willow/willow-2010-02-18-0.10.yaml")
    assert not walls_from_occupied(r.source)  # walls are the free/unknown border there
    assert abs(r.before.offset_deg) == pytest.approx(23.0, abs=1.0)
    assert abs(fold(r.angles.dominant_deg - r.before.offset_deg)) < 1.0
    assert abs(r.angles.dominant_deg) == pytest.approx(23.0, abs=1.0)


def test_intel_is_2_4_degrees_off() -> None:
    r = real("intel/intel_map.yaml")
    assert r.angles.dominant_deg == pytest.approx(2.4, abs=0.3)
    assert abs(fold(r.angles.dominant_deg - r.before.offset_deg)) < 0.3


@pytest.mark.parametrize(
    "rel",
    [
        "maps/olin_mac_2022/mac_1st_floor_final.yaml",
        "maps/olin_mac_2022/mac_1st_floor_9_23.yaml",
        "maps/olin_mac_2022/ac112_to_lot_a.yaml",
    ],
)
def test_olin_second_wing_is_reported(rel: str) -> None:
    r = real(rel)
    sec = r.angles.secondary_deg
    assert sec is not None
    assert abs(fold(sec - r.angles.dominant_deg)) >= 5.0
    assert r.report.details["secondary_wall_deg"] == pytest.approx(fold(sec - r.angles.dominant_deg))
    # method B sees long walls along both directions
    dev = np.array(r.before.segments_deg)
    length = np.array(r.before.segments_length_m)
    for direction in (r.angles.dominant_deg, sec):
        along = np.abs((dev - direction + 45.0) % 90.0 - 45.0) < 1.5
        assert length[along].sum() > 0.1 * length.sum()


def test_basement_upside_down_origin() -> None:
    r = real("maps/racecar_basement/basement_fixed.map.yaml")
    assert r.source.origin.yaw_rad == pytest.approx(3.14)
    assert abs(math.degrees(r.T_clean_source.yaw_rad)) < 1.0  # the small residual, not 180
    assert r.report.details["image_rotation_deg"] == pytest.approx(180.0, abs=1.0)
    assert r.cleaned.origin.yaw_rad == 0.0
