"""mapkit localizability: a corridor without features is flagged, a room with them is not;
twin rooms are ambiguous; the picture, the JSON and the comparison with a recording."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from mapkit.cli import main
from mapkit.geometry import Pose2D
from mapkit.localize.calibrate import CalibrationOptions
from mapkit.localize.localizability import (
    Localizability,
    LocalizabilityOptions,
    compare_with_errors,
    localizability,
    worst_regions,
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


def _run(m: OccupancyMap, step: float = 0.6) -> Localizability:
    loc, _ = prepare_localizer(
        m, SCANNER, surface="boundary", calibration_options=CalibrationOptions(n_scans=40)
    )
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
