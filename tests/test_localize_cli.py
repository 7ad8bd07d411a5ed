"""`mapkit localize BAG`: every scan localized with the map alone, the files it writes, bad input.

Small maps and recordings made on the spot; the calibration is kept small (40 synthetic
scans) so the whole file runs in seconds.
"""

from __future__ import annotations

import csv
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore

from mapkit.cli import main
from mapkit.cli.localize import default_output
from mapkit.errors import OutputExistsError, UsageError
from mapkit.geometry import Pose2D, wrap_angle
from mapkit.localize.calibrate import Calibration
from mapkit.localize.pipeline import workers_for
from mapkit.localize.run import (
    POSES_CSV_COLUMNS,
    LocalizeOptions,
    localize_recording,
)
from mapkit.occupancy.generate import generate_apartment
from mapkit.occupancy.occmap import OCCUPIED, OccupancyMap, save_map
from mapkit.recordings.laserscans import read_scans
from mapkit.recordings.simulate import SimulateOptions, simulate
from mapkit.recordings.writer import UNUSED_VARIANCE, write_initial_poses, write_recording
from mapkit.scans.scanner import ScannerModel
from tests.bagutil import ScanSpec, write_bag

# a 270 degree scanner mounted ahead of the base and turned: poses.csv must be the base's pose
MOUNTED = ScannerModel.from_increment(
    "mounted", -math.radians(135), math.radians(1.5), 181, 0.05, 12.0, T_base_laser=Pose2D(0.15, 0.05, 0.2)
)
N_SCANS = 24
BLANKED = (3, 11)  # scans with every beam a miss: not localized, "too few returns"
FAST = ["--calibration-scans", "40", "--threads", "1", "--quiet"]


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory) -> dict[str, object]:
    """A 3-room apartment, a simulated drive with two blanked scans, and one localize run."""
    d = tmp_path_factory.mktemp("localize")
    m = generate_apartment(rooms=3, seed=3, size_m=(8.0, 10.0))
    map_yaml = save_map(m, d / "apt.yaml")[0]
    sim = simulate(m, MOUNTED, d / "sim.mcap", SimulateOptions(n_scans=N_SCANS, seed=2), threads=1)
    scans = read_scans(sim.path)
    ranges = scans.ranges_m.copy()
    ranges[list(BLANKED)] = np.inf
    bag = write_recording(
        d / "run.mcap",
        stamp_ns=scans.stamp_ns,
        ranges_m=ranges,
        T_map_base=sim.trajectory.T_map_base,
        scanner=scans.scanner,
        ground_truth_map=m,
    )
    return {"dir": d, "map": m, "map_yaml": map_yaml, "bag": bag, "gt": sim.trajectory.T_map_base}


@pytest.fixture(scope="module")
def run_out(world: dict[str, object]) -> tuple[Path, str]:
    """``mapkit localize`` on the recording (its stdout too)."""
    import contextlib
    import io

    out = Path(str(world["dir"])) / "out" / "loc"  # a missing parent is made
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        rc = main(["localize", str(world["bag"]), "--map", str(world["map_yaml"]), "-o", str(out), *FAST])
    assert rc == 0
    return out, buf.getvalue()


def read_csv(path: Path) -> list[dict[str, str]]:
    with path.open(newline="") as f:
        reader = csv.DictReader(f)
        assert tuple(reader.fieldnames or ()) == POSES_CSV_COLUMNS
        return list(reader)


def one_line_error(capsys: pytest.CaptureFixture[str], rc: int, *needles: str) -> str:
    err = capsys.readouterr().err
    assert rc == 2, err
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1, err
    assert "Traceback" not in err
    for n in needles:
        assert n in lines[0], lines[0]
    return lines[0]


# ------------------------------------------------------------------ the run and its files


def test_localize_writes_poses_near_the_ground_truth(
    world: dict[str, object], run_out: tuple[Path, str]
) -> None:
    out, stdout = run_out
    assert sorted(p.name for p in out.iterdir()) == sorted(
        ["poses.csv", "poses.tum", "initialpose.mcap", "calibration.json", "summary.json"]
    )
    assert not [p for p in out.parent.iterdir() if p.name.endswith(".partial")]
    rows = read_csv(out / "poses.csv")
    assert len(rows) == N_SCANS
    stamps = read_scans(Path(str(world["bag"]))).stamp_ns
    assert [int(r["stamp_ns"]) for r in rows] == stamps.tolist()
    gt = np.asarray(world["gt"])
    good, errors_m = 0, []
    for i, r in enumerate(rows):
        if i in BLANKED:
            assert r["x_m"] == r["y_m"] == r["yaw_rad"] == r["score"] == r["cov_xx"] == ""
            assert r["confident"] == r["ambiguous"] == "false"
            assert r["reason"].startswith("too few returns")
            continue
        assert r["reason"] == ""
        x, y, yaw = float(r["x_m"]), float(r["y_m"]), float(r["yaw_rad"])
        err_m = math.hypot(x - gt[i, 0], y - gt[i, 1])  # the base's pose, not the laser's
        errors_m.append(err_m)
        good += err_m <= 0.25 and abs(wrap_angle(yaw - gt[i, 2])) <= math.radians(5)
        assert 0.0 <= float(r["score"]) <= 1.0
        assert r["confident"] in ("true", "false") and r["ambiguous"] in ("true", "false")
        assert not (r["confident"] == "true" and r["ambiguous"] == "true")
        assert float(r["cov_xx"]) > 0 and float(r["cov_yy"]) > 0 and float(r["cov_yawyaw"]) > 0
        if r["runner_up_score"]:
            assert float(r["runner_up_score"]) <= float(r["score"])
            assert r["runner_up_x_m"] and r["runner_up_yaw_rad"]
    assert good >= 0.9 * (N_SCANS - len(BLANKED))  # within 0.25 m and 5 deg
    assert float(np.median(errors_m)) < 0.02  # noise-free scans: refined to well under a cell
    # TUM: the localized scans, time order, base pose as a quaternion about z
    tum = [line.split() for line in (out / "poses.tum").read_text().splitlines() if not line.startswith("#")]
    localized = [i for i in range(N_SCANS) if i not in BLANKED]
    assert len(tum) == len(localized)
    first = tum[0]
    assert first[0] == f"{stamps[0] // 10**9}.{stamps[0] % 10**9:09d}"
    assert float(first[1]) == pytest.approx(float(rows[0]["x_m"]), abs=1e-6)
    assert 2 * math.atan2(float(first[6]), float(first[7])) == pytest.approx(
        float(rows[0]["yaw_rad"]), abs=1e-6
    )
    # summary: counts, calibration, timings, options
    s = json.loads((out / "summary.json").read_text())
    c = s["counts"]
    assert (c["scans"], c["localized"], c["not_localized"]) == (N_SCANS, N_SCANS - 2, 2)
    assert c["not_localized_reasons"] == {"too few returns": 2}
    assert c["confident"] == sum(r["confident"] == "true" for r in rows)
    assert c["ambiguous"] == sum(r["ambiguous"] == "true" for r in rows)
    assert s["surface"] == "boundary" and s["simulated_recording"] is True  # auto, from mapkit simulate
    assert s["calibration"]["n_scans"] == 40 and 0 <= s["calibration"]["coverage"] <= 1
    assert s["timings"]["workers"] == 1 and s["timings"]["ms_per_scan"] > 0
    assert s["options"]["calibration_scans"] == 40 and s["options"]["method"] == "correlative"
    assert s["scanner"]["beams"] == 181
    cal = Calibration.load(out / "calibration.json")
    assert cal.n_scans == 40 and cal.map_sha256 == s["map_sha256"]
    # what it printed: what it used, then the counts and time per scan
    for needle in ("181 beams over 271.5 deg", "surface boundary", "synthetic scans", "reached",
                   f"localized {N_SCANS - 2} of {N_SCANS}", "ms per scan", "too few returns: 2"):  # fmt: skip
        assert needle in stdout, stdout


def test_initialpose_bag_reads_back_with_rosbags(run_out: tuple[Path, str]) -> None:
    out, _ = run_out
    rows = [r for r in read_csv(out / "poses.csv") if r["x_m"] and r["confident"] == "true"]
    assert rows  # the apartment's scans are mostly confident
    ts = get_typestore(Stores.ROS2_HUMBLE)
    with AnyReader([out / "initialpose.mcap"], default_typestore=ts) as reader:
        assert [(c.topic, c.msgtype) for c in reader.connections] == [
            ("/initialpose", "geometry_msgs/msg/PoseWithCovarianceStamped")
        ]
        msgs = [(t, reader.deserialize(raw, c.msgtype)) for c, t, raw in reader.messages()]
    assert len(msgs) == len(rows)  # the confident fixes (--initialpose all: every localized scan)
    for (log_ns, msg), r in zip(msgs, rows, strict=True):
        stamp = msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec
        assert stamp == log_ns == int(r["stamp_ns"])
        assert msg.header.frame_id == "map"
        p, q = msg.pose.pose.position, msg.pose.pose.orientation
        assert (p.x, p.y, p.z) == pytest.approx((float(r["x_m"]), float(r["y_m"]), 0.0), abs=1e-6)
        assert (q.x, q.y) == (0.0, 0.0)
        assert 2 * math.atan2(q.z, q.w) == pytest.approx(float(r["yaw_rad"]), abs=1e-6)
        cov = np.asarray(msg.pose.covariance)
        assert cov.shape == (36,)
        # what nav2's AMCL reads: [0], [1], [6], [7] (x, y) and [35] (yaw)
        assert cov[0] == pytest.approx(float(r["cov_xx"]), rel=1e-5)
        assert cov[1] == cov[6] == pytest.approx(float(r["cov_xy"]), rel=1e-5, abs=1e-15)
        assert cov[7] == pytest.approx(float(r["cov_yy"]), rel=1e-5)
        assert cov[35] == pytest.approx(float(r["cov_yawyaw"]), rel=1e-5)
        assert cov[5] == cov[30] == pytest.approx(float(r["cov_xyaw"]), rel=1e-5, abs=1e-15)
        assert cov[14] == cov[21] == cov[28] == UNUSED_VARIANCE  # z, roll, pitch: unknown
        unused = np.ones(36, dtype=bool)
        unused[[0, 1, 5, 6, 7, 11, 14, 21, 28, 30, 31, 35]] = False
        assert not cov[unused].any()


def test_write_initial_poses_checks_its_input_and_output(tmp_path: Path) -> None:
    stamps = np.array([5, 7], dtype=np.int64)
    poses = np.array([[1.0, 2.0, 0.5], [1.5, 2.5, -3.0]])
    cov = np.stack([np.diag([0.01, 0.02, 0.003])] * 2)
    path = write_initial_poses(tmp_path / "a" / "p.mcap", stamps, poses, cov, frame_id="world")
    with AnyReader([path], default_typestore=get_typestore(Stores.ROS2_HUMBLE)) as reader:
        msgs = [reader.deserialize(raw, c.msgtype) for c, _t, raw in reader.messages()]
    assert [m.header.frame_id for m in msgs] == ["world", "world"]
    assert np.asarray(msgs[1].pose.covariance)[[0, 7, 35]] == pytest.approx([0.01, 0.02, 0.003])
    assert sorted(p.name for p in path.parent.iterdir()) == ["p.mcap"]  # nothing left beside it
    with pytest.raises(OutputExistsError):
        write_initial_poses(path, stamps, poses, cov)
    write_initial_poses(path, stamps[:0], poses[:0], cov[:0], force=True)  # no fix: an empty bag
    with AnyReader([path], default_typestore=get_typestore(Stores.ROS2_HUMBLE)) as reader:
        assert list(reader.messages()) == []
    for bad in (
        dict(stamps_ns=stamps[::-1]),
        dict(poses=poses[:1]),
        dict(covariances=np.full((2, 3, 3), np.nan)),
        dict(path=tmp_path / "p.bag"),
    ):
        kw: dict[str, object] = dict(path=tmp_path / "q.mcap", stamps_ns=stamps, poses=poses, covariances=cov)
        kw.update(bad)
        with pytest.raises(UsageError):
            write_initial_poses(**kw)  # type: ignore[arg-type]
    assert not (tmp_path / "q.mcap").exists()


def test_reusing_a_calibration_gives_the_same_answers(
    world: dict[str, object], run_out: tuple[Path, str], tmp_path: Path
) -> None:
    out, _ = run_out
    again = tmp_path / "again"
    cal_file = out / "calibration.json"
    args = [
        "localize",
        str(world["bag"]),
        "--map",
        str(world["map_yaml"]),
        "-o",
        str(again),
        "--threads",
        "1",
    ]
    assert main([*args, "--calibration", str(cal_file)]) == 0  # with progress bars
    s = json.loads((again / "summary.json").read_text())
    assert s["calibration"]["source"] == str(cal_file)
    assert Calibration.load(again / "calibration.json") == Calibration.load(cal_file)
    assert (again / "poses.csv").read_text() == (out / "poses.csv").read_text()
    # calibrating again with the same seed gives the same rule; --force replaces the output
    (again / "stale.txt").write_text("from before")
    assert main([*args, "--calibration-scans", "40", "--quiet", "--force"]) == 0
    assert Calibration.load(again / "calibration.json") == Calibration.load(cal_file)
    assert not (again / "stale.txt").exists()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]


def test_limit_and_parallel_workers(
    world: dict[str, object], run_out: tuple[Path, str], tmp_path: Path
) -> None:
    """``--limit`` takes the first scans; worker processes give what one process gives."""
    out, _ = run_out
    cal = Path(out / "calibration.json")
    assert workers_for(20, 4) == 1 and workers_for(101, 4) == 2 and workers_for(10_000, 3) == 3
    opts = LocalizeOptions(calibration=cal, limit=5, threads=1)
    res = localize_recording(
        Path(str(world["bag"])), Path(str(world["map_yaml"])), tmp_path / "five", options=opts
    )
    assert res.summary["counts"]["scans"] == 5 and res.summary["counts"]["scans_in_topic"] == N_SCANS
    lines = (out / "poses.csv").read_text().splitlines()
    assert (tmp_path / "five" / "poses.csv").read_text().splitlines() == lines[:6]
    # several workers (spawned processes): the same answers as one process, in the same order
    import mapkit.localize.pipeline as pipeline_module

    saved = pipeline_module.SCANS_PER_WORKER
    pipeline_module.SCANS_PER_WORKER = 10  # 24 scans -> 2 workers without a long recording
    try:
        opts = LocalizeOptions(calibration=cal, threads=2)
        res = localize_recording(
            Path(str(world["bag"])), Path(str(world["map_yaml"])), tmp_path / "two", options=opts
        )
    finally:
        pipeline_module.SCANS_PER_WORKER = saved
    assert res.summary["timings"]["workers"] == 2
    assert (tmp_path / "two" / "poses.csv").read_text() == (out / "poses.csv").read_text()


def test_defaults_map_from_mapkit_yaml_output_beside_and_surface_centre_for_real_bags(
    world: dict[str, object], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.chdir(tmp_path)
    (tmp_path / "mapkit.yaml").write_text(f"clean_map: {world['map_yaml']}\n")
    bag = write_bag(tmp_path / "robot.mcap", "mcap", scans=(ScanSpec(n_messages=2),))  # no mapkit metadata
    assert default_output(bag) == Path("robot_localized")
    assert main(["localize", "robot.mcap", *FAST]) == 0
    s = json.loads((tmp_path / "robot_localized" / "summary.json").read_text())
    assert (
        s["map"] == str(world["map_yaml"]) and s["surface"] == "centre" and s["simulated_recording"] is False
    )
    assert s["counts"]["scans"] == 2


def test_help_has_examples_and_options(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exit_:
        main(["localize", "--help"])
    assert exit_.value.code == 0
    text = capsys.readouterr().out
    for needle in ("examples:", "mapkit localize", "--map", "--calibration-scans", "--surface", "--limit",
                   "--method", "--scan-topic", "--base-frame", "--threads", "--seed", "--quiet", "--force",
                   "initialpose.mcap"):  # fmt: skip
        assert needle in text
    with pytest.raises(SystemExit):
        main(["--help"])
    assert "mapkit localize" in capsys.readouterr().out


def test_command_modules_import_no_heavy_packages() -> None:
    code = (
        "import sys, mapkit.localize.run, mapkit.cli.localize\n"
        "print(','.join(sorted(m for m in sys.modules if m.split('.')[0] in "
        "('torch', 'rosbags', 'matplotlib', 'open3d'))))\n"
        "print(','.join(sorted(m for m in sys.modules if m.startswith('mapkit.evaluate'))))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.split("\n")[:2] == ["", ""], out.stdout


# ------------------------------------------------------------------ bad input: one line, exit 2, no output


def _no_free_space(d: Path, w: dict[str, object], r: tuple[Path, str]) -> list[str]:
    m = OccupancyMap(grid=np.full((40, 40), OCCUPIED, np.int8), resolution_m=0.1, origin=Pose2D())
    return [str(w["bag"]), "--map", str(save_map(m, d / "solid.yaml")[0])]


def _junk_bag(d: Path, w: dict[str, object], r: tuple[Path, str]) -> list[str]:
    (d / "junk.mcap").write_bytes(b"not a bag at all" * 10)
    return [str(d / "junk.mcap")]


def _few_beams(d: Path, w: dict[str, object], r: tuple[Path, str]) -> list[str]:
    return [str(write_bag(d / "few.mcap", "mcap", scans=(ScanSpec(count=12),)))]


def _other_map_calibration(d: Path, w: dict[str, object], r: tuple[Path, str]) -> list[str]:
    data = json.loads((r[0] / "calibration.json").read_text())  # the run's, with another map's checksum
    data["map_sha256"] = "0" * 64
    (d / "other.json").write_text(json.dumps(data))
    return [str(w["bag"]), "--calibration", str(d / "other.json")]


def _bag_and(*extra: str) -> object:
    return lambda d, w, r: [str(w["bag"]), *[str(d / e[1:]) if e.startswith("@") else e for e in extra]]


BAD = {
    "missing bag": (lambda d, w, r: ["nope.mcap"], "nope.mcap"),
    "unreadable bag": (_junk_bag, "junk.mcap"),
    "map without free space": (_no_free_space, "no free space"),
    "too few beams": (_few_beams, "has 12 beams; a scan needs at least 20 returns"),
    "existing output": (lambda d, w, r: [str(w["bag"]), "-o", str(r[0])], "already exists"),
    "output over the bag": (lambda d, w, r: [str(w["bag"]), "-o", str(w["bag"]), "--force"], "would replace"),
    "output holding the map": (
        lambda d, w, r: [str(w["bag"]), "-o", str(Path(str(w["map_yaml"])).parent), "--force"],
        "would replace the input",
    ),
    "calibration of another map": (_other_map_calibration, "calibrated for another map"),
    "no such calibration": (_bag_and("--calibration", "@none.json"), "none.json"),
    "method net without a model": (_bag_and("--method", "net"), "--method net needs --model"),
    "method net with no such model": (
        _bag_and("--method", "net", "--model", "@none.pt"),
        "none.pt: no such file",
    ),
    "model for correlative": (_bag_and("--model", "@none.pt"), "--model is for --method net or hybrid"),
    "unknown method": (_bag_and("--method", "magic"), "unknown method 'magic'"),
    "calibration too small": (_bag_and("--calibration-scans", "5"), "at least 20"),
}


@pytest.mark.parametrize("case", list(BAD))
def test_bad_input_is_one_line_exit_2_and_writes_nothing(
    case: str,
    world: dict[str, object],
    run_out: tuple[Path, str],
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    monkeypatch.chdir(tmp_path)
    make, needle = BAD[case]
    args = make(tmp_path, world, run_out)  # type: ignore[operator]
    before = sorted(p.name for p in tmp_path.iterdir())
    existing = sorted(p.name for p in run_out[0].iterdir())
    capsys.readouterr()
    # the case's own options come last and win
    rc = main(["localize", "--map", str(world["map_yaml"]), "-o", "out", *FAST, *args])
    one_line_error(capsys, rc, needle)
    assert sorted(p.name for p in tmp_path.iterdir()) == before  # no output, no partial directory
    assert sorted(p.name for p in run_out[0].iterdir()) == existing
    assert Path(str(world["bag"])).is_file() and Path(str(world["map_yaml"])).is_file()
