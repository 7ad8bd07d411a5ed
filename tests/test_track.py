"""The tracker: a drive out of one of two twin rooms resolves the ambiguity; a kidnap is lost."""

from __future__ import annotations

import csv
import itertools
import json
import math
from pathlib import Path

import numpy as np
import pytest

from mapkit.errors import UsageError
from mapkit.geometry import Pose2D, se2_compose, se2_inverse, wrap_angle
from mapkit.localize.pipeline import LocalizerOptions, MapLocalizer
from mapkit.localize.track import Track, Tracker, TrackerOptions, relative_motion, scan_motion
from mapkit.occupancy.occmap import FREE, OCCUPIED, UNKNOWN, OccupancyMap
from mapkit.scans.effects import SensorEffects
from mapkit.scans.scanner import ScannerModel
from mapkit.scans.synth import ScanMaker

SCANNER = ScannerModel(
    name="t360", angles_rad=tuple(np.linspace(-math.pi, math.pi, 180, endpoint=False)),
    range_min_m=0.05, range_max_m=12.0,
)  # fmt: skip
RES = 0.05
H = 110


def twin_rooms_and_corridor() -> OccupancyMap:
    """Two identical 3 x 2.8 m rooms (a shelf, a cupboard), each with a door in its south wall
    onto one corridor that runs 4 m further west than room A and ends at room B's east wall."""
    grid = np.full((H, 300), UNKNOWN, dtype=np.int8)
    grid[63:88, 3:228] = OCCUPIED
    grid[66:85, 6:225] = FREE  # the corridor, 0.95 m wide
    for x0 in (85, 160):
        room = np.full((61, 65), OCCUPIED, dtype=np.int8)
        room[2:-2, 2:-2] = FREE
        room[10:14, 10:30] = OCCUPIED  # a shelf
        room[35:50, 45:49] = OCCUPIED  # a cupboard
        grid[5:66, x0 : x0 + 65] = room
        grid[63:66, x0 + 25 : x0 + 40] = FREE  # the door
    return OccupancyMap(grid=grid, resolution_m=RES, origin=Pose2D())


def _xy(col: float, row: float) -> tuple[float, float]:
    return col * RES, (H - row) * RES


def _drive(points: list[tuple[float, float]], step_m: float = 0.2) -> np.ndarray:
    """Poses every ``step_m`` along the polyline of (col, row) points, facing along it."""
    xy = np.array([_xy(c, r) for c, r in points])
    out = []
    for a, b in itertools.pairwise(xy):
        n = max(1, int(np.hypot(*(b - a)) / step_m))
        yaw = math.atan2(b[1] - a[1], b[0] - a[0])
        for t in np.arange(n) / n:
            out.append([*(a + t * (b - a)), yaw])
    return np.array(out)


@pytest.fixture(scope="module")
def world() -> tuple[OccupancyMap, MapLocalizer]:
    m = twin_rooms_and_corridor()
    loc = MapLocalizer(m, SCANNER, options=LocalizerOptions(surface="boundary"))
    return m, loc.with_rule(loc.rule.with_confidence(0.6, 0.0, 3.0))


def _scans(m: OccupancyMap, poses: np.ndarray, seed: int) -> np.ndarray:
    maker = ScanMaker(m, SCANNER, SensorEffects(noise_sigma_m=0.01), threads=1)
    return maker.scans_at(SCANNER.laser_poses(poses), np.random.default_rng(seed), encode=False)


def _odometry(poses: np.ndarray, seed: int) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    u = relative_motion(poses[:-1], poses[1:])
    return [x + rng.normal(0.0, [0.01, 0.01, 0.005]) for x in u]


def _run(loc: MapLocalizer, scans: np.ndarray, motions: list[np.ndarray | None]) -> list:  # type: ignore[type-arg]
    tr = Tracker(loc)
    return [tr.step(s, u) for s, u in zip(scans, [None, *motions], strict=True)]


def test_a_drive_out_of_twin_rooms_is_fixed_once_the_corridor_tells_them_apart(
    world: tuple[OccupancyMap, MapLocalizer],
) -> None:
    m, loc = world
    # from room A's middle to its door, out into the corridor and west along it
    poses = _drive([(117, 30), (117.5, 58), (117.5, 75), (60, 75), (20, 75)])
    scans = _scans(m, poses, seed=1)
    single = loc.localize(scans[:1])
    assert single.ambiguous is not None and single.ambiguous[0]  # one scan cannot tell the rooms apart
    steps = _run(loc, scans, _odometry(poses, seed=2))
    states = [s.state for s in steps]
    assert states[0] == "searching"
    assert "fixed" in states, states
    first = states.index("fixed")
    assert steps[first].fixed_now and sum(s.fixed_now for s in steps) == 1  # one /initialpose
    assert first < len(states) - 5
    for s, gt in zip(steps, poses, strict=True):  # never a wrong fix
        if s.state == "fixed":
            assert math.hypot(*(s.pose[:2] - gt[:2])) < 0.25
    fixed = np.array([s.pose for s in steps if s.state == "fixed"])
    truth = poses[[s.state == "fixed" for s in steps]]
    assert np.median(np.hypot(*(fixed[:, :2] - truth[:, :2]).T)) < 0.03


def test_a_kidnapped_robot_is_lost_and_fixed_again(world: tuple[OccupancyMap, MapLocalizer]) -> None:
    m, loc = world
    before = _drive([(117.5, 58), (117.5, 75), (40, 75)])
    after = _drive([(192, 30), (192.5, 58), (192.5, 75), (215, 75)])  # put down in room B, driving out
    poses = np.vstack([before, after])
    scans = _scans(m, poses, seed=3)
    motions = _odometry(poses, seed=4)
    k = len(before)
    motions[k - 1] = np.array([0.2, 0.0, 0.0])  # the odometry saw a small step, not the jump
    steps = _run(loc, scans, motions)
    states = [s.state for s in steps]
    assert "fixed" in states[:k]
    assert "lost" in states[k : k + 3], states[k:]
    lost = states.index("lost")
    assert states[lost + 1] == "searching"  # twin rooms again: no fix until the door tells them apart
    again = [i for i in range(lost, len(states)) if states[i] == "fixed"]
    assert again, states[k:]
    for i in again:
        assert math.hypot(*(steps[i].pose[:2] - poses[i, :2])) < 0.25


def test_scan_to_scan_motion_recovers_a_step_and_refuses_a_poor_match() -> None:
    pytest.importorskip("open3d")
    m = twin_rooms_and_corridor()
    a, b = np.array([(*_xy(60, 75), 0.0)]), np.array([(*_xy(60, 75), 0.0)])
    b[0, 0] -= 0.3
    b[0, 2] += 0.1
    ra, rb = _scans(m, np.vstack([a, b]), seed=5)
    angles = np.asarray(SCANNER.angles_rad)

    def pts(r: np.ndarray) -> np.ndarray:
        ok = np.isfinite(r)
        return np.column_stack([r[ok] * np.cos(angles[ok]), r[ok] * np.sin(angles[ok])])

    u = scan_motion(pts(ra), pts(rb))
    truth = se2_compose(se2_inverse(a[0]), b[0])
    assert u is not None and np.allclose(u, truth, atol=[0.05, 0.05, 0.02])
    assert scan_motion(pts(ra), pts(ra)[:5]) is None


def test_a_healthy_fix_searches_less_often_and_stays_right(world: tuple[OccupancyMap, MapLocalizer]) -> None:
    m, loc = world
    poses = _drive([(117, 30), (117.5, 58), (117.5, 75), (60, 75), (20, 75)])
    scans = _scans(m, poses, seed=1)
    calls = {"n": 0}
    propose = loc.proposer.propose

    def counted(*a: object, **k: object) -> np.ndarray:
        calls["n"] += 1
        return propose(*a, **k)  # type: ignore[arg-type]

    loc.proposer.propose = counted  # type: ignore[method-assign]
    try:
        tr = Tracker(loc, TrackerOptions(search_every=4))
        steps = [tr.step(s, u) for s, u in zip(scans, [None, *_odometry(poses, seed=2)], strict=True)]
    finally:
        loc.proposer.propose = propose  # type: ignore[method-assign]
    fixed = [i for i, s in enumerate(steps) if s.state == "fixed"]
    assert fixed and calls["n"] < len(steps) - len(fixed) // 2  # fewer searches than scans
    for i in fixed:
        assert math.hypot(*(steps[i].pose[:2] - poses[i, :2])) < 0.25


def test_a_healthy_fix_looks_for_rivals_near_its_heading_and_a_kidnap_everywhere(
    world: tuple[OccupancyMap, MapLocalizer],
) -> None:
    m, loc = world
    before = _drive([(117.5, 58), (117.5, 75), (40, 75)])
    after = _drive([(192, 30), (192.5, 58), (192.5, 75), (215, 75)])
    poses = np.vstack([before, after])
    scans = _scans(m, poses, seed=3)
    motions = _odometry(poses, seed=4)
    k = len(before)
    motions[k - 1] = np.array([0.2, 0.0, 0.0])  # the kidnap: odometry saw a small step
    yaws: list[float | None] = []
    propose = loc.proposer.propose

    def seen(pts: np.ndarray, yaw: float | None, r: np.ndarray | None = None) -> np.ndarray:
        yaws.append(yaw)
        return propose(pts, yaw, r)

    loc.proposer.propose = seen  # type: ignore[method-assign]
    try:
        tr = Tracker(loc, TrackerOptions(full_search_every=5))
        steps, asked = [], []
        for s, u in zip(scans, [None, *motions], strict=True):
            steps.append(tr.step(s, u))
            asked.append(yaws[-1] if yaws else None)
    finally:
        loc.proposer.propose = propose  # type: ignore[method-assign]
    states = [s.state for s in steps]
    healthy = [i for i in range(1, k) if states[i - 1] == "fixed" and states[i] == "fixed"]
    near = [i for i in healthy if asked[i] is not None]  # near the fix's heading
    assert len(near) >= 0.6 * len(healthy) > 0, (len(near), len(healthy))
    for i in near:
        assert (i + 1) % 5 != 0  # every 5th scan searches every heading
        assert abs(wrap_angle(asked[i] - poses[i, 2])) < math.radians(5)  # type: ignore[operator]
    assert any(asked[i] is None for i in healthy if (i + 1) % 5 == 0)
    assert asked[k] is None  # the prediction no longer explains the scan: every heading
    assert "lost" in states[k : k + 3], states[k:]


def test_a_fix_survives_a_scan_match_turned_90_degrees_and_an_unknown_motion_at_a_turn(
    world: tuple[OccupancyMap, MapLocalizer],
) -> None:
    m, loc = world
    poses = _drive([(117, 30), (117.5, 58), (117.5, 75), (40, 75), (20, 75), (20, 60)])
    scans = _scans(m, poses, seed=1)
    motions: list[np.ndarray | None] = list(relative_motion(poses[:-1], poses[1:]))
    first = next(i for i, s in enumerate(_run(loc, scans, motions)) if s.state == "fixed")  # type: ignore[arg-type]
    turn = [i for i in range(1, len(poses)) if abs(wrap_angle(poses[i, 2] - poses[i - 1, 2])) > 1.0][-1]
    bad = first + 2
    assert bad < turn - 2, (first, turn)
    u = motions[bad - 1]
    assert u is not None
    motions[bad - 1] = u + np.array([0.0, 0.0, math.pi / 2])  # scan matching turned it 90 degrees
    motions[turn - 1] = None  # and failed at the corner (a 90 degree turn)
    tr = Tracker(loc, TrackerOptions())
    steps = [tr.step(s, mu, from_scans=True) for s, mu in zip(scans, [None, *motions], strict=True)]
    states = [s.state for s in steps]
    assert "lost" not in states[first:], states[first:]
    assert states[bad] == "searching"  # the fix continued outside the motion's gate: not sure here
    assert states[turn] == "fixed" and all(s == "fixed" for s in states[bad + 1 :]), states
    for i in range(first, len(states)):
        if states[i] == "fixed":
            assert math.hypot(*(steps[i].pose[:2] - poses[i, :2])) < 0.25


def test_a_track_keeps_where_the_motion_puts_it_unless_another_place_is_clearly_better(
    world: tuple[OccupancyMap, MapLocalizer],
) -> None:
    _, loc = world
    pred = np.array([2.0, 2.0, 0.0])
    poses = np.array([[2.01, 2.0, 0.0], [2.7, 2.0, 0.0]])  # its refined prediction; a place 0.7 m on
    for rival, expect in ((0.90, 0), (0.95, 1)):
        t = Track(pred.copy(), 0.9)
        tr = Tracker(loc, TrackerOptions(switch_gap=0.05), tracks=[t])
        tr._associate([pred], poses, np.array([0.87, rival]), 1.5, 0.5, 0.25)
        assert np.allclose(t.pose, poses[expect]), (rival, t.pose)
        assert t.score == pytest.approx([0.87, rival][expect])
    t = Track(pred.copy(), 0.9)
    tr = Tracker(loc, TrackerOptions(switch_gap=0.0), tracks=[t])
    tr._associate([pred], poses, np.array([0.87, 0.90]), 1.5, 0.5, 0.25)  # 0: the best score in the gate
    assert np.allclose(t.pose, poses[1])


def test_bad_tracker_options_are_refused() -> None:
    with pytest.raises(UsageError, match="gate_m"):
        TrackerOptions(gate_m=-1.0)
    with pytest.raises(UsageError, match="lost_after"):
        TrackerOptions(lost_after=0)
    with pytest.raises(UsageError, match="search_every"):
        TrackerOptions(search_every=0)
    with pytest.raises(UsageError, match="switch_gap"):
        TrackerOptions(switch_gap=math.nan)
    with pytest.raises(UsageError, match="full_search_every"):
        TrackerOptions(full_search_every=0)


# -------------------------------------------------------------- recordings and the command


def _recording(tmp: Path, *, tf_parent: str | None) -> tuple[Path, Path, np.ndarray]:
    """The twin-room drive as a recording (``tf_parent="odom"``: perfect odometry on /tf)."""
    from mapkit.occupancy.occmap import save_map
    from mapkit.recordings.writer import RecordingFrames, write_recording

    m = twin_rooms_and_corridor()
    map_yaml = save_map(m, tmp / "twins.yaml", force=True)[0]
    poses = _drive([(117, 30), (117.5, 58), (117.5, 75), (60, 75)])
    scans = _scans(m, poses, seed=11).astype(np.float32)
    stamps = 1_700_000_000_000_000_000 + np.arange(len(poses), dtype=np.int64) * 500_000_000
    bag = write_recording(
        tmp / f"drive_{tf_parent}.mcap", stamp_ns=stamps, ranges_m=SCANNER.encode_no_return(scans),
        T_map_base=poses, scanner=SCANNER, frames=RecordingFrames(tf_parent=tf_parent), ground_truth_map=m,
    )  # fmt: skip
    return bag, map_yaml, poses


FAST = ["--calibration-scans", "40", "--threads", "1", "--quiet"]


@pytest.mark.parametrize("motion", ["odom", "scan"])
def test_localize_track_writes_states_and_one_initialpose_per_fix(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], motion: str
) -> None:
    from mapkit.cli import main
    from mapkit.localize.run import POSES_CSV_COLUMNS, TRACK_CSV_COLUMNS

    bag, map_yaml, poses = _recording(tmp_path, tf_parent="odom")
    out = tmp_path / f"out_{motion}"
    args = ["localize", str(bag), "--map", str(map_yaml), "--track", "--motion", motion, "-o", str(out)]
    assert main([*args, *FAST]) == 0
    text = capsys.readouterr().out
    assert "track    motion " + motion in text and "first fix at scan" in text, text
    rows = list(csv.DictReader((out / "poses.csv").open()))
    assert tuple(rows[0].keys()) == POSES_CSV_COLUMNS + TRACK_CSV_COLUMNS
    states = [r["state"] for r in rows]
    assert set(states) <= {"searching", "fixed", "lost"} and "fixed" in states
    for r, gt in zip(rows, poses, strict=True):
        if r["state"] == "fixed":
            assert math.hypot(float(r["track_x_m"]) - gt[0], float(r["track_y_m"]) - gt[1]) < 0.25
    s = json.loads((out / "summary.json").read_text())
    tr = s["track"]
    assert tr["motion"] == motion and tr["first_fix"]["scans"] == states.index("fixed") + 1
    assert tr["fixes"] == s["counts"]["initialposes"] >= 1  # /initialpose once per fix, not per scan


def test_odometry_is_read_from_tf_and_from_an_odometry_topic_and_checked(tmp_path: Path) -> None:
    from mapkit.recordings.bagfile import BagError
    from mapkit.recordings.trajectories import read_odometry
    from tests.bagutil import PoseTopic, ScanSpec, write_bag

    bag, _, poses = _recording(tmp_path, tf_parent="odom")
    odo = read_odometry(bag)
    assert odo is not None and len(odo) == len(poses)
    np.testing.assert_allclose(odo.xy_yaw[:, :2], poses[:, :2], atol=1e-6)
    assert np.abs(wrap_angle(odo.xy_yaw[:, 2] - poses[:, 2])).max() < 1e-6
    plain, _, _ = _recording(tmp_path, tf_parent=None)  # map -> base_link on /tf: ground truth, not odometry
    assert read_odometry(plain) is None
    t0 = 1_700_000_000_000_000_000
    topic = PoseTopic(
        "/odom", "Odometry", "odom", "base_link", tuple((t0 + k * 10**8, 0.1 * k, 0.0, 0.0) for k in range(5))
    )
    ok = write_bag(tmp_path / "odom.mcap", "mcap", scans=(ScanSpec(),), poses=(topic,))
    odo = read_odometry(ok)
    assert odo is not None and np.allclose(odo.xy_yaw[:, 0], 0.1 * np.arange(5))
    logs = tuple(t0 + k * 10**8 for k in range(5))  # logged in order, the 2nd stamped before the 1st
    shuffled = PoseTopic(
        "/odom", "Odometry", "odom", "base_link", (topic.poses[1], topic.poses[0], *topic.poses[2:]), logs
    )
    bad = write_bag(tmp_path / "odom_back.mcap", "mcap", scans=(ScanSpec(),), poses=(shuffled,))
    with pytest.raises(BagError, match="not monotonic in time"):
        read_odometry(bad)


def test_motion_odom_without_odometry_is_one_line_and_writes_nothing(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from mapkit.cli import main

    bag, map_yaml, _ = _recording(tmp_path, tf_parent=None)
    out = tmp_path / "never"
    args = ["localize", str(bag), "--map", str(map_yaml), "--track", "--motion", "odom", "-o", str(out)]
    assert main([*args, *FAST]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--motion odom" in err and "has no odometry" in err, err
    assert not out.exists()
    with pytest.raises(SystemExit) as e:
        main(["localize", str(bag), "--map", str(map_yaml), "--motion", "fast", *FAST])
    assert e.value.code == 2 and "invalid choice" in capsys.readouterr().err
