"""The tracker: a drive out of one of two twin rooms resolves the ambiguity; a kidnap is lost."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from mapkit.errors import UsageError
from mapkit.geometry import Pose2D, se2_compose, se2_inverse
from mapkit.localize.pipeline import LocalizerOptions, MapLocalizer
from mapkit.localize.track import Tracker, TrackerOptions, relative_motion, scan_motion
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


def test_bad_tracker_options_are_refused() -> None:
    with pytest.raises(UsageError, match="gate_m"):
        TrackerOptions(gate_m=-1.0)
    with pytest.raises(UsageError, match="lost_after"):
        TrackerOptions(lost_after=0)
