"""`mapkit simulate`: the drive, the recording it writes, and the command."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from mapkit.cli import main
from mapkit.errors import OutputExistsError, UsageError
from mapkit.geometry import Pose2D, se2_compose, wrap_angle
from mapkit.occupancy.generate import bundled_map_path
from mapkit.occupancy.occmap import OccupancyMap, load_map
from mapkit.recordings.laserscans import read_scans
from mapkit.recordings.simulate import DEFAULT_START_NS, SimulateOptions, plan_trajectory, simulate
from mapkit.recordings.trajectories import read_ground_truth, read_pose_topic, read_tf_trajectory
from mapkit.scans.effects import SensorEffects
from mapkit.scans.raycast import Raycaster
from mapkit.scans.sampling import clearance_ok
from mapkit.scans.scanner import ScannerModel, scanner_preset
from tests.conftest import box_map, shared_path

# a 270 degree scanner mounted 0.15 m ahead, 0.05 m left, turned 0.2 rad
MOUNTED = ScannerModel.from_increment(
    "mounted", -math.radians(135), math.radians(1.0), 271, 0.05, 12.0, T_base_laser=Pose2D(0.15, 0.05, 0.2)
)


@pytest.fixture(scope="module")
def apartment() -> OccupancyMap:
    return load_map(bundled_map_path("apartment"))


@pytest.fixture(scope="module")
def run(apartment: OccupancyMap, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, object]:
    out = tmp_path_factory.mktemp("sim") / "run.mcap"
    res = simulate(apartment, MOUNTED, out, SimulateOptions(n_scans=150, seed=4), threads=1)
    return out, res


def test_round_trip_scans_are_the_raycasts_at_the_ground_truth(apartment: OccupancyMap, run: tuple) -> None:
    out, res = run
    assert out.is_file() and sorted(p.name for p in out.parent.iterdir()) == ["run.mcap"]
    scans = read_scans(out)
    gt = read_ground_truth(out)
    assert len(scans) == 150 == res.n and scans.ranges_m.shape == (150, 271)
    assert (gt.frame_id, gt.child_frame_id) == ("map", "laser")
    np.testing.assert_array_equal(gt.stamp_ns, scans.stamp_ns)
    np.testing.assert_array_equal(scans.stamp_ns, DEFAULT_START_NS + 100_000_000 * np.arange(150))
    # the ground truth is the laser's pose: the base pose composed with the mount
    np.testing.assert_allclose(scans.scanner.T_base_laser.as_array(), [0.15, 0.05, 0.2], atol=1e-12)
    base = read_pose_topic(out, "/ground_truth")
    np.testing.assert_allclose(base.xy_yaw, res.trajectory.T_map_base, atol=1e-12)
    want = se2_compose(res.trajectory.T_map_base, [0.15, 0.05, 0.2])
    np.testing.assert_allclose(gt.xy_yaw[:, :2], want[:, :2], atol=1e-9)
    np.testing.assert_allclose(wrap_angle(gt.xy_yaw[:, 2] - want[:, 2]), 0, atol=1e-9)
    # raycasting again at the ground truth with the model read from the bag gives the scans
    recast = Raycaster(apartment).cast(
        gt.xy_yaw, scans.scanner.angles_array(), scans.scanner.range_max_m, threads=1
    )
    recast[(recast < scans.scanner.range_min_m) | (recast > scans.scanner.range_max_m)] = np.inf
    np.testing.assert_array_equal(np.isinf(recast), np.isinf(scans.ranges_m))
    np.testing.assert_allclose(recast[np.isfinite(recast)], scans.ranges_m[np.isfinite(recast)], atol=1e-5)
    # the /tf chain map -> base_link -> laser says the same
    tf = read_tf_trajectory(out, "map", "laser")
    np.testing.assert_allclose(tf.xy_yaw[:, :2], gt.xy_yaw[:, :2], atol=1e-9)


def test_the_drive_keeps_its_clearance_and_is_smooth(apartment: OccupancyMap, run: tuple) -> None:
    _, res = run
    P = res.trajectory.T_map_base
    assert clearance_ok(apartment, P[:, :2], 0.3).all()
    step = np.hypot(*np.diff(P[:, :2], axis=0).T) * 10.0  # m/s at 10 Hz
    assert step.max() <= 0.5 + 1e-9 and step.min() >= 0.09 and step.mean() > 0.4
    assert res.length_m == pytest.approx(step.sum() / 10.0)
    yaw_rate = np.abs(wrap_angle(np.diff(P[:, 2]))) * 10.0
    assert yaw_rate.max() < 3.0  # rad/s: smooth turns, no jumps
    # the heading follows the motion
    motion = np.arctan2(*np.diff(P[:, :2], axis=0)[:, ::-1].T)
    assert np.median(np.abs(wrap_angle(motion - P[1:, 2]))) < 0.15


def test_larger_clearance_on_another_map() -> None:
    m = box_map(80, 60, 0.05)  # a 3.7 x 2.7 m room
    traj = plan_trajectory(m, SimulateOptions(n_scans=300, clearance_m=0.6), np.random.default_rng(1))
    assert clearance_ok(m, traj.T_map_base[:, :2], 0.6).all()
    assert traj.length_m > 0.8 * 0.5 * 29.9  # it keeps driving in a small room


@pytest.mark.parametrize("seed", range(4))
def test_clearance_holds_for_any_seed(seed: int) -> None:
    m = load_map(bundled_map_path("apartment_7rooms"))
    traj = plan_trajectory(
        m, SimulateOptions(n_scans=300, clearance_m=0.25, seed=seed), np.random.default_rng(seed)
    )
    assert clearance_ok(m, traj.T_map_base[:, :2], 0.25).all()


def test_clearance_holds_in_a_real_map() -> None:
    m = load_map(shared_path("intel", "intel_map.yaml"))
    traj = plan_trajectory(m, SimulateOptions(n_scans=300, clearance_m=0.3), np.random.default_rng(0))
    assert clearance_ok(m, traj.T_map_base[:, :2], 0.3).all()
    assert traj.length_m > 0.7 * 0.5 * 29.9


def test_a_room_too_small_to_drive_in() -> None:
    m = box_map(22, 14, 0.1)  # free 1.6 x 0.8 m: 0.2 m clearance leaves under 1 m to drive
    with pytest.raises(UsageError, match=r"reaches only 0\.\d+ m: too small to drive in"):
        plan_trajectory(m, SimulateOptions(n_scans=50, clearance_m=0.2), np.random.default_rng(0))


def test_same_seed_same_recording(apartment: OccupancyMap, tmp_path: Path) -> None:
    opts = SimulateOptions(n_scans=40, seed=9, effects=SensorEffects(noise_sigma_m=0.02, dropout_prob=0.05))
    a = simulate(apartment, MOUNTED, tmp_path / "a.mcap", opts, threads=1)
    b = simulate(apartment, MOUNTED, tmp_path / "b.mcap", opts, threads=2)
    assert (tmp_path / "a.mcap").read_bytes() == (tmp_path / "b.mcap").read_bytes()
    np.testing.assert_array_equal(a.trajectory.T_map_base, b.trajectory.T_map_base)
    c = simulate(apartment, MOUNTED, tmp_path / "c.mcap", SimulateOptions(n_scans=40, seed=10), threads=1)
    assert not np.array_equal(c.trajectory.T_map_base, a.trajectory.T_map_base)


def test_noise_and_dropouts(apartment: OccupancyMap, tmp_path: Path) -> None:
    fx = SensorEffects(noise_sigma_m=0.03, dropout_prob=0.1)
    simulate(
        apartment, MOUNTED, tmp_path / "n.mcap", SimulateOptions(n_scans=30, seed=2, effects=fx), threads=1
    )
    simulate(apartment, MOUNTED, tmp_path / "c.mcap", SimulateOptions(n_scans=30, seed=2), threads=1)
    noisy, clean = read_scans(tmp_path / "n.mcap").ranges_m, read_scans(tmp_path / "c.mcap").ranges_m
    both = np.isfinite(noisy) & np.isfinite(clean)
    assert np.std(noisy[both] - clean[both]) == pytest.approx(0.03, rel=0.15)
    dropped = np.isinf(noisy) & np.isfinite(clean)
    assert dropped.sum() / np.isfinite(clean).sum() == pytest.approx(0.1, abs=0.03)


def test_people_and_boxes_stand_near_the_route(apartment: OccupancyMap, tmp_path: Path) -> None:
    opts = SimulateOptions(n_scans=60, seed=5, people=4, boxes=3)
    res = simulate(apartment, MOUNTED, tmp_path / "o.mcap", opts, threads=1)
    assert res.obstacles_placed + res.obstacles_unplaced == 7 and res.obstacles_placed >= 5
    plain = simulate(apartment, MOUNTED, tmp_path / "p.mcap", SimulateOptions(n_scans=60, seed=5), threads=1)
    np.testing.assert_array_equal(res.trajectory.T_map_base, plain.trajectory.T_map_base)  # same drive
    busy, empty = read_scans(tmp_path / "o.mcap").ranges_m, read_scans(tmp_path / "p.mcap").ranges_m
    shorter = np.where(np.isfinite(empty), busy < empty - 1e-4, np.isfinite(busy))
    assert shorter.mean() > 0.005  # the obstacles are seen ...
    assert not (busy > empty + 1e-4).any()  # ... and never make a beam longer
    # the same obstacles in consecutive scans: the changes persist over time
    assert shorter.any(axis=1).mean() > 0.5


def test_start_point_and_duration(apartment: OccupancyMap) -> None:
    opts = SimulateOptions(duration_s=5.0, rate_hz=4.0, start_xy=(6.0, 6.0), speed_m_s=0.3)
    traj = plan_trajectory(apartment, opts, np.random.default_rng(0))
    assert traj.T_map_base.shape == (20, 3)
    np.testing.assert_array_equal(np.diff(traj.stamp_ns), 250_000_000)
    assert np.hypot(*(traj.T_map_base[0, :2] - [6.0, 6.0])) < 0.1


def test_bad_options_and_maps(apartment: OccupancyMap, tmp_path: Path) -> None:
    for kw, msg in [
        ({"duration_s": 0}, "duration"),
        ({"rate_hz": -1}, "rate"),
        ({"n_scans": 0}, "number of scans"),
        ({"speed_m_s": math.inf}, "speed"),
        ({"clearance_m": 0}, "clearance"),
        ({"people": -1}, "people"),
        ({"unknown": "maybe"}, "unknown"),
    ]:
        with pytest.raises(UsageError, match=msg):
            SimulateOptions(**kw)  # type: ignore[arg-type]
    solid = OccupancyMap(grid=np.full((20, 20), 100, np.int8), resolution_m=0.1, origin=Pose2D())
    with pytest.raises(UsageError, match=r"no free space with 0.3 m clearance .*nowhere to drive"):
        simulate(solid, MOUNTED, tmp_path / "x.mcap", SimulateOptions(n_scans=5))
    with pytest.raises(UsageError, match=r"start \(100, 100\) m is not in a free cell"):
        simulate(apartment, MOUNTED, tmp_path / "x.mcap", SimulateOptions(n_scans=5, start_xy=(100.0, 100.0)))
    with pytest.raises(UsageError, match=r"name it \*\.mcap"):
        simulate(apartment, MOUNTED, tmp_path / "x.bag", SimulateOptions(n_scans=5))
    assert list(tmp_path.iterdir()) == []


def test_output_is_atomic_and_not_overwritten(apartment: OccupancyMap, tmp_path: Path) -> None:
    out = tmp_path / "run.mcap"
    out.write_bytes(b"keep")
    with pytest.raises(OutputExistsError):
        simulate(apartment, MOUNTED, out, SimulateOptions(n_scans=5))

    def boom(stage: str, done: int, total: int) -> None:
        if stage == "write":
            raise RuntimeError("killed while writing")

    with pytest.raises(RuntimeError, match="killed"):
        simulate(apartment, MOUNTED, out, SimulateOptions(n_scans=150), force=True, progress=boom)
    assert out.read_bytes() == b"keep" and sorted(p.name for p in tmp_path.iterdir()) == ["run.mcap"]
    seen: list[tuple[str, int, int]] = []
    simulate(
        apartment, MOUNTED, out, SimulateOptions(n_scans=5), force=True, progress=lambda *a: seen.append(a)
    )
    assert seen[-1] == ("write", 5, 5) and ("raycast", 5, 5) in seen
    assert len(read_scans(out)) == 5


def test_missing_parent_directories_are_made(apartment: OccupancyMap, tmp_path: Path) -> None:
    out = tmp_path / "runs" / "today" / "a.mcap"
    simulate(apartment, MOUNTED, out, SimulateOptions(n_scans=5), threads=1)
    assert len(read_scans(out)) == 5
    assert sorted(p.name for p in out.parent.iterdir()) == ["a.mcap"]


def test_scanner_without_even_beams_is_refused(apartment: OccupancyMap, tmp_path: Path) -> None:
    odd = ScannerModel("odd", (0.0, 0.1, 0.3), 0.1, 5.0)
    with pytest.raises(UsageError, match="evenly spaced"):
        simulate(apartment, odd, tmp_path / "x.mcap", SimulateOptions(n_scans=5))


# -- the command -------------------------------------------------------------------------------------


def test_cli_help(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as e:
        main(["simulate", "--help"])
    assert e.value.code == 0
    text = capsys.readouterr().out
    assert "examples:" in text and "mapkit simulate --map clean.yaml" in text and "--scanner-from" in text


def test_cli_writes_a_recording(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.chdir(tmp_path)
    args = ["--scans", "20", "--scanner", "sick-lms200", "--seed", "3", "--threads", "1", "--quiet"]
    rc = main(["simulate", *args, "--noise-sigma", "0.01", "--people", "2", "-o", "run.mcap"])
    assert rc == 0
    out = capsys.readouterr().out
    assert "wrote   run.mcap (/scan 20 x 181" in out and "map     " in out
    assert read_scans(tmp_path / "run.mcap").ranges_m.shape == (20, 181)
    assert scanner_preset("sick-lms200").beam_count == 181
    # an existing output needs --force
    assert main(["simulate", "--scans", "5", "-o", "run.mcap", "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert err == "mapkit: error: run.mcap: already exists (use --force to overwrite)"


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--scans", "0"], "argument --scans: must be a whole number >= 1, got '0'"),
        (["-o", "run.bag"], r"run.bag: the recording is a bare MCAP file"),
        (["--map", "nope.yaml"], "nope.yaml"),
        (["--start", "x"], "argument --start: expected X,Y"),
        (["--start", "1,nan"], "argument --start: expected X,Y"),
        (["--start", "100,100"], r"start \(100, 100\) m is not in a free cell"),
        (["--speed", "-1"], "argument --speed: must be a number > 0"),
        (["--threads", "0"], "argument --threads: must be a whole number >= 1"),
        (["--scanner", "nope"], "unknown scanner preset 'nope'"),
        (["--scanner-from", "missing.mcap"], "bag not found"),
        (["--scans", "5", "--duration", "3"], "not allowed with argument"),
        (["--scans", "five"], "argument --scans: expected a whole number, got 'five'"),
    ],
)
def test_cli_bad_input_is_one_line(
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
    args: list[str],
    message: str,
) -> None:
    monkeypatch.chdir(tmp_path)
    try:
        rc = main(["simulate", "--quiet", *args])
    except SystemExit as e:  # argparse's own errors
        rc = int(e.code or 0)
    assert rc == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and err.startswith("mapkit") and "error:" in err
    import re

    assert re.search(message, err), err
    assert not list(tmp_path.glob("*.mcap"))
