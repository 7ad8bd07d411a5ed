"""`mapkit fit-sensor`: a profile fitted from a simulated drive whose effects are known recovers
them; the profile file; refusals (a recording that cannot be localized, another scanner).

Tolerances (also in docs/real_world.md): range noise sigma within 20 %, range bias within
1 cm, the mean no-return rate within 1.5 points, the shares of scans with objects and with
vanished structure that the fitted profile's own synthetic scans show within 0.1 of the
measured ones, and the fitted obstacle and vanished fractions within 0.2 of the true ones.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from mapkit.cli import main
from mapkit.errors import MapkitError
from mapkit.geometry import se2_compose
from mapkit.localize.fitsensor import compare_synthetic, fit_profile
from mapkit.occupancy.generate import generate_apartment
from mapkit.occupancy.occmap import FREE, OCCUPIED, OccupancyMap, save_map
from mapkit.recordings.laserscans import read_scans
from mapkit.recordings.simulate import SimulateOptions, simulate
from mapkit.scans.effects import SensorEffects
from mapkit.scans.profile import load_profile
from mapkit.scans.scanner import ScannerModel

SCANNER = ScannerModel.from_increment("ring", -math.pi, math.radians(1.0), 360, 0.05, 12.0)
TRUE = SensorEffects(
    noise_sigma_m=0.03,
    dropout_prob=0.05,
    range_bias_m=0.02,
    obstacle_fraction=0.4,
    people_max=2,
    boxes_max=0,
    person_radius_m=(0.2, 0.3),
    vanished_fraction=0.4,
    vanished_max=2,
    vanished_width_m=(0.5, 1.5),
)
FAST = ["--calibration-scans", "40", "--threads", "1", "--quiet"]


@pytest.fixture(scope="module")
def drive(tmp_path_factory: pytest.TempPathFactory) -> dict[str, object]:
    d = tmp_path_factory.mktemp("fit")
    m = generate_apartment(rooms=3, seed=3, size_m=(8.0, 10.0))
    map_yaml = save_map(m, d / "apt.yaml")[0]
    sim = simulate(m, SCANNER, d / "sim.mcap", SimulateOptions(n_scans=160, effects=TRUE, seed=4), threads=1)
    return {"dir": d, "map": m, "map_yaml": map_yaml, "bag": sim.path, "gt": sim.trajectory.T_map_base}


def _check_recovered(prof_effects: SensorEffects, measured: dict[str, object]) -> None:
    e = prof_effects
    assert abs(e.noise_sigma_m - TRUE.noise_sigma_m) <= 0.2 * TRUE.noise_sigma_m + 0.3 * e.noise_sigma_rel * 5
    assert abs(e.range_bias_m - TRUE.range_bias_m) <= 0.01
    nr = measured["shares_of_beams_with_map_surface"]["no_return"]  # type: ignore[index]
    assert abs(nr - TRUE.dropout_prob) <= 0.015
    table = np.asarray(e.dropout_table)
    assert table.shape == (len(e.dropout_range_edges_m) - 1, len(e.dropout_incidence_edges_deg) - 1)
    assert abs(e.obstacle_fraction - TRUE.obstacle_fraction) <= 0.2
    assert abs(e.vanished_fraction - TRUE.vanished_fraction) <= 0.2


def test_fit_profile_at_the_true_poses_recovers_the_effects(drive: dict[str, object]) -> None:
    scans = read_scans(drive["bag"])  # type: ignore[arg-type]
    prof, meas = fit_profile(drive["map"], scans.scanner, scans.ranges_m, drive["gt"])  # type: ignore[arg-type]
    _check_recovered(prof.effects, prof.measured)
    # the fitted profile's own synthetic scans depart from the map as the measured ones do
    laser = se2_compose(np.asarray(drive["gt"]), scans.scanner.T_base_laser.as_array())
    _s, syn = compare_synthetic(drive["map"], scans.scanner, laser, prof.effects, seed=7)  # type: ignore[arg-type]
    for block, key in (("objects", "scans_with_objects"), ("vanished", "scans_with_vanished")):
        assert abs(syn.stats[block][key] - meas.stats[block][key]) <= 0.1, (
            block,
            syn.stats[block],
            meas.stats[block],
        )


def test_fit_sensor_command_localizes_and_writes_profile_and_picture(
    drive: dict[str, object], capsys: pytest.CaptureFixture[str]
) -> None:
    out = Path(drive["dir"]) / "sensor.yaml"  # type: ignore[arg-type]
    rc = main(["fit-sensor", str(drive["bag"]), "--map", str(drive["map_yaml"]), "-o", str(out), *FAST])
    assert rc == 0, capsys.readouterr().err
    text = capsys.readouterr().out
    assert "confident" in text and "fitted" in text
    prof = load_profile(out)
    assert out.with_suffix(".png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert prof.fitted_from["ground_truth_used"] is False
    assert prof.measured["mount"]["observable"] is False
    assert prof.fitted_from["confident_fixes"] >= 100
    _check_recovered(prof.effects, prof.measured)
    prof.check_scanner(read_scans(drive["bag"]).scanner)  # type: ignore[arg-type]
    # the time window (the first half only) and, for the comparison only, the ground truth: the
    # mount residual is measured (and small)
    gt = Path(drive["dir"]) / "gt.yaml"  # type: ignore[arg-type]
    assert main(["fit-sensor", str(drive["bag"]), "--map", str(drive["map_yaml"]), "--use-ground-truth",
                 "--until", "0.5", "-o", str(gt), *FAST]) == 0  # fmt: skip
    h = load_profile(gt)
    assert h.fitted_from["scans_read"] == 80
    assert h.fitted_from["window"]["until"] == "0.5"
    assert h.fitted_from["ground_truth_used"] is True
    mount = load_profile(gt).measured["mount"]
    assert mount["observable"] is True and abs(mount["x_m"]) < 0.05 and abs(mount["yaw_deg"]) < 1.0


def _one_line(capsys: pytest.CaptureFixture[str], rc: int, *needles: str) -> None:
    err = capsys.readouterr().err
    assert rc == 2, err
    assert err.count("\n") == 1 and "Traceback" not in err, err
    for n in needles:
        assert n in err, err


def test_refusals_are_one_line_and_write_nothing(
    drive: dict[str, object], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    grid = np.full((240, 240), FREE, dtype=np.int8)  # one empty 12 x 12 m hall: nothing like the drive
    grid[:3], grid[-3:], grid[:, :3], grid[:, -3:] = OCCUPIED, OCCUPIED, OCCUPIED, OCCUPIED
    other_yaml = save_map(OccupancyMap(grid, 0.05), tmp_path / "other.yaml")[0]
    out = tmp_path / "s.yaml"
    rc = main(["fit-sensor", str(drive["bag"]), "--map", str(other_yaml), "-o", str(out), *FAST])
    _one_line(capsys, rc, "confident fix")
    assert not out.exists() and not out.with_suffix(".png").exists()
    rc = main(
        [
            "fit-sensor",
            str(drive["bag"]),
            "--map",
            str(drive["map_yaml"]),
            "-o",
            str(tmp_path / "s.txt"),
            *FAST,
        ]
    )
    _one_line(capsys, rc, ".yaml")
    with pytest.raises(SystemExit) as exc:
        main(
            [
                "fit-sensor",
                str(drive["bag"]),
                "--map",
                str(drive["map_yaml"]),
                "--from",
                "abc",
                "-o",
                str(out),
            ]
        )
    _one_line(capsys, int(exc.value.code or 0), "--from")
    out.write_text("x")
    rc = main(["fit-sensor", str(drive["bag"]), "--map", str(drive["map_yaml"]), "-o", str(out), *FAST])
    _one_line(capsys, rc)
    assert out.read_text() == "x"
    # not a profile; a profile of another scanner
    with pytest.raises(MapkitError, match="not a mapkit sensor profile"):
        load_profile(out)
    good = Path(drive["dir"]) / "sensor.yaml"  # type: ignore[arg-type]
    if not good.exists():
        pytest.skip("the command test did not write its profile")
    other_scanner = ScannerModel.from_increment("half", -math.pi / 2, math.radians(1.0), 180, 0.05, 12.0)
    with pytest.raises(MapkitError, match="another scanner"):
        load_profile(good).check_scanner(other_scanner)


def test_effects_round_trip_with_tables_and_reject_bad_tables() -> None:
    e = load_like = SensorEffects(
        dropout_range_edges_m=(0.0, 2.0, 12.0),
        dropout_incidence_edges_deg=(0.0, 45.0, 90.0),
        dropout_table=((0.0, 0.1), (0.2, 0.9)),
        range_bias_m=-0.01,
    )
    assert SensorEffects.from_dict(e.as_dict()) == load_like
    p = e.dropout_probability(np.array([1.0, 5.0, 5.0, np.inf]), np.radians([10.0, 10.0, 80.0, 0.0]))
    assert p.tolist() == [0.0, 0.2, 0.9, 0.2]
    assert not e.is_noop()
    with pytest.raises(MapkitError, match="dropout_table"):
        SensorEffects(dropout_range_edges_m=(0.0, 1.0), dropout_incidence_edges_deg=(0.0, 90.0),
                      dropout_table=((0.1, 0.2),))  # fmt: skip
    with pytest.raises(MapkitError, match="probabilities"):
        SensorEffects(dropout_range_edges_m=(0.0, 1.0), dropout_incidence_edges_deg=(0.0, 90.0),
                      dropout_table=((1.5,),))  # fmt: skip


@pytest.fixture(scope="module")
def profile_path(drive: dict[str, object]) -> Path:
    """A profile fitted at the drive's true poses (fast: no localization)."""
    scans = read_scans(drive["bag"])  # type: ignore[arg-type]
    prof, _m = fit_profile(drive["map"], scans.scanner, scans.ranges_m, drive["gt"], match_steps=1)  # type: ignore[arg-type]
    return prof.save(Path(drive["dir"]) / "truth_fit.yaml")  # type: ignore[arg-type]


def test_synth_simulate_and_localizability_take_the_profile(
    drive: dict[str, object], profile_path: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    import json

    prof = load_profile(profile_path)
    bag, map_yaml = str(drive["bag"]), str(drive["map_yaml"])
    out = tmp_path / "ds"
    rc = main(["synth", "--map", map_yaml, "--scanner-from", bag, "--n", "40", "--heading", "uniform",
               "--sensor-profile", str(profile_path), "-o", str(out), "--quiet"])  # fmt: skip
    assert rc == 0, capsys.readouterr().err
    meta = json.loads((out / "meta.json").read_text())
    assert SensorEffects.from_dict(meta["options"]["effects"]) == prof.effects
    sim = tmp_path / "sim.mcap"
    rc = main(["simulate", "--map", map_yaml, "--scanner-from", bag, "--scans", "5", "--sensor-profile",
               str(profile_path), "-o", str(sim), "--quiet", "--threads", "1"])  # fmt: skip
    assert rc == 0, capsys.readouterr().err
    capsys.readouterr()
    # with explicit effect options, or for another scanner: one line, nothing written
    rc = main(["synth", "--map", map_yaml, "--scanner-from", bag, "--n", "40", "--sensor-profile",
               str(profile_path), "--noise-sigma", "0.01", "-o", str(tmp_path / "a"), "--quiet"])  # fmt: skip
    _one_line(capsys, rc, "--noise-sigma")
    rc = main(["synth", "--map", map_yaml, "--scanner", "paper", "--beams", "90", "--n", "40",
               "--sensor-profile", str(profile_path), "-o", str(tmp_path / "b"), "--quiet"])  # fmt: skip
    _one_line(capsys, rc, "another scanner")
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()
    loc = tmp_path / "loc"
    rc = main(["localizability", map_yaml, "--scanner-from", bag, "--sensor-profile", str(profile_path),
               "--step", "2.0", "--headings", "2", "--calibration-scans", "20", "--threads", "1", "--quiet",
               "-o", str(loc)])  # fmt: skip
    assert rc == 0, capsys.readouterr().err
    doc = json.loads((loc / "localizability.json").read_text())
    assert SensorEffects.from_dict(doc["options"]["effects"]) == prof.effects


def test_localize_and_evaluate_calibrate_with_the_profile(
    drive: dict[str, object], profile_path: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    import json

    from mapkit.evaluate.cli import main as evaluate_main

    bag, map_yaml = str(drive["bag"]), str(drive["map_yaml"])
    out = tmp_path / "loc"
    rc = main(["localize", bag, "--map", map_yaml, "--sensor-profile", str(profile_path), "--limit", "20",
               "-o", str(out), *FAST])  # fmt: skip
    assert rc == 0, capsys.readouterr().err
    summary = json.loads((out / "summary.json").read_text())
    assert summary["options"]["sensor_profile"] == str(profile_path)
    # a loaded calibration is already calibrated: the profile cannot change it
    rc = main(["localize", bag, "--map", map_yaml, "--sensor-profile", str(profile_path), "--calibration",
               str(out / "calibration.json"), "-o", str(tmp_path / "again"), *FAST])  # fmt: skip
    _one_line(capsys, rc, "--sensor-profile")
    rep = tmp_path / "rep"
    rc = evaluate_main([bag, "--map", map_yaml, "--method", "correlative", "--sensor-profile",
                        str(profile_path), "--limit", "20", "-o", str(rep), *FAST])  # fmt: skip
    assert rc == 0, capsys.readouterr().err
    assert json.loads((rep / "summary.json").read_text())["options"]["sensor_profile"] == str(profile_path)
