"""Reading whole recordings: every scan of a topic, ground truth from pose topics and /tf, writing runs."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from mapkit.errors import OutputExistsError, UsageError
from mapkit.geometry import Pose2D, se2_compose, wrap_angle
from mapkit.occupancy.clean import CleanOptions, clean_map_file, source_link
from mapkit.occupancy.degrade import slam_like
from mapkit.occupancy.generate import generate_apartment
from mapkit.occupancy.occmap import load_map, save_map
from mapkit.recordings.bagfile import BagError, read_custom_data
from mapkit.recordings.laserscans import read_scans
from mapkit.recordings.trajectories import (
    MAP_FRAME_KEY,
    MapFrame,
    Trajectory2D,
    read_ground_truth,
    read_map_frame,
    read_pose_topic,
    read_tf_trajectory,
)
from mapkit.recordings.writer import RecordingFrames, laserscan_geometry, write_recording
from mapkit.scans.scanner import ScannerModel, scanner_preset
from tests.bagutil import SCAN_PERIOD_NS, T0_NS, PoseTopic, ScanSpec, StaticTF, write_bag
from tests.conftest import shared_path

# base_link -> mount -> laser: 0.2 m ahead, 0.05 m right, 0.3 m up, turned 0.4 rad left
MOUNT = (
    StaticTF("base_link", "laser_mount", x=0.2, y=-0.05, z=0.3, yaw=0.3),
    StaticTF("laser_mount", "laser", yaw=0.1),
)
T_BASE_LASER = np.array([0.2, -0.05, 0.4])
KINDS = [("mcap", "run.mcap"), ("ros1", "run.bag"), ("mcap-dir", "run"), ("db3-dir", "run")]

# a base trajectory: (stamp_ns, x, y, yaw), crossing yaw = +-pi between the last two
BASE = tuple(
    (T0_NS + k * SCAN_PERIOD_NS, 0.5 * k, 1.0 - 0.2 * k, float(wrap_angle(2.2 + 0.3 * k))) for k in range(5)
)


def expected_laser(base: tuple[tuple[int, float, float, float], ...] = BASE) -> np.ndarray:
    return se2_compose(np.array([b[1:] for b in base]), T_BASE_LASER)


def assert_poses(actual: np.ndarray, expected: np.ndarray) -> None:
    np.testing.assert_allclose(actual[:, :2], expected[:, :2], atol=1e-9)
    np.testing.assert_allclose(wrap_angle(actual[:, 2] - expected[:, 2]), 0.0, atol=1e-9)


# -- scans ------------------------------------------------------------------------------------------


@pytest.mark.parametrize(("kind", "name"), KINDS)
def test_every_scan_from_each_format(tmp_path: Path, kind: str, name: str) -> None:
    spec = ScanSpec(n_messages=4)
    scans = read_scans(write_bag(tmp_path / name, kind, scans=(spec,), static_tfs=MOUNT))  # type: ignore[arg-type]
    assert len(scans) == 4 and scans.ranges_m.shape == (4, 181) and scans.ranges_m.dtype == np.float32
    assert (scans.topic, scans.frame_id, scans.stamp_source) == ("/scan", "laser", "header")
    assert scans.stamp_ns.dtype == np.int64
    np.testing.assert_array_equal(scans.stamp_ns, T0_NS + 5 + SCAN_PERIOD_NS * np.arange(4))
    np.testing.assert_array_equal(scans.log_time_ns, scans.stamp_ns)
    for k in range(4):
        want = spec.ranges(k)
        np.testing.assert_array_equal(scans.ranges_m[k], want)
    np.testing.assert_allclose(scans.scanner.T_base_laser.as_array(), T_BASE_LASER, atol=1e-9)
    assert scans.scanner.beam_count == 181


@pytest.mark.parametrize("miss", [math.nan, 0.0, -1.0, 10.0])
def test_no_returns_become_inf(tmp_path: Path, miss: float) -> None:
    # 10.0 is range_max: a driver that writes misses as range_max
    spec = ScanSpec(miss_value=miss, range_min=0.1, range_max=10.0)
    scans = read_scans(write_bag(tmp_path / "run.mcap", "mcap", scans=(spec,)))
    r = scans.ranges_m
    assert np.isposinf(r[:, ::7]).all()
    finite = np.ones(181, bool)
    finite[::7] = False
    assert np.isfinite(r[:, finite]).all()


def test_readings_outside_the_range_limits_are_no_returns(tmp_path: Path) -> None:
    # the readings run 1.0 .. 2.0 m; limits 1.2 .. 1.8 m
    spec = ScanSpec(range_min=1.2, range_max=1.8, miss_every=0)
    scans = read_scans(write_bag(tmp_path / "run.mcap", "mcap", scans=(spec,)))
    want = spec.ranges(0)
    # readings at and beyond range_max: the driver writes misses as range_max, so 1.8 is one too
    assert scans.scanner.no_return == "range_max"
    inside = (want >= np.float32(1.2)) & (want < np.float32(1.8))
    assert (want == np.float32(1.8)).any()
    np.testing.assert_array_equal(np.isfinite(scans.ranges_m[0]), inside)


def test_beam_geometry_changing_mid_bag_is_refused(tmp_path: Path) -> None:
    bag = write_bag(tmp_path / "run.mcap", "mcap", scans=(ScanSpec(count=181), ScanSpec(count=90)))
    with pytest.raises(BagError, match=r"beams on /scan .* change at scan 1 .*beam count 181 -> 90"):
        read_scans(bag)
    bag2 = write_bag(tmp_path / "b.mcap", "mcap", scans=(ScanSpec(), ScanSpec(range_max=20.0)))
    with pytest.raises(BagError, match=r"range_max 10 -> 20"):
        read_scans(bag2)


def test_scan_topic_choice(tmp_path: Path) -> None:
    two = (ScanSpec(topic="/front"), ScanSpec(topic="/rear", count=90))
    bag = write_bag(tmp_path / "run.mcap", "mcap", scans=two)
    with pytest.raises(BagError, match=r"2 sensor_msgs/LaserScan topics \(/front, /rear\)"):
        read_scans(bag)
    assert read_scans(bag, "/rear").ranges_m.shape == (3, 90)
    with pytest.raises(BagError, match=r"topic /chatter is a std_msgs/msg/String topic"):
        read_scans(bag, "/chatter")


def test_progress_bar_does_not_change_the_result(tmp_path: Path) -> None:
    bag = write_bag(tmp_path / "run.mcap", "mcap")
    np.testing.assert_array_equal(read_scans(bag, progress=True).ranges_m, read_scans(bag).ranges_m)


# -- ground truth from pose topics ----------------------------------------------------------------


@pytest.mark.parametrize("kind", ["PoseStamped", "PoseWithCovarianceStamped", "Odometry", "TransformStamped"])
@pytest.mark.parametrize("fmt", ["mcap", "ros1"])
def test_pose_topics_give_the_laser_pose(tmp_path: Path, kind: str, fmt: str) -> None:
    gt = PoseTopic(kind=kind, poses=BASE)  # type: ignore[arg-type]
    bag = write_bag(
        tmp_path / f"run.{'bag' if fmt == 'ros1' else 'mcap'}", fmt, static_tfs=MOUNT, poses=(gt,)
    )  # type: ignore[arg-type]
    traj = read_ground_truth(bag)
    assert isinstance(traj, Trajectory2D)
    assert (traj.frame_id, traj.child_frame_id) == ("map", "laser")
    np.testing.assert_array_equal(traj.stamp_ns, [b[0] for b in BASE])
    assert_poses(traj.xy_yaw, expected_laser())
    assert "/ground_truth" in traj.source and "base_link" in traj.source and "/tf_static" in traj.source
    # the body's own pose, as recorded
    body = read_pose_topic(bag, "/ground_truth")
    assert body.child_frame_id == "base_link"
    assert_poses(body.xy_yaw, np.array([b[1:] for b in BASE]))


def test_pose_of_the_laser_itself_is_not_composed(tmp_path: Path) -> None:
    # like intel.mcap: /ground_truth is the laser pose and /tf holds map -> laser
    tf = [[StaticTF("map", "laser", x=b[1], y=b[2], yaw=b[3])] for b in BASE]
    bag = write_bag(tmp_path / "run.mcap", "mcap", static_tfs=MOUNT, tf=tf, poses=(PoseTopic(poses=BASE),))
    traj = read_ground_truth(bag)
    assert traj.child_frame_id == "laser" and "/tf publishes map -> laser" in traj.source
    assert_poses(traj.xy_yaw, np.array([b[1:] for b in BASE]))


def test_pose_topic_without_any_tf_is_the_laser_pose(tmp_path: Path) -> None:
    bag = write_bag(tmp_path / "run.mcap", "mcap", poses=(PoseTopic(poses=BASE),))
    traj = read_ground_truth(bag)
    assert traj.child_frame_id == "laser" and "taken as the pose of laser" in traj.source
    assert_poses(traj.xy_yaw, np.array([b[1:] for b in BASE]))


def test_body_frame_given_explicitly(tmp_path: Path) -> None:
    bag = write_bag(tmp_path / "run.mcap", "mcap", static_tfs=MOUNT, poses=(PoseTopic(poses=BASE),))
    # say the poses are those of laser_mount: only the 0.1 rad mount -> laser turn is added
    traj = read_ground_truth(bag, body_frame="laser_mount")
    want = se2_compose(np.array([b[1:] for b in BASE]), [0.0, 0.0, 0.1])
    assert_poses(traj.xy_yaw, want)
    with pytest.raises(BagError, match=r"pose of nowhere, but no fixed transform nowhere -> laser"):
        read_ground_truth(bag, body_frame="nowhere")


def test_unusable_samples_are_dropped_and_stamps_sorted(tmp_path: Path) -> None:
    shuffled = (BASE[3], BASE[0], BASE[4], BASE[1], BASE[2], BASE[2])
    bag = write_bag(tmp_path / "run.mcap", "mcap", poses=(PoseTopic(poses=shuffled),))
    traj = read_ground_truth(bag)
    np.testing.assert_array_equal(traj.stamp_ns, [b[0] for b in BASE])
    assert "1 samples dropped" in traj.source


def test_pose_topic_errors(tmp_path: Path) -> None:
    odom = PoseTopic(topic="/odom", kind="Odometry", frame_id="odom", poses=BASE)
    bag = write_bag(tmp_path / "run.mcap", "mcap", static_tfs=MOUNT, poses=(odom,))
    with pytest.raises(
        BagError, match=r"topic /chatter is a std_msgs/msg/String topic; pose topics in .*: /odom"
    ):
        read_ground_truth(bag, topic="/chatter")
    with pytest.raises(BagError, match=r"topic /nope is not in the bag"):
        read_ground_truth(bag, topic="/nope")
    with pytest.raises(BagError, match=r"/odom in .* is in frame odom, not map, and no fixed transform"):
        read_ground_truth(bag, topic="/odom")
    # in its own frame it is fine
    assert read_ground_truth(bag, topic="/odom", gt_frame="odom").frame_id == "odom"


def test_pose_topic_in_a_frame_fixed_to_the_ground_truth_frame(tmp_path: Path) -> None:
    world = (StaticTF("map", "world", x=1.0, y=2.0, yaw=0.5), *MOUNT)
    gt = PoseTopic(topic="/mocap", frame_id="world", poses=BASE)
    bag = write_bag(tmp_path / "run.mcap", "mcap", static_tfs=world, poses=(gt,))
    traj = read_ground_truth(bag, topic="/mocap")
    assert traj.frame_id == "map" and "carried into map" in traj.source
    assert_poses(traj.xy_yaw, se2_compose([1.0, 2.0, 0.5], expected_laser()))
    # found without being named, too
    assert_poses(read_ground_truth(bag).xy_yaw, traj.xy_yaw)


# -- ground truth from /tf ------------------------------------------------------------------------------


def _tf_chain_bag(tmp_path: Path, kind: str = "mcap") -> tuple[Path, list[tuple[int, float, float, float]]]:
    """/tf: map -> odom on even messages, odom -> base_link on odd ones; /tf_static: MOUNT.

    Returns the bag and the odom -> base_link samples.
    """
    tf: list[list[StaticTF]] = []
    odom_base: list[tuple[int, float, float, float]] = []
    for i in range(10):
        t = T0_NS + 2 + i * SCAN_PERIOD_NS
        if i % 2 == 0:  # map -> odom drifts and turns across +-pi
            tf.append(
                [StaticTF("map", "odom", x=0.1 * i, y=-0.05 * i, yaw=float(wrap_angle(3.0 + 0.05 * i)))]
            )
        else:
            x, y, yaw = 0.3 * i, 0.1 * i, 0.2 * i - 1.0
            tf.append([StaticTF("odom", "base_link", x=x, y=y, yaw=yaw)])
            odom_base.append((t, x, y, yaw))
    name = "run.bag" if kind == "ros1" else "run.mcap"
    return write_bag(tmp_path / name, kind, static_tfs=MOUNT, tf=tf), odom_base  # type: ignore[arg-type]


@pytest.mark.parametrize("kind", ["mcap", "ros1"])
def test_tf_chain_with_a_static_mount_gives_the_laser_pose(tmp_path: Path, kind: str) -> None:
    bag, odom_base = _tf_chain_bag(tmp_path, kind)
    traj = read_ground_truth(bag)  # no pose topic: the /tf chain map -> laser
    assert (traj.frame_id, traj.child_frame_id) == ("map", "laser")
    assert "map -> odom -> base_link -> laser_mount -> laser" in traj.source
    # the query stamps: every moving sample inside the overlap of map->odom (0, 2, .., 8) and
    # odom->base_link (1, 3, .., 9): messages 1 .. 8
    np.testing.assert_array_equal(traj.stamp_ns, T0_NS + 2 + SCAN_PERIOD_NS * np.arange(1, 9))
    # at an odd stamp, odom->base_link is exact and map->odom halfway between two samples:
    # linear in x, y and the shorter arc in yaw
    for j, (t, x, y, yaw) in enumerate(odom_base[:4]):
        i = 2 * j + 1
        map_odom = [0.1 * i, -0.05 * i, float(wrap_angle(3.0 + 0.05 * i))]
        want = se2_compose(se2_compose(map_odom, [x, y, yaw]), T_BASE_LASER)
        k = int(np.flatnonzero(traj.stamp_ns == t)[0])
        assert_poses(traj.xy_yaw[k : k + 1], want[None])


def test_tf_chain_read_directly_and_in_reverse(tmp_path: Path) -> None:
    bag, _ = _tf_chain_bag(tmp_path)
    fwd = read_tf_trajectory(bag, "map", "laser")
    back = read_tf_trajectory(bag, "laser", "map")
    from mapkit.geometry import se2_inverse

    assert_poses(back.xy_yaw, se2_inverse(fwd.xy_yaw))
    assert read_ground_truth(bag, topic="/tf").source == fwd.source


def test_tf_chain_errors(tmp_path: Path) -> None:
    bag, _ = _tf_chain_bag(tmp_path)
    with pytest.raises(BagError, match=r"no /tf chain world -> laser .*: no transform names frame world"):
        read_tf_trajectory(bag, "world", "laser")
    with pytest.raises(BagError, match=r"the /tf chain base_link -> laser .* is fixed"):
        read_tf_trajectory(bag, "base_link", "laser")
    split = write_bag(tmp_path / "s.mcap", "mcap", static_tfs=(StaticTF("a", "b"), StaticTF("c", "d")))
    with pytest.raises(BagError, match=r"frames a and d are in separate trees"):
        read_tf_trajectory(split, "a", "d")


# -- choosing the source -----------------------------------------------------------------------------


def test_a_topic_named_ground_truth_wins(tmp_path: Path) -> None:
    amcl = PoseTopic(topic="/amcl_pose", kind="PoseWithCovarianceStamped", poses=BASE[:2])
    gt = PoseTopic(topic="/robot/ground_truth", poses=BASE)
    bag = write_bag(tmp_path / "run.mcap", "mcap", static_tfs=MOUNT, poses=(amcl, gt))
    assert read_ground_truth(bag).source.startswith("/robot/ground_truth")
    assert len(read_ground_truth(bag, topic="/amcl_pose")) == 2


def test_the_only_pose_topic_in_the_map_frame_is_taken(tmp_path: Path) -> None:
    amcl = PoseTopic(topic="/amcl_pose", kind="PoseWithCovarianceStamped", poses=BASE)
    odom = PoseTopic(topic="/odom", kind="Odometry", frame_id="odom", poses=BASE)
    bag = write_bag(tmp_path / "run.mcap", "mcap", static_tfs=MOUNT, poses=(amcl, odom))
    assert read_ground_truth(bag).source.startswith("/amcl_pose")


def test_several_candidates_are_refused(tmp_path: Path) -> None:
    a = PoseTopic(topic="/a_pose", poses=BASE)
    b = PoseTopic(topic="/b_pose", kind="Odometry", poses=BASE)
    bag = write_bag(tmp_path / "run.mcap", "mcap", poses=(a, b))
    with pytest.raises(
        BagError, match=r"2 pose topics in frame map \(/a_pose, /b_pose\); name the ground truth"
    ):
        read_ground_truth(bag)


def test_no_ground_truth_source(tmp_path: Path) -> None:
    odom = PoseTopic(topic="/odom", kind="Odometry", frame_id="odom", poses=BASE)
    odom_tf = [[StaticTF("odom", "base_link", x=0.1 * i)] for i in range(3)]
    bag = write_bag(tmp_path / "run.mcap", "mcap", static_tfs=MOUNT, tf=odom_tf, poses=(odom,))
    with pytest.raises(BagError) as e:
        read_ground_truth(bag)
    msg = str(e.value)
    assert msg.startswith("no ground truth source in ") and "\n" not in msg
    assert "pose topics: /odom (nav_msgs/msg/Odometry in odom)" in msg
    assert "no /tf chain map -> laser" in msg and "no transform names frame map" in msg
    # with the odom frame as the ground truth frame, both sources exist; the topic wins
    assert read_ground_truth(bag, gt_frame="odom").source.startswith("/odom")


def test_ground_truth_needs_the_scans_frame(tmp_path: Path) -> None:
    bag = write_bag(tmp_path / "run.mcap", "mcap", scans=(), poses=(PoseTopic(poses=BASE),))
    with pytest.raises(BagError, match=r"no sensor_msgs/LaserScan topic"):
        read_ground_truth(bag)
    assert read_ground_truth(bag, target_frame="base_link").child_frame_id == "base_link"


def test_trajectory_checks_its_arrays() -> None:
    with pytest.raises(UsageError, match="strictly increasing"):
        Trajectory2D(np.array([2, 1]), np.zeros((2, 3)), "map", "laser", "test")
    with pytest.raises(UsageError, match=r"shape \(2, 3\)"):
        Trajectory2D(np.array([1, 2]), np.zeros((2, 2)), "map", "laser", "test")
    with pytest.raises(UsageError, match="integer"):
        Trajectory2D(np.array([1.0, 2.0]), np.zeros((2, 3)), "map", "laser", "test")


# -- writing a recording --------------------------------------------------------------------------------


def _run(n: int = 20) -> tuple[np.ndarray, np.ndarray, np.ndarray, ScannerModel]:
    scanner = ScannerModel.from_increment(
        "test", -1.0, 0.01, 201, 0.15, 12.0, T_base_laser=Pose2D(0.1, -0.02, 0.25)
    )
    stamps = T0_NS + SCAN_PERIOD_NS * np.arange(n, dtype=np.int64)
    k = np.arange(n)
    poses = np.column_stack([0.1 * k, np.sin(0.1 * k), wrap_angle(3.0 + 0.1 * k)])
    ranges = np.tile(np.linspace(0.5, 11.0, 201, dtype=np.float32), (n, 1))
    ranges[:, ::10] = np.inf
    return stamps, poses, ranges, scanner


def test_recording_round_trip(tmp_path: Path) -> None:
    stamps, poses, ranges, scanner = _run()
    out = write_recording(
        tmp_path / "run.mcap", stamp_ns=stamps, ranges_m=ranges, T_map_base=poses, scanner=scanner,
        scan_period_s=0.1,
    )  # fmt: skip
    assert out == tmp_path / "run.mcap" and out.is_file()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run.mcap"]  # nothing left beside it
    scans = read_scans(out)
    np.testing.assert_array_equal(scans.stamp_ns, stamps)
    np.testing.assert_array_equal(scans.ranges_m, ranges)
    model = laserscan_geometry(scanner)
    assert scans.scanner.angles_rad == model.angles_rad  # beam for beam what the file holds
    assert scans.scanner.range_min_m == model.range_min_m
    np.testing.assert_allclose(scans.scanner.T_base_laser.as_array(), [0.1, -0.02, 0.25], atol=1e-12)
    gt = read_ground_truth(out)
    np.testing.assert_array_equal(gt.stamp_ns, stamps)
    assert_poses(gt.xy_yaw, se2_compose(poses, [0.1, -0.02, 0.25]))
    base = read_pose_topic(out, "/ground_truth")
    assert_poses(base.xy_yaw, poses)
    tf = read_tf_trajectory(out, "map", "laser")
    assert_poses(tf.xy_yaw, gt.xy_yaw)


def test_recording_with_odom_on_tf(tmp_path: Path) -> None:
    stamps, poses, ranges, scanner = _run(5)
    frames = RecordingFrames(tf_parent="odom", laser_frame="lidar", scan_topic="/front_scan")
    out = write_recording(
        tmp_path / "run.mcap",
        stamp_ns=stamps,
        ranges_m=ranges,
        T_map_base=poses,
        scanner=scanner,
        frames=frames,
    )
    assert read_scans(out).frame_id == "lidar"
    tf = read_tf_trajectory(out, "map", "lidar")
    assert "map -> odom -> base_link -> lidar" in tf.source
    assert_poses(tf.xy_yaw, read_ground_truth(out).xy_yaw)


def test_recording_is_atomic(tmp_path: Path) -> None:
    stamps, poses, ranges, scanner = _run(300)

    def boom(done: int) -> None:
        if done >= 200:
            raise RuntimeError("killed")

    with pytest.raises(RuntimeError, match="killed"):
        write_recording(
            tmp_path / "run.mcap", stamp_ns=stamps, ranges_m=ranges, T_map_base=poses, scanner=scanner,
            progress=boom,
        )  # fmt: skip
    assert list(tmp_path.iterdir()) == []
    # an existing file is kept without force, replaced with it
    target = tmp_path / "run.mcap"
    target.write_bytes(b"old")
    with pytest.raises(OutputExistsError, match="already exists"):
        write_recording(target, stamp_ns=stamps, ranges_m=ranges, T_map_base=poses, scanner=scanner)
    with pytest.raises(RuntimeError):
        write_recording(
            target,
            stamp_ns=stamps,
            ranges_m=ranges,
            T_map_base=poses,
            scanner=scanner,
            force=True,
            progress=boom,
        )
    assert target.read_bytes() == b"old"
    write_recording(target, stamp_ns=stamps, ranges_m=ranges, T_map_base=poses, scanner=scanner, force=True)
    assert len(read_scans(target)) == 300


def test_recording_bad_input(tmp_path: Path) -> None:
    stamps, poses, ranges, scanner = _run(5)
    out = tmp_path / "run.mcap"
    kw = {"stamp_ns": stamps, "ranges_m": ranges, "T_map_base": poses, "scanner": scanner}
    with pytest.raises(UsageError, match="strictly increasing"):
        write_recording(out, **{**kw, "stamp_ns": stamps[::-1]})  # type: ignore[arg-type]
    with pytest.raises(UsageError, match=r"ranges_m must have shape \(5, 201\)"):
        write_recording(out, **{**kw, "ranges_m": ranges[:, :10]})  # type: ignore[arg-type]
    with pytest.raises(UsageError, match=r"finite \(5, 3\)"):
        write_recording(out, **{**kw, "T_map_base": poses[:3]})  # type: ignore[arg-type]
    with pytest.raises(UsageError, match=r"name it \*\.mcap"):
        write_recording(tmp_path / "run.bag", **kw)  # type: ignore[arg-type]
    uneven = ScannerModel("odd", (0.0, 0.1, 0.3), 0.1, 5.0)
    with pytest.raises(UsageError, match="evenly spaced"):
        write_recording(out, **{**kw, "scanner": uneven, "ranges_m": ranges[:, :3]})  # type: ignore[arg-type]
    with pytest.raises(UsageError, match="must differ"):
        RecordingFrames(base_frame="map")
    assert list(tmp_path.iterdir()) == []


def test_recording_states_the_map_frame_of_its_ground_truth(tmp_path: Path) -> None:
    tilted = slam_like(generate_apartment(2, size_m=(6.0, 5.0), seed=1), tilt_deg=4.0, seed=0)
    src_yaml = save_map(tilted, tmp_path / "tilted.yaml")[0]
    clean_yaml = clean_map_file(src_yaml, tmp_path / "clean.yaml", options=CleanOptions()).yaml_path
    stamps, poses, ranges, scanner = _run(3)
    kw = {"stamp_ns": stamps, "ranges_m": ranges, "T_map_base": poses, "scanner": scanner}
    for name, yaml_path in (("src.mcap", src_yaml), ("clean.mcap", clean_yaml)):
        m = load_map(yaml_path)
        out = write_recording(
            tmp_path / name,
            custom_data={"mine": "kept"},
            ground_truth_map=m,
            **kw,  # type: ignore[arg-type]
        )
        assert read_custom_data(out)["mine"] == "kept"
        assert read_map_frame(out) == MapFrame.of_map(m)
    src, clean = read_map_frame(tmp_path / "src.mcap"), read_map_frame(tmp_path / "clean.mcap")
    assert src is not None and clean is not None
    assert src.T_clean_source is None and src.yaml_path == str(src_yaml.resolve())
    assert clean.T_clean_source == source_link(load_map(clean_yaml))[0]
    assert clean.source == str(src_yaml.resolve()) and clean.source_sha256 == src.image_sha256
    assert clean.T_clean_source is not None and abs(math.degrees(clean.T_clean_source.yaw_rad)) > 2
    # a bag that states nothing
    plain = write_recording(tmp_path / "plain.mcap", **kw)  # type: ignore[arg-type]
    assert read_custom_data(plain) == {} and read_map_frame(plain) is None


@pytest.mark.parametrize(
    "kind, name", [("mcap", "a.mcap"), ("mcap-dir", "d"), ("db3-dir", "s"), ("ros1", "r.bag")]
)
def test_custom_data_of_every_kind(tmp_path: Path, kind: str, name: str) -> None:
    path = write_bag(tmp_path / name, kind, custom_data={"k": "v", "x": "1"})  # type: ignore[arg-type]
    assert read_custom_data(path) == ({} if kind == "ros1" else {"k": "v", "x": "1"})


def test_custom_data_without_an_mcap_summary_and_damaged(tmp_path: Path) -> None:
    path = write_bag(tmp_path / "a.mcap", "mcap", custom_data={MAP_FRAME_KEY: "{}"})
    data = bytearray(path.read_bytes())
    data[-37 + 9 : -37 + 17] = bytes(8)  # no summary offset: the records are walked instead
    walked = tmp_path / "walked.mcap"
    walked.write_bytes(bytes(data))
    assert read_custom_data(walked) == {MAP_FRAME_KEY: "{}"}
    with pytest.raises(BagError, match=r"walked\.mcap: the mapkit\.map_frame metadata is damaged"):
        read_map_frame(walked)
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(path.read_bytes()[:-20])
    with pytest.raises(BagError, match=r"cannot read .*cut\.mcap: its MCAP metadata is damaged"):
        read_custom_data(cut)
    with pytest.raises(BagError, match="bag not found"):
        read_custom_data(tmp_path / "nope.mcap")


def test_laserscan_geometry_is_float32() -> None:
    model = laserscan_geometry(scanner_preset("rplidar-a2"))
    assert model.angle_min_rad == float(np.float32(-math.pi))
    assert np.float32(model.angle_increment_rad) == np.float32(2 * math.pi / 800)


# -- real recordings -------------------------------------------------------------------------------


def test_intel_scans_and_ground_truth() -> None:
    path = shared_path("intel", "intel.mcap")
    scans = read_scans(path)
    assert scans.ranges_m.shape == (910, 180) and scans.frame_id == "laser"
    assert np.isposinf(scans.ranges_m).any() and not np.isnan(scans.ranges_m).any()
    assert (scans.ranges_m[np.isfinite(scans.ranges_m)] > 0).all()
    assert bool(np.all(np.diff(scans.stamp_ns) > 0))
    gt = read_ground_truth(path)
    assert len(gt) == 910 and (gt.frame_id, gt.child_frame_id) == ("map", "laser")
    assert gt.source.startswith("/ground_truth (geometry_msgs/msg/PoseStamped)")
    np.testing.assert_array_equal(gt.stamp_ns, scans.stamp_ns)
    # the /tf chain map -> laser says the same
    tf = read_tf_trajectory(path, "map", "laser")
    assert_poses(tf.xy_yaw, gt.xy_yaw)


def test_olin_sqlite_scans_and_no_ground_truth() -> None:
    path = shared_path("bags", "olin_turtlebot4_db3")
    scans = read_scans(path)
    assert scans.ranges_m.shape == (357, 720) and scans.frame_id == "rplidar_link"
    with pytest.raises(
        BagError, match=r"^no ground truth source in .*/odom \(nav_msgs/msg/Odometry in odom\)"
    ):
        read_ground_truth(path)
    # odometry is a trajectory of base_link in odom, carried to the laser by the mount
    odom = read_ground_truth(path, gt_frame="odom")
    assert odom.child_frame_id == "rplidar_link" and len(odom) == 920


def test_uob_ros1_nan_misses_and_tf_ground_truth() -> None:
    path = shared_path("bags", "uob_pioneer_trace0.bag")
    scans = read_scans(path)
    assert scans.ranges_m.shape == (958, 726) and scans.scanner.no_return == "nan"
    assert not np.isnan(scans.ranges_m).any() and np.isposinf(scans.ranges_m).any()
    gt = read_ground_truth(path)  # map -> odom -> base_link -> laser on /tf
    assert gt.child_frame_id == "laser" and "map -> odom -> base_link -> laser" in gt.source


def test_csail_ros1_scans() -> None:
    scans = read_scans(shared_path("bags", "csail_ros1.bag"))
    assert scans.ranges_m.shape == (406, 361)


def test_unreadable_real_bag_is_one_line() -> None:
    path = shared_path("bags", "scan_tools_demo_unreadable.bag")
    for read in (read_scans, read_ground_truth):
        with pytest.raises(
            BagError, match=r"cannot read .*unreadable\.bag: rosbags failed while reading the index"
        ) as e:
            read(path)
        assert "\n" not in str(e.value)
