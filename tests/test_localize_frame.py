"""What `mapkit localize` hands to nav2 (issue 18, part 3): poses in the frame of the map the
robot uses (the source map of a deskewed, cleaned map), `/initialpose` of the confident fixes,
and an ambiguous fix's covariance spanning its hypotheses."""

from __future__ import annotations

import contextlib
import csv
import io
import json
import math
from pathlib import Path

import numpy as np
import pytest
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore

from mapkit.cli import main
from mapkit.geometry import Pose2D, se2_compose, wrap_angle
from mapkit.localize.interface import Hypotheses
from mapkit.localize.run import initialpose_covariances
from mapkit.occupancy.clean import source_link
from mapkit.occupancy.generate import generate_apartment
from mapkit.occupancy.occmap import load_map, save_map
from mapkit.recordings.simulate import SimulateOptions, simulate
from mapkit.scans.scanner import ScannerModel

SCANNER = ScannerModel.from_increment("t270", -math.radians(135), math.radians(1.5), 181, 0.05, 12.0)
FAST = ["--calibration-scans", "40", "--threads", "1", "--quiet"]


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory) -> dict[str, object]:
    """An apartment whose walls run at 8 deg, its cleaned (deskewed) map, a drive in the source."""
    d = tmp_path_factory.mktemp("frame")
    from dataclasses import replace

    apt = generate_apartment(rooms=3, seed=3, size_m=(8.0, 10.0))
    src = replace(apt, origin=Pose2D(1.0, -2.0, math.radians(8.0)))  # its walls at 8 deg in the map frame
    src_yaml = save_map(src, d / "src.yaml")[0]
    clean_yaml = d / "clean.yaml"
    with contextlib.redirect_stdout(io.StringIO()):
        assert main(["clean", str(src_yaml), "-o", str(clean_yaml)]) == 0
    T_clean_source, _ = source_link(load_map(clean_yaml))
    assert abs(math.degrees(T_clean_source.yaw_rad) + 8.0) < 0.5  # deskew turned it by -8 deg
    sim = simulate(src, SCANNER, d / "drive.mcap", SimulateOptions(n_scans=14, seed=1), threads=1)
    return {"dir": d, "src": src_yaml, "clean": clean_yaml, "bag": sim.path,
            "gt_source": sim.trajectory.T_map_base, "T_clean_source": T_clean_source}  # fmt: skip


def _localize(w: dict[str, object], name: str, *extra: str) -> tuple[Path, dict[str, object], np.ndarray]:
    out = Path(str(w["dir"])) / name
    argv = ["localize", str(w["bag"]), "--map", str(w["clean"]), "-o", str(out), *FAST, *extra]
    with contextlib.redirect_stdout(io.StringIO()):
        assert main(argv) == 0
    with (out / "poses.csv").open(newline="") as f:
        rows = list(csv.DictReader(f))
    est = np.array(
        [[float(r["x_m"] or "nan"), float(r["y_m"] or "nan"), float(r["yaw_rad"] or "nan")] for r in rows]
    )
    return out, json.loads((out / "summary.json").read_text()), est


def _initialposes(path: Path) -> np.ndarray:
    ts = get_typestore(Stores.ROS2_HUMBLE)
    with AnyReader([path], default_typestore=ts) as reader:
        msgs = [reader.deserialize(raw, c.msgtype) for c, _t, raw in reader.messages()]
    return np.array([[m.pose.pose.position.x, m.pose.pose.position.y] for m in msgs]).reshape(-1, 2)


def _errors(est: np.ndarray, gt: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    ok = np.isfinite(est[:, 0])
    return np.hypot(*(est[ok, :2] - gt[ok, :2]).T), np.abs(wrap_angle(est[ok, 2] - gt[ok, 2]))


def test_poses_are_written_in_the_source_maps_frame_by_default(world: dict[str, object]) -> None:
    out, summary, est = _localize(world, "default")
    assert summary["frame"] == "source"
    gt = np.asarray(world["gt_source"])
    d, dyaw = _errors(est, gt)
    assert d.size >= 12 and np.median(d) < 0.03 and np.median(dyaw) < math.radians(1.0)
    # /initialpose agrees with the ground truth in the source frame, and holds the confident fixes
    pub = _initialposes(out / "initialpose.mcap")
    assert len(pub) == summary["counts"]["confident"] == summary["counts"]["initialposes"]
    with (out / "poses.csv").open(newline="") as f:
        conf = [i for i, r in enumerate(csv.DictReader(f)) if r["confident"] == "true"]
    assert np.median(np.hypot(*(pub - gt[conf, :2]).T)) < 0.03


def test_frame_clean_keeps_the_cleaned_maps_frame_and_all_writes_every_fix(world: dict[str, object]) -> None:
    out, summary, est = _localize(world, "clean_frame", "--frame", "clean", "--initialpose", "all")
    assert summary["frame"] == "clean" and summary["T_out_map"] is None
    T = np.asarray(world["T_clean_source"].as_array())  # type: ignore[attr-defined]
    gt_clean = se2_compose(T, np.asarray(world["gt_source"]))
    d, _ = _errors(est, gt_clean)
    assert np.median(d) < 0.03
    d_source, _ = _errors(est, np.asarray(world["gt_source"]))  # 8 deg about the origin: metres off
    assert np.median(d_source) > 0.3
    assert len(_initialposes(out / "initialpose.mcap")) == summary["counts"]["localized"]


def test_frame_clean_on_a_map_that_is_not_cleaned_is_one_line(
    world: dict[str, object], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    capsys.readouterr()
    rc = main(["localize", str(world["bag"]), "--map", str(world["src"]), "-o", str(tmp_path / "x"),
               "--frame", "clean", *FAST])  # fmt: skip
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "not written by mapkit clean" in err[0], err
    assert not (tmp_path / "x").exists()


def test_an_ambiguous_fixs_initialpose_covariance_spans_its_hypotheses() -> None:
    poses = np.full((2, 4, 3), np.nan)
    poses[0, :2] = [[1.0, 2.0, 0.0], [5.0, 2.0, 0.0]]  # twin places 4 m apart, nearly as good
    poses[1, :2] = [[1.0, 2.0, 0.0], [5.0, 2.0, 0.0]]
    scores = np.array([[0.9, 0.89, np.nan, np.nan], [0.9, 0.5, np.nan, np.nan]])
    cov = np.tile(np.diag([1e-4, 1e-4, 1e-5]), (2, 1, 1))
    hyp = Hypotheses(poses, scores, True, covariance=cov, confident=np.array([False, True]),
                     ambiguous=np.array([True, False]))  # fmt: skip
    out = initialpose_covariances(hyp, np.array([0, 1]), ambiguity_gap=0.03)
    assert math.sqrt(out[0, 0, 0]) > 3.0 and out[0, 1, 1] == pytest.approx(1e-4)  # spans x only
    np.testing.assert_array_equal(out[1], cov[1])  # a sure fix keeps its own
    moved = hyp.in_frame(Pose2D(0.0, 0.0, math.pi / 2).as_array())
    np.testing.assert_allclose(moved.poses[0, 1], [-2.0, 5.0, math.pi / 2], atol=1e-12)
    assert moved.covariance is not None and np.all(np.isnan(moved.poses[0, 2]))


@pytest.fixture(scope="module")
def footprint_bag(world: dict[str, object]) -> Path:
    """The drive again, its base frame named base_footprint (no base_link in its transforms)."""
    from mapkit.recordings.laserscans import read_scans
    from mapkit.recordings.writer import RecordingFrames, write_recording

    mounted = ScannerModel.from_increment(
        "t270m", -math.radians(135), math.radians(1.5), 181, 0.05, 12.0, T_base_laser=Pose2D(0.2, 0.0, 0.0)
    )
    src = load_map(Path(str(world["src"])))
    sim = simulate(src, mounted, Path(str(world["dir"])) / "mounted.mcap", SimulateOptions(n_scans=6, seed=2),
                   threads=1)  # fmt: skip
    scans = read_scans(sim.path)
    return write_recording(
        Path(str(world["dir"])) / "footprint.mcap", stamp_ns=scans.stamp_ns, ranges_m=scans.ranges_m,
        T_map_base=sim.trajectory.T_map_base, scanner=scans.scanner,
        frames=RecordingFrames(base_frame="base_footprint"), ground_truth_map=src,
    )  # fmt: skip


def test_a_base_frame_asked_for_and_missing_is_refused_and_a_missing_default_is_said(
    world: dict[str, object], footprint_bag: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    base = ["localize", str(footprint_bag), "--map", str(world["clean"]), "--calibration-scans", "40",
            "--threads", "1"]  # fmt: skip
    capsys.readouterr()
    rc = main([*base, "-o", str(tmp_path / "bad"), "--base-frame", "base_link", "--quiet"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "--base-frame base_link" in err[0] and "no transform" in err[0], err
    assert not (tmp_path / "bad").exists()
    # the default base_link is missing too: said plainly, and the laser is the base
    assert main([*base, "-o", str(tmp_path / "laser")]) == 0
    out = capsys.readouterr().out
    assert "mount    no base_link -> laser transform in the recording: poses are of the laser frame" in out
    summary = json.loads((tmp_path / "laser" / "summary.json").read_text())
    assert summary["scanner"]["T_base_laser"] == [0.0, 0.0, 0.0]
    # named, it is found: the mount is read and the poses are the base's
    assert main([*base, "-o", str(tmp_path / "named"), "--base-frame", "base_footprint", "--quiet"]) == 0
    summary = json.loads((tmp_path / "named" / "summary.json").read_text())
    assert summary["scanner"]["T_base_laser"] == pytest.approx([0.2, 0.0, 0.0], abs=1e-6)
