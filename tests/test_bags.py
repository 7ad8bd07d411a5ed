"""Reading scanner models and transforms from bags: real recordings and ones written here."""

from __future__ import annotations

import math
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from mapkit.errors import MapkitError
from mapkit.geometry import Pose2D
from mapkit.recordings.bagfile import BagError, laserscan_topics, open_bag
from mapkit.recordings.laserscans import read_first_scan, scanner_from_bag
from mapkit.recordings.tftree import read_static_transform
from tests.bagutil import ScanSpec, StaticTF, write_bag
from tests.conftest import shared_path

DEG = math.pi / 180

# base_link -> mount -> laser: the laser 0.2 m ahead, 0.05 m right, turned 0.4 rad left.
MOUNT = (
    StaticTF("base_link", "laser_mount", x=0.2, y=-0.05, z=0.3, yaw=0.3),
    StaticTF("laser_mount", "laser", yaw=0.1),
)


def assert_pose(pose: Pose2D | None, x: float, y: float, yaw: float) -> None:
    assert pose is not None
    np.testing.assert_allclose(pose.as_array(), [x, y, yaw], atol=1e-6)


# -- real recordings ----------------------------------------------------------------------------


def test_intel_mcap() -> None:
    path = shared_path("intel", "intel.mcap")
    s = scanner_from_bag(path)
    assert s.name == "bag:intel.mcap"
    assert s.beam_count == 180
    assert math.degrees(s.fov_rad) == pytest.approx(180.0, abs=1e-4)
    assert s.angle_min_rad == pytest.approx(-math.pi / 2)
    assert s.angle_increment_rad == pytest.approx(DEG)
    assert (s.range_min_m, s.range_max_m) == (0.0, 80.0)
    assert s.no_return == "inf"
    assert s.T_base_laser == Pose2D()  # no base_link in this bag: /tf holds map -> laser only
    first = read_first_scan(path)
    assert (first.topic, first.frame_id, first.count) == ("/scan", "laser", 180)
    assert isinstance(first.stamp_ns, int) and first.stamp_ns == 1_000_000_000 * 10**9
    assert first.ranges_m.shape == (180,) and np.isposinf(first.ranges_m).any()
    assert laserscan_topics(path) == ["/scan"]


def test_olin_turtlebot4_sqlite_directory() -> None:
    path = shared_path("bags", "olin_turtlebot4_db3")
    s = scanner_from_bag(path)
    assert s.name == "bag:olin_turtlebot4_db3"
    assert s.beam_count == 720
    assert s.is_full_circle
    assert math.degrees(s.fov_rad) == pytest.approx(360.0, abs=0.6)
    assert s.range_max_m == 12.0 and s.range_min_m == pytest.approx(0.15)
    assert s.no_return == "inf"
    # /tf_static: base_link -> rplidar_link, 3.9 mm ahead, 0.139 m up, turned 90 degrees left
    assert_pose(s.T_base_laser, 0.00393584, 0.0, math.pi / 2)
    assert read_first_scan(path).frame_id == "rplidar_link"
    assert_pose(read_static_transform(path, "base_link", "rplidar_link"), 0.00393584, 0.0, math.pi / 2)
    assert_pose(read_static_transform(path, "rplidar_link", "base_link"), 0.0, 0.00393584, -math.pi / 2)
    # a chain of three /tf_static transforms (bracket -> camera -> optical frame)
    optical = read_static_transform(path, "base_link", "oakd_lite_rgb_camera_optical_frame")
    assert optical is not None and optical.x_m == pytest.approx(-0.09 + 0.05294026)
    assert read_static_transform(path, "base_link", "no_such_frame") is None


def test_olin_storage_file_alone(tmp_path: Path) -> None:
    db3 = shared_path("bags", "olin_turtlebot4_db3", "macfirst_floor_take_2_0.db3")
    bare = tmp_path / "take2.db3"
    shutil.copy(db3, bare)
    s = scanner_from_bag(bare)
    assert s.beam_count == 720 and s.name == "bag:take2.db3"
    assert_pose(s.T_base_laser, 0.00393584, 0.0, math.pi / 2)


def test_uob_pioneer_ros1() -> None:
    path = shared_path("bags", "uob_pioneer_trace0.bag")
    s = scanner_from_bag(path)
    assert laserscan_topics(path) == ["/base_scan"]
    assert s.beam_count == 726
    # a Hokuyo URG-04LX: steps 0..725 at 360/1024 degrees from -135 degrees, of which the
    # first 44 are the sensor's dead zone; the 682 beams from step 44 on cover 240 degrees
    assert s.angle_min_rad == pytest.approx(-135 * DEG)
    assert s.angle_increment_rad == pytest.approx(2 * math.pi / 1024, rel=1e-6)
    assert math.degrees((725 - 44) * s.angle_increment_rad + s.angle_increment_rad) == pytest.approx(
        239.77, abs=0.1
    )
    assert s.range_max_m == pytest.approx(5.6) and s.range_min_m == pytest.approx(0.02)
    assert s.no_return == "nan"  # this driver writes NaN, not +inf
    # no /tf_static: base_link -> laser is published, unchanging, on /tf
    assert_pose(s.T_base_laser, 0.135, 0.0, 0.0)
    assert read_static_transform(path, "base_link", "laser", tf_fallback=False) is None
    # odom -> base_link moves, so it never counts as static
    assert read_static_transform(path, "odom", "base_link") is None


def test_csail_ros1() -> None:
    s = scanner_from_bag(shared_path("bags", "csail_ros1.bag"))
    assert s.beam_count == 361
    assert math.degrees(s.span_rad) == pytest.approx(180.0, abs=1e-4)


def test_unreadable_real_bag_says_where_it_failed() -> None:
    path = shared_path("bags", "scan_tools_demo_unreadable.bag")
    with pytest.raises(
        BagError, match=r"cannot read .*unreadable\.bag: rosbags failed while reading the index"
    ) as e:
        scanner_from_bag(path)
    assert "\n" not in str(e.value)


def test_real_plain_directory() -> None:
    path = shared_path("bags")
    with pytest.raises(BagError, match=r"is a directory without metadata\.yaml"):
        laserscan_topics(path)


# -- recordings written here --------------------------------------------------------------------


@pytest.mark.parametrize(
    ("kind", "name"), [("mcap", "run.mcap"), ("ros1", "run.bag"), ("mcap-dir", "run"), ("db3-dir", "run")]
)
def test_written_bags_give_the_scanner_and_its_mount(tmp_path: Path, kind: str, name: str) -> None:
    path = write_bag(tmp_path / name, kind, static_tfs=MOUNT)  # type: ignore[arg-type]
    s = scanner_from_bag(path)
    assert s.name == f"bag:{name}"
    assert s.beam_count == 181
    assert s.angle_min_rad == pytest.approx(-math.pi / 2)
    assert s.angle_increment_rad == pytest.approx(DEG)
    assert math.degrees(s.span_rad) == pytest.approx(180.0)
    assert (s.range_min_m, s.range_max_m) == (pytest.approx(0.1), 10.0)
    assert s.no_return == "inf"
    assert_pose(s.T_base_laser, 0.2, -0.05, 0.4)
    assert_pose(read_static_transform(path, "laser_mount", "laser"), 0.0, 0.0, 0.1)
    first = read_first_scan(path)
    assert first.frame_id == "laser" and first.count == 181
    assert first.stamp_ns == first.log_time_ns == 1_700_000_000_000_000_005
    assert first.angle_max_rad == pytest.approx(math.pi / 2)


def test_bag_without_transforms_gives_identity_mount(tmp_path: Path) -> None:
    path = write_bag(tmp_path / "plain.mcap", "mcap")
    assert scanner_from_bag(path).T_base_laser == Pose2D()


def test_other_base_frame(tmp_path: Path) -> None:
    tfs = (StaticTF("base_footprint", "base_link", z=0.05), *MOUNT)
    path = write_bag(tmp_path / "fp.mcap", "mcap", static_tfs=tfs)
    assert_pose(scanner_from_bag(path, base_frame="base_footprint").T_base_laser, 0.2, -0.05, 0.4)
    assert scanner_from_bag(path, base_frame="chassis").T_base_laser == Pose2D()


def test_ros1_frames_with_leading_slash(tmp_path: Path) -> None:
    tfs = (StaticTF("/base_link", "/laser", x=0.3),)
    spec = ScanSpec(frame_id="/laser")
    path = write_bag(tmp_path / "slash.bag", "ros1", scans=(spec,), static_tfs=tfs)
    assert read_first_scan(path).frame_id == "laser"
    assert_pose(scanner_from_bag(path).T_base_laser, 0.3, 0.0, 0.0)


def test_mount_published_on_tf_only(tmp_path: Path) -> None:
    still = [StaticTF("base_link", "laser", x=0.135, z=0.2)]
    moving = [[StaticTF("odom", "base_link", x=0.1 * i)] for i in range(5)]
    tf = [still + m for m in moving]
    path = write_bag(tmp_path / "tf.bag", "ros1", tf=tf)
    assert_pose(scanner_from_bag(path).T_base_laser, 0.135, 0.0, 0.0)
    assert read_static_transform(path, "base_link", "laser", tf_fallback=False) is None
    assert read_static_transform(path, "odom", "base_link") is None
    assert read_static_transform(path, "odom", "laser") is None  # the chain needs the moving edge


def test_tf_static_wins_over_tf(tmp_path: Path) -> None:
    tf = [[StaticTF("base_link", "laser", x=9.0)]] * 3
    path = write_bag(
        tmp_path / "both.mcap", "mcap", static_tfs=(StaticTF("base_link", "laser", x=0.1),), tf=tf
    )
    assert_pose(scanner_from_bag(path).T_base_laser, 0.1, 0.0, 0.0)


def test_upside_down_laser_keeps_the_beam_directions(tmp_path: Path) -> None:
    tfs = (StaticTF("base_link", "laser", x=0.1, yaw=0.5, roll=math.pi),)
    path = write_bag(tmp_path / "flip.mcap", "mcap", static_tfs=tfs)
    s = scanner_from_bag(path)
    assert_pose(s.T_base_laser, 0.1, 0.0, 0.5)
    # laser beam at angle a points at 0.5 - a in the base frame (mirrored by the roll)
    laser_angles = -math.pi / 2 + DEG * np.arange(181)
    np.testing.assert_allclose(s.angles_in_base_rad(), 0.5 - laser_angles, atol=1e-6)


@pytest.mark.parametrize(
    ("miss_value", "expected"),
    [(math.inf, "inf"), (math.nan, "nan"), (10.0, "range_max")],
)
def test_no_return_is_learnt_from_the_scans(tmp_path: Path, miss_value: float, expected: str) -> None:
    path = write_bag(tmp_path / "nr.mcap", "mcap", scans=(ScanSpec(miss_value=miss_value),))
    assert scanner_from_bag(path).no_return == expected
    assert scanner_from_bag(path, no_return="inf").no_return == "inf"


def test_scans_without_misses_default_to_rep117(tmp_path: Path) -> None:
    path = write_bag(tmp_path / "full.mcap", "mcap", scans=(ScanSpec(miss_every=0),))
    assert scanner_from_bag(path).no_return == "inf"


def test_mcap_with_an_odd_suffix_is_recognised_by_its_content(tmp_path: Path) -> None:
    src = write_bag(tmp_path / "x.mcap", "mcap", static_tfs=MOUNT)
    odd = tmp_path / "recording.dat"
    src.rename(odd)
    s = scanner_from_bag(odd)
    assert s.beam_count == 181 and s.name == "bag:recording.dat"


def test_ros1_bag_with_an_odd_suffix(tmp_path: Path) -> None:
    src = write_bag(tmp_path / "x.bag", "ros1")
    odd = tmp_path / "x.rosbag"
    src.rename(odd)
    assert laserscan_topics(odd) == ["/scan"]


def test_two_scan_topics(tmp_path: Path) -> None:
    specs = (ScanSpec(topic="/scan_front"), ScanSpec(topic="/scan_rear", frame_id="rear", count=90))
    path = write_bag(tmp_path / "two.mcap", "mcap", scans=specs)
    assert laserscan_topics(path) == ["/scan_front", "/scan_rear"]
    with pytest.raises(BagError, match=r"has 2 sensor_msgs/LaserScan topics \(/scan_front, /scan_rear\)"):
        scanner_from_bag(path)
    with pytest.raises(BagError, match="has 2 sensor_msgs/LaserScan topics"):
        read_first_scan(path)
    assert scanner_from_bag(path, "/scan_rear").beam_count == 90
    assert read_first_scan(path, "/scan_rear").frame_id == "rear"
    with pytest.raises(
        BagError, match=r"topic /chatter is a std_msgs/msg/String topic; .*: /scan_front, /scan_rear"
    ):
        scanner_from_bag(path, "/chatter")
    with pytest.raises(BagError, match="topic /scan is not in the bag"):
        scanner_from_bag(path, "/scan")


@pytest.mark.parametrize("kind", ["mcap", "ros1"])
def test_bag_without_laserscan(tmp_path: Path, kind: str) -> None:
    name = "none.bag" if kind == "ros1" else "none.mcap"
    path = write_bag(tmp_path / name, kind, scans=(), static_tfs=MOUNT)  # type: ignore[arg-type]
    assert laserscan_topics(path) == []
    with pytest.raises(
        BagError,
        match=r"no sensor_msgs/LaserScan topic in .*none\.(bag|mcap) \(topics: /chatter, /tf_static\)",
    ):
        scanner_from_bag(path)
    with pytest.raises(BagError, match="no sensor_msgs/LaserScan topic"):
        read_first_scan(path)


def test_scan_with_no_beams(tmp_path: Path) -> None:
    path = write_bag(tmp_path / "empty.mcap", "mcap", scans=(ScanSpec(count=0, miss_every=0),))
    with pytest.raises(
        BagError, match=r"first LaserScan on /scan .* does not describe a scanner: .*beam count 0"
    ):
        scanner_from_bag(path)


def test_scan_with_bad_range_limits(tmp_path: Path) -> None:
    path = write_bag(tmp_path / "limits.mcap", "mcap", scans=(ScanSpec(range_min=5.0, range_max=5.0),))
    with pytest.raises(BagError, match=r"range_max_m .* must be greater than range_min_m"):
        scanner_from_bag(path)


# -- bad input ----------------------------------------------------------------------------------


def test_missing_path(tmp_path: Path) -> None:
    with pytest.raises(BagError, match=r"bag not found: .*nope\.bag does not exist"):
        scanner_from_bag(tmp_path / "nope.bag")


def test_plain_directory_points_at_its_storage_file(tmp_path: Path) -> None:
    write_bag(tmp_path / "data.mcap", "mcap")
    with pytest.raises(BagError, match=r"directory without metadata.yaml .*pass .*data\.mcap"):
        laserscan_topics(tmp_path)
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(BagError, match=r"empty is a directory without metadata.yaml \(not a ROS 2 bag\)$"):
        read_first_scan(empty)


@pytest.mark.parametrize(
    ("name", "content", "message"),
    [
        (
            "notes.txt",
            b"just some text\n",
            r"not a bag: .*notes\.txt is neither a ROS 1 \.bag.*starts with b'just som'",
        ),
        ("blank.bag", b"", r"blank\.bag .*\(it is empty\)"),
        ("random.mcap", bytes(range(256)) * 4, "not a bag"),
        ("old.bag", b"#ROSBAG V1.2\n" + b"\0" * 64, r"ROS 1 bag format 1\.2 \(rosbags reads format 2\.0\)"),
        ("broken.bag", b"#ROSBAG V2.0\n" + b"\xff" * 64, r"cannot read .*broken\.bag: rosbags failed"),
        ("broken.mcap", b"\x89MCAP0\r\n" + b"\x00" * 40, r"cannot read .*broken\.mcap: rosbags failed"),
        ("broken.db3", b"SQLite format 3\x00" + b"\x00" * 200, r"cannot read .*broken\.db3: rosbags failed"),
    ],
)
def test_files_that_are_not_readable_bags(tmp_path: Path, name: str, content: bytes, message: str) -> None:
    path = tmp_path / name
    path.write_bytes(content)
    with pytest.raises(BagError, match=message) as e:
        scanner_from_bag(path)
    assert "\n" not in str(e.value)


def test_truncated_mcap(tmp_path: Path) -> None:
    path = write_bag(tmp_path / "cut.mcap", "mcap")
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    with pytest.raises(BagError, match=r"cannot read .*cut\.mcap"):
        scanner_from_bag(path)


def test_directory_whose_storage_is_missing(tmp_path: Path) -> None:
    bag = write_bag(tmp_path / "run", "db3-dir")
    for f in bag.glob("*.db3"):
        f.unlink()
    with pytest.raises(BagError, match=r"cannot read .*run: rosbags failed .*database files are missing"):
        laserscan_topics(bag)


def test_bag_errors_are_mapkit_errors() -> None:
    assert issubclass(BagError, MapkitError)


def test_errors_inside_the_with_block_pass_through(tmp_path: Path) -> None:
    path = write_bag(tmp_path / "ok.mcap", "mcap")
    with pytest.raises(KeyError, match="mine"), open_bag(path) as reader:
        assert reader.connections
        raise KeyError("mine")


def test_open_bag_accepts_strings(tmp_path: Path) -> None:
    path = write_bag(tmp_path / "ok.bag", "ros1")
    with open_bag(str(path)) as reader:
        assert {c.topic for c in reader.connections} == {"/chatter", "/scan"}


def test_importing_bags_loads_neither_rosbags_nor_heavy_packages() -> None:
    code = (
        "import sys, mapkit.recordings.bagfile, mapkit.recordings.tftree, mapkit.recordings.laserscans, "
        "mapkit.recordings.trajectories, mapkit.recordings.writer\n"
        "print(','.join(sorted(m for m in sys.modules if m.split('.')[0] in "
        "('torch', 'rosbags', 'matplotlib', 'open3d'))))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == ""
