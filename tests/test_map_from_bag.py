"""`mapkit map-from-bag`: log-odds mapping with known poses, the recording reader, the command."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from mapkit.cli import main
from mapkit.errors import UsageError
from mapkit.geometry import Pose2D, se2_compose
from mapkit.occupancy import _logodds_numba
from mapkit.occupancy.generate import generate_apartment
from mapkit.occupancy.logodds import (
    GridPlan,
    LogOddsOptions,
    integrate_scans,
    logit,
    occupied_within,
    plan_grid,
    trinary_from_log_odds,
)
from mapkit.occupancy.occmap import FREE, OCCUPIED, UNKNOWN, OccupancyMap, load_map
from mapkit.recordings.mapping import MapFromBagOptions, map_from_bag, map_from_bag_file
from mapkit.recordings.simulate import SimulateOptions, SimulateResult, simulate
from mapkit.recordings.trajectories import Trajectory2D
from mapkit.scans.scanner import ScannerModel
from tests.bagutil import ScanSpec, write_bag
from tests.conftest import shared_path

# a 270 degree scanner mounted 0.15 m ahead, 0.05 m left, turned 0.2 rad: the mount must be used
MOUNTED = ScannerModel.from_increment(
    "mounted", -math.radians(135), math.radians(1.0), 271, 0.05, 12.0, T_base_laser=Pose2D(0.15, 0.05, 0.2)
)


@pytest.fixture(scope="module")
def drive(tmp_path_factory: pytest.TempPathFactory) -> tuple[OccupancyMap, Path, SimulateResult]:
    m = generate_apartment(2, size_m=(8.0, 6.0), seed=0)
    bag = tmp_path_factory.mktemp("drive") / "drive.mcap"
    res = simulate(m, MOUNTED, bag, SimulateOptions(n_scans=80, seed=3), threads=1)
    return m, bag, res


# ------------------------------------------------------------------ the kernel


def _cells_crossed(u0: float, v0: float, u1: float, v1: float, W: int, H: int) -> set[tuple[int, int]]:
    """Brute force: the cells ``(row, col)`` whose open square the segment crosses for a
    positive length (Liang-Barsky against every cell of the grid)."""
    out = set()
    du, dv = u1 - u0, v1 - v0
    for r in range(H):
        for c in range(W):
            t0, t1 = 0.0, 1.0
            ok = True
            for p, q in ((-du, u0 - c), (du, c + 1 - u0), (-dv, v0 - r), (dv, r + 1 - v0)):
                if p == 0:
                    if q <= 0:
                        ok = False
                        break
                    continue
                t = q / p
                if p < 0:
                    t0 = max(t0, t)
                else:
                    t1 = min(t1, t)
            if ok and t1 - t0 > 1e-9:
                out.add((r, c))
    return out


def test_each_beam_frees_exactly_the_cells_it_crosses_and_hits_its_end_cell() -> None:
    rng = np.random.default_rng(0)
    W = H = 24
    res = 0.1
    plan = GridPlan(0.0, 0.0, W, H, res)
    o = LogOddsOptions(resolution_m=res)
    for _ in range(40):
        x, y = rng.uniform(0.3, 2.1, 2)
        yaw, angle = rng.uniform(-math.pi, math.pi, 2)
        r = float(rng.uniform(0.05, 1.5))
        end = (x + r * math.cos(yaw + angle), y + r * math.sin(yaw + angle))
        if not (0 < end[0] < W * res and 0 < end[1] < H * res):
            continue
        g = integrate_scans([[r]], [angle], 0.0, 10.0, [[x, y, yaw]], o, plan=plan)
        u0, v0 = x / res, H - y / res
        u1, v1 = end[0] / res, H - end[1] / res
        end_cell = (math.floor(v1), math.floor(u1))
        crossed = _cells_crossed(u0, v0, u1, v1, W, H)
        freed = {(int(a), int(b)) for a, b in zip(*np.nonzero(g.log_odds < 0), strict=True)}
        hit = {(int(a), int(b)) for a, b in zip(*np.nonzero(g.log_odds > 0), strict=True)}
        assert hit == {end_cell}
        assert freed == crossed - {end_cell}
        np.testing.assert_allclose(g.log_odds[g.log_odds < 0], o.l_free)
        np.testing.assert_allclose(g.log_odds[end_cell], o.l_occ)
        assert set(zip(*np.nonzero(g.observed), strict=True)) == freed | hit


def test_one_update_per_cell_per_scan_hits_first_and_the_clamp() -> None:
    plan = GridPlan(0.0, 0.0, 20, 5, 0.1)
    o = LogOddsOptions(resolution_m=0.1)
    # two beams of one scan end in the same cell at x = 1.55; a third, longer one passes it
    angles = [0.0, 0.001, 0.0]
    ranges = [[1.5, 1.5, 1.8]]
    g = integrate_scans(ranges, angles, 0.0, 10.0, [[0.05, 0.25, 0.0]], o, plan=plan)
    row = g.log_odds[2]
    assert row[15] == pytest.approx(o.l_occ)  # hit once, not twice, and not freed by the third beam
    assert row[18] == pytest.approx(o.l_occ)
    np.testing.assert_allclose(row[:15], o.l_free)  # freed once, however many beams crossed
    np.testing.assert_allclose(row[16:18], o.l_free)
    # 30 scans from the same place: clamped at l_max and l_min
    poses = np.repeat([[0.05, 0.25, 0.0]], 30, 0)
    g = integrate_scans(np.repeat(ranges, 30, 0), angles, 0.0, 10.0, poses, o, plan=plan)
    assert g.log_odds[2, 15] == pytest.approx(o.l_max) and g.log_odds[2, 3] == pytest.approx(o.l_min)
    grid = g.to_map().grid
    assert grid[2, 15] == OCCUPIED and grid[2, 3] == FREE and grid[0, 0] == UNKNOWN


def test_misses_clear_nothing_by_default_and_long_returns_clear_to_max_range() -> None:
    plan = GridPlan(0.0, 0.0, 40, 3, 0.1)
    pose = [[0.05, 0.15, 0.0]]
    g = integrate_scans([[np.inf]], [0.0], 0.0, 10.0, pose, LogOddsOptions(resolution_m=0.1), plan=plan)
    assert not g.observed.any()
    clear = LogOddsOptions(resolution_m=0.1, miss_clear_m=2.0)
    g = integrate_scans([[np.nan]], [0.0], 0.0, 10.0, pose, clear, plan=plan)
    assert np.nonzero(g.log_odds[1] < 0)[0].tolist() == list(range(21))  # up to x = 2.05
    assert not (g.log_odds > 0).any()
    short = LogOddsOptions(resolution_m=0.1, max_range_m=1.0)
    g = integrate_scans([[3.0]], [0.0], 0.0, 10.0, pose, short, plan=plan)
    assert np.nonzero(g.log_odds[1] < 0)[0].tolist() == list(range(11)) and not (g.log_odds > 0).any()
    # a return below range_min is ignored
    g = integrate_scans([[0.5]], [0.0], 1.0, 10.0, pose, LogOddsOptions(resolution_m=0.1), plan=plan)
    assert not g.observed.any()


def test_thresholds_are_map_servers() -> None:
    lo = np.array([[logit(0.65) + 1e-4, logit(0.65) - 1e-4, logit(0.196) + 1e-4, logit(0.196) - 1e-4, 0.0]])
    assert trinary_from_log_odds(lo).tolist() == [[OCCUPIED, UNKNOWN, UNKNOWN, FREE, UNKNOWN]]


def test_grid_covers_poses_and_end_points_with_the_margin() -> None:
    o = LogOddsOptions(resolution_m=0.05, margin_m=0.5)
    plan = plan_grid([[2.0, np.inf]], [0.0, math.pi / 2], 0.0, 10.0, [[1.02, -3.0, math.pi / 2]], o)
    # the pose (1.02, -3) and the end point (1.02, -1); the miss clears nothing
    assert plan.x0_m == pytest.approx(0.50) and plan.y0_m == pytest.approx(-3.5)
    assert (
        plan.x0_m + plan.width_px * 0.05 >= 1.52 - 1e-9 and plan.y0_m + plan.height_px * 0.05 >= -0.5 - 1e-9
    )
    assert plan.width_px == 21 and plan.height_px == 60


def test_too_fine_a_grid_is_refused_before_it_is_allocated(monkeypatch: pytest.MonkeyPatch) -> None:
    def kernel_must_not_run(*_a: object) -> None:
        raise AssertionError("the kernel ran: the grid was allocated")

    monkeypatch.setattr(_logodds_numba, "integrate", kernel_must_not_run)
    ranges, angles, pose = [[5.0]], [0.0], [[0.0, 0.0, 0.0]]
    with pytest.raises(UsageError, match=r"too fine .* use a resolution of ([\d.]+) m or coarser"):
        integrate_scans(ranges, angles, 0.0, 10.0, pose, LogOddsOptions(resolution_m=1e-6))
    # the suggested resolution fits
    o = LogOddsOptions(resolution_m=0.01, max_cells=2_000)
    with pytest.raises(UsageError, match="too fine") as err:
        plan_grid(ranges, angles, 0.0, 10.0, pose, o)
    suggested = float(str(err.value).split("resolution of ")[1].split(" m")[0])
    assert plan_grid(ranges, angles, 0.0, 10.0, pose, LogOddsOptions(resolution_m=suggested, max_cells=2_000))


@pytest.mark.parametrize(
    ("field", "value"),
    [("resolution_m", 0.0), ("l_occ", -1.0), ("l_free", 0.5), ("free_thresh", 0.7), ("miss_clear_m", -1.0)],
)
def test_bad_options_are_one_line_errors(field: str, value: float) -> None:
    with pytest.raises(UsageError):
        LogOddsOptions(**{field: value})


# ------------------------------------------------------------------ association


def test_poses_are_interpolated_along_the_shorter_arc_within_max_dt() -> None:
    traj = Trajectory2D(
        np.array([0, 100, 1000], np.int64),
        np.array([[0.0, 0.0, math.pi - 0.1], [1.0, 2.0, -math.pi + 0.1], [2.0, 2.0, 0.0]]),
        "map",
        "laser",
        "test",
    )
    got = traj.at(np.array([50, 100, 500, -1, 1001], np.int64), max_dt_ns=100)
    np.testing.assert_allclose(got[0, :2], [0.5, 1.0])
    assert abs(abs(got[0, 2]) - math.pi) < 1e-9  # through 180 degrees, not 0
    np.testing.assert_allclose(got[1], [1.0, 2.0, -math.pi + 0.1])  # an exact stamp
    assert np.isnan(got[2:]).all()  # in a gap wider than max_dt, before and after


# ------------------------------------------------------------------ recordings


def test_simulated_drive_gives_the_walls_it_saw_and_free_where_it_drove(
    drive: tuple[OccupancyMap, Path, SimulateResult], tmp_path: Path
) -> None:
    truth, bag, sim = drive
    res = map_from_bag_file(bag, tmp_path / "made.yaml")
    made = load_map(tmp_path / "made.yaml")
    assert res.n_used == res.n_scans == 80 and res.frame_id == "map"
    np.testing.assert_array_equal(made.grid, res.map.grid)
    assert made.mapkit_meta["made_by"] == "mapkit map-from-bag"
    # every wall cell of the made map is a true wall (within one cell) ...
    assert occupied_within(made, truth) >= 0.95
    # ... and the true walls the drive saw are in it: true wall cells within one cell of an
    # end point of a recorded beam, the end points taken from the simulator's own poses
    T_map_laser = se2_compose(sim.trajectory.T_map_base, MOUNTED.T_base_laser.as_array())
    from mapkit.recordings.laserscans import read_scans

    r = read_scans(bag).ranges_m.astype(np.float64)
    a = T_map_laser[:, 2:3] + MOUNTED.angles_array()[None, :]
    ok = np.isfinite(r)
    ends = np.stack([T_map_laser[:, :1] + r * np.cos(a), T_map_laser[:, 1:2] + r * np.sin(a)], axis=-1)[ok]
    rows, cols = truth.world_to_cell(ends)
    seen = np.zeros(truth.grid.shape, np.uint8)
    seen[rows, cols] = 1
    import cv2

    seen_walls = (cv2.dilate(seen, np.ones((3, 3), np.uint8)) > 0) & truth.occupied_mask
    assert seen_walls.sum() > 1000
    assert occupied_within(truth, made, where=seen_walls) >= 0.95
    # free where the robot drove: the base and the laser positions
    for xy in (sim.trajectory.T_map_base[:, :2], T_map_laser[:, :2]):
        rr, cc = made.world_to_cell(xy)
        assert (made.grid[rr, cc] == FREE).all()
    # free space of the made map is free in truth (within one cell of it)
    free_true = cv2.dilate(truth.free_mask.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
    fr, fc = np.nonzero(made.free_mask)
    tr, tc = truth.world_to_cell(made.cell_centers_world(fr, fc))
    inside = truth.in_bounds(tr, tc)
    assert inside.all() and free_true[tr, tc].mean() > 0.999


def test_a_wrong_mount_would_not_agree(drive: tuple[OccupancyMap, Path, SimulateResult]) -> None:
    """The agreement figure tells a right map from a wrong one: the scans at the base poses
    (the mount left out) give walls that are not the true ones."""
    truth, bag, sim = drive
    from mapkit.recordings.laserscans import read_scans

    scans = read_scans(bag)
    sc = scans.scanner
    g = integrate_scans(
        scans.ranges_m, sc.angles_array(), sc.range_min_m, sc.range_max_m, sim.trajectory.T_map_base
    )
    assert occupied_within(g.to_map(), truth) < 0.8


def test_a_bag_without_poses_is_one_line_and_writes_nothing(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.chdir(tmp_path)
    bag = write_bag(tmp_path / "noposes.mcap", "mcap", scans=(ScanSpec(n_messages=3),), chatter=False)
    rc = main(["map-from-bag", str(bag), "-o", "out/map.yaml", "--quiet"])
    err = capsys.readouterr().err
    assert rc == 2
    assert err.count("\n") == 1 and "no poses to map with" in err and "--pose-topic" in err
    assert "Traceback" not in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["noposes.mcap"]


def test_existing_output_is_refused_without_force(
    drive: tuple[OccupancyMap, Path, SimulateResult],
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    _truth, bag, _sim = drive
    monkeypatch.chdir(tmp_path)
    (tmp_path / "map.pgm").write_bytes(b"keep")
    rc = main(["map-from-bag", str(bag), "-o", "map.yaml", "--quiet"])
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1 and "already exists" in err
    assert (tmp_path / "map.pgm").read_bytes() == b"keep" and not (tmp_path / "map.yaml").exists()
    rc = main(["map-from-bag", str(bag), "-o", "map.yaml", "--force", "--quiet", "--resolution", "0.1"])
    out = capsys.readouterr().out
    assert rc == 0 and "wrote" in out
    m = load_map(tmp_path / "map.yaml")
    assert m.resolution_m == 0.1 and m.occupied_mask.any()
    # the recording is never an output, even with --force
    before = bag.read_bytes()
    rc = main(["map-from-bag", str(bag), "-o", str(bag), "--force", "--quiet"])
    assert rc == 2 and "needs a .yaml suffix" in capsys.readouterr().err
    assert bag.read_bytes() == before


def test_too_fine_resolution_on_the_command_line_writes_nothing(
    drive: tuple[OccupancyMap, Path, SimulateResult],
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    _truth, bag, _sim = drive
    monkeypatch.chdir(tmp_path)
    rc = main(["map-from-bag", str(bag), "-o", "fine.yaml", "--resolution", "0.00001", "--quiet"])
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1 and "too fine" in err and "or coarser" in err
    assert list(tmp_path.iterdir()) == []


def test_help_has_examples(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as ex:
        main(["map-from-bag", "--help"])
    assert ex.value.code == 0
    out = capsys.readouterr().out
    assert "examples:" in out and "--pose-topic" in out and "--miss-clear" in out


def test_pose_topic_option_reads_that_topic(drive: tuple[OccupancyMap, Path, SimulateResult]) -> None:
    _truth, bag, _sim = drive
    by_topic = map_from_bag(bag, MapFromBagOptions(pose_topic="/ground_truth"))
    by_tf = map_from_bag(bag, MapFromBagOptions(pose_topic="/tf"))
    assert "/ground_truth" in by_topic.pose_source and "/tf chain" in by_tf.pose_source
    np.testing.assert_array_equal(by_topic.map.grid, by_tf.map.grid)
    with pytest.raises(Exception, match="not in the bag"):
        map_from_bag(bag, MapFromBagOptions(pose_topic="/nothing"))


# ------------------------------------------------------------------ the Intel recording


def test_intel_map_from_the_bag_agrees_with_the_given_map() -> None:
    bag = shared_path("intel", "intel.mcap")
    given = load_map(shared_path("intel", "intel_map.yaml"))
    res = map_from_bag(bag)
    assert res.n_used == res.n_scans == 910
    made_in_given = occupied_within(res.map, given)
    given_in_made = occupied_within(given, res.map)
    assert made_in_given >= 0.90 and given_in_made >= 0.90, (made_in_given, given_in_made)
    # the figures docs/map_from_bag.md reports
    assert made_in_given == pytest.approx(0.961, abs=0.002)
    assert given_in_made == pytest.approx(0.983, abs=0.002)


def test_the_new_core_modules_import_no_heavy_packages() -> None:
    import subprocess
    import sys

    code = (
        "import sys, mapkit.occupancy.logodds, mapkit.recordings.mapping, mapkit.cli.map_from_bag\n"
        "print(','.join(sorted(m for m in sys.modules if m.split('.')[0] in "
        "('torch', 'rosbags', 'matplotlib', 'open3d') or m.startswith('mapkit.evaluate'))))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == ""
