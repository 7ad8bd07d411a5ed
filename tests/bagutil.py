"""Small recordings written on the spot for the bag tests (rosbags' own writers and serializers).

``write_bag(path, kind, ...)`` writes one of

* ``"mcap"``: a bare ``.mcap`` file (no ``metadata.yaml``), the way ``intel.mcap`` is stored;
* ``"mcap-dir"`` / ``"db3-dir"``: a ROS 2 bag directory with MCAP or SQLite storage;
* ``"ros1"``: a ROS 1 ``.bag`` (format 2.0).

holding LaserScan topics (:class:`ScanSpec`), a ``/tf_static`` tree (:class:`StaticTF`),
optionally transforms on ``/tf``, pose topics (:class:`PoseTopic`: PoseStamped,
PoseWithCovarianceStamped, Odometry, TransformStamped) and a ``std_msgs/String`` topic.
Stamps are integer nanoseconds.
"""

from __future__ import annotations

import math
import shutil
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
from rosbags.rosbag1 import Writer as Writer1
from rosbags.rosbag2 import StoragePlugin
from rosbags.rosbag2 import Writer as Writer2
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

BagKind = Literal["mcap", "mcap-dir", "db3-dir", "ros1"]

T0_NS = 1_700_000_000_000_000_000  # 2023-11-14, an arbitrary start
SCAN_PERIOD_NS = 100_000_000


@dataclass(frozen=True)
class ScanSpec:
    """A LaserScan topic: ``n_messages`` scans, every ``miss_every``-th beam without return."""

    topic: str = "/scan"
    frame_id: str = "laser"
    angle_min: float = -math.pi / 2
    angle_increment: float = math.radians(1.0)
    count: int = 181
    range_min: float = 0.1
    range_max: float = 10.0
    n_messages: int = 3
    miss_every: int = 7
    miss_value: float = math.inf

    def ranges(self, k: int) -> np.ndarray:
        r = np.linspace(1.0, 2.0, self.count, dtype=np.float32) + np.float32(0.01 * k)
        if self.miss_every > 0:
            r[:: self.miss_every] = self.miss_value
        return r


PoseKind = Literal["PoseStamped", "PoseWithCovarianceStamped", "Odometry", "TransformStamped"]
POSE_MSGTYPES: dict[str, str] = {
    "PoseStamped": "geometry_msgs/msg/PoseStamped",
    "PoseWithCovarianceStamped": "geometry_msgs/msg/PoseWithCovarianceStamped",
    "Odometry": "nav_msgs/msg/Odometry",
    "TransformStamped": "geometry_msgs/msg/TransformStamped",
}


@dataclass(frozen=True)
class PoseTopic:
    """A pose topic: ``poses`` are ``(stamp_ns, x, y, yaw)`` of ``child_frame_id`` in ``frame_id``.

    ``child_frame_id`` is written only by the types that have one (Odometry, TransformStamped).
    Log times equal the stamps unless ``log_times`` gives them.
    """

    topic: str = "/ground_truth"
    kind: PoseKind = "PoseStamped"
    frame_id: str = "map"
    child_frame_id: str = "base_link"
    poses: tuple[tuple[int, float, float, float], ...] = ()
    log_times: tuple[int, ...] | None = None  # when given: the log times (a late recorder), not the stamps

    @property
    def msgtype(self) -> str:
        return POSE_MSGTYPES[self.kind]


@dataclass(frozen=True)
class StaticTF:
    """``T_parent_child``: translation in metres, yaw (about z) after roll (about x), radians."""

    parent: str
    child: str
    x: float = 0.0
    y: float = 0.0
    z: float = 0.0
    yaw: float = 0.0
    roll: float = 0.0

    def quaternion_xyzw(self) -> tuple[float, float, float, float]:
        cz, sz = math.cos(self.yaw / 2), math.sin(self.yaw / 2)
        cx, sx = math.cos(self.roll / 2), math.sin(self.roll / 2)
        return (cz * sx, sz * sx, cx * sz, cz * cx)  # q_z(yaw) * q_x(roll)


class _Msgs:
    """Builds messages with one typestore (ROS 1 headers have ``seq``, ROS 2 ones do not)."""

    def __init__(self, ros1: bool) -> None:
        self.ts = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
        if "tf2_msgs/msg/TFMessage" not in self.ts.types:  # rosbags' Noetic store lacks tf2_msgs
            self.ts.register(
                get_types_from_msg("geometry_msgs/TransformStamped[] transforms", "tf2_msgs/msg/TFMessage")
            )
        self.ros1 = ros1
        self.t = self.ts.types

    def serialize(self, msg: Any, msgtype: str) -> bytes:
        if self.ros1:
            return bytes(self.ts.serialize_ros1(msg, msgtype))
        return bytes(self.ts.serialize_cdr(msg, msgtype))

    def header(self, stamp_ns: int, frame_id: str) -> Any:
        stamp = self.t["builtin_interfaces/msg/Time"](sec=stamp_ns // 10**9, nanosec=stamp_ns % 10**9)
        if self.ros1:
            return self.t["std_msgs/msg/Header"](seq=0, stamp=stamp, frame_id=frame_id)
        return self.t["std_msgs/msg/Header"](stamp=stamp, frame_id=frame_id)

    def scan(self, spec: ScanSpec, k: int, stamp_ns: int) -> Any:
        return self.t["sensor_msgs/msg/LaserScan"](
            header=self.header(stamp_ns, spec.frame_id),
            angle_min=spec.angle_min,
            angle_max=spec.angle_min + (spec.count - 1) * spec.angle_increment,
            angle_increment=spec.angle_increment,
            time_increment=0.0,
            scan_time=0.1,
            range_min=spec.range_min,
            range_max=spec.range_max,
            ranges=spec.ranges(k),
            intensities=np.zeros(0, dtype=np.float32),
        )

    def tf(self, transforms: Sequence[StaticTF], stamp_ns: int) -> Any:
        t = self.t
        items = []
        for tr in transforms:
            qx, qy, qz, qw = tr.quaternion_xyzw()
            items.append(
                t["geometry_msgs/msg/TransformStamped"](
                    header=self.header(stamp_ns, tr.parent),
                    child_frame_id=tr.child,
                    transform=t["geometry_msgs/msg/Transform"](
                        translation=t["geometry_msgs/msg/Vector3"](x=tr.x, y=tr.y, z=tr.z),
                        rotation=t["geometry_msgs/msg/Quaternion"](x=qx, y=qy, z=qz, w=qw),
                    ),
                )
            )
        return t["tf2_msgs/msg/TFMessage"](transforms=items)

    def pose_message(self, spec: PoseTopic, stamp_ns: int, x: float, y: float, yaw: float) -> Any:
        t = self.t
        q = t["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=math.sin(yaw / 2), w=math.cos(yaw / 2))
        header = self.header(stamp_ns, spec.frame_id)
        if spec.kind == "TransformStamped":
            return t["geometry_msgs/msg/TransformStamped"](
                header=header,
                child_frame_id=spec.child_frame_id,
                transform=t["geometry_msgs/msg/Transform"](
                    translation=t["geometry_msgs/msg/Vector3"](x=x, y=y, z=0.0), rotation=q
                ),
            )
        pose = t["geometry_msgs/msg/Pose"](
            position=t["geometry_msgs/msg/Point"](x=x, y=y, z=0.0), orientation=q
        )
        if spec.kind == "PoseStamped":
            return t["geometry_msgs/msg/PoseStamped"](header=header, pose=pose)
        cov = np.zeros(36, dtype=np.float64)
        with_cov = t["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=cov)
        if spec.kind == "PoseWithCovarianceStamped":
            return t["geometry_msgs/msg/PoseWithCovarianceStamped"](header=header, pose=with_cov)
        zero = t["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0)
        twist = t["geometry_msgs/msg/TwistWithCovariance"](
            twist=t["geometry_msgs/msg/Twist"](linear=zero, angular=zero), covariance=cov
        )
        return t["nav_msgs/msg/Odometry"](
            header=header, child_frame_id=spec.child_frame_id, pose=with_cov, twist=twist
        )

    def string(self, text: str) -> Any:
        return self.t["std_msgs/msg/String"](data=text)


def _records(
    m: _Msgs,
    scans: Sequence[ScanSpec],
    static_tfs: Sequence[StaticTF],
    tf: Sequence[Sequence[StaticTF]],
    chatter: bool,
    poses: Sequence[PoseTopic] = (),
) -> list[tuple[str, str, int, Any]]:
    """``(topic, msgtype, log_time_ns, message)`` in time order."""
    rec: list[tuple[str, str, int, Any]] = []
    if static_tfs:
        rec.append(("/tf_static", "tf2_msgs/msg/TFMessage", T0_NS, m.tf(static_tfs, T0_NS)))
    if chatter:
        rec.append(("/chatter", "std_msgs/msg/String", T0_NS + 1, m.string("hello")))
    for i, transforms in enumerate(tf):
        t = T0_NS + 2 + i * SCAN_PERIOD_NS
        rec.append(("/tf", "tf2_msgs/msg/TFMessage", t, m.tf(transforms, t)))
    for j, spec in enumerate(scans):
        for k in range(spec.n_messages):
            t = T0_NS + 5 + j + k * SCAN_PERIOD_NS
            rec.append((spec.topic, "sensor_msgs/msg/LaserScan", t, m.scan(spec, k, t)))
    for pose_spec in poses:
        for k, (stamp, x, y, yaw) in enumerate(pose_spec.poses):
            msg = m.pose_message(pose_spec, stamp, x, y, yaw)
            log = pose_spec.log_times[k] if pose_spec.log_times is not None else stamp
            rec.append((pose_spec.topic, pose_spec.msgtype, log, msg))
    rec.sort(key=lambda r: r[2])
    return rec


def write_bag(
    path: Path,
    kind: BagKind,
    *,
    scans: Sequence[ScanSpec] = (ScanSpec(),),
    static_tfs: Sequence[StaticTF] = (),
    tf: Sequence[Sequence[StaticTF]] = (),
    chatter: bool = True,
    poses: Sequence[PoseTopic] = (),
    custom_data: dict[str, str] | None = None,
) -> Path:
    """Write a recording at ``path`` (a file for ``mcap``/``ros1``, a directory otherwise).

    ``custom_data`` goes into a ROS 2 bag's metadata (rosbag2 ``custom_data``; ROS 1 has none).

    ``tf`` is a list of ``/tf`` messages, each a list of transforms, stamped
    ``T0_NS + 2 + i * SCAN_PERIOD_NS`` (0.1 s apart). Scan ``k`` of the ``j``-th
    :class:`ScanSpec` is stamped ``T0_NS + 5 + j + k * SCAN_PERIOD_NS``. Returns ``path``.
    """
    m = _Msgs(ros1=kind == "ros1")
    records = _records(m, scans, static_tfs, tf, chatter, poses)
    if kind == "ros1":
        with Writer1(path) as w1:
            conns1: dict[str, Any] = {}
            for topic, msgtype, t, msg in records:
                if topic not in conns1:
                    conns1[topic] = w1.add_connection(topic, msgtype, typestore=m.ts)
                w1.write(conns1[topic], t, m.serialize(msg, msgtype))
        return path
    storage = StoragePlugin.SQLITE3 if kind == "db3-dir" else StoragePlugin.MCAP
    bagdir = path if kind != "mcap" else path.parent / (path.name + ".dir")
    writer2 = Writer2(bagdir, version=9, storage_plugin=storage)
    for key, value in (custom_data or {}).items():
        writer2.set_custom_data(key, value)
    with writer2 as w2:
        conns2: dict[str, Any] = {}
        for topic, msgtype, t, msg in records:
            if topic not in conns2:
                conns2[topic] = w2.add_connection(topic, msgtype, typestore=m.ts)
            w2.write(conns2[topic], t, m.serialize(msg, msgtype))
    if kind == "mcap":
        (single,) = sorted(bagdir.glob("*.mcap"))
        shutil.move(str(single), str(path))
        shutil.rmtree(bagdir)
    return path
