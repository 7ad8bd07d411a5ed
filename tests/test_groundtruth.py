"""Associating scans with ground truth by time, and carrying ground truth into a cleaned map's frame."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest
from numpy.typing import NDArray

from mapkit.errors import UsageError
from mapkit.evaluate.groundtruth import (
    DEFAULT_MAX_DT_NS,
    GT_IN,
    REASON_AFTER,
    REASON_BEFORE,
    REASON_GAP,
    REASON_OK,
    REASONS,
    associate,
    ground_truth_frame,
    ground_truth_in_map,
    to_clean_frame,
)
from mapkit.geometry import Pose2D, se2_compose, se2_inverse, wrap_angle
from mapkit.occupancy.clean import CleanOptions, clean_map, clean_map_file
from mapkit.occupancy.degrade import slam_like
from mapkit.occupancy.generate import generate_apartment
from mapkit.occupancy.occmap import OccupancyMap, load_map, save_map
from mapkit.recordings.laserscans import read_scans
from mapkit.recordings.simulate import SimulateOptions, simulate
from mapkit.recordings.trajectories import MapFrame, Trajectory2D, read_ground_truth
from mapkit.scans.raycast import Raycaster
from mapkit.scans.scanner import scanner_preset
from tests.conftest import shared_path

T0 = 1_700_000_000_000_000_000  # large stamps: float seconds would lose the nanoseconds
MS = 1_000_000


def traj(stamps: list[int], poses: list[list[float]]) -> Trajectory2D:
    return Trajectory2D(np.array(stamps, np.int64), np.array(poses, float), "map", "laser", "test")


def test_linear_interpolation_between_neighbours() -> None:
    gt = traj([T0, T0 + 40 * MS], [[0.0, 0.0, 0.0], [1.0, -2.0, 0.4]])
    a = associate(np.array([T0 + 10 * MS, T0 + 20 * MS, T0 + 30 * MS]), gt)
    assert a.valid.all() and (a.reason == REASON_OK).all()
    np.testing.assert_allclose(a.xy_yaw, [[0.25, -0.5, 0.1], [0.5, -1.0, 0.2], [0.75, -1.5, 0.3]], atol=1e-12)
    np.testing.assert_array_equal(a.gap_ns, [30 * MS, 20 * MS, 30 * MS])


def test_yaw_takes_the_shorter_arc_across_pi() -> None:
    gt = traj([T0, T0 + 20 * MS], [[0.0, 0.0, math.pi - 0.1], [0.0, 0.0, -math.pi + 0.1]])
    a = associate(np.array([T0 + 10 * MS, T0 + 5 * MS, T0 + 15 * MS]), gt)
    # halfway is pi (wrapped to -pi), not 0
    assert abs(wrap_angle(a.xy_yaw[0, 2] - math.pi)) < 1e-12
    np.testing.assert_allclose(wrap_angle(a.xy_yaw[1:, 2] - [math.pi - 0.05, -math.pi + 0.05]), 0, atol=1e-12)
    assert (np.abs(a.xy_yaw[:, 2]) > 3.0).all()


def test_exact_stamps_and_nanosecond_weights() -> None:
    gt = traj([T0, T0 + 3, T0 + 7], [[0.0, 0.0, 0.0], [3.0, 0.0, 0.0], [7.0, 0.0, 0.0]])
    # 1 ns resolution at 1.7e18 ns: the weights come from integer differences
    a = associate(np.array([T0 + 1, T0 + 3, T0 + 5, T0 + 7]), gt, max_dt_ns=10)
    np.testing.assert_allclose(a.xy_yaw[:, 0], [1.0, 3.0, 5.0, 7.0], rtol=0, atol=1e-12)
    np.testing.assert_array_equal(a.gap_ns, [2, 0, 2, 0])


def test_gaps_and_the_time_span() -> None:
    stamps = [T0, T0 + 20 * MS, T0 + 200 * MS, T0 + 220 * MS]
    gt = traj(stamps, [[float(i), 0.0, 0.0] for i in range(4)])
    scans = np.array(
        [
            T0 - 1,  # before the first sample
            T0,  # exact
            T0 + 10 * MS,  # between close samples
            T0 + 60 * MS,  # 40 ms after one sample, 140 ms before the next: a gap
            T0 + 180 * MS,  # 20 ms before the next but 160 ms after the previous: a gap too
            T0 + 220 * MS,  # exact, the last
            T0 + 220 * MS + 1,  # after the last
        ]
    )
    a = associate(scans, gt, max_dt_ns=50 * MS)
    np.testing.assert_array_equal(a.valid, [False, True, True, False, False, True, False])
    np.testing.assert_array_equal(
        a.reason, [REASON_BEFORE, REASON_OK, REASON_OK, REASON_GAP, REASON_GAP, REASON_OK, REASON_AFTER]
    )
    assert np.isnan(a.xy_yaw[~a.valid]).all() and np.isfinite(a.xy_yaw[a.valid]).all()
    np.testing.assert_array_equal(a.gap_ns[[0, 3, 4, 6]], [1, 140 * MS, 160 * MS, 1])
    counts = a.reason_counts()
    assert counts[REASONS[REASON_GAP]] == 2 and counts[REASONS[REASON_OK]] == 3
    assert all(text.startswith("no ground truth within max_dt") for code, text in REASONS.items() if code)
    assert a.n_valid == 3 and len(a) == 7
    # a wider tolerance bridges the gap
    assert associate(scans, gt, max_dt_ns=200 * MS).valid[[3, 4]].all()


def test_max_dt_bounds_both_neighbours() -> None:
    gt = traj([T0, T0 + 100 * MS], [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    assert DEFAULT_MAX_DT_NS == 50 * MS
    a = associate(np.array([T0 + 50 * MS, T0 + 49 * MS, T0 + 51 * MS]), gt)
    np.testing.assert_array_equal(a.valid, [True, False, False])
    assert a.xy_yaw[0, 0] == pytest.approx(0.5)


def test_single_pose_and_unsorted_scans() -> None:
    one = traj([T0], [[1.0, 2.0, 3.0]])
    a = associate(np.array([T0 + 1, T0, T0 - 1]), one)
    np.testing.assert_array_equal(a.valid, [False, True, False])
    np.testing.assert_array_equal(a.reason, [REASON_AFTER, REASON_OK, REASON_BEFORE])
    np.testing.assert_allclose(a.xy_yaw[1], [1.0, 2.0, 3.0])
    empty = associate(np.zeros(0, np.int64), one)
    assert len(empty) == 0 and empty.xy_yaw.shape == (0, 3)


def test_bad_arguments() -> None:
    gt = traj([T0], [[0.0, 0.0, 0.0]])
    with pytest.raises(UsageError, match="integer nanosecond"):
        associate(np.array([1.5]), gt)
    with pytest.raises(UsageError, match="max_dt_ns"):
        associate(np.array([T0]), gt, max_dt_ns=-1)
    with pytest.raises(UsageError, match="max_dt_ns"):
        associate(np.array([T0]), gt, max_dt_ns=0.05)  # type: ignore[arg-type]


def test_intel_scans_all_have_ground_truth() -> None:
    path = shared_path("intel", "intel.mcap")
    a = associate(read_scans(path).stamp_ns, read_ground_truth(path))
    assert a.n_valid == 910 and (a.gap_ns == 0).all()


# -- the cleaned map's frame --------------------------------------------------------------------------


def test_to_clean_frame_composes_and_keeps_errors() -> None:
    T = Pose2D(1.0, -2.0, 0.3)
    gt = np.array([[0.5, 0.5, 0.1], [2.0, 1.0, -3.0], [np.nan, np.nan, np.nan]])
    est = gt + np.array([0.1, -0.2, 0.05])
    out = to_clean_frame(gt, T)
    np.testing.assert_allclose(out[:2], se2_compose(T.as_array(), gt[:2]))
    assert np.isnan(out[2]).all()
    np.testing.assert_allclose(to_clean_frame(gt[:2], [1.0, -2.0, 0.3]), out[:2])
    # position and heading errors do not depend on the frame
    moved = to_clean_frame(est, T)
    np.testing.assert_allclose(
        np.hypot(*(moved[:2, :2] - out[:2, :2]).T), np.hypot(*(est[:2, :2] - gt[:2, :2]).T), atol=1e-12
    )
    np.testing.assert_allclose(wrap_angle(moved[:2, 2] - out[:2, 2]), 0.05, atol=1e-12)
    back = to_clean_frame(out[:2], se2_inverse(T.as_array()))
    np.testing.assert_allclose(back, gt[:2], atol=1e-12)
    with pytest.raises(UsageError, match="one pose"):
        to_clean_frame(gt, np.zeros((2, 3)))


def test_recording_in_a_tilted_map_lands_on_its_deskewed_map(tmp_path: Path) -> None:
    """Scans simulated in a tilted map match scans raycast in the cleaned map at the carried poses."""
    truth = generate_apartment(3, seed=2, size_m=(8.0, 8.0))
    tilted = slam_like(truth, tilt_deg=7.0, speckle_per_m2=0.0, salt_per_m2=0.0, window_fans=0, seed=0)
    res = clean_map(tilted, CleanOptions(close_doorways=False, crop=True))
    assert res.T_clean_source.yaw_rad == pytest.approx(math.radians(-7.0), abs=math.radians(0.3))
    cleaned = res.cleaned
    assert "T_clean_source" in cleaned.mapkit_meta
    scanner = scanner_preset("paper")
    bag = tmp_path / "tilted.mcap"
    simulate(tilted, scanner, bag, SimulateOptions(n_scans=30, clearance_m=0.4, seed=3), threads=1)
    scans = read_scans(bag)
    gt = read_ground_truth(bag)
    a = associate(scans.stamp_ns, gt)
    assert a.valid.all()
    in_clean = ground_truth_in_map(a.xy_yaw, cleaned)
    np.testing.assert_allclose(in_clean, to_clean_frame(a.xy_yaw, res.T_clean_source))
    recast = Raycaster(cleaned).cast(in_clean, scans.scanner.angles_array(), scanner.range_max_m, threads=1)
    diff = np.abs(recast - scans.ranges_m)
    # walls were resampled twice (tilt, deskew): most beams agree to a couple of cells
    assert np.median(diff) < 2 * truth.resolution_m
    assert np.mean(diff < 3 * truth.resolution_m) > 0.9
    # without the transform they do not
    wrong = Raycaster(cleaned).cast(a.xy_yaw, scans.scanner.angles_array(), scanner.range_max_m, threads=1)
    assert np.median(np.abs(wrong - scans.ranges_m)) > 5 * np.median(diff)
    # a map that mapkit clean did not write: the poses stay as they are
    np.testing.assert_array_equal(ground_truth_in_map(a.xy_yaw, tilted), a.xy_yaw)


# -- which frame the ground truth is in ------------------------------------------------------------


@pytest.fixture(scope="module")
def maps(tmp_path_factory: pytest.TempPathFactory) -> dict[str, OccupancyMap]:
    """A tilted source map, two cleanings of it (deskewed, and only cropped), a copy of the first
    under another name, and an unrelated map; all read from their YAML files."""
    root = tmp_path_factory.mktemp("frames")
    tilted = slam_like(generate_apartment(2, size_m=(6.0, 5.0), seed=1), tilt_deg=5.0, seed=0)
    src = save_map(tilted, root / "tilted.yaml")[0]
    a = clean_map_file(src, root / "a.yaml").yaml_path
    b = clean_map_file(src, root / "b.yaml", options=CleanOptions(deskew=False)).yaml_path
    copy = save_map(load_map(a), root / "copy_of_a.yaml")[0]
    other = save_map(generate_apartment(2, size_m=(6.0, 5.0), seed=7), root / "other.yaml")[0]
    return {k: load_map(v) for k, v in dict(src=src, a=a, b=b, copy=copy, other=other).items()}


def _T(m: OccupancyMap) -> Pose2D:
    return Pose2D.from_array(m.mapkit_meta["T_clean_source"])


def test_ground_truth_frame_follows_what_the_recording_says(maps: dict[str, OccupancyMap]) -> None:
    src, a, b = maps["src"], maps["a"], maps["b"]
    T_a = _T(a)
    assert abs(math.degrees(T_a.yaw_rad)) > 3 and abs(_T(b).yaw_rad) < 1e-12

    def link(m: OccupancyMap, recorded: OccupancyMap | None, gt_in: str = "auto") -> tuple[str, NDArray, str]:
        f = ground_truth_frame(m, None if recorded is None else MapFrame.of_map(recorded), gt_in)
        return f.used, f.T_map_gt.as_array(), f.text

    def close(x: NDArray, want: Pose2D) -> None:
        np.testing.assert_allclose(x, want.as_array(), atol=1e-12)

    # simulated in the cleaned map itself (or a copy of it): already in its frame
    used, T, text = link(a, a)
    assert used == "map" and "the map's own" in text
    close(T, Pose2D())
    close(link(a, maps["copy"])[1], Pose2D())
    # simulated in the source map: carried with T_clean_source
    used, T, text = link(a, src)
    assert used == "source" and "tilted.yaml, the map" in text
    close(T, T_a)
    # simulated in the cleaned map, evaluated in its source, or in another cleaning of it
    used, T, _ = link(src, a)
    assert used == "recorded"
    close(T, T_a.inverse())
    close(link(b, a)[1], _T(b).compose(T_a.inverse()))
    # a recording that does not say: the source map's frame, as before
    used, T, text = link(a, None)
    assert used == "source" and "does not say" in text and "--gt-in map" in text
    close(T, T_a)
    close(link(src, None)[1], Pose2D())
    # --gt-in overrides the recording
    close(link(a, a, "source")[1], T_a)
    close(link(a, src, "map")[1], Pose2D())
    assert "--gt-in map" in link(a, src, "map")[2]
    assert set(GT_IN) == {"auto", "source", "map"}


def test_ground_truth_frame_refuses_what_it_cannot_link(maps: dict[str, OccupancyMap]) -> None:
    with pytest.raises(UsageError, match=r"neither .* pass --gt-in map or --gt-in source"):
        ground_truth_frame(maps["a"], MapFrame.of_map(maps["other"]))
    with pytest.raises(UsageError, match="--gt-in must be one of auto, source, map"):
        ground_truth_frame(maps["a"], None, "clean")
    # the same map edited after the recording: a different image, so not the source any more
    edited = dataclasses.replace(MapFrame.of_map(maps["src"]), image_sha256="0" * 64)
    with pytest.raises(UsageError, match="neither"):
        ground_truth_frame(maps["a"], edited)


def test_map_frame_record_round_trip(maps: dict[str, OccupancyMap]) -> None:
    for m in maps.values():
        f = MapFrame.of_map(m)
        assert MapFrame.from_json(f.to_json()) == f
    in_memory = MapFrame.of_map(generate_apartment(2, size_m=(6.0, 5.0), seed=1))
    assert in_memory.yaml_path is None and in_memory.name == "a map not read from a file"
    for bad in (
        "not json",
        "{}",
        '{"grid_sha256": "x", "T_clean_source": [1, 2]}',
        '{"grid_sha256": "x", "source": 3}',
    ):
        with pytest.raises(UsageError, match="not a map frame record"):
            MapFrame.from_json(bad)
