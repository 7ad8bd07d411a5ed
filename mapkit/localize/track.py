"""Hypotheses carried across scans while the robot moves: ``searching``, ``fixed``, ``lost``.

One scan is sometimes not enough: in twin rooms or along a corridor of identical doors a
single scan is truly ambiguous, and the single-scan localizer says so. A few metres of driving
separate the look-alikes. :class:`Tracker` is a fifth stage after propose -> refine -> score ->
decide (:class:`~mapkit.localize.pipeline.MapLocalizer`): it keeps a few **tracks** (places
the robot may be), and for every new scan

1. **predicts** each track by the motion since the previous scan (``T_map_base * u``, ``u``
   the base's relative motion: from odometry, or :func:`scan_motion`, scan-to-scan matching
   with the localizer's correlative search; ``None``: unknown, a wide gate);
2. **refines and scores** the predictions, then the scan's own proposals (the global search or
   the network, whatever the localizer proposes; near the fix's heading only while the fix is
   healthy, :attr:`TrackerOptions.full_search_every`) through the localizer's refine and
   score stages;
3. **associates**: each track continues with its refined prediction unless another candidate
   within its gate (``gate_m`` plus the motion's own uncertainty around the prediction,
   ``gate_yaw_rad``; with scan-matched motion also anywhere within ``unknown_gate_m`` of where
   it was) scores ``switch_gap`` more; candidates no track claims become new tracks; tracks
   that find nothing twice are dropped, tracks that land on the same place are merged;
4. **decides**: the evidence that the best track, not the second, is the place is the
   per-scan lead (:func:`~mapkit.localize.decide.lead_z`, beam by beam on that scan; 0 on a
   scan where the second scores within the rule's ``ambiguity_gap``: twins add no evidence)
   summed over the scans since it became the best, Stouffer's way (``sum z / sqrt(n)``). The state
   is ``fixed`` once that evidence reaches the single-scan rule's calibrated lead threshold
   (``confident_lead_z``) and the scan scores at least ``confident_score``: the same
   calibration as the single-scan ``confident`` flag, with evidence from several scans. A
   scan on which the fixed track fails (its score under the rule's ``min_score``, or another
   track scoring more than ``ambiguity_gap`` above it, the track gone, or continued outside
   its motion's gate) is said as
   ``searching`` (a ``fixed`` scan is one the fix explains best); ``lost_after`` such scans in
   a row make it ``lost`` (kidnapped, or the map changed), and the tracker searches again
   from the scans alone.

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
from mapkit.localize.decide import same_place
from mapkit.localize.pipeline import MapLocalizer
from mapkit.localize.scan_deskew import deskew_ranges

__all__ = [
    "MOTIONS", "STATES", "Track", "TrackRun", "TrackStep", "Tracker", "TrackerOptions",
    "odometry_motion", "relative_motion", "scan_motion", "scan_motions", "track_scans",
]  # fmt: skip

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
        gate_yaw_rad: ... and this much of heading (any heading when the motion is unknown:
            CSAIL turns up to 0.9 rad between scans, where scan-to-scan matching fails).
        scan_gate_m: the gate when the motion comes from scan-to-scan matching, whose rare
            mistakes slide a scan a metre along a corridor (odometry's are small and smooth).
        unknown_gate_m: the gate when the motion is unknown (``None``).
        max_tracks: tracks kept (the best by evidence).
        search_every: while a fix is healthy (its last scan scored the rule's
            ``confident_score``, the motion is known), the global search runs on every
            ``search_every``-th scan only, the fix's prediction refined on the others.
        lost_after: scans in a row a fixed track must fail before ``lost``.
        full_search_every: on a scan the fix's refined prediction explains (it scores the
            rule's ``confident_score`` and no more than ``score_drop`` below the fix's score on
            the scan before; the fix healthy, the motion known), the search for rivals looks
            only near the fix's heading (the proposal stage's known-heading window), except on
            every ``full_search_every``-th scan; any other scan gets the search over every
            heading. A kidnap into a look-alike place, whose prediction still explains the scan,
            is found by the full searches (1: every scan searches every heading). Measured on
            Intel, the whole recording tracked on one thread: 1: 910 full searches, 30 ms a scan;
            8: 177 full, 9.3 ms; the same wrong and lost scans.
        score_drop: see ``full_search_every``.
        switch_gap: a track continues with its own refined prediction (where the motion says
            it is) unless another candidate inside its gate scores more than this above it
            (measured on Intel, the whole recording tracked: 3 wrong ``fixed`` scans at 0, 1 at
            0.05, where the map explains a place 0.3-1 m off a little better than the truth).
    """

    gate_m: float = 0.5
    gate_per_m: float = 0.3
    gate_yaw_rad: float = math.radians(30.0)
    scan_gate_m: float = 1.5
    unknown_gate_m: float = 2.0
    max_tracks: int = 16
    lost_after: int = 2
    search_every: int = 1
    switch_gap: float = 0.05
    full_search_every: int = 8
    score_drop: float = 0.1

    def __post_init__(self) -> None:
        for name in (
            "gate_m", "gate_per_m", "gate_yaw_rad", "scan_gate_m", "unknown_gate_m", "switch_gap",
            "score_drop",
        ):  # fmt: skip
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v >= 0):
                raise UsageError(f"tracker: {name} must be a finite number >= 0, got {v!r}")
        for name in ("max_tracks", "lost_after", "search_every", "full_search_every"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise UsageError(f"tracker: {name} must be a whole number >= 1, got {v!r}")


@dataclass
class Track:
    """One place the robot may be: its base pose and the evidence for it."""

    pose: NDArray[np.float64]  # (3,) T_map_base
    score: float  # the latest scan's score at the pose
    misses: int = 0
    slipped: bool = False  # it continued outside its motion's gate (the slip gate)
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
    _best: Track | None = None  # the best track while searching: its evidence runs since then
    _fixed: Track | None = None

    def step(
        self, ranges_m: ArrayLike, motion: ArrayLike | None = None, *, from_scans: bool = False
    ) -> TrackStep:
        """Take one scan ``(B,)`` and the base's relative motion ``u`` ``(3,)`` since the previous
        scan (``T_prev_now``; ``None``: unknown; ``from_scans``: it came from scan-to-scan
        matching, gated by ``scan_gate_m``)."""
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
        if u is not None and from_scans:
            gate = max(gate, o.scan_gate_m)
        from mapkit.localize.correlative import TooFewPoints

        T_bl = loc.scanner.T_base_laser.as_array()
        pred_laser = se2_compose(np.asarray(preds).reshape(-1, 3), T_bl) if preds else np.zeros((0, 3))
        poses, scores = loc.refine_and_score(r, pts, pred_laser)[:2]  # the predictions first
        f = self._fixed
        i_f = next((i for i, t in enumerate(self.tracks) if t is f), None)
        s_f = float(scores[i_f]) if i_f is not None else math.nan
        healthy = (
            self.state == "fixed" and self._fails == 0 and f is not None and u is not None
            and math.isfinite(s_f) and s_f >= rule.confident_score and not s_f < f.score - o.score_drop
        )  # fmt: skip
        yaw = None  # the global search, every heading
        if healthy and self.k % o.full_search_every != 0:  # rivals near the fix's heading
            yaw = float(pred_laser[i_f, 2])
        search = not healthy or self.k % o.search_every == 0
        try:  # the scan's own proposals: rivals of a fix, and the way back after a slip
            proposals = loc.proposer.propose(pts, yaw, r) if search else np.zeros((0, 3))
        except TooFewPoints:
            proposals = np.zeros((0, 3))
        if proposals.shape[0]:
            more_poses, more_scores = loc.refine_and_score(r, pts, proposals)[:2]
            poses, scores = np.concatenate([poses, more_poses]), np.concatenate([scores, more_scores])
        if poses.shape[0] == 0:
            self._predict_only(u)
            return self._result(self.state, self._fixed, fixed_now=False)
        gate_yaw = o.gate_yaw_rad if u is not None else math.pi  # unknown motion: any turn
        slip = o.unknown_gate_m if u is not None and from_scans else 0.0
        self._associate(preds, poses, scores, gate, gate_yaw, rule.min_score, slip)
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
        gate_yaw_rad: float,
        min_score: float,
        slip_gate_m: float = 0.0,
    ) -> None:
        """Each track continues with the best candidate inside its gate: within ``gate_m`` and
        ``gate_yaw_rad`` of its prediction or, with ``slip_gate_m`` > 0 (a motion from scan
        matching, which now and then turns a scan 90 degrees or slides it a metre), within
        that distance of where it was, at any heading."""
        o, rule = self.options, self.loc.options.rule
        ok = np.all(np.isfinite(poses), axis=1) & np.isfinite(scores) & (scores >= min_score)
        claimed = np.zeros(poses.shape[0], dtype=bool)
        order = sorted(range(len(self.tracks)), key=lambda i: -self.tracks[i].evidence)
        for i in order:
            t, p = self.tracks[i], preds[i]
            d = np.hypot(poses[:, 0] - p[0], poses[:, 1] - p[1])
            dyaw = np.abs(wrap_angle(poses[:, 2] - p[2]))
            by_motion = (d <= gate_m) & (dyaw <= gate_yaw_rad)
            gated = by_motion.copy()
            if slip_gate_m > 0:
                gated |= np.hypot(poses[:, 0] - t.pose[0], poses[:, 1] - t.pose[1]) <= slip_gate_m
            inside = ok & ~claimed & gated
            if inside.any():
                j = int(np.flatnonzero(inside)[np.argmax(scores[inside])])
                if o.switch_gap > 0 and inside[i] and scores[j] - scores[i] < o.switch_gap:
                    j = i  # the refined prediction: the motion says it is here
                claimed[j] = True
                t.pose, t.score, t.misses, t.slipped = poses[j].copy(), float(scores[j]), 0, not by_motion[j]
            else:
                t.pose, t.score, t.misses, t.slipped = p.copy(), math.nan, t.misses + 1, False
        self.tracks = [t for t in self.tracks if t.misses < 2]
        for j in np.flatnonzero(ok & ~claimed)[np.argsort(-scores[ok & ~claimed], kind="stable")]:
            if not self._near_a_track(poses[j]):
                self.tracks.append(Track(poses[j].copy(), float(scores[j])))
        # merge tracks that landed on one place: keep the fix, else the one with the most evidence
        kept: list[Track] = []
        for t in sorted(self.tracks, key=lambda t: (t is not self._fixed, -t.evidence, -_finite(t.score))):
            same = same_place(np.stack([q.pose for q in kept]), t.pose, rule) if kept else np.zeros(0, bool)
            if not same.any():
                kept.append(t)
            elif kept[int(np.argmax(same))] is self._fixed:  # the fix keeps the stronger evidence
                f = kept[int(np.argmax(same))]
                if t.evidence > f.evidence:
                    f.z_sum, f.z_n = t.z_sum, t.z_n
        kept.sort(key=lambda t: -_finite(t.score))
        self.tracks = kept[: o.max_tracks]

    def _near_a_track(self, pose: NDArray[np.float64]) -> bool:
        if not self.tracks:
            return False
        return bool(same_place(np.stack([t.pose for t in self.tracks]), pose, self.loc.options.rule).any())

    def _lead(self, r: NDArray[np.float64], a: Track, b: Track) -> float:
        """The lead of track ``a`` over track ``b`` on scan ``r`` (:meth:`MapLocalizer.lead`),
        capped at :data:`_LEAD_CAP`."""
        z = self.loc.lead(r, a.pose, b.pose)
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
            rival: Track | None = None
            if alive:
                assert f is not None
                failing = f.score < rule.min_score or f.slipped  # a jump: not sure on this scan
                rivals = [t for t in live if t is not f and t.score >= f.score + rule.ambiguity_gap]
                if rivals:  # another place explains this scan clearly better: not sure now
                    rival, failing = max(rivals, key=lambda t: t.score), True
            self._fails = self._fails + 1 if failing else 0
            if self._fails >= self.options.lost_after:
                self.state, self._fails, self._fixed, self._best = "lost", 0, None, None
                return self._result("lost", rival or f, fixed_now=False)
            if failing:  # doubt for this scan: said as searching, the fix kept until lost
                return self._result("searching", rival or f, fixed_now=False)
            return self._result("fixed", f, fixed_now=False)
        if not live:
            return self._result(self.state, None, fixed_now=False)
        best = max(live, key=lambda t: t.score)
        others = [t for t in live if t is not best]
        z = _LEAD_CAP
        if others:  # an ambiguous scan (the second within the ambiguity gap) adds no evidence
            second = max(others, key=lambda t: t.score)
            z = self._lead(r, best, second) if best.score - second.score >= rule.ambiguity_gap else 0.0
        if self._best is not best:  # a new best: its evidence starts now
            best.z_sum, best.z_n = 0.0, 0
            self._best = best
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


#: Scan-to-scan matching: the grid the previous scan is drawn into, and how far (m) the laser may
#: have moved between two scans.
_MOTION_RES_M = 0.05
_MOTION_REACH_M = 1.5


def scan_motion(
    prev_xy_m: ArrayLike,
    now_xy_m: ArrayLike,
    *,
    max_step_m: float = _MOTION_REACH_M,
    min_score: float = 0.5,
) -> NDArray[np.float64] | None:
    """The laser's motion ``T_prev_now`` ``(3,)`` from two scans' endpoints in the laser frame
    (``(N, 2)`` and ``(M, 2)``, metres): the previous scan's endpoints are drawn into a
    5 cm grid, and the correlative branch-and-bound search of the localizer
    (:func:`mapkit.localize.correlative.match_bnb`, every heading, positions within
    ``max_step_m`` of the previous pose) places the new scan in it. ``None`` when even the
    best placement explains less than ``min_score`` of the new points (the likelihood
    field's mean), or either scan has fewer than 10 points. Large turns between scans (a
    robot spinning at 200°/s, one scan a second) are no harder than small ones."""
    from mapkit.localize.correlative import SearchParams, TooFewPoints, build_search_map, match_bnb

    a = np.asarray(prev_xy_m, dtype=np.float64).reshape(-1, 2)
    b = np.asarray(now_xy_m, dtype=np.float64).reshape(-1, 2)
    a, b = a[np.all(np.isfinite(a), axis=1)], b[np.all(np.isfinite(b), axis=1)]
    if a.shape[0] < 10 or b.shape[0] < 10:
        return None
    res = _MOTION_RES_M
    lo = np.minimum(a.min(axis=0), -max_step_m) - 0.5
    hi = np.maximum(a.max(axis=0), max_step_m) + 0.5
    w, h = (np.ceil((hi - lo) / res)).astype(int) + 1
    occ = np.zeros((h, w), dtype=bool)
    ij = np.floor((a - lo) / res).astype(int)
    occ[ij[:, 1], ij[:, 0]] = True  # row 0 at the bottom (row0_is_top=False)
    cy, cx = np.mgrid[0:h, 0:w]
    near = np.hypot((cx + 0.5) * res + lo[0], (cy + 0.5) * res + lo[1]) <= max_step_m
    params = SearchParams(search_resolution_m=res, voxel_m=0.1, top_k=1, min_relative_score=0.0)
    smap = build_search_map(occ, near, res, (float(lo[0]), float(lo[1])), params, row0_is_top=False)
    try:
        found = match_bnb(smap, b, params)
    except (TooFewPoints, ValueError):
        return None
    if found.poses_xyyaw.shape[0] == 0 or float(found.scores[0]) < min_score:
        return None
    x, y, yaw = (float(v) for v in found.poses_xyyaw[0])
    return np.array([x, y, float(wrap_angle(yaw))])


def relative_motion(T_a: ArrayLike, T_b: ArrayLike) -> NDArray[np.float64]:
    """``T_a^-1 * T_b`` ``(..., 3)``: the motion from pose ``a`` to pose ``b`` in ``a``'s frame."""
    return np.asarray(se2_compose(se2_inverse(np.asarray(T_a, dtype=np.float64)), T_b))


MOTIONS = ("auto", "odom", "scan")
"""``--motion``: odometry, scan-to-scan matching, or odometry where the recording has it."""


@dataclass(frozen=True, eq=False)
class TrackRun:
    """The tracker over a recording, one entry per scan (``N`` scans, in time order).

    Attributes:
        states: ``N`` states (:data:`STATES`).
        poses: ``(N, 3)`` the best track's base pose (NaN: no track).
        track_score: ``(N,)`` the best track's evidence, standard errors.
        fixed_now: ``(N,)`` the scans where the state turned ``fixed``.
        motion: ``(N, 3)`` the base's motion since the previous scan (NaN: unknown).
        motion_source: ``"odom"`` or ``"scan"``.
    """

    states: tuple[str, ...]
    poses: NDArray[np.float64]
    track_score: NDArray[np.float64]
    fixed_now: NDArray[np.bool_]
    motion: NDArray[np.float64]
    motion_source: str

    def first_fix(self, stamps_ns: ArrayLike) -> dict[str, float | int | None]:
        """Time to the first ``fixed`` state: scans, seconds and metres driven (by the motion,
        unknown steps not counted) from the first scan; ``None`` values when never fixed."""
        t = np.asarray(stamps_ns, dtype=np.int64)
        idx = np.flatnonzero(self.fixed_now)
        if idx.size == 0:
            return {"scan": None, "scans": None, "seconds": None, "metres": None}
        k = int(idx[0])
        step = np.hypot(self.motion[1 : k + 1, 0], self.motion[1 : k + 1, 1])
        return {
            "scan": k,
            "scans": k + 1,
            "seconds": float((t[k] - t[0]) / 1e9),
            "metres": float(np.nansum(step)),
        }


def odometry_motion(T_odom_base: ArrayLike) -> NDArray[np.float64]:
    """``(N, 3)`` motions ``T_prev_now`` from odometry poses ``(N, 3)`` at the scans (row 0 and
    rows next to a NaN pose: NaN)."""
    p = np.asarray(T_odom_base, dtype=np.float64).reshape(-1, 3)
    out = np.full_like(p, np.nan)
    if p.shape[0] > 1:
        ok = np.all(np.isfinite(p[:-1]), axis=1) & np.all(np.isfinite(p[1:]), axis=1)
        if ok.any():
            out[1:][ok] = relative_motion(p[:-1][ok], p[1:][ok])
    return out


def scan_motions(loc: MapLocalizer, ranges_m: ArrayLike) -> NDArray[np.float64]:
    """``(N, 3)`` the base's motion ``T_prev_now`` before each of the scans ``(N, B)`` (time
    order) by :func:`scan_motion`, seen from the base; row 0 and failed matches NaN."""
    r = np.asarray(ranges_m, dtype=np.float64)
    T_bl = loc.scanner.T_base_laser.as_array()
    out = np.full((r.shape[0], 3), np.nan)
    prev: NDArray[np.float64] | None = None
    for i in range(r.shape[0]):
        pts = loc.endpoints(r[i])
        if prev is not None:
            u_laser = scan_motion(prev, pts)
            if u_laser is not None:  # the laser's motion, seen from the base
                out[i] = se2_compose(se2_compose(T_bl, u_laser), se2_inverse(T_bl))
        prev = pts
    return out


def track_scans(
    loc: MapLocalizer,
    ranges_m: ArrayLike,
    *,
    odometry: ArrayLike | None = None,
    motion: ArrayLike | None = None,
    options: TrackerOptions | None = None,
    progress: object | None = None,
    beam_dt_s: ArrayLike | None = None,
    stamps_ns: ArrayLike | None = None,
) -> TrackRun:
    """Run the :class:`Tracker` over scans ``(N, B)`` in time order from a cold start.

    ``odometry``: ``(N, 3)`` ``T_odom_base`` at the scans (NaN where unknown); else
    ``motion``: ``(N, 3)`` scan-to-scan motions already computed (:func:`scan_motions`);
    else they are computed here. ``progress``: a tqdm bar (updated once per scan) or ``None``.
    ``beam_dt_s`` (``(N,)`` or one number: each scan's ``time_increment``) and ``stamps_ns``
    ``(N,)``: each scan is de-skewed (:func:`~mapkit.localize.scan_deskew.deskew_ranges`) by the
    motion before it taken as the velocity during it (what a robot knows live; no motion: as
    it is).
    """
    r = np.asarray(ranges_m, dtype=np.float64)
    n = int(r.shape[0])
    tr = Tracker(loc, options or TrackerOptions())
    states: list[str] = []
    poses = np.full((n, 3), np.nan)
    score = np.full(n, np.nan)
    fixed_now = np.zeros(n, dtype=bool)
    if odometry is not None:
        u_all, source = odometry_motion(odometry), "odom"
    else:
        u_all = scan_motions(loc, r) if motion is None else np.asarray(motion, dtype=np.float64).reshape(n, 3)
        source = "scan"
    beam_dt = np.zeros(n) if beam_dt_s is None else np.asarray(beam_dt_s, dtype=np.float64)
    beam_dt = np.broadcast_to(beam_dt, (n,))
    if np.any(beam_dt != 0) and stamps_ns is None:
        raise UsageError("track_scans: de-skewing by time_increment needs the scans' stamps")
    t_s = np.zeros(n) if stamps_ns is None else np.asarray(stamps_ns, dtype=np.int64).reshape(n) / 1e9
    T_bl = loc.scanner.T_base_laser.as_array()
    angles = np.asarray(loc.scanner.angles_rad, dtype=np.float64)
    for i in range(n):
        u = u_all[i] if i > 0 and np.all(np.isfinite(u_all[i])) else None
        ri = r[i]
        if u is not None and beam_dt[i] != 0:  # the laser's motion during this scan, as before it
            u_laser = se2_compose(se2_compose(se2_inverse(T_bl), u), T_bl)
            ri = deskew_ranges(ri, angles, float(beam_dt[i]), u_laser, float(t_s[i] - t_s[i - 1]))
        st = tr.step(ri, u, from_scans=source == "scan")
        states.append(st.state)
        poses[i], score[i], fixed_now[i] = st.pose, st.evidence, st.fixed_now
        if progress is not None:
            progress.update(1)  # type: ignore[attr-defined]
    return TrackRun(tuple(states), poses, score, fixed_now, u_all, source)
