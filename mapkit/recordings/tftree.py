"""The transform tree of a recording: fixed transforms and chains along ``/tf`` and ``/tf_static``.

Frames follow REP 103/105; a transform is ``T_parent_child`` (the pose of ``child`` in
``parent``), a 4x4 matrix here, reduced to its planar part (:class:`~mapkit.geometry.Pose2D`,
``[x_m, y_m, yaw_rad]``) at the end.

* Fixed transforms: every ``/tf_static`` message, and (for ROS 1 recordings that publish
  the laser mount with tf's static_transform_publisher) transforms on ``/tf`` that never
  change over the bag's first seconds; chains of them are composed in either direction
  (:func:`read_static_transform`, :func:`find_transform`).
* Moving transforms: every ``/tf`` sample by ``(parent, child)`` (:func:`tf_samples`),
  interpolated per edge (linear translation, shortest-arc slerp) at query times
  (:func:`interpolate_edge`); :func:`mapkit.recordings.trajectories.read_tf_trajectory`
  composes them into a trajectory.

Built on :mod:`mapkit.recordings.bagfile`; the helpers without an underscore that are not in
``__all__`` take an open reader (or plain arrays) and serve
:mod:`~mapkit.recordings.laserscans` (the laser mount) and
:mod:`~mapkit.recordings.trajectories`. rosbags is never imported here.
"""

from __future__ import annotations

import math
import os
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from mapkit.geometry import Pose2D
from mapkit.recordings.bagfile import decoded_messages, header_stamp_ns, open_bag

if TYPE_CHECKING:
    from rosbags.highlevel import AnyReader
    from rosbags.interfaces import Connection

__all__ = ["read_static_transform"]

TF_TYPES = frozenset({"tf2_msgs/msg/TFMessage", "tf/msg/tfMessage"})

# Transforms on /tf that stay constant over this first stretch of a bag count as static.
_CONSTANT_TF_WINDOW_NS = 10_000_000_000

Matrix4 = NDArray[np.float64]
"""A ``(4, 4)`` homogeneous transform ``T_parent_child``."""


# -- fixed transforms -------------------------------------------------------------------------------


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


def inverse(m: Matrix4) -> Matrix4:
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


def static_edges(reader: AnyReader, path: Path) -> Edges:
    """``(parent, child) -> T_parent_child`` from every ``/tf_static`` message (last one wins)."""
    edges: Edges = {}
    for _c, _t, msg in decoded_messages(reader, path, _tf_connections(reader, "tf_static")):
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
    for _c, _t, msg in decoded_messages(
        reader, path, conns, start_ns=start, stop_ns=start + _CONSTANT_TF_WINDOW_NS
    ):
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
        adj.setdefault(b, []).append((a, inverse(m)))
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


def find_transform(
    reader: AnyReader, path: Path, parent: str, child: str, *, tf_fallback: bool
) -> tuple[Matrix4, str] | None:
    parent, child = parent.lstrip("/"), child.lstrip("/")
    static = static_edges(reader, path)
    m = _chain(static, parent, child)
    if m is not None:
        return m, "/tf_static"
    if tf_fallback:
        m = _chain({**_constant_tf_edges(reader, path), **static}, parent, child)
        if m is not None:
            return m, "constant /tf"
    return None


def planar(m: Matrix4) -> Pose2D:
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
        found = find_transform(reader, p, parent, child, tf_fallback=tf_fallback)
    return None if found is None else planar(found[0])


# -- moving transforms: samples on /tf, interpolated ---------------------------------------------


def _sorted_unique(stamp: NDArray[np.int64], *arrays: NDArray[Any]) -> tuple[NDArray[Any], ...]:
    """Sort by stamp (stable) and keep the last sample of each stamp."""
    order = np.argsort(stamp, kind="stable")
    s = stamp[order]
    keep = np.ones(s.shape[0], dtype=np.bool_)
    keep[:-1] = s[1:] != s[:-1]
    return (s[keep], *(a[order][keep] for a in arrays))


def matrices(translation: NDArray[np.float64], quat_xyzw: NDArray[np.float64]) -> NDArray[np.float64]:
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


def planar_array(m: NDArray[np.float64]) -> NDArray[np.float64]:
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
class TransformSamples:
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


def tf_pairs(reader: AnyReader, path: Path) -> set[tuple[str, str]]:
    """``(parent, child)`` pairs published on ``/tf`` during the bag's first stretch."""
    conns = _tf_connections(reader, "tf")
    pairs: set[tuple[str, str]] = set()
    if not conns:
        return pairs
    start = reader.start_time
    for _c, _t, msg in decoded_messages(
        reader, path, conns, start_ns=start, stop_ns=start + _CONSTANT_TF_WINDOW_NS
    ):
        for tr in msg.transforms:
            pairs.add((str(tr.header.frame_id).lstrip("/"), str(tr.child_frame_id).lstrip("/")))
    return pairs


def tf_samples(reader: AnyReader, path: Path, progress: bool) -> dict[tuple[str, str], TransformSamples]:
    """Every transform on ``/tf``, by ``(parent, child)``."""
    from tqdm import tqdm

    conns = _tf_connections(reader, "tf")
    edges: dict[tuple[str, str], TransformSamples] = {}
    total = sum(int(c.msgcount) for c in conns) or None
    with tqdm(total=total, unit="msg", desc="read /tf", disable=not progress, leave=False) as bar:
        for _c, _t, msg in decoded_messages(reader, path, conns):
            for tr in msg.transforms:
                key = (str(tr.header.frame_id).lstrip("/"), str(tr.child_frame_id).lstrip("/"))
                edges.setdefault(key, TransformSamples()).add(
                    header_stamp_ns(tr.header.stamp), tr.transform.translation, tr.transform.rotation
                )
            bar.update(1)
    return edges


def tf_path(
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


def interpolate_edge(
    stamp: NDArray[np.int64], xyz: NDArray[np.float64], quat: NDArray[np.float64], at_ns: NDArray[np.int64]
) -> NDArray[np.float64]:
    """``(Q, 4, 4)`` transforms of one edge at ``at_ns`` (inside its span): linear + slerp."""
    i = np.clip(np.searchsorted(stamp, at_ns, side="right") - 1, 0, max(stamp.shape[0] - 2, 0))
    j = np.minimum(i + 1, stamp.shape[0] - 1)
    span = stamp[j] - stamp[i]
    alpha = np.where(span > 0, (at_ns - stamp[i]) / np.where(span > 0, span, 1), 0.0)
    alpha = np.clip(alpha.astype(np.float64), 0.0, 1.0)
    t = xyz[i] + alpha[:, None] * (xyz[j] - xyz[i])
    return matrices(t, _slerp(quat[i], quat[j], alpha))


def inverse_batch(m: NDArray[np.float64]) -> NDArray[np.float64]:
    inv = np.zeros_like(m)
    rt = np.swapaxes(m[..., :3, :3], -1, -2)
    inv[..., :3, :3] = rt
    inv[..., :3, 3] = -np.einsum("...ij,...j->...i", rt, m[..., :3, 3])
    inv[..., 3, 3] = 1.0
    return inv
