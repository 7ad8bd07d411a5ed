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

rosbags is imported inside the functions, so ``import mapkit.bags`` stays light.
"""

from __future__ import annotations

import math
import os
import traceback
from collections import deque
from collections.abc import Iterator, Sequence
from contextlib import ExitStack, contextmanager, suppress
from dataclasses import dataclass, field
from pathlib import Path
from tempfile import TemporaryDirectory
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
from numpy.typing import NDArray

from mapkit.errors import MapkitError, UsageError
from mapkit.geometry import Pose2D
from mapkit.scanner import NoReturn, ScannerModel

if TYPE_CHECKING:
    from rosbags.highlevel import AnyReader
    from rosbags.interfaces import Connection

__all__ = [
    "LASERSCAN_TYPE",
    "BagError",
    "FirstScan",
    "laserscan_topics",
    "open_bag",
    "read_first_scan",
    "read_static_transform",
    "scanner_from_bag",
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
        chosen = _pick_topic(reader, p, topic)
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
        return ScannerModel.from_increment(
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
