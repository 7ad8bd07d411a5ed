"""Recorded ROS bags: the one module that talks to rosbags.

Every reader here opens a recording with :func:`open_bag`, which accepts

* a ROS 1 ``.bag`` file (version 2.0),
* a ROS 2 bag directory (``metadata.yaml`` beside SQLite ``.db3`` or ``.mcap`` files),
* a bare ``.mcap`` or ``.db3`` file without ``metadata.yaml``.

The kind is told from the file's first bytes, not only its suffix. Messages are decoded
with the type definitions stored in the bag (ROS 1 bags and MCAP files carry them); a bag
without them (older SQLite bags) is decoded with rosbags' ROS 2 Humble types.

Every failure is a :class:`BagError` (a :class:`~mapkit.errors.MapkitError`) with one line
saying what is wrong: the path does not exist, it is not a bag, rosbags cannot read it (and
at which step), or it lacks what was asked for (no ``sensor_msgs/LaserScan`` topic).

Times are integer nanoseconds (``stamp_ns`` from message headers, ``log_time_ns`` from the
bag's record times). Frames follow REP 103/105; transforms are ``T_parent_child``.

What it reads and writes:

* the scanner model of a LaserScan topic (:func:`scanner_from_bag`) and all its scans
  (:func:`read_scans`, no returns normalized to ``+inf``);
* trajectories (:class:`Trajectory2D`) from pose topics (:func:`read_pose_topic`), from the
  ``/tf`` + ``/tf_static`` tree (:func:`read_tf_trajectory`), or the ground truth found
  automatically (:func:`read_ground_truth`). **Ground truth convention**: the ground truth of
  a scan is the pose of the *scan's own frame* (the laser, where its beams start) in the
  ground-truth frame (``map``), ``T_map_laser``; a pose topic that describes the robot base
  is composed with the fixed ``T_base_laser`` from ``/tf_static``;
* a simulated run as a bare MCAP file (:func:`write_recording`).

rosbags is imported inside the functions, so ``import mapkit.recordings.bags`` stays light.
"""

from __future__ import annotations

import math
import os
import traceback
from collections import deque
from collections.abc import Callable, Iterator, Sequence
from contextlib import ExitStack, contextmanager, suppress
from dataclasses import dataclass, field
from pathlib import Path
from tempfile import TemporaryDirectory
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
from numpy.typing import NDArray

from mapkit.errors import MapkitError, UsageError
from mapkit.geometry import Pose2D
from mapkit.scans.scanner import NoReturn, ScannerModel

if TYPE_CHECKING:
    from rosbags.highlevel import AnyReader
    from rosbags.interfaces import Connection

__all__ = [
    "LASERSCAN_TYPE",
    "POSE_TYPES",
    "BagError",
    "FirstScan",
    "RecordingFrames",
    "Scans",
    "Trajectory2D",
    "laserscan_geometry",
    "laserscan_topics",
    "no_return_mask",
    "open_bag",
    "read_first_scan",
    "read_ground_truth",
    "read_pose_topic",
    "read_scans",
    "read_static_transform",
    "read_tf_trajectory",
    "scanner_from_bag",
    "write_recording",
]

LASERSCAN_TYPE = "sensor_msgs/msg/LaserScan"
TF_TYPES = frozenset({"tf2_msgs/msg/TFMessage", "tf/msg/tfMessage"})

# How many scans scanner_from_bag looks at to learn how the driver writes "no return".
_NO_RETURN_SAMPLE_SCANS = 50
# Transforms on /tf that stay constant over this first stretch of a bag count as static.
_CONSTANT_TF_WINDOW_NS = 10_000_000_000

_MAGIC_ROS1 = b"#ROSBAG V"
_MAGIC_MCAP = b"\x89MCAP0\r\n"
_MAGIC_SQLITE = b"SQLite format 3\x00"

BagKind = Literal["ros1", "mcap", "db3", "dir"]
Matrix4 = NDArray[np.float64]


class BagError(MapkitError):
    """A recording that is missing, is not a bag, cannot be read, or lacks the data asked for."""


@dataclass(frozen=True)
class FirstScan:
    """The first ``sensor_msgs/LaserScan`` message on a topic.

    Angles are radians in the scan's ``frame_id`` (counter-clockwise, REP 103); beam ``i``
    points at ``angle_min_rad + i * angle_increment_rad``. ``ranges_m`` is the message's
    ``ranges`` (float32, metres, as the driver wrote them).
    """

    topic: str
    frame_id: str
    angle_min_rad: float
    angle_max_rad: float
    angle_increment_rad: float
    count: int
    range_min_m: float
    range_max_m: float
    stamp_ns: int
    """``header.stamp`` in integer nanoseconds."""
    log_time_ns: int
    """When the bag recorded the message, integer nanoseconds."""
    time_increment_s: float
    scan_time_s: float
    ranges_m: NDArray[np.float32] = field(compare=False, repr=False)


# -- opening ----------------------------------------------------------------------------------


def _sniff(path: Path) -> tuple[BagKind | None, bytes]:
    try:
        with path.open("rb") as f:
            head = f.read(16)
    except PermissionError:
        raise BagError(f"cannot read {path}: permission denied") from None
    except OSError as err:
        raise BagError(f"cannot read {path}: {err.strerror or err}") from None
    if head.startswith(_MAGIC_ROS1):
        return "ros1", head
    if head.startswith(_MAGIC_MCAP):
        return "mcap", head
    if head.startswith(_MAGIC_SQLITE):
        return "db3", head
    return None, head


_SUFFIX: dict[str, str] = {"ros1": ".bag", "mcap": ".mcap", "db3": ".db3"}


def _resolve(path: Path, stack: ExitStack) -> tuple[Path, BagKind]:
    """The path to hand to rosbags and what kind of bag it is; BagError when it is none."""
    if not path.exists():
        raise BagError(f"bag not found: {path} does not exist")
    if path.is_dir():
        if (path / "metadata.yaml").is_file():
            return path, "dir"
        storage = sorted(p.name for p in path.iterdir() if p.suffix in (".mcap", ".db3"))
        hint = f"; to read a storage file on its own, pass {path / storage[0]}" if storage else ""
        raise BagError(f"not a bag: {path} is a directory without metadata.yaml (not a ROS 2 bag){hint}")
    kind, head = _sniff(path)
    if kind is None:
        what = "it is empty" if not head else f"it starts with {head[:8]!r}"
        raise BagError(f"not a bag: {path} is neither a ROS 1 .bag, an MCAP file nor a SQLite .db3 ({what})")
    if kind == "ros1" and not head.startswith(b"#ROSBAG V2.0"):
        version = head[len(_MAGIC_ROS1) :].split(b"\n", 1)[0].decode("ascii", "replace")
        raise BagError(f"cannot read {path}: ROS 1 bag format {version} (rosbags reads format 2.0)")
    want = _SUFFIX[kind]
    if path.suffix == want:
        return path, kind
    # rosbags picks its reader by suffix: give it a link with the right one.
    tmp = Path(stack.enter_context(TemporaryDirectory(prefix="mapkit-bag-")))
    link = tmp / (path.stem + want)
    try:
        os.symlink(path.resolve(), link)
    except OSError as err:
        raise BagError(f"cannot read {path}: rename it to end in {want} ({err.strerror or err})") from None
    return link, kind


def _failure_step(err: BaseException) -> str:
    names = [frame.name.lower() for frame in traceback.extract_tb(err.__traceback__)]
    steps = (
        ("index", "while reading the index"),
        ("metadata", "while reading metadata.yaml"),
        ("chunk", "while reading a chunk"),
        ("connection", "while reading the connection records"),
        ("schema", "while reading the message schemas"),
    )
    for key, text in steps:
        if any(key in n for n in names):
            return text
    return "while opening it"


def _one_line(err: BaseException) -> str:
    detail = " ".join(str(err).split())
    return f"{type(err).__name__}: {detail}" if detail else type(err).__name__


def _open_failure(path: Path, err: BaseException) -> BagError:
    if isinstance(err, PermissionError):
        return BagError(f"cannot read {path}: permission denied")
    return BagError(f"cannot read {path}: rosbags failed {_failure_step(err)} ({_one_line(err)})")


@contextmanager
def open_bag(path: str | os.PathLike[str]) -> Iterator[AnyReader]:
    """Open a recording for reading: ``with open_bag(p) as reader: ...``.

    ``reader`` is an open ``rosbags.highlevel.AnyReader`` (``reader.connections``,
    ``reader.topics``, ``reader.messages(connections)``, ``reader.deserialize``). Any
    problem opening it raises :class:`BagError`; errors raised inside the ``with`` block
    pass through unchanged.
    """
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    p = Path(path).expanduser()
    with ExitStack() as stack:
        target, kind = _resolve(p, stack)
        store = Stores.ROS1_NOETIC if kind == "ros1" else Stores.ROS2_HUMBLE
        try:
            reader = AnyReader([target], default_typestore=get_typestore(store))
            reader.open()
        except Exception as err:  # rosbags' errors on a broken file are the user's input
            raise _open_failure(p, err) from err
        stack.callback(_close_quietly, reader)
        yield reader


def _close_quietly(reader: AnyReader) -> None:
    with suppress(Exception):
        reader.close()


def _messages(
    reader: AnyReader,
    path: Path,
    connections: Sequence[Connection],
    *,
    start_ns: int | None = None,
    stop_ns: int | None = None,
) -> Iterator[tuple[Connection, int, Any]]:
    """Decoded messages on ``connections`` in log-time order; nothing when there are none.

    (rosbags reads *every* connection when given an empty list: this does not.)
    """
    if not connections:
        return
    it = reader.messages(connections=connections, start=start_ns, stop=stop_ns)
    while True:
        try:
            conn, log_time_ns, raw = next(it)
            msg = reader.deserialize(raw, conn.msgtype)
        except StopIteration:
            return
        except Exception as err:
            topics = ", ".join(sorted({c.topic for c in connections}))
            raise BagError(
                f"cannot read {path}: rosbags failed while reading messages on {topics} ({_one_line(err)})"
            ) from err
        yield conn, log_time_ns, msg


# -- LaserScan ----------------------------------------------------------------------------------


def _scan_topics(reader: AnyReader) -> list[str]:
    return sorted({c.topic for c in reader.connections if c.msgtype == LASERSCAN_TYPE})


def laserscan_topics(path: str | os.PathLike[str]) -> list[str]:
    """The topics carrying ``sensor_msgs/LaserScan`` in the bag, sorted."""
    with open_bag(path) as reader:
        return _scan_topics(reader)


def _pick_topic(reader: AnyReader, path: Path, topic: str | None) -> str:
    topics = _scan_topics(reader)
    if not topics:
        present = ", ".join(sorted({c.topic for c in reader.connections})) or "none"
        raise BagError(f"no sensor_msgs/LaserScan topic in {path} (topics: {present})")
    if topic is None:
        if len(topics) > 1:
            raise BagError(
                f"{path} has {len(topics)} sensor_msgs/LaserScan topics ({', '.join(topics)}); "
                "name the one to use"
            )
        return topics[0]
    if topic not in topics:
        types = sorted({c.msgtype for c in reader.connections if c.topic == topic})
        what = f"is a {', '.join(types)} topic" if types else "is not in the bag"
        raise BagError(
            f"topic {topic} {what}; the sensor_msgs/LaserScan topics in {path}: {', '.join(topics)}"
        )
    return topic


def _stamp_ns(stamp: Any) -> int:
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def _first_scan(reader: AnyReader, path: Path, topic: str) -> FirstScan:
    conns = [c for c in reader.connections if c.topic == topic and c.msgtype == LASERSCAN_TYPE]
    for _conn, log_time_ns, msg in _messages(reader, path, conns):
        return FirstScan(
            topic=topic,
            frame_id=str(msg.header.frame_id).lstrip("/"),
            angle_min_rad=float(msg.angle_min),
            angle_max_rad=float(msg.angle_max),
            angle_increment_rad=float(msg.angle_increment),
            count=len(msg.ranges),
            range_min_m=float(msg.range_min),
            range_max_m=float(msg.range_max),
            stamp_ns=_stamp_ns(msg.header.stamp),
            log_time_ns=int(log_time_ns),
            time_increment_s=float(msg.time_increment),
            scan_time_s=float(msg.scan_time),
            ranges_m=np.asarray(msg.ranges, dtype=np.float32).copy(),
        )
    raise BagError(f"topic {topic} in {path} has no messages")


def read_first_scan(path: str | os.PathLike[str], topic: str | None = None) -> FirstScan:
    """The first LaserScan (by log time) on ``topic``.

    ``topic=None`` takes the bag's only LaserScan topic; with none, or several, it raises
    :class:`BagError` (the message lists them).
    """
    p = Path(path).expanduser()
    with open_bag(p) as reader:
        return _first_scan(reader, p, _pick_topic(reader, p, topic))


def _infer_no_return(reader: AnyReader, path: Path, topic: str) -> NoReturn:
    """How the driver writes a beam with no return, from the first scans on ``topic``.

    ``+inf`` seen: ``"inf"``; else NaN seen: ``"nan"``; else readings at ``range_max``:
    ``"range_max"``; nothing of the kind in the sample: ``"inf"`` (REP 117).
    """
    conns = [c for c in reader.connections if c.topic == topic and c.msgtype == LASERSCAN_TYPE]
    seen_nan = seen_max = False
    for n, (_c, _t, msg) in enumerate(_messages(reader, path, conns)):
        r = np.asarray(msg.ranges, dtype=np.float32)
        if np.isposinf(r).any():
            return "inf"
        seen_nan |= bool(np.isnan(r).any())
        seen_max |= bool((r >= np.float32(msg.range_max)).any())
        if n + 1 >= _NO_RETURN_SAMPLE_SCANS:
            break
    if seen_nan:
        return "nan"
    return "range_max" if seen_max else "inf"


# -- transforms -------------------------------------------------------------------------------


def _matrix(translation: Any, rotation: Any) -> Matrix4 | None:
    """4x4 ``T_parent_child`` of a geometry_msgs/Transform; ``None`` for a zero quaternion."""
    q = np.array([rotation.x, rotation.y, rotation.z, rotation.w], dtype=np.float64)
    t = np.array([translation.x, translation.y, translation.z], dtype=np.float64)
    norm = float(np.linalg.norm(q))
    if not (math.isfinite(norm) and norm > 1e-9) or not np.isfinite(t).all():
        return None
    x, y, z, w = q / norm
    m = np.eye(4)
    m[:3, :3] = [
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ]
    m[:3, 3] = t
    return m


def _inverse(m: Matrix4) -> Matrix4:
    inv = np.eye(4)
    inv[:3, :3] = m[:3, :3].T
    inv[:3, 3] = -m[:3, :3].T @ m[:3, 3]
    return inv


Edges = dict[tuple[str, str], Matrix4]


def _tf_connections(reader: AnyReader, name: str) -> list[Connection]:
    return [
        c
        for c in reader.connections
        if c.msgtype in TF_TYPES and c.topic.rstrip("/").rsplit("/", 1)[-1] == name
    ]


def _static_edges(reader: AnyReader, path: Path) -> Edges:
    """``(parent, child) -> T_parent_child`` from every ``/tf_static`` message (last one wins)."""
    edges: Edges = {}
    for _c, _t, msg in _messages(reader, path, _tf_connections(reader, "tf_static")):
        for tr in msg.transforms:
            m = _matrix(tr.transform.translation, tr.transform.rotation)
            if m is not None:
                edges[(str(tr.header.frame_id).lstrip("/"), str(tr.child_frame_id).lstrip("/"))] = m
    return edges


def _constant_tf_edges(reader: AnyReader, path: Path) -> Edges:
    """Transforms on ``/tf`` that are published at least twice and never change.

    Only the bag's first ``_CONSTANT_TF_WINDOW_NS`` are read. ROS 1 recordings often carry
    the laser mount on ``/tf`` (tf's static_transform_publisher) instead of ``/tf_static``.
    """
    conns = _tf_connections(reader, "tf")
    if not conns:
        return {}
    start = reader.start_time
    samples: dict[tuple[str, str], list[Matrix4]] = {}
    changing: set[tuple[str, str]] = set()
    for _c, _t, msg in _messages(reader, path, conns, start_ns=start, stop_ns=start + _CONSTANT_TF_WINDOW_NS):
        for tr in msg.transforms:
            key = (str(tr.header.frame_id).lstrip("/"), str(tr.child_frame_id).lstrip("/"))
            if key in changing:
                continue
            m = _matrix(tr.transform.translation, tr.transform.rotation)
            if m is None:
                continue
            seen = samples.setdefault(key, [])
            if seen and not np.allclose(m, seen[0], atol=1e-6):
                changing.add(key)
                del samples[key]
                continue
            if len(seen) < 2:
                seen.append(m)
    return {k: v[0] for k, v in samples.items() if len(v) >= 2}


def _chain(edges: Edges, parent: str, child: str) -> Matrix4 | None:
    """``T_parent_child`` composed along the transform tree (edges usable both ways)."""
    if parent == child:
        return np.eye(4)
    adj: dict[str, list[tuple[str, Matrix4]]] = {}
    for (a, b), m in edges.items():
        adj.setdefault(a, []).append((b, m))
        adj.setdefault(b, []).append((a, _inverse(m)))
    best: dict[str, Matrix4] = {parent: np.eye(4)}
    queue = deque([parent])
    while queue:
        frame = queue.popleft()
        for nxt, m in adj.get(frame, []):
            if nxt not in best:
                best[nxt] = best[frame] @ m
                if nxt == child:
                    return best[nxt]
                queue.append(nxt)
    return None


def _find_transform(
    reader: AnyReader, path: Path, parent: str, child: str, *, tf_fallback: bool
) -> tuple[Matrix4, str] | None:
    parent, child = parent.lstrip("/"), child.lstrip("/")
    static = _static_edges(reader, path)
    m = _chain(static, parent, child)
    if m is not None:
        return m, "/tf_static"
    if tf_fallback:
        m = _chain({**_constant_tf_edges(reader, path), **static}, parent, child)
        if m is not None:
            return m, "constant /tf"
    return None


def _planar(m: Matrix4) -> Pose2D:
    return Pose2D(float(m[0, 3]), float(m[1, 3]), math.atan2(float(m[1, 0]), float(m[0, 0])))


def read_static_transform(
    path: str | os.PathLike[str], parent: str, child: str, *, tf_fallback: bool = True
) -> Pose2D | None:
    """The planar part of the fixed transform ``T_parent_child``, or ``None`` if not recorded.

    Reads ``/tf_static`` (``tf2_msgs/TFMessage``) and composes a chain of transforms when
    ``child`` is not a direct child of ``parent`` (edges are used in either direction). With
    ``tf_fallback`` (the default), transforms on ``/tf`` that stay constant over the start of
    the bag also count, as ROS 1 recordings often publish the laser mount there. The result
    keeps ``x_m``, ``y_m`` and the yaw of the composed 3D transform.
    """
    p = Path(path).expanduser()
    with open_bag(p) as reader:
        found = _find_transform(reader, p, parent, child, tf_fallback=tf_fallback)
    return None if found is None else _planar(found[0])


# -- the scanner model ---------------------------------------------------------------------------


def scanner_from_bag(
    path: str | os.PathLike[str],
    topic: str | None = None,
    *,
    base_frame: str = "base_link",
    no_return: NoReturn | None = None,
) -> ScannerModel:
    """The scanner that recorded the bag, beam for beam, from its first LaserScan.

    * Beams: ``angle_min + i * angle_increment`` for ``i < len(ranges)``; range limits from
      the message. Name: ``"bag:<file or directory name>"``.
    * ``T_base_laser``: the transform ``base_frame -> frame_id`` of the scan from
      ``/tf_static`` (or a constant one on ``/tf``, see :func:`read_static_transform`);
      identity when the bag does not record it. A laser mounted upside down (its z axis
      pointing down) is described in an equivalent upright frame, so beam angles change
      sign and the driver's order is kept.
    * ``no_return``: as given, or learnt from the first scans (``+inf``, ``NaN`` or
      ``range_max`` readings; ``"inf"`` when the sample shows none).

    Raises :class:`BagError` for a bag that cannot be read, has no (or several, with
    ``topic=None``) LaserScan topics, or whose first scan does not describe a scanner.
    """
    p = Path(path).expanduser()
    with open_bag(p) as reader:
        return _scanner_from_reader(reader, p, _pick_topic(reader, p, topic), base_frame, no_return)[0]


def _scanner_from_reader(
    reader: AnyReader, p: Path, chosen: str, base_frame: str, no_return: NoReturn | None
) -> tuple[ScannerModel, FirstScan]:
    """The scanner model of ``chosen`` (see :func:`scanner_from_bag`) and its first scan."""
    scan = _first_scan(reader, p, chosen)
    mode = no_return if no_return is not None else _infer_no_return(reader, p, chosen)
    found = _find_transform(reader, p, base_frame, scan.frame_id, tf_fallback=True)
    angle_min, increment = scan.angle_min_rad, scan.angle_increment_rad
    mount = Pose2D()
    if found is not None:
        m = found[0]
        if m[2, 2] < 0.0:  # upside down: turn the frame half a turn about its x axis
            m = m @ np.diag([1.0, -1.0, -1.0, 1.0])
            angle_min, increment = -angle_min, -increment
        mount = _planar(m)
    name = f"bag:{p.resolve().name or p.name}"
    try:
        model = ScannerModel.from_increment(
            name,
            angle_min,
            increment,
            scan.count,
            scan.range_min_m,
            scan.range_max_m,
            no_return=mode,
            T_base_laser=mount,
        )
    except UsageError as err:
        raise BagError(f"the first LaserScan on {chosen} in {p} does not describe a scanner: {err}") from None
    return model, scan


# -- all the scans on a topic ------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class Scans:
    """Every ``sensor_msgs/LaserScan`` on one topic, as arrays.

    ``ranges_m[i, j]`` is beam ``j`` of scan ``i`` in metres, in the driver's beam order,
    which is the order of ``scanner.angles_rad`` (beam directions in the laser frame
    ``frame_id``). Readings that are no return (NaN, ``inf``, 0, below ``range_min`` or
    above ``range_max``, and ``range_max`` itself for a driver that writes misses that way)
    are ``+inf``.
    """

    topic: str
    frame_id: str
    scanner: ScannerModel
    """The beam geometry (the same for every scan) and the laser mount ``T_base_laser``."""
    stamp_ns: NDArray[np.int64] = field(repr=False)
    """``(N,)`` when each scan was taken: ``header.stamp`` (``log_time_ns`` when every header
    stamp is zero), integer nanoseconds, in the bag's order."""
    log_time_ns: NDArray[np.int64] = field(repr=False)
    """``(N,)`` when the bag recorded each scan, integer nanoseconds."""
    ranges_m: NDArray[np.float32] = field(repr=False)
    """``(N, B)`` float32 metres, ``+inf`` = no return."""
    stamp_source: Literal["header", "log_time"] = "header"

    def __len__(self) -> int:
        return int(self.stamp_ns.shape[0])


_GEOMETRY_FIELDS = ("angle_min", "angle_increment", "range_min", "range_max")


def _geometry(msg: Any) -> tuple[int, tuple[float, ...]]:
    return len(msg.ranges), tuple(float(getattr(msg, f)) for f in _GEOMETRY_FIELDS)


def _same_geometry(a: tuple[int, tuple[float, ...]], b: tuple[int, tuple[float, ...]]) -> str | None:
    """What differs between two scans' geometry, or ``None``."""
    if a[0] != b[0]:
        return f"beam count {a[0]} -> {b[0]}"
    for name, x, y in zip(_GEOMETRY_FIELDS, a[1], b[1], strict=True):
        if not (x == y or math.isclose(x, y, rel_tol=1e-6, abs_tol=1e-9)):
            return f"{name} {x:.9g} -> {y:.9g}"
    return None


def no_return_mask(ranges_m: NDArray[np.floating[Any]], scanner: ScannerModel) -> NDArray[np.bool_]:
    """``(..., B)`` readings that are no return for ``scanner``'s driver.

    Not finite, ``<= 0``, below ``range_min_m``, above ``range_max_m``, or equal to
    ``range_max_m`` when the driver writes misses as ``range_max`` (``no_return ==
    "range_max"``; compared in float32, as LaserScan stores it).
    """
    r = np.asarray(ranges_m)
    with np.errstate(invalid="ignore"):
        miss = ~np.isfinite(r) | (r <= 0) | (r < scanner.range_min_m) | (r > scanner.range_max_m)
        if scanner.no_return == "range_max":
            miss |= r >= np.float32(scanner.range_max_m)
    return np.asarray(miss)


def read_scans(
    path: str | os.PathLike[str],
    topic: str | None = None,
    *,
    base_frame: str = "base_link",
    no_return: NoReturn | None = None,
    progress: bool = False,
) -> Scans:
    """Every LaserScan on ``topic`` (default: the bag's only LaserScan topic), in log-time order.

    The scanner model is :func:`scanner_from_bag`'s (beams of the first scan, mount
    ``base_frame -> frame_id`` from ``/tf_static``, the driver's no-return encoding); every
    later scan must have the same beam count, angles and range limits, else
    :class:`BagError` says where it changes. ``progress`` shows a tqdm bar on stderr.
    """
    from tqdm import tqdm

    p = Path(path).expanduser()
    with open_bag(p) as reader:
        chosen = _pick_topic(reader, p, topic)
        model, first = _scanner_from_reader(reader, p, chosen, base_frame, no_return)
        conns = [c for c in reader.connections if c.topic == chosen and c.msgtype == LASERSCAN_TYPE]
        total = sum(int(c.msgcount) for c in conns) or None
        want = None
        stamps: list[int] = []
        logs: list[int] = []
        rows: list[NDArray[np.float32]] = []
        with tqdm(total=total, unit="scan", desc="read scans", disable=not progress, leave=False) as bar:
            for _c, log_time_ns, msg in _messages(reader, p, conns):
                geometry = _geometry(msg)
                if want is None:
                    want = geometry
                elif (change := _same_geometry(want, geometry)) is not None:
                    raise BagError(
                        f"the LaserScan beams on {chosen} in {p} change at scan {len(rows)} "
                        f"(stamp {_stamp_ns(msg.header.stamp)} ns): {change}; mapkit reads one scanner "
                        "per topic (split the recording where the driver's settings change)"
                    )
                stamps.append(_stamp_ns(msg.header.stamp))
                logs.append(int(log_time_ns))
                rows.append(np.asarray(msg.ranges, dtype=np.float32))
                bar.update(1)
    ranges = np.stack(rows) if rows else np.zeros((0, first.count), np.float32)
    ranges[no_return_mask(ranges, model)] = np.inf
    stamp = np.asarray(stamps, dtype=np.int64)
    log = np.asarray(logs, dtype=np.int64)
    source: Literal["header", "log_time"] = "header"
    if stamp.size and not stamp.any():
        stamp, source = log.copy(), "log_time"
    return Scans(chosen, first.frame_id, model, stamp, log, ranges, source)


# -- trajectories: ground truth from pose topics and /tf ---------------------------------------------

POSE_TYPES: dict[str, str] = {
    "geometry_msgs/msg/PoseStamped": "pose",
    "geometry_msgs/msg/PoseWithCovarianceStamped": "pose.pose",
    "nav_msgs/msg/Odometry": "pose.pose",
    "geometry_msgs/msg/TransformStamped": "transform",
}
"""Message types that carry a trajectory, and where their pose sits in the message."""


@dataclass(frozen=True, eq=False)
class Trajectory2D:
    """Planar poses over time: ``xy_yaw[k]`` is ``T_frame_child`` at ``stamp_ns[k]``.

    ``stamp_ns`` is ``(M,)`` int64, strictly increasing (integer nanoseconds); ``xy_yaw`` is
    ``(M, 3)`` float64 ``[x_m, y_m, yaw_rad]`` with yaw in ``[-pi, pi)``: the pose of frame
    ``child_frame_id`` in frame ``frame_id`` (the planar part of the 3D transform: x, y and
    the heading of the child's x axis). ``source`` says where it came from, in words.
    """

    stamp_ns: NDArray[np.int64] = field(repr=False)
    xy_yaw: NDArray[np.float64] = field(repr=False)
    frame_id: str
    child_frame_id: str
    source: str

    def __post_init__(self) -> None:
        stamp = np.asarray(self.stamp_ns)
        pose = np.asarray(self.xy_yaw, dtype=np.float64)
        if stamp.ndim != 1 or not np.issubdtype(stamp.dtype, np.integer):
            raise UsageError(
                f"a trajectory's stamp_ns must be an (M,) integer array, got {stamp.dtype} {stamp.shape}"
            )
        if pose.shape != (stamp.shape[0], 3):
            raise UsageError(f"a trajectory's xy_yaw must have shape ({stamp.shape[0]}, 3), got {pose.shape}")
        if stamp.size > 1 and not bool(np.all(np.diff(stamp) > 0)):
            raise UsageError("a trajectory's stamp_ns must be strictly increasing")
        object.__setattr__(self, "stamp_ns", stamp.astype(np.int64, copy=False))
        object.__setattr__(self, "xy_yaw", pose)

    def __len__(self) -> int:
        return int(self.stamp_ns.shape[0])


def _sorted_unique(stamp: NDArray[np.int64], *arrays: NDArray[Any]) -> tuple[NDArray[Any], ...]:
    """Sort by stamp (stable) and keep the last sample of each stamp."""
    order = np.argsort(stamp, kind="stable")
    s = stamp[order]
    keep = np.ones(s.shape[0], dtype=np.bool_)
    keep[:-1] = s[1:] != s[:-1]
    return (s[keep], *(a[order][keep] for a in arrays))


def _matrices(translation: NDArray[np.float64], quat_xyzw: NDArray[np.float64]) -> NDArray[np.float64]:
    """``(K, 4, 4)`` transforms from ``(K, 3)`` translations and ``(K, 4)`` unit quaternions."""
    x, y, z, w = (quat_xyzw[:, i] for i in range(4))
    m = np.zeros((translation.shape[0], 4, 4))
    m[:, 0, 0] = 1 - 2 * (y * y + z * z)
    m[:, 0, 1] = 2 * (x * y - z * w)
    m[:, 0, 2] = 2 * (x * z + y * w)
    m[:, 1, 0] = 2 * (x * y + z * w)
    m[:, 1, 1] = 1 - 2 * (x * x + z * z)
    m[:, 1, 2] = 2 * (y * z - x * w)
    m[:, 2, 0] = 2 * (x * z - y * w)
    m[:, 2, 1] = 2 * (y * z + x * w)
    m[:, 2, 2] = 1 - 2 * (x * x + y * y)
    m[:, :3, 3] = translation
    m[:, 3, 3] = 1.0
    return m


def _planar_array(m: NDArray[np.float64]) -> NDArray[np.float64]:
    """``(K, 4, 4) -> (K, 3)`` planar parts ``[x, y, yaw]`` (yaw of the x axis, wrapped)."""
    from mapkit.geometry import wrap_angle

    yaw = wrap_angle(np.arctan2(m[:, 1, 0], m[:, 0, 0]))
    return np.column_stack([m[:, 0, 3], m[:, 1, 3], yaw])


def _clean_quaternions(
    translation: NDArray[np.float64], quat_xyzw: NDArray[np.float64]
) -> tuple[NDArray[np.bool_], NDArray[np.float64]]:
    """Which samples are usable (finite, non-zero quaternion) and the normalized quaternions."""
    norm = np.linalg.norm(quat_xyzw, axis=1)
    ok = np.isfinite(translation).all(axis=1) & np.isfinite(quat_xyzw).all(axis=1) & (norm > 1e-9)
    q = np.where(ok[:, None], quat_xyzw / np.where(ok, norm, 1.0)[:, None], [0.0, 0.0, 0.0, 1.0])
    return ok, q


@dataclass
class _Samples:
    """Raw transform samples of one ``(parent, child)`` pair: stamps, translations, quaternions."""

    stamp: list[int] = field(default_factory=list)
    xyz: list[tuple[float, float, float]] = field(default_factory=list)
    quat: list[tuple[float, float, float, float]] = field(default_factory=list)

    def add(self, stamp_ns: int, translation: Any, rotation: Any) -> None:
        self.stamp.append(stamp_ns)
        self.xyz.append((float(translation.x), float(translation.y), float(translation.z)))
        self.quat.append((float(rotation.x), float(rotation.y), float(rotation.z), float(rotation.w)))

    def arrays(self) -> tuple[NDArray[np.int64], NDArray[np.float64], NDArray[np.float64]]:
        """Usable samples sorted by stamp (one per stamp): ``(K,)``, ``(K, 3)``, ``(K, 4)``."""
        stamp = np.asarray(self.stamp, dtype=np.int64)
        xyz = np.asarray(self.xyz, dtype=np.float64).reshape(-1, 3)
        ok, quat = _clean_quaternions(xyz, np.asarray(self.quat, dtype=np.float64).reshape(-1, 4))
        s, t, q = _sorted_unique(stamp[ok], xyz[ok], quat[ok])
        return s, t, q


def _pose_of(msg: Any, where: str) -> tuple[Any, Any]:
    """``(position-like, orientation)`` of a pose-carrying message (fields per :data:`POSE_TYPES`)."""
    obj = msg
    for part in where.split("."):
        obj = getattr(obj, part)
    if where == "transform":
        return obj.translation, obj.rotation
    return obj.position, obj.orientation


def _pose_topics(reader: AnyReader) -> dict[str, str]:
    """``topic -> msgtype`` of the topics carrying one of :data:`POSE_TYPES`."""
    return {c.topic: c.msgtype for c in reader.connections if c.msgtype in POSE_TYPES}


def _first_message(reader: AnyReader, path: Path, topic: str) -> Any | None:
    conns = [c for c in reader.connections if c.topic == topic]
    for _c, _t, msg in _messages(reader, path, conns):
        return msg
    return None


def _frames_of(msg: Any) -> tuple[str, str]:
    """``(header frame, child frame or "")`` of a pose-carrying message."""
    return str(msg.header.frame_id).lstrip("/"), str(getattr(msg, "child_frame_id", "")).lstrip("/")


def _tf_pairs(reader: AnyReader, path: Path) -> set[tuple[str, str]]:
    """``(parent, child)`` pairs published on ``/tf`` during the bag's first stretch."""
    conns = _tf_connections(reader, "tf")
    pairs: set[tuple[str, str]] = set()
    if not conns:
        return pairs
    start = reader.start_time
    for _c, _t, msg in _messages(reader, path, conns, start_ns=start, stop_ns=start + _CONSTANT_TF_WINDOW_NS):
        for tr in msg.transforms:
            pairs.add((str(tr.header.frame_id).lstrip("/"), str(tr.child_frame_id).lstrip("/")))
    return pairs


def _body_frame(
    reader: AnyReader, path: Path, frame: str, child: str, target: str, base_frame: str
) -> tuple[str, str]:
    """Which frame a pose topic describes, and why (see :func:`read_pose_topic`)."""
    if child:
        return child, "its child_frame_id"
    for parent, kid in sorted(_tf_pairs(reader, path)):
        if parent != frame:
            continue
        if not target or kid == target or _find_transform(reader, path, kid, target, tf_fallback=True):
            return kid, f"/tf publishes {frame} -> {kid}"
    if not target:
        static = {f for key in _static_edges(reader, path) for f in key}
        if base_frame in static:
            return base_frame, f"{base_frame} is in the transform tree"
        return "", "no child frame is recorded"
    if _find_transform(reader, path, base_frame, target, tf_fallback=True) is not None:
        return base_frame, f"{base_frame} is linked to {target} by a fixed transform"
    return target, f"no base frame is linked to {target}, so it is taken as the pose of {target}"


def read_pose_topic(
    path: str | os.PathLike[str],
    topic: str,
    *,
    target_frame: str | None = None,
    body_frame: str | None = None,
    base_frame: str = "base_link",
    progress: bool = False,
) -> Trajectory2D:
    """The trajectory on a pose topic, as the pose of ``target_frame`` in the topic's frame.

    ``topic`` carries ``geometry_msgs/PoseStamped``, ``PoseWithCovarianceStamped``,
    ``TransformStamped`` or ``nav_msgs/Odometry``. Its parent frame is the messages'
    ``header.frame_id``; the frame it describes (the *body*) is, in this order:
    ``body_frame`` when given; the messages' ``child_frame_id`` (Odometry,
    TransformStamped); a frame that ``/tf`` publishes as a child of the header frame and
    that is ``target_frame`` or fixed to it; ``base_frame`` when a fixed transform links it
    to ``target_frame``; else ``target_frame`` itself. With ``target_frame`` (e.g. the
    scan's laser frame) each pose is composed with the fixed ``T_body_target`` from
    ``/tf_static`` (or a constant ``/tf``), so the result is ``T_frame_target``; without
    it, the body's pose as recorded. Stamps are ``header.stamp`` (log times when every
    header stamp is zero); samples with a zero or non-finite quaternion are dropped.
    """
    from tqdm import tqdm

    p = Path(path).expanduser()
    with open_bag(p) as reader:
        types = _pose_topics(reader)
        if topic not in types:
            present = sorted({c.msgtype for c in reader.connections if c.topic == topic})
            what = f"is a {', '.join(present)} topic" if present else "is not in the bag"
            listed = ", ".join(f"{t} ({m})" for t, m in sorted(types.items())) or "none"
            raise BagError(f"ground truth topic {topic} {what}; pose topics in {p}: {listed}")
        msgtype = types[topic]
        where = POSE_TYPES[msgtype]
        conns = [c for c in reader.connections if c.topic == topic and c.msgtype == msgtype]
        samples = _Samples()
        logs: list[int] = []
        frames: set[str] = set()
        children: set[str] = set()
        total = sum(int(c.msgcount) for c in conns) or None
        with tqdm(total=total, unit="pose", desc="read poses", disable=not progress, leave=False) as bar:
            for _c, log_time_ns, msg in _messages(reader, p, conns):
                frame, child = _frames_of(msg)
                frames.add(frame)
                children.add(child)
                position, orientation = _pose_of(msg, where)
                samples.add(_stamp_ns(msg.header.stamp), position, orientation)
                logs.append(int(log_time_ns))
                bar.update(1)
        if not samples.stamp:
            raise BagError(f"ground truth topic {topic} in {p} has no messages")
        if len(frames) > 1 or len(children) > 1:
            which = frames if len(frames) > 1 else children
            raise BagError(f"ground truth topic {topic} in {p} mixes frames {', '.join(sorted(which))}")
        (frame,), (child,) = frames, children
        stamp_note = ""
        if not any(samples.stamp):
            samples.stamp, stamp_note = logs, "; header stamps are zero, so log times are used"
        if body_frame is not None:
            body, why = body_frame.lstrip("/"), "as given"
        else:
            body, why = _body_frame(reader, p, frame, child, (target_frame or "").lstrip("/"), base_frame)
        mount = np.eye(4)
        target = body
        mount_note = ""
        if target_frame is not None and target_frame.lstrip("/") != body:
            target = target_frame.lstrip("/")
            found = _find_transform(reader, p, body, target, tf_fallback=True)
            if found is None:
                raise BagError(
                    f"ground truth topic {topic} in {p} gives the pose of {body}, but no fixed transform "
                    f"{body} -> {target} is recorded (/tf_static) to carry it to the scan's frame"
                )
            mount, via = found
            t = _planar(mount)
            mount_note = (
                f", composed with T_{body}_{target} = [{t.x_m:.4f}, {t.y_m:.4f}, {t.yaw_rad:.4f}] from {via}"
            )
    stamp, xyz, quat = samples.arrays()
    dropped = len(samples.stamp) - stamp.shape[0]
    pose = _planar_array(_matrices(xyz, quat) @ mount)
    note = f"; {dropped} samples dropped (bad quaternion or repeated stamp)" if dropped else ""
    return Trajectory2D(
        stamp,
        pose,
        frame,
        target,
        f"{topic} ({msgtype}) in {frame}: pose of {body} ({why}){mount_note}{stamp_note}{note}",
    )


# -- /tf chains -------------------------------------------------------------------------------------


def _tf_samples(reader: AnyReader, path: Path, progress: bool) -> dict[tuple[str, str], _Samples]:
    """Every transform on ``/tf``, by ``(parent, child)``."""
    from tqdm import tqdm

    conns = _tf_connections(reader, "tf")
    edges: dict[tuple[str, str], _Samples] = {}
    total = sum(int(c.msgcount) for c in conns) or None
    with tqdm(total=total, unit="msg", desc="read /tf", disable=not progress, leave=False) as bar:
        for _c, _t, msg in _messages(reader, path, conns):
            for tr in msg.transforms:
                key = (str(tr.header.frame_id).lstrip("/"), str(tr.child_frame_id).lstrip("/"))
                edges.setdefault(key, _Samples()).add(
                    _stamp_ns(tr.header.stamp), tr.transform.translation, tr.transform.rotation
                )
            bar.update(1)
    return edges


def _path(
    keys: Sequence[tuple[str, str]], parent: str, child: str
) -> list[tuple[tuple[str, str], bool]] | None:
    """Edges ``(key, forward)`` from ``parent`` to ``child`` (edges usable both ways), or ``None``."""
    adj: dict[str, list[tuple[str, tuple[str, str], bool]]] = {}
    for a, b in keys:
        adj.setdefault(a, []).append((b, (a, b), True))
        adj.setdefault(b, []).append((a, (a, b), False))
    back: dict[str, tuple[str, tuple[str, str], bool] | None] = {parent: None}
    queue = deque([parent])
    while queue:
        frame = queue.popleft()
        if frame == child:
            break
        for nxt, key, forward in adj.get(frame, []):
            if nxt not in back:
                back[nxt] = (frame, key, forward)
                queue.append(nxt)
    if child not in back:
        return None
    out: list[tuple[tuple[str, str], bool]] = []
    frame = child
    while (step := back[frame]) is not None:
        frame, key, forward = step
        out.append((key, forward))
    return out[::-1]


def _slerp(
    q0: NDArray[np.float64], q1: NDArray[np.float64], alpha: NDArray[np.float64]
) -> NDArray[np.float64]:
    """Shortest-arc spherical interpolation of ``(Q, 4)`` unit quaternions, ``alpha`` ``(Q,)``."""
    dot = np.sum(q0 * q1, axis=1)
    q1 = np.where(dot[:, None] < 0, -q1, q1)
    dot = np.abs(dot)
    theta = np.arccos(np.clip(dot, -1.0, 1.0))
    small = theta < 1e-6
    sin = np.where(small, 1.0, np.sin(theta))
    w0 = np.where(small, 1.0 - alpha, np.sin((1.0 - alpha) * theta) / sin)
    w1 = np.where(small, alpha, np.sin(alpha * theta) / sin)
    q = w0[:, None] * q0 + w1[:, None] * q1
    return np.asarray(q / np.linalg.norm(q, axis=1, keepdims=True))


def _interpolate_edge(
    stamp: NDArray[np.int64], xyz: NDArray[np.float64], quat: NDArray[np.float64], at_ns: NDArray[np.int64]
) -> NDArray[np.float64]:
    """``(Q, 4, 4)`` transforms of one edge at ``at_ns`` (inside its span): linear + slerp."""
    i = np.clip(np.searchsorted(stamp, at_ns, side="right") - 1, 0, max(stamp.shape[0] - 2, 0))
    j = np.minimum(i + 1, stamp.shape[0] - 1)
    span = stamp[j] - stamp[i]
    alpha = np.where(span > 0, (at_ns - stamp[i]) / np.where(span > 0, span, 1), 0.0)
    alpha = np.clip(alpha.astype(np.float64), 0.0, 1.0)
    t = xyz[i] + alpha[:, None] * (xyz[j] - xyz[i])
    return _matrices(t, _slerp(quat[i], quat[j], alpha))


def _inverse_batch(m: NDArray[np.float64]) -> NDArray[np.float64]:
    inv = np.zeros_like(m)
    rt = np.swapaxes(m[..., :3, :3], -1, -2)
    inv[..., :3, :3] = rt
    inv[..., :3, 3] = -np.einsum("...ij,...j->...i", rt, m[..., :3, 3])
    inv[..., 3, 3] = 1.0
    return inv


def read_tf_trajectory(
    path: str | os.PathLike[str],
    parent: str,
    child: str,
    *,
    progress: bool = False,
) -> Trajectory2D:
    """``T_parent_child`` over time from the transform tree on ``/tf`` and ``/tf_static``.

    The chain from ``parent`` to ``child`` may run through any number of transforms, in
    either direction. Fixed ones (``/tf_static``, and ``/tf`` transforms that never change)
    are composed as they are; each moving one is interpolated at the query times between
    its own two neighbouring samples (linear translation, shortest-arc slerp rotation; the
    samples' ``header.stamp``). The query times are every sample time of the moving
    transforms where all of them are defined (their time spans overlap), so the result
    holds one pose per tf update. The 3D result is reduced to its planar part.

    Raises :class:`BagError` when the frames are not linked, or the chain never moves.
    """
    p = Path(path).expanduser()
    parent, child = parent.lstrip("/"), child.lstrip("/")
    with open_bag(p) as reader:
        static = _static_edges(reader, p)
        moving = _tf_samples(reader, p, progress)
    dynamic: dict[tuple[str, str], tuple[NDArray[np.int64], NDArray[np.float64], NDArray[np.float64]]] = {}
    fixed: Edges = dict(static)
    for key, samples in moving.items():
        if key in static:
            continue
        s, t, q = samples.arrays()
        if s.size == 0:
            continue
        m = _matrices(t, q)
        if s.size == 1 or np.allclose(m, m[0], atol=1e-9):
            fixed[key] = m[0]
        else:
            dynamic[key] = (s, t, q)
    chain = _path([*fixed, *dynamic], parent, child)
    if chain is None:
        frames = sorted({f for key in [*fixed, *dynamic] for f in key})
        shown = ", ".join(frames[:8]) + (f" and {len(frames) - 8} more" if len(frames) > 8 else "")
        missing = [f for f in (parent, child) if f not in frames]
        why = (
            f"no transform names frame {' or '.join(missing)}"
            if missing
            else f"frames {parent} and {child} are in separate trees"
        )
        raise BagError(f"no /tf chain {parent} -> {child} in {p}: {why} (tf frames: {shown or 'none'})")
    moving_keys = [key for key, _fw in chain if key in dynamic]
    if not moving_keys:
        raise BagError(f"the /tf chain {parent} -> {child} in {p} is fixed: it holds no trajectory")
    lo = max(int(dynamic[k][0][0]) for k in moving_keys)
    hi = min(int(dynamic[k][0][-1]) for k in moving_keys)
    at = np.unique(np.concatenate([dynamic[k][0] for k in moving_keys]))
    at = at[(at >= lo) & (at <= hi)]
    if at.size == 0:
        raise BagError(
            f"the moving transforms of the /tf chain {parent} -> {child} in {p} "
            f"({', '.join(f'{a} -> {b}' for a, b in moving_keys)}) never overlap in time"
        )
    T = np.broadcast_to(np.eye(4), (at.size, 4, 4)).copy()
    for key, forward in chain:
        if key in dynamic:
            e = _interpolate_edge(*dynamic[key], at)
            T = T @ (e if forward else _inverse_batch(e))
        else:
            T = T @ (fixed[key] if forward else _inverse(fixed[key]))
    steps = " -> ".join([parent, *[(b if fw else a) for (a, b), fw in chain]])
    moving_text = ", ".join(f"{a} -> {b}" for a, b in moving_keys)
    return Trajectory2D(
        at.astype(np.int64),
        _planar_array(T),
        parent,
        child,
        f"/tf chain {steps} (moving: {moving_text}; interpolated at their stamps)",
    )


# -- choosing the ground truth ------------------------------------------------------------------------


def _looks_like_ground_truth(topic: str) -> bool:
    name = "".join(ch for ch in topic.lower() if ch.isalnum() or ch == "/")
    last = name.rstrip("/").rsplit("/", 1)[-1]
    return "groundtruth" in name or last == "gt"


def read_ground_truth(
    path: str | os.PathLike[str],
    *,
    topic: str | None = None,
    gt_frame: str = "map",
    scan_topic: str | None = None,
    target_frame: str | None = None,
    body_frame: str | None = None,
    base_frame: str = "base_link",
    progress: bool = False,
) -> Trajectory2D:
    """The ground truth trajectory of the scans' frame: ``T_gt_frame_laser`` over time.

    ``target_frame`` defaults to the ``frame_id`` of the scans on ``scan_topic`` (the bag's
    only LaserScan topic when ``None``), so the poses are those of the laser, the frame the
    beams start in; a pose topic that describes the robot base is composed with the fixed
    base -> laser transform (see :func:`read_pose_topic`).

    The source is ``topic`` when given (a pose topic; ``/tf`` or ``tf`` for the transform
    tree). Otherwise it is found: among the pose topics (:data:`POSE_TYPES`) whose frame is
    ``gt_frame``, the one named like ground truth (``/ground_truth``,
    ``/base_pose_ground_truth``, ``.../gt``), else the only one; else the ``/tf`` chain
    ``gt_frame -> target_frame``; else :class:`BagError` lists what the bag has. A pose
    topic in another frame counts (and is carried into ``gt_frame``) only when
    ``/tf_static`` fixes that frame to ``gt_frame``, so odometry in ``odom`` is never taken
    for ground truth in ``map``.
    """
    p = Path(path).expanduser()
    gt_frame = gt_frame.lstrip("/")
    with open_bag(p) as reader:
        if target_frame is None:
            target_frame = _first_scan(reader, p, _pick_topic(reader, p, scan_topic)).frame_id
        types = _pose_topics(reader)
        frames = {}
        for t in sorted(types):
            first = _first_message(reader, p, t)
            if first is not None:
                frames[t] = _frames_of(first)[0]
        # pose topics in another frame count when /tf_static fixes that frame to gt_frame
        links = {
            t: _find_transform(reader, p, gt_frame, f, tf_fallback=False) if f != gt_frame else None
            for t, f in frames.items()
        }
        link: tuple[Matrix4, str] | None = None
        if topic is not None and topic.strip("/") not in ("tf", ""):
            frame = frames.get(topic)
            link = links.get(topic)
            if frame is not None and frame != gt_frame and link is None:
                raise BagError(
                    f"ground truth topic {topic} in {p} is in frame {frame}, not {gt_frame}, and no fixed "
                    f"transform links them (pass the frame it is in as the ground truth frame)"
                )
            chosen: str | None = topic
        elif topic is not None:
            chosen = None
        else:
            eligible = [t for t, f in frames.items() if f == gt_frame or links[t] is not None]
            named = [t for t in eligible if _looks_like_ground_truth(t)]
            pool = named if named else eligible
            if len(pool) > 1:
                raise BagError(
                    f"{p} has {len(pool)} pose topics in frame {gt_frame} ({', '.join(pool)}); "
                    "name the ground truth topic to use"
                )
            chosen = pool[0] if pool else None
            link = links[chosen] if chosen is not None else None
    if chosen is not None:
        traj = read_pose_topic(
            p,
            chosen,
            target_frame=target_frame,
            body_frame=body_frame,
            base_frame=base_frame,
            progress=progress,
        )
        if link is None:
            return traj
        from mapkit.geometry import se2_compose

        T = _planar(link[0])
        return Trajectory2D(
            traj.stamp_ns,
            se2_compose(T.as_array(), traj.xy_yaw),
            gt_frame,
            traj.child_frame_id,
            f"{traj.source}, carried into {gt_frame} by the fixed transform from {link[1]}",
        )
    try:
        return read_tf_trajectory(p, gt_frame, target_frame, progress=progress)
    except BagError as err:
        if topic is not None:
            raise
        listed = ", ".join(f"{t} ({types[t]} in {f})" for t, f in frames.items()) or "none"
        raise BagError(
            f"no ground truth source in {p}: no pose topic in frame {gt_frame} (pose topics: {listed}) "
            f"and {str(err).replace(f' in {p}', '')}"
        ) from None


# -- writing a recording ------------------------------------------------------------------------------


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

    What :func:`read_scans` reads back from a recording written with :func:`write_recording`
    is this model, beam for beam (name and mount aside). Raises :class:`UsageError` for
    beams that are not evenly spaced (a LaserScan cannot describe them).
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
) -> Path:
    """Write a robot run as one bare MCAP file (ROS 2, CDR, the way ``intel.mcap`` is stored).

    Topics (names from ``frames``):

    * ``/scan``: ``sensor_msgs/LaserScan`` in ``laser_frame``, ``ranges_m[i]`` (``(N, B)``,
      written as given: encode no returns first, :meth:`ScannerModel.encode_no_return`),
      beam geometry from :func:`laserscan_geometry`, ``scan_time`` = ``scan_period_s``,
      ``time_increment`` 0 (every beam from the same pose);
    * ``/ground_truth``: ``geometry_msgs/PoseStamped`` in ``map_frame``, ``T_map_base[i]``
      (``(N, 3)``, the pose of ``base_frame``; read it back as the laser's pose with
      :func:`read_ground_truth`);
    * ``/tf``: ``tf_parent -> base_frame`` at every stamp;
    * ``/tf_static``: ``base_frame -> laser_frame`` (``scanner.T_base_laser``, identity when
      unmounted), and the identity ``map_frame -> tf_parent`` when they differ.

    Message header stamps and log times are ``stamp_ns`` (``(N,)``, strictly increasing).
    The file is built in a ``.NAME.*.partial`` directory beside ``path`` and renamed onto
    ``path`` at the end, so a failed or killed run never leaves a complete-looking file.
    ``progress`` is called with the number of scans written; ``custom_data`` (string keys and
    values) goes into the bag's metadata (rosbag2 ``custom_data``, stored inside the file). Raises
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
        for key, value in (custom_data or {}).items():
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
                    time_increment=0.0,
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
