"""Hypotheses carried across scans while the robot moves: ``searching``, ``fixed``, ``lost``.

One scan is sometimes not enough: in twin rooms or along a corridor of identical doors a
single scan is truly ambiguous, and the single-scan localizer says so. A few metres of driving
separate the look-alikes. :class:`Tracker` is a fifth stage after propose -> refine -> score ->
decide (:class:`~mapkit.localize.pipeline.MapLocalizer`): it keeps a few **tracks** (places
the robot may be), and for every new scan

1. **predicts** each track by the motion since the previous scan (``T_map_base * u``, ``u``
   the base's relative motion: from odometry, or :func:`scan_motion`, scan-to-scan matching
   with Open3D's ICP; ``None``: unknown, a wide gate);
2. **refines and scores** the predictions together with the scan's own proposals (the global
   search or the network, whatever the localizer proposes) through the localizer's refine and
   score stages;
3. **associates**: each track continues with the best-scoring refined candidate within its
   gate (``gate_m`` plus the motion's own uncertainty around the prediction, ``gate_yaw_rad``);
   candidates no track claims become new tracks; tracks that find nothing twice are dropped,
   tracks that land on the same place are merged;
4. **decides**: the evidence that the best track, not the second, is the place is the
   per-scan lead (:func:`~mapkit.localize.decide.lead_z`, beam by beam on that scan; 0 on a
   scan where the second scores within the rule's ``ambiguity_gap``: twins add no evidence)
   summed over the scans since it became the best, Stouffer's way (``sum z / sqrt(n)``). The state
   is ``fixed`` once that evidence reaches the single-scan rule's calibrated lead threshold
   (``confident_lead_z``) and the scan scores at least ``confident_score``: the same
   calibration as the single-scan ``confident`` flag, with evidence from several scans. A
   fixed track that stops explaining the scans (its score under the rule's ``min_score``, or
   another track leading it by the threshold) for ``lost_after`` scans in a row is ``lost``
   (kidnapped, or the map changed); the tracker then searches again from the scans alone.

The tracker starts cold (``searching``) wherever it is started, knowing nothing before.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from mapkit.errors import UsageError
from mapkit.geometry import se2_compose, se2_inverse, wrap_angle
from mapkit.localize.decide import lead_z
from mapkit.localize.pipeline import MapLocalizer

__all__ = ["STATES", "Track", "TrackStep", "Tracker", "TrackerOptions", "scan_motion"]

State = Literal["searching", "fixed", "lost"]
#: The states a scan gets, as written in ``poses.csv``'s ``state`` column.
STATES: tuple[State, ...] = ("searching", "fixed", "lost")
#: A lead without a second track (nothing else explains the scan) counts as this many
#: standard errors on one scan.
_LEAD_CAP = 10.0


@dataclass(frozen=True)
class TrackerOptions:
    """How tracks are gated, kept and decided.

    Attributes:
        gate_m: a track continues with a candidate this far (m) from its prediction, plus
            ``gate_per_m`` of the distance the motion moved it (odometry drifts with distance).
        gate_yaw_rad: ... and this much of heading.
        unknown_gate_m: the gate when the motion is unknown (``None``).
        max_tracks: tracks kept (the best by evidence).
        lost_after: scans in a row a fixed track must fail before ``lost``.
    """

    gate_m: float = 0.5
    gate_per_m: float = 0.3
    gate_yaw_rad: float = math.radians(30.0)
    unknown_gate_m: float = 2.0
    max_tracks: int = 16
    lost_after: int = 2

    def __post_init__(self) -> None:
        for name in ("gate_m", "gate_per_m", "gate_yaw_rad", "unknown_gate_m"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v >= 0):
                raise UsageError(f"tracker: {name} must be a finite number >= 0, got {v!r}")
        for name in ("max_tracks", "lost_after"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise UsageError(f"tracker: {name} must be a whole number >= 1, got {v!r}")


@dataclass
class Track:
    """One place the robot may be: its base pose and the evidence for it."""

    pose: NDArray[np.float64]  # (3,) T_map_base
    score: float  # the latest scan's score at the pose
    born: int  # the scan it was born on
    misses: int = 0
    z_sum: float = 0.0  # sum of per-scan leads while it was the best track
    z_n: int = 0

    @property
    def evidence(self) -> float:
        """Stouffer's combination of its per-scan leads over the second track (standard errors)."""
        return self.z_sum / math.sqrt(self.z_n) if self.z_n else 0.0


@dataclass(frozen=True)
class TrackStep:
    """What the tracker says after one scan.

    Attributes:
        state: ``searching``, ``fixed`` or ``lost``.
        pose: ``(3,)`` the best track's base pose (NaN when there is no track).
        score: the scan's score at that pose.
        evidence: the best track's evidence (standard errors, :attr:`Track.evidence`).
        tracks: how many tracks are kept.
        fixed_now: this scan turned the state to ``fixed`` (a new ``/initialpose``).
    """

    state: State
    pose: NDArray[np.float64]
    score: float
    evidence: float
    tracks: int
    fixed_now: bool


@dataclass
class Tracker:
    """The multi-hypothesis tracker over a localizer's single-scan stages (module docstring)."""

    loc: MapLocalizer
    options: TrackerOptions = field(default_factory=TrackerOptions)
    tracks: list[Track] = field(default_factory=list)
    state: State = "searching"
    k: int = 0
    _fails: int = 0
    _best_id: int | None = None
    _fixed: Track | None = None

    def step(self, ranges_m: ArrayLike, motion: ArrayLike | None = None) -> TrackStep:
        """Take one scan ``(B,)`` and the base's relative motion ``u`` ``(3,)`` since the previous
        scan (``T_prev_now``; ``None``: unknown)."""
        loc, o = self.loc, self.options
        r = np.asarray(ranges_m, dtype=np.float64).reshape(-1)
        u = None if motion is None else np.asarray(motion, dtype=np.float64).reshape(3)
        self.k += 1
        pts = loc.endpoints(r)
        rule = loc.options.rule
        if pts.shape[0] < rule.min_returns:  # nothing to say about this scan: predict only
            self._predict_only(u)
            return self._result(self.state, self._fixed, fixed_now=False)
        preds = [se2_compose(t.pose, u) if u is not None else t.pose.copy() for t in self.tracks]
        gate = o.unknown_gate_m if u is None else o.gate_m + o.gate_per_m * float(np.hypot(u[0], u[1]))
        from mapkit.localize.correlative import TooFewPoints

        f = self._fixed
        healthy = (
            self.state == "fixed" and self._fails == 0 and f is not None and f.score >= rule.confident_score
        )
        try:  # a healthy fix needs no global search: its prediction is refined, rivals kept
            proposals = np.zeros((0, 3)) if healthy else loc.proposer.propose(pts, None, r)
        except TooFewPoints:
            proposals = np.zeros((0, 3))
        T_bl = loc.scanner.T_base_laser.as_array()
        pred_laser = se2_compose(np.asarray(preds).reshape(-1, 3), T_bl) if preds else np.zeros((0, 3))
        cand = np.concatenate([pred_laser, proposals], axis=0)
        if cand.shape[0] == 0:
            self._predict_only(u)
            return self._result(self.state, self._fixed, fixed_now=False)
        _, refined = loc._refine_score_decide(r, pts, cand)
        poses, scores = refined[0], refined[1]
        self._associate(preds, poses, scores, gate, rule.min_score)
        return self._decide(r)

    # -- the stages -------------------------------------------------------------------

    def _predict_only(self, u: NDArray[np.float64] | None) -> None:
        if u is not None:
            for t in self.tracks:
                t.pose = se2_compose(t.pose, u)

    def _associate(
        self,
        preds: list[NDArray[np.float64]],
        poses: NDArray[np.float64],
        scores: NDArray[np.float64],
        gate_m: float,
        min_score: float,
    ) -> None:
        o, rule = self.options, self.loc.options.rule
        ok = np.all(np.isfinite(poses), axis=1) & np.isfinite(scores) & (scores >= min_score)
        claimed = np.zeros(poses.shape[0], dtype=bool)
        order = sorted(range(len(self.tracks)), key=lambda i: -self.tracks[i].evidence)
        for i in order:
            t, p = self.tracks[i], preds[i]
            d = np.hypot(poses[:, 0] - p[0], poses[:, 1] - p[1])
            dyaw = np.abs(wrap_angle(poses[:, 2] - p[2]))
            inside = ok & ~claimed & (d <= gate_m) & (dyaw <= o.gate_yaw_rad)
            if inside.any():
                j = int(np.flatnonzero(inside)[np.argmax(scores[inside])])
                claimed[j] = True
                t.pose, t.score, t.misses = poses[j].copy(), float(scores[j]), 0
            else:
                t.pose, t.score, t.misses = p.copy(), math.nan, t.misses + 1
        self.tracks = [t for t in self.tracks if t.misses < 2]
        for j in np.flatnonzero(ok & ~claimed)[np.argsort(-scores[ok & ~claimed], kind="stable")]:
            if not self._near_a_track(poses[j], rule.nms_radius_m, rule.nms_yaw_rad):
                self.tracks.append(Track(poses[j].copy(), float(scores[j]), self.k))
        # merge tracks that landed on one place: keep the one with the most evidence
        kept: list[Track] = []
        for t in sorted(
            self.tracks, key=lambda t: (-t.evidence, -(t.score if math.isfinite(t.score) else -1))
        ):
            if not any(_same_place(t.pose, q.pose, rule.nms_radius_m, rule.nms_yaw_rad) for q in kept):
                kept.append(t)
        kept.sort(key=lambda t: -_finite(t.score))
        self.tracks = kept[: o.max_tracks]

    def _near_a_track(self, pose: NDArray[np.float64], radius_m: float, yaw_rad: float) -> bool:
        return any(_same_place(pose, t.pose, radius_m, yaw_rad) for t in self.tracks)

    def _lead(self, r: NDArray[np.float64], a: Track, b: Track) -> float:
        """:func:`lead_z` of track ``a`` over track ``b`` on scan ``r``, capped at :data:`_LEAD_CAP`."""
        resp = self.loc.scorer.responsibilities(r[None, :], np.stack([a.pose, b.pose])[None])[0]
        z = lead_z(resp[0], resp[1])
        return min(z, _LEAD_CAP) if not math.isnan(z) else 0.0

    def _threshold(self) -> float:
        z = self.loc.options.rule.confident_lead_z
        return z if z > 0 else 3.0

    def _decide(self, r: NDArray[np.float64]) -> TrackStep:
        rule = self.loc.options.rule
        live = [t for t in self.tracks if math.isfinite(t.score)]
        if self.state == "fixed":
            f = self._fixed
            alive = f is not None and any(t is f for t in live)
            failing = not alive
            if alive:
                assert f is not None
                failing = f.score < rule.min_score
                rivals = [t for t in live if t is not f and t.score >= f.score + rule.ambiguity_gap]
                if rivals and not failing:
                    failing = self._lead(r, max(rivals, key=lambda t: t.score), f) >= self._threshold()
            self._fails = self._fails + 1 if failing else 0
            if self._fails >= self.options.lost_after:
                self.state, self._fails, self._fixed, self._best_id = "lost", 0, None, None
                return self._result("lost", f, fixed_now=False)
            return self._result("fixed", f, fixed_now=False)  # not alive: its prediction
        if not live:
            return self._result(self.state, None, fixed_now=False)
        best = max(live, key=lambda t: t.score)
        others = [t for t in live if t is not best]
        z = _LEAD_CAP
        if others:  # an ambiguous scan (the second within the ambiguity gap) adds no evidence
            second = max(others, key=lambda t: t.score)
            z = self._lead(r, best, second) if best.score - second.score >= rule.ambiguity_gap else 0.0
        if self._best_id != id(best):  # a new best: its evidence starts now
            best.z_sum, best.z_n = 0.0, 0
            self._best_id = id(best)
        best.z_sum += z
        best.z_n += 1
        if best.evidence >= self._threshold() and best.score >= rule.confident_score and z > 0:
            self.state, self._fixed, self._fails = "fixed", best, 0
            return self._result("fixed", best, fixed_now=True)
        return self._result("searching", best, fixed_now=False)

    def _result(self, state: State, best: Track | None, *, fixed_now: bool) -> TrackStep:
        if state == "lost":  # said once; then search again from the scans alone
            self.state = "searching"
        if best is None:
            return TrackStep(state, np.full(3, np.nan), math.nan, 0.0, len(self.tracks), fixed_now)
        return TrackStep(state, best.pose.copy(), best.score, best.evidence, len(self.tracks), fixed_now)


def _finite(score: float) -> float:
    return score if math.isfinite(score) else -1.0


def _same_place(a: NDArray[np.float64], b: NDArray[np.float64], radius_m: float, yaw_rad: float) -> bool:
    return bool(math.hypot(a[0] - b[0], a[1] - b[1]) <= radius_m and abs(wrap_angle(a[2] - b[2])) <= yaw_rad)


def scan_motion(
    prev_xy_m: ArrayLike,
    now_xy_m: ArrayLike,
    *,
    max_correspondence_m: float = 0.5,
    min_fitness: float = 0.5,
    guess: ArrayLike | None = None,
) -> NDArray[np.float64] | None:
    """The base's motion ``T_prev_now`` ``(3,)`` from two scans' endpoints in the base frame
    (``(N, 2)`` and ``(M, 2)``, metres), by Open3D's point-to-point ICP (2D points at z = 0,
    the answer's rotation taken about z); ``None`` when the match is poor (fewer than
    ``min_fitness`` of the new points within ``max_correspondence_m`` of an old one).
    ``guess``: a starting ``T_prev_now`` (default: not moved)."""
    import open3d as o3d

    a = np.asarray(prev_xy_m, dtype=np.float64).reshape(-1, 2)
    b = np.asarray(now_xy_m, dtype=np.float64).reshape(-1, 2)
    if a.shape[0] < 10 or b.shape[0] < 10:
        return None

    def cloud(xy: NDArray[np.float64]) -> o3d.geometry.PointCloud:
        return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.column_stack([xy, np.zeros(len(xy))])))

    g = np.zeros(3) if guess is None else np.asarray(guess, dtype=np.float64).reshape(3)
    init = np.eye(4)
    c, s = math.cos(g[2]), math.sin(g[2])
    init[:2, :2] = [[c, -s], [s, c]]
    init[:2, 3] = g[:2]
    reg = o3d.pipelines.registration.registration_icp(
        cloud(b), cloud(a), max_correspondence_m, init,
        o3d.pipelines.registration.TransformationEstimationPointToPoint(),
        o3d.pipelines.registration.ICPConvergenceCriteria(max_iteration=60),
    )  # fmt: skip
    if reg.fitness < min_fitness:
        return None
    T = np.asarray(reg.transformation)
    return np.array([T[0, 3], T[1, 3], math.atan2(T[1, 0], T[0, 0])])


def relative_motion(T_a: ArrayLike, T_b: ArrayLike) -> NDArray[np.float64]:
    """``T_a^-1 * T_b`` ``(..., 3)``: the motion from pose ``a`` to pose ``b`` in ``a``'s frame."""
    return np.asarray(se2_compose(se2_inverse(np.asarray(T_a, dtype=np.float64)), T_b))
