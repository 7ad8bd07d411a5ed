"""De-skewing by ``time_increment``: a scan taken while turning, straightened with the motion."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from mapkit.geometry import Pose2D, wrap_angle
from mapkit.localize.pipeline import LocalizerOptions, MapLocalizer
from mapkit.localize.scan_deskew import deskew_ranges
from mapkit.localize.track import relative_motion, track_scans
from mapkit.occupancy.occmap import FREE, OCCUPIED, OccupancyMap
from mapkit.scans.effects import SensorEffects
from mapkit.scans.scanner import ScannerModel
from mapkit.scans.synth import ScanMaker

SCANNER = ScannerModel(
    name="spinning", angles_rad=tuple(np.linspace(-math.pi, math.pi, 180, endpoint=False)),
    range_min_m=0.05, range_max_m=12.0,
)  # fmt: skip
SWEEP_S = 0.1  # one turn of the mirror
BEAM_DT_S = SWEEP_S / 180
SPIN_RAD_S = math.pi  # the robot turns at 180 deg/s: 18 deg during one sweep


def room() -> OccupancyMap:
    """A 6 x 4 m room with an L-shaped cupboard and a pillar: one place, no twin."""
    g = np.full((90, 130), OCCUPIED, dtype=np.int8)
    g[5:85, 5:125] = FREE
    g[20:50, 20:26] = OCCUPIED
    g[44:50, 20:45] = OCCUPIED
    g[60:66, 90:96] = OCCUPIED
    return OccupancyMap(grid=g, resolution_m=0.05, origin=Pose2D())


def _spin(n: int, start: tuple[float, float, float], v_m_s: float, period_s: float) -> np.ndarray:
    """``(n, 3)`` base poses every ``period_s`` of a robot driving at ``v_m_s`` and turning at
    :data:`SPIN_RAD_S` (a circle), and the same function of time for any time."""
    return _at(np.arange(n) * period_s, start, v_m_s)


def _at(t_s: np.ndarray, start: tuple[float, float, float], v_m_s: float) -> np.ndarray:
    x0, y0, a0 = start
    w = SPIN_RAD_S
    a = a0 + w * t_s
    return np.column_stack(
        [x0 + v_m_s / w * (np.sin(a) - math.sin(a0)), y0 - v_m_s / w * (np.cos(a) - math.cos(a0)), a]
    )


def _skewed_scans(
    m: OccupancyMap, t_s: np.ndarray, start: tuple[float, float, float], v: float
) -> np.ndarray:
    """``(N, B)`` scans whose beam ``j`` leaves from the pose at ``t + j * BEAM_DT_S``."""
    maker = ScanMaker(m, SCANNER, SensorEffects(noise_sigma_m=0.005), threads=1)
    b = len(SCANNER.angles_rad)
    out = np.empty((t_s.size, b))
    rng = np.random.default_rng(0)
    for i, t in enumerate(t_s):
        poses = _at(t + np.arange(b) * BEAM_DT_S, start, v)
        out[i] = maker.scans_at(poses, rng, encode=False)[np.arange(b), np.arange(b)]
    return out


def test_a_scan_taken_while_turning_reads_as_the_scan_of_a_still_laser() -> None:
    m = room()
    start = (3.5, 1.5, 0.3)
    skewed = _skewed_scans(m, np.zeros(1), start, 0.3)[0]
    still = ScanMaker(m, SCANNER, SensorEffects(noise_sigma_m=0.005), threads=1).scans_at(
        np.array([start]), np.random.default_rng(1), encode=False
    )[0]
    ahead = _at(np.array([0.2]), start, 0.3)[0]
    u = relative_motion(np.array(start), ahead)  # the motion over the next 0.2 s, as odometry says
    straight = deskew_ranges(skewed, np.asarray(SCANNER.angles_rad), BEAM_DT_S, u, 0.2)
    both = np.isfinite(still) & np.isfinite(straight)
    assert both.sum() >= 175
    assert np.median(np.abs(straight[both] - still[both])) < 0.01
    assert np.median(np.abs(skewed[both] - still[both])) > 0.05  # it was bent
    loc = MapLocalizer(m, SCANNER, options=LocalizerOptions(surface="boundary"))
    at = np.array([[start]])
    s_skewed = loc.scorer.score(skewed[None], at)[0, 0]
    s_straight = loc.scorer.score(straight[None], at)[0, 0]
    assert s_straight > 0.95 > s_skewed + 0.1, (s_straight, s_skewed)
    # no motion, or no time between beams: the scan as it is
    assert np.array_equal(deskew_ranges(skewed, SCANNER.angles_rad, 0.0, u, 0.2), skewed)
    assert np.array_equal(deskew_ranges(skewed, SCANNER.angles_rad, BEAM_DT_S, np.zeros(3), 0.2), skewed)
    with pytest.raises(ValueError, match="ranges for"):
        deskew_ranges(skewed[:-1], SCANNER.angles_rad, BEAM_DT_S, u, 0.2)


def test_the_tracker_deskews_each_scan_by_the_motion_and_is_more_accurate() -> None:
    m = room()
    start, v, period = (3.5, 1.5, 0.3), 0.3, 0.2
    t = np.arange(25) * period
    truth = _spin(t.size, start, v, period)
    scans = _skewed_scans(m, t, start, v)
    stamps = (t * 1e9).astype(np.int64)
    loc = MapLocalizer(m, SCANNER, options=LocalizerOptions(surface="boundary"))
    loc = loc.with_rule(loc.rule.with_confidence(0.6, 0.0, 3.0))

    def errors(**kw: object) -> tuple[np.ndarray, np.ndarray, list[str]]:
        run = track_scans(loc, scans, odometry=truth, **kw)  # type: ignore[arg-type]
        fixed = np.array([s == "fixed" for s in run.states])
        d = np.hypot(*(run.poses[fixed, :2] - truth[fixed, :2]).T)
        a = np.degrees(np.abs(wrap_angle(run.poses[fixed, 2] - truth[fixed, 2])))
        return d, a, list(run.states)

    _, a0, _ = errors()
    d1, a1, states = errors(beam_dt_s=BEAM_DT_S, stamps_ns=stamps)
    assert states.count("fixed") >= 20, states
    assert np.median(d1) < 0.02 and np.median(a1) < 0.5, (np.median(d1), np.median(a1))
    assert np.median(a1) < 0.5 * np.median(a0), (np.median(a1), np.median(a0))  # the bend was 18 deg


def test_localize_track_reads_time_increment_and_deskews(tmp_path: Path) -> None:
    from mapkit.cli import main
    from mapkit.occupancy.occmap import save_map
    from mapkit.recordings.laserscans import read_scans
    from mapkit.recordings.writer import RecordingFrames, write_recording

    m = room()
    start, v, period = (3.5, 1.5, 0.3), 0.3, 0.2
    t = np.arange(12) * period
    truth = _spin(t.size, start, v, period)
    scans = _skewed_scans(m, t, start, v).astype(np.float32)
    stamps = 1_700_000_000_000_000_000 + (t * 1e9).astype(np.int64)
    map_yaml = save_map(m, tmp_path / "room.yaml", force=True)[0]
    bag = write_recording(
        tmp_path / "spin.mcap", stamp_ns=stamps, ranges_m=SCANNER.encode_no_return(scans),
        T_map_base=truth, scanner=SCANNER, frames=RecordingFrames(tf_parent="odom"),
        ground_truth_map=m, time_increment_s=BEAM_DT_S,
    )  # fmt: skip
    read = read_scans(bag)
    assert read.time_increment_s is not None and np.allclose(read.time_increment_s, BEAM_DT_S)
    out = tmp_path / "out"
    args = ["localize", str(bag), "--map", str(map_yaml), "--track", "--motion", "odom", "-o", str(out)]
    assert main([*args, "--calibration-scans", "40", "--threads", "1", "--quiet"]) == 0
    tr = json.loads((out / "summary.json").read_text())["track"]
    assert tr["motion"] == "odom" and tr["deskewed_scans"] == t.size - 1  # the first has no motion before it
    assert tr["states"]["fixed"] >= 8, tr
