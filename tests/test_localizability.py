"""mapkit localizability: a corridor without features is flagged, a room with them is not;
twin rooms are ambiguous; the picture, the JSON and the comparison with a recording."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from mapkit.cli import main
from mapkit.errors import UsageError
from mapkit.formats import read_tum, tum_text
from mapkit.geometry import Pose2D
from mapkit.localize.calibrate import CalibrationOptions
from mapkit.localize.localizability import (
    Localizability,
    LocalizabilityOptions,
    compare_with_errors,
    localizability,
    localizability_at,
    predicted_for_scans,
    scan_auc,
    worst_regions,
    wrong_scans,
)
from mapkit.localize.setup import prepare_localizer
from mapkit.occupancy.occmap import FREE, OCCUPIED, UNKNOWN, OccupancyMap, save_map
from mapkit.scans.effects import SensorEffects
from mapkit.scans.scanner import scanner_preset
from tests.conftest import fill_world_rect
from tests.test_proposer import twin_rooms

RES = 0.05
SCANNER = scanner_preset("lds-01")  # 360 beams, 3.5 m: a corridor longer than that looks the same all along


def room_and_corridor() -> OccupancyMap:
    """A 4 x 4 m room with a box and a pillar, and a featureless 1.2 m x 14 m corridor off it."""
    m = OccupancyMap(grid=np.full((round(5.0 / RES), round(19.0 / RES)), UNKNOWN, np.int8), resolution_m=RES,
                     origin=Pose2D())  # fmt: skip
    g = m.grid.copy()
    fill_world_rect(m, g, 0.2, 0.2, 4.4, 4.4, OCCUPIED)
    fill_world_rect(m, g, 0.3, 0.3, 4.3, 4.3, FREE)
    fill_world_rect(m, g, 1.0, 1.0, 1.6, 1.4, OCCUPIED)  # a box
    fill_world_rect(m, g, 3.0, 3.2, 3.2, 3.4, OCCUPIED)  # a pillar
    fill_world_rect(m, g, 4.2, 1.6, 18.8, 3.0, OCCUPIED)  # the corridor's walls
    fill_world_rect(m, g, 4.2, 1.7, 18.7, 2.9, FREE)
    return m.with_grid(g)


def _calibrated(m: OccupancyMap) -> tuple[Any, Any]:
    return prepare_localizer(
        m, SCANNER, surface="boundary", calibration_options=CalibrationOptions(n_scans=40)
    )


def _run(m: OccupancyMap, step: float = 0.6) -> Localizability:
    loc, _ = _calibrated(m)
    opts = LocalizabilityOptions(step_m=step, headings=4, effects=SensorEffects(noise_sigma_m=0.01))
    return localizability(loc, opts)


@pytest.fixture(scope="module")
def corridor() -> Localizability:
    return _run(room_and_corridor())


def test_the_featureless_corridor_is_flagged_and_the_room_is_not(corridor: Localizability) -> None:
    xy = corridor.positions_xy_m
    room = xy[:, 0] < 4.2
    far = xy[:, 0] > 9.0  # deep in the corridor: more than the scanner's 3.5 m from both ends
    assert room.sum() >= 10 and far.sum() >= 5
    wrong, amb = corridor.figures["wrong"], corridor.figures["ambiguous"]
    assert wrong[room].mean() < 0.15
    assert np.maximum(wrong, amb)[far].mean() > 0.6
    assert np.median(corridor.figures["error_m"][far]) > 10 * np.median(corridor.figures["error_m"][room])
    regions = worst_regions(corridor)
    assert regions and regions[0].x_min_m > 4.0  # the worst region is in the corridor
    assert "90 % wrong" in regions[0].describe() or regions[0].wrong > 0.5
    assert regions[0].x_max_m > 12.0  # to within the scanner range of the corridor's far end


def test_twin_rooms_are_ambiguous_everywhere() -> None:
    res = _run(twin_rooms(), step=0.8)
    assert res.figures["ambiguous"].mean() > 0.7
    assert res.summary()["ambiguous"] > 0.7


def test_the_prediction_correlates_with_errors_where_the_errors_follow_it(corridor: Localizability) -> None:
    rng = np.random.default_rng(0)
    xy = np.repeat(corridor.positions_xy_m, 4, axis=0) + rng.uniform(
        -0.1, 0.1, (corridor.positions_xy_m.shape[0] * 4, 2)
    )
    err = np.repeat(corridor.figures["error_m"], 4) * rng.uniform(0.8, 1.25, xy.shape[0])
    out = compare_with_errors(corridor, xy, err)
    assert out["cells"] >= 10 and out["error_pearson_log"] > 0.9
    # the ceiling an exact prediction would reach with these few scans per cell
    assert 0.0 < out["wrong_pearson_if_prediction_exact"] <= 1.0
    shuffled = compare_with_errors(corridor, xy, rng.permutation(err))
    assert shuffled["error_pearson_log"] < 0.5
    assert compare_with_errors(corridor, xy[:2], err[:2])["cells"] < 3  # too few: said, not computed


def test_the_command_writes_the_picture_and_the_json(tmp_path: Path) -> None:
    yaml_path = save_map(room_and_corridor(), tmp_path / "map.yaml")[0]
    out = tmp_path / "loc"
    args = ["localizability", str(yaml_path), "--scanner", "lds-01", "--step", "1.0", "--headings", "2",
            "--calibration-scans", "20", "--threads", "1", "--quiet", "-o", str(out)]  # fmt: skip
    assert main(args) == 0
    doc = json.loads((out / "localizability.json").read_text())
    assert doc["summary"]["positions"] == len(doc["positions"]) > 5 and doc["summary"]["headings"] == 2
    assert {"error_m", "wrong", "ambiguous", "confident_wrong"} <= set(doc["positions"][0])
    assert (out / "localizability.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert main(args) == 2  # exists: refused without --force
    bad = tmp_path / "nope.csv"
    assert (
        main([*args[:-1], str(tmp_path / "b"), "--errors", str(bad)]) == 2 and not (tmp_path / "b").exists()
    )
    assert main([*args[:-1], str(tmp_path / "c"), "--method", "net"]) == 2 and not (tmp_path / "c").exists()
    with pytest.raises(SystemExit) as info:  # argparse refuses the value, exit 2
        main([*args[:-1], str(tmp_path / "d"), "--step", "0"])
    assert info.value.code == 2 and not (tmp_path / "d").exists()


def test_at_given_poses_the_corridor_is_flagged_and_the_room_is_not() -> None:
    m = room_and_corridor()
    loc, _ = prepare_localizer(
        m, SCANNER, surface="boundary", calibration_options=CalibrationOptions(n_scans=40)
    )
    route = np.array([[2.0, 2.5, 0.0], [3.0, 1.5, 1.0], [11.0, 2.3, 0.0], [12.0, 2.3, math.pi]])
    res = localizability_at(loc, route, repeats=3, effects=SensorEffects(noise_sigma_m=0.01), region_m=1.0)
    assert res.at_poses and res.poses.shape == (4, 3, 3)
    np.testing.assert_allclose(res.positions_xy_m, route[:, :2])
    np.testing.assert_allclose(res.poses[:, 1], route)  # every repeat at its pose, its heading
    wrong, amb = res.figures["wrong"], res.figures["ambiguous"]
    assert wrong[:2].max() == 0.0  # the room
    assert np.maximum(wrong, amb)[2:].min() >= 2 / 3  # deep in the featureless corridor
    assert res.summary()["repeats"] == 3 and "headings" not in res.summary()
    with pytest.raises(UsageError, match="repeats"):
        localizability_at(loc, route, repeats=0)
    with pytest.raises(UsageError, match="poses"):
        localizability_at(loc, route[:, :2])


def test_scan_auc_ranks_real_misses_against_real_successes() -> None:
    wrong = np.array([False, False, True, True])
    assert scan_auc(np.array([0.0, 0.1, 0.5, 0.9]), wrong) == 1.0
    assert scan_auc(np.array([0.9, 0.5, 0.1, 0.0]), wrong) == 0.0
    assert scan_auc(np.zeros(4), wrong) == 0.5  # a prediction that says nothing
    assert scan_auc(np.zeros(4), np.zeros(4, bool)) is None  # no miss to find
    np.testing.assert_array_equal(
        wrong_scans(np.array([0.1, 0.3, np.nan, 0.1]), np.array([1.0, 1.0, 1.0, -7.0])),
        [False, True, True, True],
    )


def test_a_prediction_at_the_scans_poses_is_compared_scan_for_scan(corridor: Localizability) -> None:
    m = room_and_corridor()
    loc, _ = prepare_localizer(
        m, SCANNER, surface="boundary", calibration_options=CalibrationOptions(n_scans=40)
    )
    rng = np.random.default_rng(1)
    xy = np.concatenate(
        [rng.uniform([0.6, 0.6], [4.0, 4.0], (30, 2)), rng.uniform([5.0, 2.1], [18.0, 2.5], (30, 2))]
    )
    gt = np.concatenate([xy, rng.uniform(-math.pi, math.pi, (60, 1))], axis=1)
    at = localizability_at(loc, gt, repeats=2, effects=SensorEffects(noise_sigma_m=0.01), region_m=2.0)
    real = np.where(at.figures["wrong"] > 0.4, 3.0, 0.02)  # errors where the prediction says wrong
    out = compare_with_errors(at, xy, real, heading_error_deg=np.zeros(60), region_m=2.0)
    assert out["real_misses"] > 5 and out["scan_auc"] > 0.95 and out["wrong_pearson"] > 0.8
    assert out["real_misses_where_predicted_bad"] == 1.0 and out["scans_where_predicted_bad"] < 0.8
    shuffled = compare_with_errors(at, xy, rng.permutation(real), region_m=2.0)
    assert shuffled["scan_auc"] < 0.8
    with pytest.raises(UsageError, match="only with the scans taken at those poses"):
        compare_with_errors(at, xy[::-1], real)
    # the lattice result: each scan takes its cell's prediction
    lat = compare_with_errors(corridor, xy, real, region_m=2.0)
    assert lat["scans_compared"] > 40 and lat["scan_auc"] > 0.7


def test_tum_routes_are_read_back_and_bad_ones_refused(tmp_path: Path) -> None:
    p = tmp_path / "route.tum"
    poses = np.array([[1.0, 2.0, 3.0], [0.0, -1.0, -2.5]])
    p.write_text(tum_text(np.array([1_700_000_000_123_456_789, 5]), poses))
    stamps, back = read_tum(p)
    assert stamps.tolist() == [1_700_000_000_123_456_789, 5]
    np.testing.assert_allclose(back, poses, atol=1e-9)
    (tmp_path / "bad.tum").write_text("# header\n0 1 2 0 0 0 0 1\n1 2 3\n")
    with pytest.raises(UsageError, match=r"bad.tum:3: not a TUM pose"):
        read_tum(tmp_path / "bad.tum")
    (tmp_path / "empty.tum").write_text("# nothing\n")
    with pytest.raises(UsageError, match="no poses"):
        read_tum(tmp_path / "empty.tum")
    with pytest.raises(UsageError, match="cannot read"):
        read_tum(tmp_path / "missing.tum")


def _errors_csv(path: Path, gt: np.ndarray, error_m: np.ndarray) -> Path:
    lines = ["stamp_ns,gt_x_m,gt_y_m,gt_yaw_rad,est_x_m,error_m,heading_error_deg,score"]
    for i, ((x, y, yaw), e) in enumerate(zip(gt.tolist(), error_m.tolist(), strict=True)):
        lines.append(f"{i},{x},{y},{yaw},{x},{'' if np.isnan(e) else e},{'' if np.isnan(e) else 0.1},0.9")
    path.write_text("\n".join(lines) + "\n")
    return path


def test_the_command_predicts_along_a_route_and_at_a_recordings_poses(tmp_path: Path) -> None:
    yaml_path = save_map(room_and_corridor(), tmp_path / "map.yaml")[0]
    base = ["localizability", str(yaml_path), "--scanner", "lds-01", "--headings", "2", "--repeats", "2",
            "--calibration-scans", "20", "--threads", "1", "--quiet"]  # fmt: skip
    route = tmp_path / "route.tum"
    route.write_text(tum_text(np.arange(3), np.array([[2.0, 2.5, 0.0], [11.0, 2.3, 0.0], [12.0, 2.3, 3.1]])))
    assert main([*base, "--poses", str(route), "-o", str(tmp_path / "r")]) == 0
    doc = json.loads((tmp_path / "r" / "localizability.json").read_text())
    assert doc["summary"]["positions"] == 3 and doc["summary"]["repeats"] == 2
    assert [p["x_m"] for p in doc["positions"]] == [2.0, 11.0, 12.0]
    rng = np.random.default_rng(2)
    gt = np.concatenate(
        [rng.uniform([0.6, 0.6], [4.0, 4.0], (8, 2)), rng.uniform([6.0, 2.1], [17.0, 2.5], (8, 2))]
    )
    gt = np.concatenate([gt, np.zeros((16, 1))], axis=1)
    errors = _errors_csv(tmp_path / "errors.csv", gt, np.r_[np.full(8, 0.02), np.full(7, 4.0), np.nan])
    assert main([*base, "--step", "1.0", "--errors", str(errors), "-o", str(tmp_path / "e")]) == 0
    doc = json.loads((tmp_path / "e" / "localizability.json").read_text())
    against = doc["against_recording"]
    assert (
        against["at_recording_poses"]["real_misses"] == 8
        and against["at_recording_poses"]["scans_compared"] == 16
    )
    assert (tmp_path / "e" / "against_recording.png").read_bytes()[:4] == b"\x89PNG"
    # refused before any work, nothing written: a route through a wall, and bad combinations
    wall = tmp_path / "wall.tum"
    wall.write_text(tum_text(np.arange(2), np.array([[2.0, 2.5, 0.0], [0.25, 2.0, 0.0]])))
    out = tmp_path / "w"
    assert main([*base, "--poses", str(wall), "-o", str(out)]) == 2 and not out.exists()
    for extra in (["--poses", str(route), "--errors", str(errors)], ["--errors", str(route)],
                  ["--poses", str(errors)]):  # fmt: skip
        out = tmp_path / "x"
        assert main([*base, *extra, "-o", str(out)]) == 2 and not out.exists()


def test_a_real_scan_takes_the_nearest_lattice_position_within_a_step() -> None:
    xy = np.array([[0.5, 0.5], [1.5, 0.5], [0.5, 1.5]])
    p = np.zeros((3, 1, 3))
    p[:, 0, :2] = xy
    figures = {k: np.zeros(3) for k in ("error_m", "wrong", "ambiguous", "confident_wrong")}
    res = Localizability(xy, 1.0, p, p.copy(), np.ones((3, 1), bool), np.zeros((3, 1), bool), figures, "x")
    q = np.array([[1.1, 0.6], [0.9, 0.6], [1.4, 1.6], [0.5, 2.3], [5.0, 5.0], [np.nan, 0.0]])
    # (1.4, 1.6) lies in a cell without a lattice position: its neighbour's nearest, within a step
    assert predicted_for_scans(res, q).tolist() == [1, 0, 2, 2, -1, -1]
