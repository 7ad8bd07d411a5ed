"""Trajectories in a recording, and its ground truth: pose topics, ``/tf`` chains, the map frame.

* :class:`Trajectory2D`: planar poses over time, ``T_frame_child``;
* :func:`read_pose_topic`: a PoseStamped, PoseWithCovarianceStamped, Odometry or
  TransformStamped topic (:data:`POSE_TYPES`), carried to a target frame with the fixed
  transforms of the tree;
* :func:`read_tf_trajectory`: a chain of the ``/tf`` + ``/tf_static`` tree over time;
* :func:`read_ground_truth`: the ground truth found automatically. **Ground truth
  convention**: the ground truth of a scan is the pose of the *scan's own frame* (the laser,
  where its beams start) in the ground-truth frame (``map``), ``T_map_laser``; a pose topic
  that describes the robot base is composed with the fixed ``T_base_laser`` from
  ``/tf_static``;
* :class:`MapFrame` and :func:`read_map_frame`: *which* map's frame that ``map`` is, when the
  recording says so (``mapkit simulate`` does, in the bag's metadata), so that evaluation
  knows whether the ground truth is already in a cleaned map's frame.

Built on :mod:`mapkit.recordings.bagfile`, :mod:`~mapkit.recordings.tftree` and
:mod:`~mapkit.recordings.laserscans` (the scans' frame). rosbags is never imported here.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from mapkit.errors import UsageError
from mapkit.geometry import Pose2D, wrap_angle
from mapkit.recordings.bagfile import (
    BagError,
    decoded_messages,
    header_stamp_ns,
    open_bag,
    pick_scan_topic,
    read_custom_data,
)
from mapkit.recordings.laserscans import first_scan
from mapkit.recordings.tftree import (
    Edges,
    Matrix4,
    TransformSamples,
    find_transform,
    interpolate_edge,
    inverse,
    inverse_batch,
    matrices,
    planar,
    planar_array,
    static_edges,
    tf_pairs,
    tf_path,
    tf_samples,
)

if TYPE_CHECKING:
    from rosbags.highlevel import AnyReader

    from mapkit.occupancy.occmap import OccupancyMap

__all__ = [
    "MAP_FRAME_KEY",
    "POSE_TYPES",
    "MapFrame",
    "Trajectory2D",
    "read_ground_truth",
    "read_map_frame",
    "read_odometry",
    "read_pose_topic",
    "read_tf_trajectory",
]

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

    def at(self, stamp_ns: ArrayLike, max_dt_ns: int) -> NDArray[np.float64]:
        """``(N, 3)`` poses at the ``(N,)`` integer-nanosecond stamps, NaN where there is none.

        Interpolated between the neighbouring samples ``s_i <= t <= s_{i+1}`` (x, y linearly,
        yaw along the shorter arc) when both lie within ``max_dt_ns`` of ``t``; a sample at
        exactly ``t`` is taken as it is. The one association rule of ``evaluate`` and
        ``mapkit map-from-bag``.
        """
        t = np.asarray(stamp_ns, dtype=np.int64)
        s, pose = self.stamp_ns, self.xy_yaw
        n, m = t.shape[0], s.shape[0]
        out = np.full((n, 3), np.nan)
        if m == 0 or n == 0:
            return out
        hi = np.searchsorted(s, t, side="right")  # first sample after t; hi - 1: the last at or before
        lo = hi - 1
        lo_c, hi_c = np.clip(lo, 0, m - 1), np.clip(hi, 0, m - 1)
        exact = (lo >= 0) & (s[lo_c] == t)
        inside = (lo >= 0) & (hi < m)
        d_lo, d_hi = t - s[lo_c], s[hi_c] - t
        ok = exact | (inside & (d_lo <= max_dt_ns) & (d_hi <= max_dt_ns))
        # the weight from two integer differences; float only for the ratio itself
        span = np.where(inside, s[hi_c] - s[lo_c], 1)
        alpha = np.where(exact | ~inside, 0.0, d_lo / span)
        p0, p1 = pose[lo_c], pose[hi_c]
        out[:, :2] = p0[:, :2] + alpha[:, None] * (p1[:, :2] - p0[:, :2])
        out[:, 2] = wrap_angle(p0[:, 2] + alpha * wrap_angle(p1[:, 2] - p0[:, 2]))
        out[~ok] = np.nan
        return out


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
    for _c, _t, msg in decoded_messages(reader, path, conns):
        return msg
    return None


def _frames_of(msg: Any) -> tuple[str, str]:
    """``(header frame, child frame or "")`` of a pose-carrying message."""
    return str(msg.header.frame_id).lstrip("/"), str(getattr(msg, "child_frame_id", "")).lstrip("/")


def _body_frame(
    reader: AnyReader, path: Path, frame: str, child: str, target: str, base_frame: str
) -> tuple[str, str]:
    """Which frame a pose topic describes, and why (see :func:`read_pose_topic`)."""
    if child:
        return child, "its child_frame_id"
    for parent, kid in sorted(tf_pairs(reader, path)):
        if parent != frame:
            continue
        if not target or kid == target or find_transform(reader, path, kid, target, tf_fallback=True):
            return kid, f"/tf publishes {frame} -> {kid}"
    if not target:
        static = {f for key in static_edges(reader, path) for f in key}
        if base_frame in static:
            return base_frame, f"{base_frame} is in the transform tree"
        return "", "no child frame is recorded"
    if find_transform(reader, path, base_frame, target, tf_fallback=True) is not None:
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
        samples = TransformSamples()
        logs: list[int] = []
        frames: set[str] = set()
        children: set[str] = set()
        total = sum(int(c.msgcount) for c in conns) or None
        with tqdm(total=total, unit="pose", desc="read poses", disable=not progress, leave=False) as bar:
            for _c, log_time_ns, msg in decoded_messages(reader, p, conns):
                frame, child = _frames_of(msg)
                frames.add(frame)
                children.add(child)
                position, orientation = _pose_of(msg, where)
                samples.add(header_stamp_ns(msg.header.stamp), position, orientation)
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
            found = find_transform(reader, p, body, target, tf_fallback=True)
            if found is None:
                raise BagError(
                    f"ground truth topic {topic} in {p} gives the pose of {body}, but no fixed transform "
                    f"{body} -> {target} is recorded (/tf_static) to carry it to the scan's frame"
                )
            mount, via = found
            t = planar(mount)
            mount_note = (
                f", composed with T_{body}_{target} = [{t.x_m:.4f}, {t.y_m:.4f}, {t.yaw_rad:.4f}] from {via}"
            )
    stamp, xyz, quat = samples.arrays()
    dropped = len(samples.stamp) - stamp.shape[0]
    pose = planar_array(matrices(xyz, quat) @ mount)
    note = f"; {dropped} samples dropped (bad quaternion or repeated stamp)" if dropped else ""
    return Trajectory2D(
        stamp,
        pose,
        frame,
        target,
        f"{topic} ({msgtype}) in {frame}: pose of {body} ({why}){mount_note}{stamp_note}{note}",
    )


# -- odometry ---------------------------------------------------------------------------------------

#: The frame odometry is given in (REP 105), and the topic it is usually published on.
ODOM_FRAME = "odom"
ODOM_TOPIC = "/odom"


def read_odometry(
    path: str | os.PathLike[str], *, base_frame: str = "base_link", topic: str | None = None
) -> Trajectory2D | None:
    """The robot's odometry in a recording, ``T_odom_base`` over time; ``None`` when it has none.

    From a ``nav_msgs/Odometry`` topic (``topic``; default ``/odom``, else the only Odometry
    topic), else from the ``/tf`` chain ``odom -> base_frame``. A ``/tf`` that carries
    ``map -> laser`` (ground truth) is never taken: only a chain from ``odom``.

    Raises:
        BagError: an unreadable bag, a ``topic`` that is not Odometry, or odometry whose
            stamps do not increase (one line).
    """
    p = Path(path).expanduser()
    with open_bag(p) as reader:
        odo = {c.topic for c in reader.connections if c.msgtype == "nav_msgs/msg/Odometry"}
        if topic is not None and topic not in odo:
            raise BagError(f"--odom-topic {topic}: not a nav_msgs/Odometry topic of {p}")
        name = topic or (ODOM_TOPIC if ODOM_TOPIC in odo else (next(iter(odo)) if len(odo) == 1 else None))
        if name is not None:
            conns = [c for c in reader.connections if c.topic == name]
            stamps: list[int] = []
            poses: list[list[float]] = []
            for _c, _t, msg in decoded_messages(reader, p, conns):
                position, q = _pose_of(msg, "pose.pose")
                stamps.append(header_stamp_ns(msg.header.stamp))
                yaw = math.atan2(2.0 * (q.w * q.z + q.x * q.y), 1.0 - 2.0 * (q.y**2 + q.z**2))
                poses.append([float(position.x), float(position.y), yaw])
            t = np.asarray(stamps, dtype=np.int64)
            if t.size == 0:
                return None
            if t.size > 1 and not bool(np.all(np.diff(t) > 0)):
                k = int(np.flatnonzero(np.diff(t) <= 0)[0])
                raise BagError(
                    f"odometry {name} in {p} is not monotonic in time: message {k + 1} is stamped "
                    f"{(t[k + 1] - t[k]) / 1e9:+.3f} s after the one before"
                )
            return Trajectory2D(t, np.asarray(poses), ODOM_FRAME, base_frame, f"{name} (nav_msgs/Odometry)")
    try:
        return read_tf_trajectory(p, ODOM_FRAME, base_frame)
    except (BagError, UsageError):
        return None


# -- /tf chains -------------------------------------------------------------------------------------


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
        static = static_edges(reader, p)
        moving = tf_samples(reader, p, progress)
    dynamic: dict[tuple[str, str], tuple[NDArray[np.int64], NDArray[np.float64], NDArray[np.float64]]] = {}
    fixed: Edges = dict(static)
    for key, samples in moving.items():
        if key in static:
            continue
        s, t, q = samples.arrays()
        if s.size == 0:
            continue
        m = matrices(t, q)
        if s.size == 1 or np.allclose(m, m[0], atol=1e-9):
            fixed[key] = m[0]
        else:
            dynamic[key] = (s, t, q)
    chain = tf_path([*fixed, *dynamic], parent, child)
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
            e = interpolate_edge(*dynamic[key], at)
            T = T @ (e if forward else inverse_batch(e))
        else:
            T = T @ (fixed[key] if forward else inverse(fixed[key]))
    steps = " -> ".join([parent, *[(b if fw else a) for (a, b), fw in chain]])
    moving_text = ", ".join(f"{a} -> {b}" for a, b in moving_keys)
    return Trajectory2D(
        at.astype(np.int64),
        planar_array(T),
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
            target_frame = first_scan(reader, p, pick_scan_topic(reader, p, scan_topic)).frame_id
        types = _pose_topics(reader)
        frames = {}
        for t in sorted(types):
            first = _first_message(reader, p, t)
            if first is not None:
                frames[t] = _frames_of(first)[0]
        # pose topics in another frame count when /tf_static fixes that frame to gt_frame
        links = {
            t: find_transform(reader, p, gt_frame, f, tf_fallback=False) if f != gt_frame else None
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

        T = planar(link[0])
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


# -- the map frame of the ground truth -----------------------------------------------------------------

MAP_FRAME_KEY = "mapkit.map_frame"
"""The rosbag2 ``custom_data`` key under which a recording states :class:`MapFrame` (JSON)."""


@dataclass(frozen=True)
class MapFrame:
    """The map whose frame a recording's ground truth (``map``) is, as the recording states it.

    :func:`~mapkit.recordings.writer.write_recording` stores it for the map it is given
    (``mapkit simulate`` gives the map it drove in) under :data:`MAP_FRAME_KEY` in the
    bag's metadata; :func:`read_map_frame` reads it back. Two maps share a frame when their
    grids, resolution and origin are the same (``grid_sha256``: the YAML may be another
    file, or none, for the same map). A cleaned map (``T_clean_source`` set) is linked to the
    map it was cleaned from by that transform (:meth:`T_to`).
    """

    grid_sha256: str
    """:func:`mapkit.scans.synth.grid_sha256` of the map: its grid, resolution and origin."""
    yaml_path: str | None = None
    """The map's YAML file (resolved), ``None`` for a map that was not read from one."""
    yaml_sha256: str | None = None
    """SHA-256 of that YAML file's bytes."""
    image_sha256: str | None = None
    """SHA-256 of the image the YAML names (what ``mapkit clean`` records of its source)."""
    T_clean_source: Pose2D | None = None
    """For a map written by ``mapkit clean``: the pose of its source map's frame in its own
    (:func:`mapkit.occupancy.clean.source_link`); ``None`` for any other map."""
    source: str | None = None
    """For a cleaned map: the source map's YAML, as ``mapkit clean`` recorded it."""
    source_sha256: str | None = None
    """For a cleaned map: SHA-256 of the source map's image, when ``mapkit clean`` recorded it."""

    @classmethod
    def of_map(cls, m: OccupancyMap) -> MapFrame:
        """The frame of map ``m`` (files hashed when ``m`` was read from a YAML that is still there)."""
        from mapkit.fileio import sha256_file
        from mapkit.occupancy.clean import source_link
        from mapkit.occupancy.occmap import image_path_of
        from mapkit.scans.synth import grid_sha256

        yaml_path = yaml_sha = image_sha = None
        if m.source_path is not None and Path(m.source_path).is_file():
            yaml_path = str(Path(m.source_path).resolve())
            yaml_sha = sha256_file(Path(m.source_path))
            image = image_path_of(m.source_path)
            image_sha = sha256_file(image) if image.is_file() else None
        T, source = source_link(m)
        cleaned = "T_clean_source" in m.mapkit_meta
        source_sha = m.mapkit_meta.get("source_sha256") if cleaned else None
        return cls(
            grid_sha256=grid_sha256(m),
            yaml_path=yaml_path,
            yaml_sha256=yaml_sha,
            image_sha256=image_sha,
            T_clean_source=T if cleaned else None,
            source=source if cleaned else None,
            source_sha256=str(source_sha) if source_sha is not None else None,
        )

    def to_json(self) -> str:
        doc: dict[str, Any] = {k: getattr(self, k) for k in self.__dataclass_fields__}
        if self.T_clean_source is not None:
            doc["T_clean_source"] = [float(v) for v in self.T_clean_source.as_array()]
        return json.dumps(doc, sort_keys=True)

    @classmethod
    def from_json(cls, text: str) -> MapFrame:
        """The inverse of :meth:`to_json`; :class:`UsageError` for anything else."""
        try:
            doc = json.loads(text)
            if not isinstance(doc, dict) or not isinstance(doc.get("grid_sha256"), str):
                raise ValueError("no grid_sha256")
            T = doc.get("T_clean_source")
            pose = None if T is None else Pose2D.from_array([float(v) for v in T])
            if pose is not None and not all(math.isfinite(v) for v in pose.as_array()):
                raise ValueError("T_clean_source is not finite")

            def text_or_none(key: str) -> str | None:
                v = doc.get(key)
                if v is not None and not isinstance(v, str):
                    raise ValueError(f"{key} is not a string")
                return v

            return cls(
                grid_sha256=doc["grid_sha256"],
                yaml_path=text_or_none("yaml_path"),
                yaml_sha256=text_or_none("yaml_sha256"),
                image_sha256=text_or_none("image_sha256"),
                T_clean_source=pose,
                source=text_or_none("source"),
                source_sha256=text_or_none("source_sha256"),
            )
        except (ValueError, TypeError) as err:
            raise UsageError(f"not a map frame record ({err})") from None

    @property
    def name(self) -> str:
        """The map's file name, or ``"a map not read from a file"``."""
        return Path(self.yaml_path).name if self.yaml_path else "a map not read from a file"

    def _root(self) -> tuple[str | None, str | None, Pose2D]:
        """``(path, image sha256, T_self_root)`` of the map this one descends from: its source
        when it is a cleaned map, else itself."""
        if self.T_clean_source is not None:
            return self.source, self.source_sha256, self.T_clean_source
        return self.yaml_path, self.image_sha256, Pose2D()

    def same_frame(self, other: MapFrame) -> bool:
        return self.grid_sha256 == other.grid_sha256

    def T_to(self, other: MapFrame) -> Pose2D | None:
        """``T_other_self``: carries poses in this map's frame into ``other``'s, or ``None`` when
        nothing recorded links the two.

        The identity for the same frame (:meth:`same_frame`); else, when both descend from
        the same source map (a map itself, or the map a cleaned one was cleaned from; the same
        when the SHA-256 of its image agrees where both know it, else when its path does),
        ``T_other_source * T_self_source^-1``.
        """
        if self.same_frame(other):
            return Pose2D()
        a_path, a_sha, T_a_root = self._root()
        b_path, b_sha, T_b_root = other._root()
        if a_sha is not None and b_sha is not None:
            same = a_sha == b_sha
        else:
            same = a_path is not None and b_path is not None and Path(a_path) == Path(b_path)
        return T_b_root.compose(T_a_root.inverse()) if same else None


def read_map_frame(path: str | os.PathLike[str]) -> MapFrame | None:
    """The map frame the recording says its ground truth is in (:class:`MapFrame`), or ``None``
    when it does not say (bags not written by :func:`~mapkit.recordings.writer.write_recording`
    with a map). Raises :class:`BagError` when the record is there but unreadable."""
    text = read_custom_data(path).get(MAP_FRAME_KEY)
    if text is None:
        return None
    try:
        return MapFrame.from_json(text)
    except UsageError as err:
        raise BagError(f"{Path(path)}: the {MAP_FRAME_KEY} metadata is damaged: {err}") from None
