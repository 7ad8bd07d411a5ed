"""The whole `mapkit clean` pipeline: known truth from a degraded apartment, real maps, the frame link."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from mapkit.errors import UsageError
from mapkit.geometry import Pose2D, se2_compose
from mapkit.occupancy.clean import CleanOptions, clean_map, clean_map_file, load_segments, parse_segment
from mapkit.occupancy.degrade import slam_like
from mapkit.occupancy.deskew import measure_tilt, tilt_after_deskew
from mapkit.occupancy.generate import generate_apartment
from mapkit.occupancy.occmap import OccupancyMap, load_map, save_map
from mapkit.occupancy.steps import auto_thresholds, to_trinary
from tests.conftest import SHARED_DATA, shared_path

TILT_DEG = 6.0


@pytest.fixture(scope="module")
def truth() -> OccupancyMap:
    return generate_apartment(5, seed=3)


@pytest.fixture(scope="module")
def degraded(truth: OccupancyMap) -> OccupancyMap:
    return slam_like(truth, tilt_deg=TILT_DEG, window_fans=3, seed=1)


def test_recovers_the_known_tilt_and_links_frames(degraded: OccupancyMap) -> None:
    res = clean_map(degraded)
    assert res.deskew_deg == pytest.approx(TILT_DEG, abs=0.15)
    assert res.T_clean_source.yaw_rad == pytest.approx(-np.radians(TILT_DEG), abs=np.radians(0.15))
    assert res.cleaned.origin.yaw_rad == 0.0
    assert measure_tilt(res.cleaned).residual_deg < 0.5
    # the frame link: occupied cells of the source land on occupied cells of the cleaned map
    rows, cols = np.nonzero(degraded.occupied_mask)
    pts_src = degraded.cell_centers_world(rows, cols)
    pts_clean = res.T_clean_source.transform_points(pts_src)
    r, c = res.cleaned.world_to_cell(pts_clean)
    ok = res.cleaned.in_bounds(r, c)
    near = np.zeros(r.shape, dtype=bool)
    occ = res.cleaned.occupied_mask
    for dr in (-1, 0, 1):
        for dc in (-1, 0, 1):
            rr = np.clip(r + dr, 0, res.cleaned.height_px - 1)
            cc = np.clip(c + dc, 0, res.cleaned.width_px - 1)
            near |= ok & occ[rr, cc]
    assert near.mean() > 0.9  # specks removed by denoise are the rest


def test_removes_speckle_and_window_fans(truth: OccupancyMap, degraded: OccupancyMap) -> None:
    res = clean_map(degraded)
    # the degraded map has free fans outside the apartment; the cleaned map's free area is the
    # apartment's (within a few per cent: walls resampled twice)
    truth_free = truth.free_mask.sum() * truth.cell_area_m2
    degraded_free = degraded.free_mask.sum() * degraded.cell_area_m2
    cleaned_free = res.cleaned.free_mask.sum() * res.cleaned.cell_area_m2
    assert degraded_free > truth_free * 1.03
    assert cleaned_free == pytest.approx(truth_free, rel=0.04)
    names = [s.name for s in res.steps]
    # (no "thresholds" step: a map made in memory has no image levels to re-read)
    assert names == ["denoise", "deskew", "close_doorways", "leaks", "crop"]
    report = json.loads(json.dumps(res.report()))
    assert {"deskew_deg", "T_clean_source", "steps", "doors", "secondary_wall_deg"} <= set(report)
    assert all("pixels_changed" in s for s in report["steps"])


def test_every_step_can_be_switched_off(degraded: OccupancyMap) -> None:
    off = CleanOptions(
        thresholds="yaml", denoise=False, deskew=False, close_doorways=False, remove_leaks=False, crop=False
    )
    res = clean_map(degraded, off)
    assert res.steps == ()
    np.testing.assert_array_equal(res.cleaned.grid, to_trinary(degraded).grid)
    assert res.T_clean_source == Pose2D()


def test_cleaning_a_cleaned_map_chains_the_frame_link(tmp_path: Path, degraded: OccupancyMap) -> None:
    src = save_map(degraded, tmp_path / "slam.yaml")[0]
    first = clean_map_file(src, tmp_path / "c1.yaml")
    second = clean_map_file(first.yaml_path, tmp_path / "c2.yaml", options=CleanOptions(deskew_deg=2.0))
    meta = load_map(second.yaml_path).mapkit_meta
    assert meta["source"] == str(src.resolve())
    assert meta["parent"] == str(first.yaml_path.resolve())
    # T_c2_source = T_c2_c1 * T_c1_source, where T_c2_c1 removes the forced 2 deg
    chained = se2_compose(Pose2D(0, 0, -np.radians(2.0)).as_array(), first.result.T_clean_source.as_array())
    np.testing.assert_allclose(np.asarray(meta["T_clean_source"], dtype=np.float64), chained, atol=1e-9)
    np.testing.assert_allclose(second.result.T_clean_source.as_array(), chained, atol=1e-9)


def test_explicit_segments_and_parsing(tmp_path: Path) -> None:
    assert parse_segment("1, 2,3.5,-4") == (1.0, 2.0, 3.5, -4.0)
    with pytest.raises(UsageError, match="x1,y1,x2,y2"):
        parse_segment("1,2,3")
    f = tmp_path / "doors.yaml"
    f.write_text("doors:\n  - [0, 0, 1, 0]\n  - [1, 1, 1, 2]\n")
    assert load_segments(f) == [(0.0, 0.0, 1.0, 0.0), (1.0, 1.0, 1.0, 2.0)]
    f.write_text("- [0, 0, 1]\n")
    with pytest.raises(UsageError, match=r"\[x1, y1, x2, y2\]"):
        load_segments(f)


def test_explicit_door_is_drawn_where_the_source_frame_says(truth: OccupancyMap) -> None:
    # close the corridor's mouth with a segment across it, given in the source frame
    layout_free = truth.free_mask
    res_open = clean_map(truth, CleanOptions(close_doorways=False, remove_leaks=False, crop=False))
    rows = np.nonzero(layout_free)[0]
    y = float(truth.cell_centers_world(rows.max() // 2, 0)[1])
    seg = (0.0, y, truth.width_m, y)
    res = clean_map(
        truth, CleanOptions(close_segments_m=(seg,), close_doorways=False, remove_leaks=False, crop=False)
    )
    assert res.cleaned.occupied_mask.sum() > res_open.cleaned.occupied_mask.sum()
    assert len(res.doors) == 1 and res.doors[0].kind == "explicit"
    r, c = res.cleaned.world_to_cell(res.T_clean_source.transform_points([[truth.width_m / 2, y]]))
    assert res.cleaned.occupied_mask[r[0], c[0]]


def test_bad_options() -> None:
    with pytest.raises(UsageError, match="door_width_m"):
        CleanOptions(door_width_m=-1)
    with pytest.raises(UsageError, match="deskew angle"):
        CleanOptions(deskew_deg=60.0)
    with pytest.raises(UsageError, match="thresholds"):
        CleanOptions(thresholds=(0.2, 0.5))
    with pytest.raises(UsageError, match="thresholds"):
        CleanOptions(thresholds="magic")


# ------------------------------------------------------------------ real maps

REAL = sorted(
    str(p.relative_to(SHARED_DATA))
    for p in [*SHARED_DATA.glob("maps/*/*.yaml"), *SHARED_DATA.glob("intel/*.yaml")]
)
# Straight buildings: the independent Hough measure (measure_tilt) on the cleaned map reads
# < 0.5 deg. Elsewhere (small rooms, ragged walls) line fits on a freshly rotated raster are
# unreliable at the 1-deg level, so the deskew is checked on the source raster instead
# (tilt_after_deskew). ac109_2 is not rectilinear (walls at -14, +2 and +6 deg).
STRAIGHT = {
    "maps/f1tenth_levine/levine.yaml",
    "maps/olin_mac_2022/ac112_to_lot_a.yaml",
    "maps/olin_mac_2022/gauntlet.yaml",
    "maps/olin_mac_2022/mac_1st_floor_9_23.yaml",
    "maps/olin_mac_2022/mac_1st_floor_final.yaml",
    "maps/turtlebot_willow/willow-2010-02-18-0.10.yaml",
    "intel/intel_map.yaml",
}
IRREGULAR = {"maps/olin_ac109_2017/ac109_2.yaml"}


@pytest.mark.parametrize("rel", REAL)
def test_real_map_cleans_straight(rel: str) -> None:
    src = load_map(shared_path(rel))
    res = clean_map(src)
    free_m2 = res.cleaned.free_mask.sum() * res.cleaned.cell_area_m2
    assert free_m2 > 0.5  # ac109_3 is one 3 m² room; ac109_4 a partial scan of a room, mostly fans
    assert res.cleaned.origin.yaw_rad == 0.0
    assert res.source_as_read is not None
    family = tilt_after_deskew(res.source_as_read, res.deskew_deg)
    if rel in IRREGULAR:
        assert abs(family.offset_deg) < 1.0
    else:
        assert abs(family.offset_deg) < 0.5, family
    if rel in STRAIGHT:
        assert measure_tilt(res.cleaned).residual_deg < 0.5
    # never a half turn: the smallest rotation that aligns the walls
    assert abs(res.T_clean_source.yaw_rad) <= np.radians(45.0) + 1e-9


def test_racecar_basement_keeps_its_frame_link() -> None:
    src = load_map(shared_path("maps/racecar_basement/basement_fixed.map.yaml"))
    assert src.origin.yaw_rad == pytest.approx(3.14)
    res = clean_map(src)
    assert abs(res.T_clean_source.yaw_rad) < np.radians(2.0)
    rows, cols = np.nonzero(res.source_as_read.occupied_mask if res.source_as_read else src.occupied_mask)
    p = res.T_clean_source.transform_points(src.cell_centers_world(rows, cols))
    r, c = res.cleaned.world_to_cell(p)
    inside = res.cleaned.in_bounds(r, c)
    hit = (
        res.cleaned.occupied_mask[r[inside], c[inside]]
        | res.cleaned.occupied_mask[np.clip(r[inside] + 1, 0, res.cleaned.height_px - 1), c[inside]]
    )
    assert hit.mean() > 0.7


def test_olin_thresholds_read_grey_as_unknown() -> None:
    src = load_map(shared_path("maps/olin_mac_2022/mac_1st_floor_final.yaml"))
    assert src.free_mask.mean() > 0.95  # map_server's reading: the grey background is free
    t = auto_thresholds(src)
    assert t.free_thresh < 1 - 205 / 255 and "205" in t.reason
    res = clean_map(src)
    assert res.cleaned.free_mask.mean() < 0.6
    assert res.secondary_wall_deg is not None  # the second wing is reported, not pretended away
    kept = clean_map(src, CleanOptions(thresholds="yaml", remove_leaks=False, crop=False))
    assert kept.steps[0].name == "denoise"
