"""`evaluate`: a simulated recording end to end, the cleaned-map frame, bad input, the command."""

from __future__ import annotations

import csv
import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from numpy.typing import ArrayLike, NDArray

from mapkit.errors import MapkitError, OutputExistsError, UsageError
from mapkit.evaluate.cli import main as evaluate_main
from mapkit.evaluate.cli import pick_method
from mapkit.evaluate.run import (
    EvaluateOptions,
    EvaluationError,
    evaluate_recording,
    resample_to_model,
    resolve_device,
)
from mapkit.geometry import Pose2D, se2_compose
from mapkit.localize.interface import Hypotheses
from mapkit.occupancy.clean import CleanOptions, clean_map, clean_map_file
from mapkit.occupancy.degrade import slam_like
from mapkit.occupancy.deskew import deskew
from mapkit.occupancy.generate import generate_apartment
from mapkit.occupancy.occmap import load_map, save_map
from mapkit.recordings.laserscans import read_scans
from mapkit.recordings.simulate import SimulateOptions, simulate
from mapkit.scans.scanner import ScannerModel, scanner_preset
from mapkit.scans.synth import SynthOptions, synthesize
from mapkit.train.infer import NetLocalizer
from mapkit.train.loop import train
from tests.bagutil import T0_NS, PoseTopic, ScanSpec, write_bag
from tests.conftest import shared_path
from tests.test_train import TINY

torch.set_num_threads(1)

SCANNER = scanner_preset("lds-01")


@pytest.fixture(scope="module")
def drive(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """A small apartment and a 40-scan simulated drive through it."""
    root = tmp_path_factory.mktemp("evaluate")
    yaml_path = save_map(generate_apartment(2, size_m=(8.0, 6.0), seed=0), root / "apt.yaml")[0]
    bag = root / "run.mcap"
    simulate(load_map(yaml_path), SCANNER, bag, SimulateOptions(n_scans=40, seed=1), threads=1)
    return {"root": root, "map": yaml_path, "bag": bag}


@pytest.fixture(scope="module")
def world(drive: dict[str, Path]) -> dict[str, Path]:
    """The drive, and a model trained on its apartment."""
    root = drive["root"]
    m = load_map(drive["map"])
    ds = synthesize(m, SCANNER, root / "ds", SynthOptions(n=3000, seed=0), threads=1).path
    model = train(ds, root / "model.pt", TINY, progress=False).best_path
    return {**drive, "model": model}


def _rows(report: Path) -> list[dict[str, str]]:
    with (report / "errors.csv").open() as f:
        return list(csv.DictReader(f))


def test_covariance_stats_of_gaussian_errors_sit_in_their_bands() -> None:
    from mapkit.evaluate.metrics import CovarianceStats

    rng = np.random.default_rng(0)
    n = 4000
    cov = np.tile(np.diag([0.02**2, 0.01**2, 0.005**2]), (n, 1, 1))
    err = rng.multivariate_normal(np.zeros(3), cov[0], size=n)
    right = np.ones(n, dtype=bool)
    right[:100] = False  # wrong fixes are counted apart
    st = CovarianceStats.from_errors(err, cov, right, ~right, right)
    assert st is not None and st.right == n - 100 and st.wrong == 100
    for dof in (2, 3):
        assert st.inside_95[dof] == pytest.approx(0.95, abs=0.015)
        assert st.inside_50[dof] == pytest.approx(0.50, abs=0.03)
        lo, hi = st.band(dof, st.right)
        assert lo <= st.mean_nees[dof] <= hi
    small = CovarianceStats.from_errors(err, cov / 4.0, right, ~right, right)  # too sure: caught
    assert small is not None and small.inside_95[2] < 0.7 and not small.to_dict()["xy"]["mean_nees_in_band"]


def test_simulated_recording_end_to_end(world: dict[str, Path]) -> None:
    out = world["root"] / "report"
    rep = evaluate_recording(world["bag"], world["model"], out, map_path=world["map"], progress=False)
    doc = json.loads((out / "summary.json").read_text())
    assert doc["scans"]["read"] == 40 and doc["scans"]["localized"] == 40
    files = {p.name for p in out.iterdir()}
    assert {"summary.json", "errors.csv", "trajectory_est.tum", "trajectory_gt.tum", "index.html"} <= files
    assert len([f for f in files if f.endswith(".png")]) == 5
    # the estimates are the network's on the recorded scans at the ground-truth heading
    scans = read_scans(world["bag"])
    rows = _rows(out)
    assert [int(r["stamp_ns"]) for r in rows] == scans.stamp_ns.tolist()
    gt = np.array([[float(r["gt_x_m"]), float(r["gt_y_m"]), float(r["gt_yaw_rad"])] for r in rows])
    est = np.array([[float(r["est_x_m"]), float(r["est_y_m"])] for r in rows])
    loc = NetLocalizer.from_checkpoint(world["model"])
    want = loc.localize(scans.ranges_m, yaw_rad=gt[:, 2]).best()
    np.testing.assert_allclose(est, want[:, :2], atol=1e-6)
    err = np.linalg.norm(est - gt[:, :2], axis=1)
    assert rep.summary.position_error_m.mean == pytest.approx(err.mean(), rel=1e-6)
    # a model that learned something: far better than guessing the map centre
    m = load_map(world["map"])
    centre = np.array([m.width_px, m.height_px]) * m.resolution_m / 2
    assert err.mean() < 0.5 * np.linalg.norm(gt[:, :2] - centre, axis=1).mean()
    assert doc["latency"]["scans_per_s"] > 0 and doc["latency"]["median_ms"] > 0


class Oracle:
    """A test Localizer: the true base pose in its map frame plus a fixed offset in the robot frame."""

    def __init__(self, true_T_map_base: NDArray[np.float64], offset: tuple[float, float]) -> None:
        self.truth = true_T_map_base
        self.offset = np.array([offset[0], offset[1], 0.0])
        self.calls = 0

    @property
    def scanner(self) -> ScannerModel:
        return SCANNER

    @property
    def needs_yaw(self) -> bool:
        return True

    def localize(self, ranges_m: ArrayLike, *, yaw_rad: ArrayLike | None = None) -> Hypotheses:
        n = np.asarray(ranges_m).shape[0]
        if n == len(self.truth):  # the batched pass; later calls are the one-scan latency probes
            poses = se2_compose(self.truth, self.offset)
        else:
            poses = np.zeros((n, 3))
        return Hypotheses(poses[:, None, :], np.ones((n, 1)), heading_estimated=False)


def test_ground_truth_follows_the_cleaned_maps_frame(tmp_path: Path) -> None:
    """A drive recorded in a tilted map, evaluated against the tilted map and against its
    deskewed copy: the same errors, because the ground truth is carried into the clean frame."""
    straight = generate_apartment(2, size_m=(8.0, 6.0), seed=0)
    tilted, _, _ = deskew(straight, angle_deg=-9.0)  # the "GMapping" map, 9 degrees off
    tilted_yaml = save_map(tilted, tmp_path / "tilted.yaml")[0]
    cleaned = clean_map(load_map(tilted_yaml), CleanOptions())
    assert abs(math.degrees(cleaned.T_clean_source.yaw_rad)) > 5
    clean_yaml = save_map(cleaned.cleaned, tmp_path / "clean.yaml")[0]
    bag = tmp_path / "run.mcap"
    res = simulate(load_map(tilted_yaml), SCANNER, bag, SimulateOptions(n_scans=30, seed=2), threads=1)
    truth_tilted = res.trajectory.T_map_base
    truth_clean = se2_compose(cleaned.T_clean_source.as_array(), truth_tilted)
    offset = (0.07, -0.03)
    a = evaluate_recording(
        bag, Oracle(truth_tilted, offset), tmp_path / "a", map_path=tilted_yaml, progress=False
    )
    b = evaluate_recording(
        bag, Oracle(truth_clean, offset), tmp_path / "b", map_path=clean_yaml, progress=False
    )
    ea = np.array([float(r["error_m"]) for r in _rows(tmp_path / "a")])
    eb = np.array([float(r["error_m"]) for r in _rows(tmp_path / "b")])
    np.testing.assert_allclose(ea, math.hypot(*offset), atol=1e-6)
    np.testing.assert_allclose(eb, ea, atol=1e-6)
    assert a.summary.position_error_m.mean == pytest.approx(b.summary.position_error_m.mean, abs=1e-6)
    # ground truth in the report is in each map's own frame
    gb = np.array([[float(r["gt_x_m"]), float(r["gt_y_m"])] for r in _rows(tmp_path / "b")])
    np.testing.assert_allclose(gb, truth_clean[:, :2], atol=1e-6)


def test_clean_simulate_evaluate_on_a_tilted_map_gives_zero_error(tmp_path: Path) -> None:
    """The README's chain: a tilted (GMapping-like) map, cleaned (deskewed), a drive simulated in
    the cleaned map, evaluated in it with a perfect localizer: the ground truth must not be
    carried into the cleaned frame a second time."""
    tilted = slam_like(
        generate_apartment(2, size_m=(8.0, 6.0), seed=0),
        tilt_deg=4.0,
        speckle_per_m2=0.0,
        salt_per_m2=0.0,
        window_fans=0,
        seed=0,
    )
    src_yaml = save_map(tilted, tmp_path / "tilted.yaml")[0]
    clean = clean_map_file(src_yaml, tmp_path / "tilted_clean.yaml")
    assert abs(math.degrees(clean.result.T_clean_source.yaw_rad)) > 2
    bag = tmp_path / "run.mcap"
    res = simulate(load_map(clean.yaml_path), SCANNER, bag, SimulateOptions(n_scans=30, seed=2), threads=1)
    truth = res.trajectory.T_map_base  # the cleaned map's frame: where the robot drove
    lines: list[str] = []
    out = tmp_path / "reports" / "tilted" / "auto"  # missing parents are made
    evaluate_recording(
        bag, Oracle(truth, (0.0, 0.0)), out, map_path=clean.yaml_path, progress=False, info=lines.append
    )
    rows = _rows(out)
    np.testing.assert_allclose([float(r["error_m"]) for r in rows], 0.0, atol=1e-6)
    gt = np.array([[float(r["gt_x_m"]), float(r["gt_y_m"]), float(r["gt_yaw_rad"])] for r in rows])
    np.testing.assert_allclose(gt, truth, atol=1e-6)
    frame = [line for line in lines if line.startswith("frame   ")]
    assert frame == [
        "frame   the recording says its ground truth is in the frame of tilted_clean.yaml, "
        "the map's own: used as recorded"
    ]
    doc = json.loads((out / "summary.json").read_text())
    assert doc["options"]["gt_in_resolved"] == "map"
    # taken as the source map's frame (what evaluate assumed of every bag): carried twice, wrong
    twice = tmp_path / "reports" / "tilted" / "source"
    evaluate_recording(
        bag,
        Oracle(truth, (0.0, 0.0)),
        twice,
        map_path=clean.yaml_path,
        options=EvaluateOptions(gt_in="source"),
        progress=False,
    )
    assert np.mean([float(r["error_m"]) for r in _rows(twice)]) > 0.1


def test_resampling_onto_the_models_beams() -> None:
    fine = ScannerModel.from_increment("fine", -math.pi, math.radians(0.5), 720, 0.1, 10.0)
    coarse = ScannerModel.from_increment("coarse", 0.0, math.radians(1.0), 360, 0.1, 10.0)
    r = np.tile(np.arange(720, dtype=np.float32), (2, 1))
    out, worst = resample_to_model(r, fine, coarse)
    assert out.shape == (2, 360) and worst < 1e-6
    assert out[0, 0] == 360 and out[0, 90] == 540  # 0 deg is fine beam 360, 90 deg beam 540
    half = ScannerModel.from_increment("half", -math.pi / 2, math.radians(1.0), 181, 0.1, 10.0)
    with pytest.raises(EvaluationError, match="does not cover 179 of the model's 360 beams"):
        resample_to_model(np.zeros((1, 181), np.float32), half, coarse)
    mounted = ScannerModel.from_increment(
        "m", 0.0, math.radians(1.0), 360, 0.1, 10.0, T_base_laser=Pose2D(0, 0, math.radians(90))
    )
    out, _ = resample_to_model(np.tile(np.arange(360, dtype=np.float32), (1, 1)), mounted, coarse)
    assert out[0, 90] == 0  # the model's 90 deg (base frame) is the mounted laser's beam 0


def test_bad_inputs_are_one_line_errors(world: dict[str, Path], tmp_path: Path) -> None:
    ok = dict(map_path=world["map"], progress=False)
    with pytest.raises(MapkitError, match=r"does not exist|no such"):
        evaluate_recording(tmp_path / "nope.mcap", world["model"], tmp_path / "r1", **ok)  # type: ignore[arg-type]
    not_a_bag = tmp_path / "dir"
    not_a_bag.mkdir()
    with pytest.raises(MapkitError, match="not a"):
        evaluate_recording(not_a_bag, world["model"], tmp_path / "r2", **ok)  # type: ignore[arg-type]
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a checkpoint")
    with pytest.raises(MapkitError, match="not a mapkit checkpoint"):
        evaluate_recording(world["bag"], junk, tmp_path / "r3", **ok)  # type: ignore[arg-type]
    other = save_map(generate_apartment(2, size_m=(8.0, 6.0), seed=5), tmp_path / "other.yaml")[0]
    with pytest.raises(EvaluationError, match="trained on another map"):
        evaluate_recording(world["bag"], world["model"], tmp_path / "r4", map_path=other, progress=False)
    exists = tmp_path / "exists"
    exists.mkdir()
    with pytest.raises(OutputExistsError):
        evaluate_recording(world["bag"], world["model"], exists, **ok)  # type: ignore[arg-type]
    with pytest.raises(UsageError, match="--heading gt"):
        evaluate_recording(
            world["bag"], world["model"], tmp_path / "r5", options=EvaluateOptions(heading="model"), **ok
        )  # type: ignore[arg-type]
    for name in ("r1", "r2", "r3", "r4", "r5"):
        assert not (tmp_path / name).exists()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no half-written report


LDS = ScanSpec(angle_min=0.0, angle_increment=2 * math.pi / 360, count=360, range_min=0.12, range_max=3.5)


def _bag(tmp: Path, name: str, **kw: object) -> Path:
    return write_bag(tmp / name, "mcap", **{"chatter": False, **kw})  # type: ignore[arg-type]


def test_recordings_that_cannot_be_evaluated(world: dict[str, Path], tmp_path: Path) -> None:
    ok = dict(map_path=world["map"], progress=False)
    far = PoseTopic(poses=tuple((T0_NS + 10**10 + k, 1.0, 1.0, 0.0) for k in range(3)))  # 10 s later
    cases = [
        (_bag(tmp_path, "no_scan.mcap", scans=(), chatter=True), "no sensor_msgs/LaserScan"),
        (
            _bag(tmp_path, "two.mcap", scans=(LDS, dataclasses.replace(LDS, topic="/scan2"))),
            "2 sensor_msgs/LaserScan topics",
        ),
        (_bag(tmp_path, "no_gt.mcap", scans=(LDS,)), "no ground truth"),
        (_bag(tmp_path, "late_gt.mcap", scans=(LDS,), poses=(far,)), "no scan has ground truth within"),
    ]
    for k, (bag, match) in enumerate(cases):
        with pytest.raises(MapkitError, match=match):
            evaluate_recording(bag, world["model"], tmp_path / f"r{k}", **ok)  # type: ignore[arg-type]
        assert not (tmp_path / f"r{k}").exists()
    # with the right topic, the two-topic bag is fine up to its (missing) ground truth
    with pytest.raises(MapkitError, match="no ground truth"):
        evaluate_recording(
            cases[1][0], world["model"], tmp_path / "r", options=EvaluateOptions(scan_topic="/scan2"), **ok
        )  # type: ignore[arg-type]
    # ground truth up to 0.2 s: the scan after its end is counted as skipped, with its reason
    near = PoseTopic(poses=tuple((T0_NS + k * 100_000_000, 1.0 + 0.1 * k, 1.0, 0.0) for k in range(3)))
    rep = evaluate_recording(
        _bag(tmp_path, "partial.mcap", scans=(LDS,), poses=(near,)),
        world["model"],
        tmp_path / "partial",
        options=EvaluateOptions(max_dt_s=0.2),
        **ok,  # type: ignore[arg-type]
    )
    assert rep.summary.counts.read == 3 and rep.summary.counts.localized == 2
    assert dict(rep.summary.counts.skipped_reasons) == {
        "no ground truth within max_dt (after the ground truth ends)": 1
    }


def test_command_line(world: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "rep"
    args = [
        str(world["bag"]),
        "--model",
        str(world["model"]),
        "--map",
        str(world["map"]),
        "-o",
        str(out),
        "--quiet",
    ]
    assert evaluate_main(args) == 0
    text = capsys.readouterr().out
    assert "40 read, 40 localized" in text and "index.html" in text
    # what it used, one line each
    lines = text.splitlines()
    assert f"map     {world['map']}" in lines
    (truth,) = [line for line in lines if line.startswith("truth   ")]
    assert truth.startswith("truth   /ground_truth (geometry_msgs/msg/PoseStamped) in map: pose of base_link")
    said = "the recording says its ground truth is in the frame of apt.yaml, the map's own: used as recorded"
    assert f"frame   {said}" in lines
    device = "cuda" if torch.cuda.is_available() else "cpu"
    assert f"device  {device}" in lines
    assert json.loads((out / "summary.json").read_text())["options"]["device_resolved"] == device
    assert evaluate_main(args) == 2  # exists
    assert "already exists" in capsys.readouterr().err
    assert evaluate_main([*args, "--force"]) == 0
    capsys.readouterr()
    # without --map: the map the model was trained on
    no_map = [str(world["bag"]), "--model", str(world["model"]), "-o", str(tmp_path / "rep2"), "--quiet"]
    assert evaluate_main(no_map) == 0
    assert json.loads((tmp_path / "rep2" / "summary.json").read_text())["inputs"]["map"]["path"] == str(
        world["map"]
    )
    assert (
        f"map     {world['map']} (the map the model was trained on)" in capsys.readouterr().out.splitlines()
    )
    capsys.readouterr()
    assert (
        evaluate_main(
            [str(tmp_path / "missing.mcap"), "--model", str(world["model"]), "-o", str(tmp_path / "x")]
        )
        == 2
    )
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("evaluate: error:")
    with pytest.raises(SystemExit) as e:
        evaluate_main(["--help"])
    assert e.value.code == 0
    assert "examples:" in capsys.readouterr().out


@pytest.mark.parametrize(
    "rel, match",
    [
        ("bags/scan_tools_demo_unreadable.bag", r"bag|read"),
        ("intel/intel_map.yaml", "not a"),
    ],
)
def test_real_bad_bags(world: dict[str, Path], tmp_path: Path, rel: str, match: str) -> None:
    path = shared_path(rel)
    with pytest.raises(MapkitError, match=match):
        evaluate_recording(path, world["model"], tmp_path / "r", map_path=world["map"], progress=False)


def test_device_is_checked_first(
    world: dict[str, Path],
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert resolve_device("auto") == "cpu" and resolve_device("cpu") == "cpu"
    with pytest.raises(UsageError, match="must be auto, cpu or cuda"):
        resolve_device("tpu")
    # before any work: the bag is not even there
    with pytest.raises(UsageError, match=r"^CUDA is not available on this machine; use --device cpu$"):
        evaluate_recording(
            tmp_path / "missing.mcap",
            world["model"],
            tmp_path / "r",
            map_path=world["map"],
            options=EvaluateOptions(device="cuda"),
            progress=False,
        )
    args = [str(world["bag"]), "--model", str(world["model"]), "-o", str(tmp_path / "r"), "--quiet"]
    assert evaluate_main([*args, "--device", "cuda"]) == 2
    assert (
        capsys.readouterr().err
        == "evaluate: error: CUDA is not available on this machine; use --device cpu\n"
    )
    assert not (tmp_path / "r").exists()
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    assert resolve_device("auto") == "cuda" and resolve_device("cuda") == "cuda"


def test_report_below_a_file_is_refused_before_any_work(world: dict[str, Path], tmp_path: Path) -> None:
    (tmp_path / "report").write_text("not a directory")
    with pytest.raises(OutputExistsError, match=r"cannot make its directory, .*report is a file"):
        evaluate_recording(
            tmp_path / "missing.mcap", world["model"], tmp_path / "report" / "intel", map_path=world["map"]
        )


# ----------------------------------------------------------------------------- --method correlative

CORRELATIVE = EvaluateOptions(calibration_scans=40, threads=1)


def test_correlative_end_to_end(drive: dict[str, Path]) -> None:
    """No model: the map alone, heading unknown; the report carries the decisions."""
    out = drive["root"] / "corr"
    rep = evaluate_recording(
        drive["bag"], None, out, map_path=drive["map"], options=CORRELATIVE, progress=False
    )
    files = {p.name for p in out.iterdir()}
    assert {
        "summary.json",
        "errors.csv",
        "index.html",
        "precision_coverage.png",
        "covariance.png",
        "worst_hypotheses.png",
    } <= files
    assert len([f for f in files if f.endswith(".png")]) == 8
    doc = json.loads((out / "summary.json").read_text())
    assert doc["options"]["method_resolved"] == "correlative"
    assert doc["options"]["heading_resolved"] == "model" and doc["heading_estimated"]
    assert doc["options"]["surface_resolved"] == "boundary"  # a recording of mapkit simulate
    assert doc["inputs"]["model"] is None
    assert doc["scans"]["read"] == doc["scans"]["evaluated"] == 40
    # noise-free simulated scans in their own map: (nearly) every scan right
    assert doc["success_rate"]["within_0.25_m_and_5_deg"] >= 0.9
    assert doc["position_error_m"]["median"] < 0.05 and doc["heading_error_deg"]["median"] < 1.0
    conf = doc["confidence"]
    assert 0.0 < conf["coverage"] <= 1.0 and conf["precision"] >= 0.9
    assert conf["calibration"]["n_scans"] == 40 and conf["calibration"]["source"] == "calibrated now"
    assert abs(doc["mean_error_vector_cm"]["x"]) < 2.0 and abs(doc["mean_error_vector_cm"]["y"]) < 2.0
    assert doc["latency"]["median_ms"] > 0 and doc["options"]["latency_scans"] == 40
    assert rep.summary.confidence is not None and rep.summary.pose_success is not None
    # the covariances, measured as estimators are: noise-free scans of the map itself hold
    cov = doc["covariance"]
    assert cov["right_fixes"] + cov["wrong_fixes_apart"] == doc["scans"]["localized"]
    assert cov["xy"]["inside_95_percent_ellipse"] >= 0.9 and len(cov["xy"]["mean_nees_band_95"]) == 2
    # errors.csv: every scan with its score, flags, runner-up and covariance
    rows = _rows(out)
    assert len(rows) == 40
    assert all(0.0 <= float(r["score"]) <= 1.0 and r["confident"] in ("true", "false") for r in rows)
    assert all(float(r["cov_xx"]) > 0 and float(r["cov_yy"]) > 0 for r in rows)
    assert sum(r["confident"] == "true" for r in rows) == conf["confident"]
    # the ground truth scored like the estimates: right answers score like their ground truth
    good = [r for r in rows if float(r["error_m"]) < 0.05]
    assert good and all(abs(float(r["gt_score"]) - float(r["score"])) < 0.1 for r in good)
    assert conf["misses_where_ground_truth_scores_lower"] is not None
    page = (out / "index.html").read_text()
    assert "Confidence" in page and "within 0.25 m and 5°" in page


def test_correlative_command_line(
    drive: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "rep"
    args = [str(drive["bag"]), "--map", str(drive["map"]), "--calibration-scans", "40", "--threads", "1"]
    assert evaluate_main([*args, "-o", str(out), "--quiet"]) == 0  # --map alone: correlative
    text = capsys.readouterr().out
    lines = text.splitlines()
    assert "method  correlative, refinement surface boundary (auto: recorded by mapkit simulate)" in lines
    assert any(line.startswith("calib   calibrated now on 40 synthetic scans: ") for line in lines)
    assert "model   " not in text and "device  " not in text  # no torch, no model
    assert "confidence: " in text and "within 0.25 m and 5°" in text
    # a saved calibration of this map and scanner is reused; one of another map is refused
    from mapkit.localize.calibrate import CalibrationOptions
    from mapkit.localize.setup import prepare_localizer

    scanner = read_scans(drive["bag"]).scanner
    _, cal = prepare_localizer(
        load_map(drive["map"]), scanner, calibration_options=CalibrationOptions(n_scans=20)
    )
    cal_file = cal.save(tmp_path / "calibration.json")
    assert (
        evaluate_main(
            [
                str(drive["bag"]),
                "--map",
                str(drive["map"]),
                "--calibration",
                str(cal_file),
                "-o",
                str(tmp_path / "rep2"),
                "--quiet",
                "--surface",
                "centre",
            ]
        )
        == 0
    )
    doc = json.loads((tmp_path / "rep2" / "summary.json").read_text())
    assert doc["options"]["calibration_resolved"] == f"loaded from {cal_file}"
    assert doc["options"]["surface_resolved"] == "centre"
    assert doc["confidence"]["calibration"]["n_scans"] == 20
    capsys.readouterr()
    other = save_map(generate_apartment(2, size_m=(8.0, 6.0), seed=5), tmp_path / "other.yaml")[0]
    assert (
        evaluate_main(
            [
                str(drive["bag"]),
                "--map",
                str(other),
                "--calibration",
                str(cal_file),
                "-o",
                str(tmp_path / "r3"),
                "--quiet",
            ]
        )
        == 2
    )
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "calibrated for another map" in err
    assert not (tmp_path / "r3").exists()


def test_method_choice_and_refusals(
    drive: dict[str, Path],
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    monkeypatch.chdir(tmp_path)  # no mapkit.yaml here
    m, p = Path("m.pt"), Path("map.yaml")
    assert pick_method(None, m, None) == "net" and pick_method(None, m, p) == "net"
    assert pick_method(None, None, None) == "net"  # the model in mapkit.yaml, as before
    assert pick_method(None, None, p) == "correlative"
    assert pick_method("correlative", None, None) == "correlative"
    bag, mp = str(drive["bag"]), str(drive["map"])
    cases = [
        ([bag, "--method", "net", "--map", mp], "--method net needs one: evaluate BAG --model model.pt"),
        ([bag, "--method", "correlative", "--model", "m.pt", "--map", mp], "--model is for --method net"),
        ([bag, "--model", "m.pt", "--surface", "centre"], "m.pt: no such checkpoint"),
        (
            [bag, "--method", "net,magic", "--map", mp],
            "--method: magic is not one of correlative, net, hybrid",
        ),
        ([bag, "--method", "correlative,correlative", "--map", mp], "--method names a method twice"),
        ([bag, "--method", "hybrid", "--map", mp], "--method hybrid needs one"),
        ([bag, "--map", mp, "--calibration-scans", "5"], "calibration needs at least 20 scans"),
        ([bag, "--method", "correlative"], "--method correlative needs one: evaluate BAG --map map.yaml"),
    ]
    for argv, match in cases:
        assert evaluate_main([*argv, "-o", str(tmp_path / "r"), "--quiet"]) == 2, argv
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and err.startswith("evaluate: error:") and match in err, err
    assert not (tmp_path / "r").exists()
    with pytest.raises(UsageError, match="--method net needs a model"):
        evaluate_recording(
            drive["bag"],
            None,
            tmp_path / "r",
            map_path=drive["map"],
            options=EvaluateOptions(method="net"),
            progress=False,
        )
    # a bag whose scans the map cannot take: one line, nothing written
    few = ScanSpec(angle_min=0.0, angle_increment=2 * math.pi / 10, count=10, range_min=0.12, range_max=3.5)
    near = PoseTopic(poses=tuple((T0_NS + k * 100_000_000, 1.0, 1.0, 0.0) for k in range(3)))
    small = _bag(tmp_path, "few.mcap", scans=(few,), poses=(near,))
    with pytest.raises(UsageError, match="has 10 beams; a scan needs at least 20 returns"):
        evaluate_recording(
            small, None, tmp_path / "r", map_path=drive["map"], options=CORRELATIVE, progress=False
        )
    assert not (tmp_path / "r").exists()
