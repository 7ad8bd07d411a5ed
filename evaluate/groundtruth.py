"""Ground truth for recorded scans: association by time and the frame of a cleaned map.

Reading the trajectories is :mod:`mapkit.recordings.trajectories`' job
(:func:`mapkit.recordings.trajectories.read_ground_truth` gives a
:class:`~mapkit.recordings.trajectories.Trajectory2D` of the laser's pose ``T_map_laser``); this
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

Frames (:func:`ground_truth_frame`, :func:`to_clean_frame`)
-----------------------------------------------------------
A real robot records ground truth in the frame of the map it ran in (the *source* map).
``mapkit clean`` deskews and crops, and stores ``T_clean_source`` (the pose of the source
frame in the cleaned frame) in the cleaned map's YAML; ``T_clean_laser = T_clean_source *
T_source_laser`` carries the poses over. :func:`ground_truth_in_map` reads the transform
from the map (identity for a map that ``mapkit clean`` did not write).

A recording can also say which map's frame its ground truth is in
(:class:`~mapkit.recordings.trajectories.MapFrame`; ``mapkit simulate`` does, and it drives
in the cleaned map by default, so its ground truth is *already* in the cleaned frame).
:func:`ground_truth_frame` decides, with ``gt_in``:

* ``"map"``: the ground truth is in the evaluation map's frame: no transform;
* ``"source"``: it is in the frame of the map the evaluation map was cleaned from:
  ``T_clean_source`` (identity for a map that was not cleaned);
* ``"auto"`` (the default): what the recording says (its map, the evaluation map's source,
  or another cleaning of that source: ``T_map_source * T_recorded_source^-1``); a
  recording that does not say is taken as ``"source"``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from mapkit.errors import UsageError
from mapkit.geometry import Pose2D, se2_compose
from mapkit.occupancy.occmap import OccupancyMap
from mapkit.recordings.trajectories import MapFrame, Trajectory2D

__all__ = [
    "DEFAULT_MAX_DT_NS",
    "GT_IN",
    "REASONS",
    "REASON_AFTER",
    "REASON_BEFORE",
    "REASON_GAP",
    "REASON_OK",
    "Association",
    "GroundTruthFrame",
    "associate",
    "ground_truth_frame",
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
    out = traj.at(t, max_dt)  # NaN exactly where not ok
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


#: The values of ``gt_in`` (``evaluate --gt-in``).
GT_IN = ("auto", "source", "map")


@dataclass(frozen=True)
class GroundTruthFrame:
    """How ground truth poses go into the evaluation map's frame (:func:`ground_truth_frame`)."""

    T_map_gt: Pose2D
    """The pose of the ground truth's frame in the evaluation map's frame:
    ``T_map_laser = T_map_gt * T_gt_laser``."""
    used: Literal["map", "source", "recorded"]
    """``"map"``: taken as in the map's own frame; ``"source"``: in the frame the map was
    cleaned from; ``"recorded"``: in another map that the recording names, linked to this one."""
    text: str
    """One line for the user: which frame, and why."""


def _pose_text(T: Pose2D) -> str:
    return f"[{T.x_m:.3f} m, {T.y_m:.3f} m, {math.degrees(T.yaw_rad):.2f} deg]"


def ground_truth_frame(
    m: OccupancyMap, recorded: MapFrame | None, gt_in: str = "auto", *, map_name: str | None = None
) -> GroundTruthFrame:
    """The frame of a recording's ground truth and how it goes into map ``m`` (module docstring).

    ``recorded`` is what the recording says (:func:`mapkit.recordings.trajectories.read_map_frame`,
    ``None`` when it does not say); ``map_name`` names ``m`` in the text. Raises
    :class:`UsageError` for another ``gt_in``, and with ``"auto"`` when the recording names a
    map that nothing links to ``m`` (pass ``"map"`` or ``"source"`` to say).
    """
    from mapkit.occupancy.clean import source_link

    if gt_in not in GT_IN:
        raise UsageError(f"--gt-in must be one of {', '.join(GT_IN)}, got {gt_in!r}")
    name = map_name or (m.source_path.name if m.source_path is not None else "the map")
    T_map_source, source = source_link(m)
    cleaned = "T_clean_source" in m.mapkit_meta
    if gt_in == "map":
        return GroundTruthFrame(Pose2D(), "map", f"--gt-in map: in the frame of {name}, used as recorded")
    carried = f"carried into {name} with its T_clean_source {_pose_text(T_map_source)}"
    if gt_in == "source":
        what = (
            f"{carried} (from {source or 'its source'})"
            if cleaned
            else f"{name} was not cleaned: used as recorded"
        )
        return GroundTruthFrame(T_map_source, "source", f"--gt-in source: in the source map's frame; {what}")
    if recorded is None:
        unsaid = "the recording does not say which map frame its ground truth is in:"
        if not cleaned:
            return GroundTruthFrame(
                Pose2D(), "source", f"{unsaid} taken as the frame of {name} (not a cleaned map)"
            )
        return GroundTruthFrame(
            T_map_source,
            "source",
            f"{unsaid} taken as the source map's ({source or 'unknown'}), {carried} "
            "(--gt-in map if it is in the cleaned map's frame)",
        )
    said = f"the recording says its ground truth is in the frame of {recorded.name}"
    here = MapFrame.of_map(m)
    T = recorded.T_to(here)
    if T is None:
        raise UsageError(
            f"{said}, which is neither {name} nor linked to it by mapkit clean: pass --gt-in map or "
            "--gt-in source to say which frame it is in"
        )
    if recorded.same_frame(here):
        return GroundTruthFrame(Pose2D(), "map", f"{said}, the map's own: used as recorded")
    if recorded.T_clean_source is None and cleaned:
        return GroundTruthFrame(T, "source", f"{said}, the map {name} was cleaned from: {carried}")
    return GroundTruthFrame(
        T, "recorded", f"{said}, linked to {name} by mapkit clean: carried with {_pose_text(T)}"
    )
