"""Writing bags: a simulated robot run (:func:`write_recording`) and pose fixes for nav2
(:func:`write_initial_poses`), each as one bare MCAP file.

:func:`write_recording` writes ``/scan``, ``/ground_truth``, ``/tf`` and ``/tf_static`` under
the names of :class:`RecordingFrames`, with beams as a ``sensor_msgs/LaserScan`` can hold
them (:func:`laserscan_geometry`), so that :func:`mapkit.recordings.laserscans.read_scans`
and :func:`mapkit.recordings.trajectories.read_ground_truth` read back what was written.
Given the map the run was driven in, it also states that map's frame in the bag's
metadata (:class:`~mapkit.recordings.trajectories.MapFrame`).

:func:`write_initial_poses` writes ``geometry_msgs/msg/PoseWithCovarianceStamped`` messages on
``/initialpose`` in the map frame: what nav2's AMCL (and RViz's "2D Pose Estimate") publishes
to set a robot's pose, so a bag of fixes from ``mapkit localize`` can be played to a robot.

The top of :mod:`mapkit.recordings` (nothing else in it imports this module); rosbags is
imported inside the writing functions.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from mapkit.errors import UsageError
from mapkit.geometry import Pose2D
from mapkit.recordings.bagfile import LASERSCAN_TYPE
from mapkit.recordings.trajectories import MAP_FRAME_KEY, MapFrame
from mapkit.scans.scanner import ScannerModel

if TYPE_CHECKING:
    from mapkit.occupancy.occmap import OccupancyMap

__all__ = [
    "INITIALPOSE_TOPIC",
    "INITIALPOSE_TYPE",
    "UNUSED_VARIANCE",
    "RecordingFrames",
    "laserscan_geometry",
    "pose_covariance_6x6",
    "write_initial_poses",
    "write_recording",
]

#: The topic nav2's AMCL takes an initial pose from.
INITIALPOSE_TOPIC = "/initialpose"
INITIALPOSE_TYPE = "geometry_msgs/msg/PoseWithCovarianceStamped"
#: Variance (m², rad²) written on the diagonal for z, roll and pitch, which a planar pose does
#: not know: large, so nothing takes them for measured (AMCL reads x, y and yaw only).
UNUSED_VARIANCE = 1e6


@dataclass(frozen=True)
class RecordingFrames:
    """Topic and frame names of a recording written by :func:`write_recording`.

    ``tf_parent`` is the parent of ``base_frame`` on ``/tf`` (``map_frame`` when ``None``);
    when it differs from ``map_frame``, ``/tf_static`` also holds an identity
    ``map_frame -> tf_parent`` (perfect odometry), so the tf chain ``map_frame ->
    laser_frame`` exists either way.
    """

    map_frame: str = "map"
    base_frame: str = "base_link"
    laser_frame: str = "laser"
    tf_parent: str | None = None
    scan_topic: str = "/scan"
    gt_topic: str = "/ground_truth"

    def __post_init__(self) -> None:
        names = [self.map_frame, self.base_frame, self.laser_frame, self.scan_topic, self.gt_topic]
        if not all(isinstance(n, str) and n.strip("/ ") for n in names):
            raise UsageError("recording frames and topics must be non-empty names")
        if len({self.map_frame, self.base_frame, self.laser_frame}) != 3:
            raise UsageError(
                f"the map, base and laser frames must differ, got {self.map_frame}, "
                f"{self.base_frame}, {self.laser_frame}"
            )
        parent = self.tf_parent if self.tf_parent is not None else self.map_frame
        if parent in (self.base_frame, self.laser_frame) or not parent.strip("/ "):
            raise UsageError(f"the /tf parent of {self.base_frame} cannot be {parent!r}")


def laserscan_geometry(scanner: ScannerModel) -> ScannerModel:
    """``scanner`` with the values a LaserScan can hold: float32 ``angle_min``,
    ``angle_increment`` and range limits, beams at ``angle_min + i * angle_increment``.

    What :func:`~mapkit.recordings.laserscans.read_scans` reads back from a recording written
    with :func:`write_recording` is this model, beam for beam (name and mount aside). Raises
    :class:`UsageError` for beams that are not evenly spaced (a LaserScan cannot describe them).
    """
    inc = scanner.angle_increment_rad
    if inc is None and scanner.beam_count > 1:
        raise UsageError(f"scanner {scanner.name!r}: a LaserScan needs evenly spaced beams")
    f32 = np.float32
    return ScannerModel.from_increment(
        scanner.name,
        float(f32(scanner.angle_min_rad)),
        float(f32(inc if inc is not None else 0.0)),
        scanner.beam_count,
        float(f32(scanner.range_min_m)),
        float(f32(scanner.range_max_m)),
        no_return=scanner.no_return,
        T_base_laser=scanner.T_base_laser,
    )


def _quat_yaw(yaw_rad: float) -> tuple[float, float, float, float]:
    return (0.0, 0.0, math.sin(yaw_rad / 2), math.cos(yaw_rad / 2))


def write_recording(
    path: str | os.PathLike[str],
    *,
    stamp_ns: NDArray[np.int64],
    ranges_m: NDArray[np.float32],
    T_map_base: NDArray[np.float64],
    scanner: ScannerModel,
    frames: RecordingFrames | None = None,
    scan_period_s: float | None = None,
    force: bool = False,
    progress: Callable[[int], None] | None = None,
    custom_data: dict[str, str] | None = None,
    ground_truth_map: OccupancyMap | None = None,
    time_increment_s: float = 0.0,
) -> Path:
    """Write a robot run as one bare MCAP file (ROS 2, CDR, the way ``intel.mcap`` is stored).

    Topics (names from ``frames``):

    * ``/scan``: ``sensor_msgs/LaserScan`` in ``laser_frame``, ``ranges_m[i]`` (``(N, B)``,
      written as given: encode no returns first, :meth:`ScannerModel.encode_no_return`),
      beam geometry from :func:`laserscan_geometry`, ``scan_time`` = ``scan_period_s``,
      ``time_increment`` = ``time_increment_s`` (0: every beam from the same pose; else beam
      ``j`` was taken ``j * time_increment_s`` after the stamp, and ``ranges_m`` should be
      what a moving scanner read so);
    * ``/ground_truth``: ``geometry_msgs/PoseStamped`` in ``map_frame``, ``T_map_base[i]``
      (``(N, 3)``, the pose of ``base_frame``; read it back as the laser's pose with
      :func:`~mapkit.recordings.trajectories.read_ground_truth`);
    * ``/tf``: ``tf_parent -> base_frame`` at every stamp;
    * ``/tf_static``: ``base_frame -> laser_frame`` (``scanner.T_base_laser``, identity when
      unmounted), and the identity ``map_frame -> tf_parent`` when they differ.

    Message header stamps and log times are ``stamp_ns`` (``(N,)``, strictly increasing).
    The file is built in a ``.NAME.*.partial`` directory beside ``path`` and renamed onto
    ``path`` at the end, so a failed or killed run never leaves a complete-looking file.
    ``progress`` is called with the number of scans written; ``custom_data`` (string keys and
    values) goes into the bag's metadata (rosbag2 ``custom_data``, stored inside the file).
    ``ground_truth_map`` is the map whose frame ``map_frame`` is (the map the run was driven
    in): its :class:`~mapkit.recordings.trajectories.MapFrame` goes into the metadata under
    :data:`~mapkit.recordings.trajectories.MAP_FRAME_KEY`, so that an evaluation knows
    whether the ground truth is already in a cleaned map's frame. Raises
    :class:`~mapkit.errors.OutputExistsError` for an existing ``path`` without ``force``.
    """
    import shutil
    import tempfile

    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    from mapkit.fileio import check_writable

    out = Path(path).expanduser()
    fr = frames or RecordingFrames()
    stamps = np.asarray(stamp_ns)
    ranges = np.asarray(ranges_m, dtype=np.float32)
    poses = np.asarray(T_map_base, dtype=np.float64)
    n = stamps.shape[0] if stamps.ndim == 1 else -1
    if n < 1 or not np.issubdtype(stamps.dtype, np.integer):
        raise UsageError(
            f"stamp_ns must be a non-empty (N,) integer array, got {stamps.dtype} {stamps.shape}"
        )
    if n > 1 and not bool(np.all(np.diff(stamps) > 0)):
        raise UsageError("stamp_ns must be strictly increasing")
    if int(stamps[0]) < 0:
        raise UsageError("stamp_ns must be >= 0")
    if ranges.shape != (n, scanner.beam_count):
        raise UsageError(f"ranges_m must have shape ({n}, {scanner.beam_count}), got {ranges.shape}")
    if poses.shape != (n, 3) or not np.isfinite(poses).all():
        raise UsageError(f"T_map_base must be a finite ({n}, 3) array, got shape {poses.shape}")
    geometry = laserscan_geometry(scanner)
    if out.suffix != ".mcap":
        raise UsageError(f"{out}: a recording is a bare MCAP file; name it *.mcap")
    check_writable(out, force=force)
    if out.is_dir():
        raise UsageError(f"{out}: is a directory")
    if not out.parent.is_dir():
        raise UsageError(f"{out}: directory {out.parent} does not exist")
    metadata = dict(custom_data or {})
    if ground_truth_map is not None:
        metadata[MAP_FRAME_KEY] = MapFrame.of_map(ground_truth_map).to_json()

    ts = get_typestore(Stores.ROS2_HUMBLE)
    T = ts.types
    tf_parent = fr.tf_parent if fr.tf_parent is not None else fr.map_frame

    def header(t_ns: int, frame: str) -> Any:
        return T["std_msgs/msg/Header"](
            stamp=T["builtin_interfaces/msg/Time"](sec=t_ns // 1_000_000_000, nanosec=t_ns % 1_000_000_000),
            frame_id=frame,
        )

    def transform(t_ns: int, parent: str, child: str, pose: Pose2D) -> Any:
        qx, qy, qz, qw = _quat_yaw(pose.yaw_rad)
        return T["geometry_msgs/msg/TransformStamped"](
            header=header(t_ns, parent),
            child_frame_id=child,
            transform=T["geometry_msgs/msg/Transform"](
                translation=T["geometry_msgs/msg/Vector3"](x=pose.x_m, y=pose.y_m, z=0.0),
                rotation=T["geometry_msgs/msg/Quaternion"](x=qx, y=qy, z=qz, w=qw),
            ),
        )

    inc = geometry.angle_increment_rad or 0.0
    period = float(scan_period_s) if scan_period_s is not None else 0.0
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".partial", dir=out.parent))
    try:
        bagdir = tmp / "recording"  # a fixed name: the bytes do not depend on the output name
        writer = Writer(bagdir, version=9, storage_plugin=StoragePlugin.MCAP)
        for key, value in metadata.items():
            writer.set_custom_data(str(key), str(value))
        with writer as w:
            tf_type, scan_type, pose_type = (
                "tf2_msgs/msg/TFMessage",
                LASERSCAN_TYPE,
                "geometry_msgs/msg/PoseStamped",
            )
            c_static = w.add_connection("/tf_static", tf_type, typestore=ts, **_static_qos())
            c_tf = w.add_connection("/tf", tf_type, typestore=ts)
            c_gt = w.add_connection(fr.gt_topic, pose_type, typestore=ts)
            c_scan = w.add_connection(fr.scan_topic, scan_type, typestore=ts)
            t0 = int(stamps[0])
            static = [transform(t0, fr.base_frame, fr.laser_frame, scanner.T_base_laser)]
            if tf_parent != fr.map_frame:
                static.append(transform(t0, fr.map_frame, tf_parent, Pose2D()))
            w.write(c_static, t0, ts.serialize_cdr(T[tf_type](transforms=static), tf_type))
            empty = np.zeros(0, dtype=np.float32)
            for i in range(n):
                t = int(stamps[i])
                pose = Pose2D(float(poses[i, 0]), float(poses[i, 1]), float(poses[i, 2]))
                tf_msg = T[tf_type](transforms=[transform(t, tf_parent, fr.base_frame, pose)])
                w.write(c_tf, t, ts.serialize_cdr(tf_msg, tf_type))
                qx, qy, qz, qw = _quat_yaw(pose.yaw_rad)
                gt = T[pose_type](
                    header=header(t, fr.map_frame),
                    pose=T["geometry_msgs/msg/Pose"](
                        position=T["geometry_msgs/msg/Point"](x=pose.x_m, y=pose.y_m, z=0.0),
                        orientation=T["geometry_msgs/msg/Quaternion"](x=qx, y=qy, z=qz, w=qw),
                    ),
                )
                w.write(c_gt, t, ts.serialize_cdr(gt, pose_type))
                scan = T[scan_type](
                    header=header(t, fr.laser_frame),
                    angle_min=geometry.angle_min_rad,
                    angle_max=geometry.angles_rad[-1],
                    angle_increment=inc,
                    time_increment=float(time_increment_s),
                    scan_time=period,
                    range_min=geometry.range_min_m,
                    range_max=geometry.range_max_m,
                    ranges=ranges[i],
                    intensities=empty,
                )
                w.write(c_scan, t, ts.serialize_cdr(scan, scan_type))
                if progress is not None and ((i + 1) % 100 == 0 or i + 1 == n):
                    progress(i + 1)
        (single,) = sorted(bagdir.glob("*.mcap"))
        with single.open("rb") as f:
            os.fsync(f.fileno())
        os.replace(single, out)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return out


def _static_qos() -> dict[str, Any]:
    """``offered_qos_profiles`` for ``/tf_static`` (transient local, as tf2 publishes it), when
    this rosbags version takes QoS objects; nothing otherwise."""
    try:
        from rosbags.interfaces import (
            Qos,
            QosDurability,
            QosHistory,
            QosLiveliness,
            QosReliability,
            QosTime,
        )
    except ImportError:  # rosbags < 0.11 wants a YAML string: leave it at the default
        return {}
    never = QosTime(sec=0, nsec=0)
    qos = Qos(
        history=QosHistory.KEEP_LAST,
        depth=1,
        reliability=QosReliability.RELIABLE,
        durability=QosDurability.TRANSIENT_LOCAL,
        deadline=never,
        lifespan=never,
        liveliness=QosLiveliness.AUTOMATIC,
        liveliness_lease_duration=never,
        avoid_ros_namespace_conventions=False,
    )
    return {"offered_qos_profiles": [qos]}


def pose_covariance_6x6(cov_xyyaw: NDArray[np.float64]) -> NDArray[np.float64]:
    """``(3, 3)`` covariance of ``[x_m, y_m, yaw_rad]`` -> the ``(36,)`` row-major covariance of a
    ``geometry_msgs/msg/PoseWithCovariance`` (order x, y, z, rot x, rot y, rot z).

    The x, y, yaw block goes to entries 0, 1, 5 / 6, 7, 11 / 30, 31, 35 (nav2's AMCL reads 0,
    1, 6, 7 and 35), made exactly symmetric; z, roll and pitch are unknown: :data:`UNUSED_VARIANCE` on their
    diagonal (14, 21, 28), zero elsewhere.
    """
    c = np.asarray(cov_xyyaw, dtype=np.float64)
    if c.shape != (3, 3):
        raise UsageError(f"a pose covariance must be (3, 3), got {c.shape}")
    out = np.zeros((6, 6), dtype=np.float64)
    idx = np.array([0, 1, 5])
    out[np.ix_(idx, idx)] = 0.5 * (c + c.T)  # exactly symmetric: readers copy [1] and [6] apart
    for k in (2, 3, 4):
        out[k, k] = UNUSED_VARIANCE
    return out.reshape(36)


def write_initial_poses(
    path: str | os.PathLike[str],
    stamps_ns: NDArray[np.int64],
    poses: NDArray[np.float64],
    covariances: NDArray[np.float64],
    *,
    frame_id: str = "map",
    topic: str = INITIALPOSE_TOPIC,
    force: bool = False,
) -> Path:
    """Write pose fixes as one bare MCAP file of ``PoseWithCovarianceStamped`` on ``/initialpose``.

    Args:
        path: the output ``*.mcap`` (refused when it exists, unless ``force``).
        stamps_ns: ``(N,)`` integer nanoseconds, non-decreasing, >= 0: the header stamps and
            the log times (N may be 0: a bag with the connection and no message).
        poses: ``(N, 3)`` finite ``[x_m, y_m, yaw_rad]`` of the robot base in ``frame_id``
            (``T_map_base``); written with z 0 and a quaternion about z.
        covariances: ``(N, 3, 3)`` finite covariance of each pose (x, y in m², yaw in rad²),
            written as :func:`pose_covariance_6x6` lays it out.
        frame_id: the header's frame (the map frame AMCL works in).
        topic: the topic name.
        force: replace an existing ``path``.

    The file is built in a ``.NAME.*.partial`` directory beside ``path`` and renamed onto it
    at the end, as :func:`write_recording` does. Raises :class:`UsageError` for bad arrays
    and :class:`~mapkit.errors.OutputExistsError` for an existing ``path`` without ``force``.
    """
    from mapkit.fileio import check_writable, make_parent_dirs

    out = Path(path).expanduser()
    stamps = np.asarray(stamps_ns)
    p = np.asarray(poses, dtype=np.float64)
    cov = np.asarray(covariances, dtype=np.float64)
    if stamps.ndim != 1 or not (np.issubdtype(stamps.dtype, np.integer) or stamps.size == 0):
        raise UsageError(f"stamps_ns must be an (N,) integer array, got {stamps.dtype} {stamps.shape}")
    n = stamps.shape[0]
    if n and (int(stamps.min()) < 0 or not bool(np.all(np.diff(stamps) >= 0))):
        raise UsageError("stamps_ns must be >= 0 and in time order")
    if p.shape != (n, 3) or not np.isfinite(p).all():
        raise UsageError(f"poses must be a finite ({n}, 3) array, got shape {p.shape}")
    if cov.shape != (n, 3, 3) or not np.isfinite(cov).all():
        raise UsageError(f"covariances must be a finite ({n}, 3, 3) array, got shape {cov.shape}")
    if not (isinstance(frame_id, str) and frame_id.strip("/ ")):
        raise UsageError("frame_id must be a non-empty name")
    if not (isinstance(topic, str) and topic.strip("/ ")):
        raise UsageError("topic must be a non-empty name")
    if out.suffix != ".mcap":
        raise UsageError(f"{out}: the poses are a bare MCAP file; name it *.mcap")
    check_writable(out, force=force)
    if out.is_dir():
        raise UsageError(f"{out}: is a directory")
    make_parent_dirs(out)

    def fill(w: Any, ts: Any) -> None:
        T = ts.types
        conn = w.add_connection(topic, INITIALPOSE_TYPE, typestore=ts)
        for i in range(n):
            t = int(stamps[i])
            qx, qy, qz, qw = _quat_yaw(float(p[i, 2]))
            msg = T[INITIALPOSE_TYPE](
                header=T["std_msgs/msg/Header"](
                    stamp=T["builtin_interfaces/msg/Time"](sec=t // 1_000_000_000, nanosec=t % 1_000_000_000),
                    frame_id=frame_id,
                ),
                pose=T["geometry_msgs/msg/PoseWithCovariance"](
                    pose=T["geometry_msgs/msg/Pose"](
                        position=T["geometry_msgs/msg/Point"](x=float(p[i, 0]), y=float(p[i, 1]), z=0.0),
                        orientation=T["geometry_msgs/msg/Quaternion"](x=qx, y=qy, z=qz, w=qw),
                    ),
                    covariance=pose_covariance_6x6(cov[i]),
                ),
            )
            w.write(conn, t, ts.serialize_cdr(msg, INITIALPOSE_TYPE))

    _write_bare_mcap(out, fill)
    return out


def _write_bare_mcap(out: Path, fill: Callable[[Any, Any], None]) -> None:
    """Write a ROS 2 MCAP bag with ``fill(writer, typestore)`` in a temporary directory beside
    ``out`` and move its one ``.mcap`` file onto ``out`` (atomic; nothing left on failure)."""
    import shutil
    import tempfile

    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".partial", dir=out.parent))
    try:
        bagdir = tmp / "bag"
        with Writer(bagdir, version=9, storage_plugin=StoragePlugin.MCAP) as w:
            fill(w, ts)
        (single,) = sorted(bagdir.glob("*.mcap"))
        with single.open("rb") as f:
            os.fsync(f.fileno())
        os.replace(single, out)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
