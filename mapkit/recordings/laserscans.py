"""The ``sensor_msgs/LaserScan`` messages of a recording: the scanner that wrote them and every scan.

* :func:`read_first_scan`: the first message on a topic, as the driver wrote it
  (:class:`FirstScan`);
* :func:`scanner_from_bag`: the scanner model, beam for beam, with its mount
  ``T_base_laser`` from the transform tree (:mod:`mapkit.recordings.tftree`) and the way
  the driver writes "no return";
* :func:`read_scans`: every scan on the topic as arrays (:class:`Scans`), no returns
  normalized to ``+inf`` (:func:`no_return_mask`).

``topic=None`` everywhere means the bag's only LaserScan topic; with none, or several,
:class:`~mapkit.recordings.bagfile.BagError` lists them. Angles are radians in the scan's
``frame_id`` (counter-clockwise, REP 103), times integer nanoseconds. rosbags is never
imported here (:mod:`mapkit.recordings.bagfile` opens the bag).
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
from numpy.typing import NDArray

from mapkit.errors import UsageError
from mapkit.geometry import Pose2D
from mapkit.recordings.bagfile import (
    LASERSCAN_TYPE,
    BagError,
    decoded_messages,
    header_stamp_ns,
    open_bag,
    pick_scan_topic,
)
from mapkit.recordings.tftree import find_transform, planar
from mapkit.scans.scanner import NoReturn, ScannerModel

if TYPE_CHECKING:
    from rosbags.highlevel import AnyReader

__all__ = ["FirstScan", "Scans", "no_return_mask", "read_first_scan", "read_scans", "scanner_from_bag"]

# How many scans scanner_from_bag looks at to learn how the driver writes "no return".
_NO_RETURN_SAMPLE_SCANS = 50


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


# -- the first scan and the scanner model ---------------------------------------------------------


def first_scan(reader: AnyReader, path: Path, topic: str) -> FirstScan:
    """The first LaserScan on ``topic`` of an open bag (see :func:`read_first_scan`)."""
    conns = [c for c in reader.connections if c.topic == topic and c.msgtype == LASERSCAN_TYPE]
    for _conn, log_time_ns, msg in decoded_messages(reader, path, conns):
        return FirstScan(
            topic=topic,
            frame_id=str(msg.header.frame_id).lstrip("/"),
            angle_min_rad=float(msg.angle_min),
            angle_max_rad=float(msg.angle_max),
            angle_increment_rad=float(msg.angle_increment),
            count=len(msg.ranges),
            range_min_m=float(msg.range_min),
            range_max_m=float(msg.range_max),
            stamp_ns=header_stamp_ns(msg.header.stamp),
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
        return first_scan(reader, p, pick_scan_topic(reader, p, topic))


def _infer_no_return(reader: AnyReader, path: Path, topic: str) -> NoReturn:
    """How the driver writes a beam with no return, from the first scans on ``topic``.

    ``+inf`` seen: ``"inf"``; else NaN seen: ``"nan"``; else readings at ``range_max``:
    ``"range_max"``; nothing of the kind in the sample: ``"inf"`` (REP 117).
    """
    conns = [c for c in reader.connections if c.topic == topic and c.msgtype == LASERSCAN_TYPE]
    seen_nan = seen_max = False
    for n, (_c, _t, msg) in enumerate(decoded_messages(reader, path, conns)):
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
      ``/tf_static`` (or a constant one on ``/tf``, see
      :func:`~mapkit.recordings.tftree.read_static_transform`); identity when the bag does not
      record it. A laser mounted upside down (its z axis pointing down) is described in an
      equivalent upright frame, so beam angles change sign and the driver's order is kept.
    * ``no_return``: as given, or learnt from the first scans (``+inf``, ``NaN`` or
      ``range_max`` readings; ``"inf"`` when the sample shows none).

    Raises :class:`BagError` for a bag that cannot be read, has no (or several, with
    ``topic=None``) LaserScan topics, or whose first scan does not describe a scanner.
    """
    p = Path(path).expanduser()
    with open_bag(p) as reader:
        return _scanner_from_reader(reader, p, pick_scan_topic(reader, p, topic), base_frame, no_return)[0]


def _scanner_from_reader(
    reader: AnyReader, p: Path, chosen: str, base_frame: str, no_return: NoReturn | None
) -> tuple[ScannerModel, FirstScan, str | None]:
    """The scanner model of ``chosen`` (see :func:`scanner_from_bag`), its first scan, and where
    the mount came from (``"/tf_static"``, ``"constant /tf"``, ``"same frame"``; ``None``: no
    ``base_frame -> laser`` transform, the mount is the identity)."""
    scan = first_scan(reader, p, chosen)
    mode = no_return if no_return is not None else _infer_no_return(reader, p, chosen)
    found = find_transform(reader, p, base_frame, scan.frame_id, tf_fallback=True)
    angle_min, increment = scan.angle_min_rad, scan.angle_increment_rad
    mount = Pose2D()
    mount_from = None if found is None else found[1]
    if base_frame.lstrip("/") == scan.frame_id.lstrip("/"):
        mount_from = "same frame"
    if found is not None:
        m = found[0]
        if m[2, 2] < 0.0:  # upside down: turn the frame half a turn about its x axis
            m = m @ np.diag([1.0, -1.0, -1.0, 1.0])
            angle_min, increment = -angle_min, -increment
        mount = planar(m)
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
    return model, scan, mount_from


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
    mount_from: str | None = "same frame"
    """Where ``scanner.T_base_laser`` came from: ``"/tf_static"``, ``"constant /tf"``, ``"same
    frame"`` (the base frame is the laser's); ``None`` when the recording has no transform from
    the base frame asked for to the laser (the mount is then the identity: the laser is the base)."""
    time_increment_s: NDArray[np.float64] | None = field(default=None, repr=False)
    """``(N,)`` each scan's ``time_increment``: seconds between beams (beam ``j`` at
    ``stamp + j * time_increment``; 0: the driver does not say). ``None``: not read."""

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
        chosen = pick_scan_topic(reader, p, topic)
        model, first, mount_from = _scanner_from_reader(reader, p, chosen, base_frame, no_return)
        conns = [c for c in reader.connections if c.topic == chosen and c.msgtype == LASERSCAN_TYPE]
        total = sum(int(c.msgcount) for c in conns) or None
        want = None
        stamps: list[int] = []
        logs: list[int] = []
        beam_dt: list[float] = []
        rows: list[NDArray[np.float32]] = []
        with tqdm(total=total, unit="scan", desc="read scans", disable=not progress, leave=False) as bar:
            for _c, log_time_ns, msg in decoded_messages(reader, p, conns):
                geometry = _geometry(msg)
                if want is None:
                    want = geometry
                elif (change := _same_geometry(want, geometry)) is not None:
                    raise BagError(
                        f"the LaserScan beams on {chosen} in {p} change at scan {len(rows)} "
                        f"(stamp {header_stamp_ns(msg.header.stamp)} ns): {change}; mapkit reads one scanner "
                        "per topic (split the recording where the driver's settings change)"
                    )
                stamps.append(header_stamp_ns(msg.header.stamp))
                logs.append(int(log_time_ns))
                beam_dt.append(float(msg.time_increment))
                rows.append(np.asarray(msg.ranges, dtype=np.float32))
                bar.update(1)
    ranges = np.stack(rows) if rows else np.zeros((0, first.count), np.float32)
    ranges[no_return_mask(ranges, model)] = np.inf
    stamp = np.asarray(stamps, dtype=np.int64)
    log = np.asarray(logs, dtype=np.int64)
    source: Literal["header", "log_time"] = "header"
    if stamp.size and not stamp.any():
        stamp, source = log.copy(), "log_time"
    beam_dt_s = np.asarray(beam_dt, dtype=np.float64)
    beam_dt_s[~np.isfinite(beam_dt_s)] = 0.0
    return Scans(chosen, first.frame_id, model, stamp, log, ranges, source, mount_from, beam_dt_s)
