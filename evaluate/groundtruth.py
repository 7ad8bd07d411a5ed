"""Ground truth for recorded scans: association by time and the frame of a cleaned map.

Reading the trajectories is :mod:`mapkit.recordings.bags`' job
(:func:`mapkit.recordings.bags.read_ground_truth` gives a
:class:`~mapkit.recordings.bags.Trajectory2D` of the laser's pose ``T_map_laser``); this
module is numpy only.

Association (:func:`associate`)
-------------------------------
Times are integer nanoseconds throughout. A scan at ``t`` gets the ground truth pose
interpolated between its two neighbouring ground-truth samples ``s_i <= t <= s_{i+1}``:
``x`` and ``y`` linearly, yaw along the shorter arc (so ``+179°`` and ``-179°`` meet at
``180°``, not at ``0°``), with weight ``(t - s_i) / (s_{i+1} - s_i)``. It is associated only
when both neighbours lie within ``max_dt_ns`` of it, or a sample has its exact stamp. Other
scans keep NaN poses and a reason code (:data:`REASONS`): before the first or after the last
ground truth sample, or in a gap of the ground truth wider than that.

Frames (:func:`to_clean_frame`)
-------------------------------
Ground truth is recorded in the frame of the map the robot ran in (the *source* map).
``mapkit clean`` deskews and crops, and stores ``T_clean_source`` (the pose of the source
frame in the cleaned frame) in the cleaned map's YAML; ``T_clean_laser = T_clean_source *
T_source_laser`` carries the poses over. :func:`ground_truth_in_map` reads the transform
from the map (identity for a map that ``mapkit clean`` did not write).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

from mapkit.errors import UsageError
from mapkit.geometry import Pose2D, se2_compose, wrap_angle
from mapkit.occupancy.occmap import OccupancyMap
from mapkit.recordings.bags import Trajectory2D

__all__ = [
    "DEFAULT_MAX_DT_NS",
    "REASONS",
    "REASON_AFTER",
    "REASON_BEFORE",
    "REASON_GAP",
    "REASON_OK",
    "Association",
    "associate",
    "ground_truth_in_map",
    "to_clean_frame",
]

#: ``--max-dt`` default: 0.05 s.
DEFAULT_MAX_DT_NS = 50_000_000

REASON_OK = 0
REASON_GAP = 1
REASON_BEFORE = 2
REASON_AFTER = 3
#: Reason code -> what a report says about the scan.
REASONS: dict[int, str] = {
    REASON_OK: "associated",
    REASON_GAP: "no ground truth within max_dt (a gap in the ground truth)",
    REASON_BEFORE: "no ground truth within max_dt (before the ground truth starts)",
    REASON_AFTER: "no ground truth within max_dt (after the ground truth ends)",
}


@dataclass(frozen=True, eq=False)
class Association:
    """Ground truth of ``N`` scans.

    Attributes:
        xy_yaw: ``(N, 3)`` float64 ``[x_m, y_m, yaw_rad]`` in the trajectory's frame, NaN
            where not ``valid``.
        valid: ``(N,)`` scans with a ground truth pose.
        reason: ``(N,)`` int8 codes of :data:`REASONS` (``REASON_OK`` where valid).
        gap_ns: ``(N,)`` int64 distance from each scan to the farther of the ground-truth
            samples its pose comes from (0 for an exact match; for scans outside the time
            span, the distance to the nearest sample).
        max_dt_ns: the tolerance used.
    """

    xy_yaw: NDArray[np.float64] = field(repr=False)
    valid: NDArray[np.bool_] = field(repr=False)
    reason: NDArray[np.int8] = field(repr=False)
    gap_ns: NDArray[np.int64] = field(repr=False)
    max_dt_ns: int

    def __len__(self) -> int:
        return int(self.valid.shape[0])

    @property
    def n_valid(self) -> int:
        return int(self.valid.sum())

    def reason_counts(self) -> dict[str, int]:
        """How many scans have each reason (only the reasons that occur), by text."""
        codes, counts = np.unique(self.reason, return_counts=True)
        return {REASONS[int(c)]: int(k) for c, k in zip(codes, counts, strict=True)}


def associate(
    scan_stamp_ns: ArrayLike, traj: Trajectory2D, max_dt_ns: int = DEFAULT_MAX_DT_NS
) -> Association:
    """Interpolate ``traj`` at the scans' stamps (see the module docstring).

    Args:
        scan_stamp_ns: ``(N,)`` integer nanoseconds, any order.
        traj: the ground truth, ``(M,)`` strictly increasing stamps.
        max_dt_ns: both neighbouring samples must lie within this of the scan (``>= 0``).

    Raises:
        UsageError: stamps that are not integers, or a negative ``max_dt_ns``.
    """
    t = np.asarray(scan_stamp_ns)
    if t.ndim != 1 or not (np.issubdtype(t.dtype, np.integer) or t.size == 0):
        raise UsageError(f"scan stamps must be an (N,) integer nanosecond array, got {t.dtype} {t.shape}")
    t = t.astype(np.int64)
    if isinstance(max_dt_ns, bool) or not isinstance(max_dt_ns, (int, np.integer)) or max_dt_ns < 0:
        raise UsageError(f"max_dt_ns must be a whole number of nanoseconds >= 0, got {max_dt_ns!r}")
    max_dt = int(max_dt_ns)
    s = traj.stamp_ns
    pose = traj.xy_yaw
    n, m = t.shape[0], s.shape[0]
    out = np.full((n, 3), np.nan)
    reason = np.full(n, REASON_GAP, dtype=np.int8)
    gap = np.zeros(n, dtype=np.int64)
    if m == 0:
        reason[:] = REASON_BEFORE
        return Association(out, np.zeros(n, np.bool_), reason, gap, max_dt)
    # hi: first sample after t; lo = hi - 1: the last sample at or before t
    hi = np.searchsorted(s, t, side="right")
    lo = hi - 1
    before = lo < 0
    after = hi >= m
    lo_c = np.clip(lo, 0, m - 1)
    hi_c = np.clip(hi, 0, m - 1)
    exact = ~before & (s[lo_c] == t)
    inside = ~before & ~after
    d_lo = t - s[lo_c]  # >= 0 where not before
    d_hi = s[hi_c] - t  # > 0 where not after
    ok = exact | (inside & (d_lo <= max_dt) & (d_hi <= max_dt))
    gap = np.where(exact, 0, np.where(inside, np.maximum(d_lo, d_hi), np.where(before, s[0] - t, t - s[-1])))
    reason[before & ~ok] = REASON_BEFORE
    reason[after & ~exact] = REASON_AFTER
    reason[ok] = REASON_OK
    # the weight from two integer differences; float only for the ratio itself
    span = np.where(inside, s[hi_c] - s[lo_c], 1)
    alpha = np.where(exact | ~inside, 0.0, d_lo / span)
    p0, p1 = pose[lo_c], pose[hi_c]
    dyaw = wrap_angle(p1[:, 2] - p0[:, 2])
    xy = p0[:, :2] + alpha[:, None] * (p1[:, :2] - p0[:, :2])
    yaw = wrap_angle(p0[:, 2] + alpha * dyaw)
    out[ok, :2] = xy[ok]
    out[ok, 2] = yaw[ok]
    return Association(out, ok, reason, gap.astype(np.int64), max_dt)


def to_clean_frame(poses: ArrayLike, T_clean_source: Pose2D | ArrayLike) -> NDArray[np.float64]:
    """Carry ``(..., 3)`` poses ``T_source_x`` into the cleaned map's frame: ``T_clean_source * T_source_x``.

    NaN poses stay NaN. ``T_clean_source`` is the :class:`Pose2D` (or ``[x_m, y_m, yaw_rad]``)
    that ``mapkit clean`` stored.
    """
    T = T_clean_source.as_array() if isinstance(T_clean_source, Pose2D) else np.asarray(T_clean_source, float)
    if T.shape != (3,):
        raise UsageError(f"T_clean_source must be one pose [x_m, y_m, yaw_rad], got shape {T.shape}")
    return se2_compose(T, poses)


def ground_truth_in_map(poses: ArrayLike, m: OccupancyMap) -> NDArray[np.float64]:
    """``(..., 3)`` poses recorded in the source map's frame, in the frame of map ``m``.

    ``m``'s ``T_clean_source`` (:func:`mapkit.occupancy.clean.source_link`) when ``mapkit clean``
    wrote it, else the poses unchanged (the map is the one the robot ran in).
    """
    from mapkit.occupancy.clean import source_link

    T, _source = source_link(m)
    return to_clean_frame(poses, T)
