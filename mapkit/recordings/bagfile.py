"""Opening a recorded bag: what kind it is, its messages, its topics and its metadata.

:func:`open_bag` accepts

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
bag's record times).

This is the bottom of :mod:`mapkit.recordings`: :mod:`~mapkit.recordings.tftree`,
:mod:`~mapkit.recordings.laserscans`, :mod:`~mapkit.recordings.trajectories` and
:mod:`~mapkit.recordings.writer` build on it, in that order. The functions without an
underscore that are not in ``__all__`` (:func:`decoded_messages`, :func:`pick_scan_topic`,
...) take an open reader and are shared by those modules. rosbags is imported inside the
functions, so importing this module stays light.
"""

from __future__ import annotations

import os
import struct
import traceback
from collections.abc import Iterator, Sequence
from contextlib import ExitStack, contextmanager, suppress
from pathlib import Path
from tempfile import TemporaryDirectory
from typing import TYPE_CHECKING, Any, BinaryIO, Literal

from mapkit.errors import MapkitError

if TYPE_CHECKING:
    from rosbags.highlevel import AnyReader
    from rosbags.interfaces import Connection

__all__ = ["LASERSCAN_TYPE", "BagError", "laserscan_topics", "open_bag", "read_custom_data"]

LASERSCAN_TYPE = "sensor_msgs/msg/LaserScan"

_MAGIC_ROS1 = b"#ROSBAG V"
_MAGIC_MCAP = b"\x89MCAP0\r\n"
_MAGIC_SQLITE = b"SQLite format 3\x00"

BagKind = Literal["ros1", "mcap", "db3", "dir"]


class BagError(MapkitError):
    """A recording that is missing, is not a bag, cannot be read, or lacks the data asked for."""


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


def one_line(err: BaseException) -> str:
    detail = " ".join(str(err).split())
    return f"{type(err).__name__}: {detail}" if detail else type(err).__name__


def _open_failure(path: Path, err: BaseException) -> BagError:
    if isinstance(err, PermissionError):
        return BagError(f"cannot read {path}: permission denied")
    return BagError(f"cannot read {path}: rosbags failed {_failure_step(err)} ({one_line(err)})")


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


def decoded_messages(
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
                f"cannot read {path}: rosbags failed while reading messages on {topics} ({one_line(err)})"
            ) from err
        yield conn, log_time_ns, msg


# -- LaserScan topics ----------------------------------------------------------------------------------


def scan_topics(reader: AnyReader) -> list[str]:
    return sorted({c.topic for c in reader.connections if c.msgtype == LASERSCAN_TYPE})


def laserscan_topics(path: str | os.PathLike[str]) -> list[str]:
    """The topics carrying ``sensor_msgs/LaserScan`` in the bag, sorted."""
    with open_bag(path) as reader:
        return scan_topics(reader)


def pick_scan_topic(reader: AnyReader, path: Path, topic: str | None) -> str:
    topics = scan_topics(reader)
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


def header_stamp_ns(stamp: Any) -> int:
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


# -- metadata ---------------------------------------------------------------------------------

_MCAP_FOOTER = 0x02
_MCAP_METADATA = 0x0C
_MCAP_METADATA_INDEX = 0x0D
_MCAP_FOOTER_BYTES = 37  # the footer record (opcode, length, 20 bytes) and the closing magic


def read_custom_data(path: str | os.PathLike[str]) -> dict[str, str]:
    """The string pairs the recorder stored with a ROS 2 bag (rosbag2 ``custom_data``).

    A ROS 2 bag directory keeps them in its ``metadata.yaml``; a bare MCAP file in its
    ``rosbag2`` metadata record (written by ``ros2 bag record`` and by
    :func:`mapkit.recordings.writer.write_recording`). ROS 1 bags, bare SQLite files and bags
    that store none give ``{}``. Raises :class:`BagError` for a path that is not a bag, or
    metadata that cannot be read.
    """
    p = Path(path).expanduser()
    with ExitStack() as stack:
        target, kind = _resolve(p, stack)
        if kind == "dir":
            try:
                text = (target / "metadata.yaml").read_text(encoding="utf-8")
            except (OSError, UnicodeDecodeError) as err:
                raise BagError(f"cannot read {p / 'metadata.yaml'}: {one_line(err)}") from None
            return _custom_data(text, p / "metadata.yaml")
        if kind == "mcap":
            try:
                records = _mcap_metadata(target)
            except (OSError, ValueError, struct.error) as err:
                raise BagError(f"cannot read {p}: its MCAP metadata is damaged ({one_line(err)})") from None
            found: dict[str, str] = {}
            for name, pairs in records:
                if name == "rosbag2" and "serialized_metadata" in pairs:
                    found.update(_custom_data(pairs["serialized_metadata"], p))
            return found
    return {}


def _custom_data(yaml_text: str, where: Path) -> dict[str, str]:
    """``custom_data`` of rosbag2 metadata YAML (with or without its ``rosbag2_bagfile_information`` key)."""
    import yaml

    try:
        doc = yaml.safe_load(yaml_text)
    except yaml.YAMLError as err:
        raise BagError(f"cannot read {where}: its bag metadata is not YAML ({one_line(err)})") from None
    if isinstance(doc, dict) and isinstance(doc.get("rosbag2_bagfile_information"), dict):
        doc = doc["rosbag2_bagfile_information"]
    custom = doc.get("custom_data") if isinstance(doc, dict) else None
    if not isinstance(custom, dict):
        return {}
    return {str(k): str(v) for k, v in custom.items()}


def _mcap_metadata(path: Path) -> list[tuple[str, dict[str, str]]]:
    """``(name, pairs)`` of the Metadata records of an MCAP file, read without rosbags (which
    skips them): through the summary's metadata index, else by walking the records."""
    with path.open("rb") as f:
        size = f.seek(0, os.SEEK_END)
        if size < len(_MAGIC_MCAP) + _MCAP_FOOTER_BYTES:
            raise ValueError("too short for an MCAP file")
        end = size - _MCAP_FOOTER_BYTES
        f.seek(end)
        footer = f.read(_MCAP_FOOTER_BYTES)
        if footer[0] != _MCAP_FOOTER or footer[-len(_MAGIC_MCAP) :] != _MAGIC_MCAP:
            raise ValueError("no MCAP footer")
        (summary_start,) = struct.unpack_from("<Q", footer, 9)
        if summary_start:
            offsets = []
            for opcode, at, _length in _mcap_records(f, summary_start, end):
                if opcode == _MCAP_METADATA_INDEX:
                    f.seek(at)
                    (offset,) = struct.unpack("<Q", _read(f, 8))
                    offsets.append(offset)
            out = []
            for offset in offsets:
                ((opcode, at, length),) = _mcap_records(f, offset, offset + 9, one=True)
                if opcode != _MCAP_METADATA:
                    raise ValueError(f"the metadata index points at a record of type {opcode:#04x}")
                f.seek(at)
                out.append(_parse_metadata(_read(f, length)))
            return out
        out = []
        for opcode, at, length in _mcap_records(f, len(_MAGIC_MCAP), end):
            if opcode == _MCAP_METADATA:
                f.seek(at)
                out.append(_parse_metadata(_read(f, length)))
        return out


def _mcap_records(f: BinaryIO, start: int, end: int, *, one: bool = False) -> list[tuple[int, int, int]]:
    """``(opcode, content offset, content length)`` of the records from ``start`` up to ``end``
    (only the first with ``one``)."""
    out = []
    pos = start
    while pos < end:
        f.seek(pos)
        opcode, length = struct.unpack("<BQ", _read(f, 9))
        out.append((opcode, pos + 9, length))
        if one:
            break
        pos += 9 + length
    return out


def _read(f: BinaryIO, n: int) -> bytes:
    data = f.read(n)
    if len(data) != n:
        raise ValueError("the file ends inside a record")
    return data


def _parse_metadata(content: bytes) -> tuple[str, dict[str, str]]:
    """An MCAP Metadata record: its name and its string map."""

    def string(at: int) -> tuple[str, int]:
        (n,) = struct.unpack_from("<I", content, at)
        if at + 4 + n > len(content):
            raise ValueError("a string runs past its record")
        return content[at + 4 : at + 4 + n].decode("utf-8"), at + 4 + n

    name, at = string(0)
    (size,) = struct.unpack_from("<I", content, at)
    at += 4
    stop = at + size
    if stop > len(content):
        raise ValueError("the metadata map runs past its record")
    pairs: dict[str, str] = {}
    while at < stop:
        key, at = string(at)
        value, at = string(at)
        pairs[key] = value
    return name, pairs
