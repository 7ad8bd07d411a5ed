"""The decision: distinct places, the best and its runner-up, ``ambiguous`` and ``confident``.

After refinement and scoring every candidate pose of a scan has a score in ``[0, 1]`` (the
share of beams the map explains, :mod:`mapkit.localize.score`). This stage

1. keeps **distinct places** only: candidates are taken best first and one is dropped when
   an already kept one lies within ``nms_radius_m`` *and* ``nms_yaw_rad`` of it (refinement
   often pulls several candidates into the same optimum);
2. calls the scan **not localized** when it has too few returns to say anything
   (``min_returns``) or when even the best place explains too little of it
   (``min_score``), with the reason in words, never a made-up pose;
3. flags it **ambiguous** when the runner-up, at another place, explains the scan nearly as
   well as the best (score gap below ``ambiguity_gap``): the classic case is two identical
   rooms;
4. flags it **confident** when the best is good enough and far enough ahead of the runner-up
   to be trusted: ``score >= confident_score``, ``score - runner_up >= confident_gap`` and
   ``lead_z >= confident_lead_z``. The **lead** (:func:`lead_z`) compares the two places beam
   by beam: the mean of ``resp_best - resp_runner_up`` over the scan's beams in units of its
   standard error. A runner-up that explains the scan almost as well, beam for beam (a
   look-alike: the same corridor a door further on), has a small lead even where the two
   scores differ by a few points, because the difference rests on a handful of beams;
   clutter that both places fail to explain (people, open doors) lowers both scores alike
   and cancels in the paired difference, which is why the lead transfers from synthetic
   scans to real ones where the raw gap does not (measured: ``docs/localization.md``).

The ``confident_*`` thresholds come from a calibration on synthetic scans of the map
itself (:mod:`mapkit.localize.calibrate`): at deployment there is no ground truth to tune
them on, but the map is known, and the thresholds that reach the wanted precision on scans
simulated in it (with noise and unmapped obstacles) transfer to real scans of the same
place. :class:`DecisionRule` holds the defaults, used until a calibration replaces them.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from mapkit.errors import UsageError
from mapkit.geometry import wrap_angle

__all__ = ["Decision", "DecisionRule", "decide", "distinct", "lead_z", "reason_kind", "same_place"]


@dataclass(frozen=True)
class DecisionRule:
    """Thresholds of the decision (see the module docstring); scores are shares of beams."""

    nms_radius_m: float = 0.5
    nms_yaw_rad: float = math.radians(20.0)
    min_returns: int = 20
    min_score: float = 0.25
    ambiguity_gap: float = 0.03
    confident_score: float = 0.5
    confident_gap: float = 0.05
    confident_lead_z: float = 0.0
    """Smallest :func:`lead_z` of a confident fix (0: the lead is not looked at)."""
    calibrated: bool = False
    """True once :mod:`mapkit.localize.calibrate` has set the ``confident_*`` thresholds."""

    def __post_init__(self) -> None:
        for name in ("nms_radius_m", "nms_yaw_rad"):
            if not (math.isfinite(getattr(self, name)) and getattr(self, name) >= 0):
                raise UsageError(f"decision rule: {name} must be >= 0")
        n = self.min_returns
        if isinstance(n, bool) or not isinstance(n, int) or n < 1:
            raise UsageError(f"decision rule: min_returns must be an integer >= 1, got {self.min_returns!r}")
        for name in ("min_score", "ambiguity_gap", "confident_score", "confident_gap"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and 0.0 <= v <= 1.0):
                raise UsageError(f"decision rule: {name} must lie in [0, 1], got {v!r}")
        z = self.confident_lead_z
        if not (isinstance(z, int | float) and math.isfinite(z) and z >= 0.0):
            raise UsageError(f"decision rule: confident_lead_z must be a finite number >= 0, got {z!r}")

    def with_confidence(self, score: float, gap: float, lead_z: float = 0.0) -> DecisionRule:
        return replace(
            self,
            confident_score=float(score),
            confident_gap=float(gap),
            confident_lead_z=float(lead_z),
            calibrated=True,
        )

    def confidence_text(self) -> str:
        """The confident rule in words: ``"score >= 0.350, lead >= 2.48 standard errors"``
        (and the score gap, where it is set)."""
        parts = [f"score >= {self.confident_score:.3f}"]
        if self.confident_gap > 0:
            parts.append(f"gap over the runner-up >= {self.confident_gap:.3f}")
        if self.confident_lead_z > 0:
            parts.append(f"lead over the runner-up >= {self.confident_lead_z:.2f} standard errors")
        return ", ".join(parts)

    def as_dict(self) -> dict[str, Any]:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> DecisionRule:
        known = set(cls.__dataclass_fields__)
        unknown = set(data) - known
        if unknown:
            raise UsageError(f"decision rule: unknown keys {sorted(unknown)}")
        return cls(**data)


@dataclass(frozen=True)
class Decision:
    """What the decision says about one scan.

    Attributes:
        order: indices of the kept (distinct) candidates, best first.
        localized: whether the scan gets a pose.
        reason: why not (``""`` when localized).
        ambiguous: the runner-up explains the scan nearly as well, at another place.
        confident: the best can be trusted (calibrated rule).
    """

    order: NDArray[np.intp]
    localized: bool
    reason: str
    ambiguous: bool
    confident: bool


def same_place(poses: ArrayLike, pose: ArrayLike, rule: DecisionRule) -> NDArray[np.bool_]:
    """``(K,)`` whether each of ``poses`` ``(K, 3)`` lies within ``nms_radius_m`` *and*
    ``nms_yaw_rad`` of ``pose`` ``(3,)``: one place to :func:`distinct` and the tracker."""
    p = np.asarray(poses, dtype=np.float64).reshape(-1, 3)
    q = np.asarray(pose, dtype=np.float64).reshape(3)
    d = np.hypot(p[:, 0] - q[0], p[:, 1] - q[1])
    dyaw = np.abs(wrap_angle(p[:, 2] - q[2]))
    return np.asarray((d <= rule.nms_radius_m) & (dyaw <= rule.nms_yaw_rad))


def distinct(poses: NDArray[np.float64], scores: NDArray[np.float64], rule: DecisionRule) -> NDArray[np.intp]:
    """Non-maximum suppression in x, y and yaw: indices of distinct candidates, best first.

    Args:
        poses: ``(K, 3)`` candidate poses ``[x_m, y_m, yaw_rad]`` (NaN rows are dropped).
        scores: ``(K,)`` their scores (NaN dropped).
        rule: ``nms_radius_m`` and ``nms_yaw_rad``.
    """
    ok = np.all(np.isfinite(poses), axis=1) & np.isfinite(scores)
    idx = np.flatnonzero(ok)
    # best first; ties broken by index, so the answer is deterministic
    idx = idx[np.lexsort((idx, -scores[idx]))]
    kept: list[int] = []
    for i in idx:
        if kept and same_place(poses[kept], poses[i], rule).any():
            continue
        kept.append(int(i))
    return np.asarray(kept, dtype=np.intp)


def lead_z(resp_best: ArrayLike, resp_runner_up: ArrayLike) -> float:
    """How far the best place leads the runner-up, beam by beam, in standard errors.

    Args:
        resp_best, resp_runner_up: ``(B,)`` how well each beam is explained at the two poses
            (:meth:`mapkit.localize.score.ScanScorer.responsibilities`, in ``[0, 1]``).

    Returns:
        ``mean(d) / (std(d) / sqrt(B))`` of ``d = resp_best - resp_runner_up`` (``std`` with
        ``B - 1`` degrees of freedom); ``inf`` where every beam leads by the same positive
        amount, ``0`` where none leads at all, ``-inf`` for the opposite.
    """
    d = np.asarray(resp_best, dtype=np.float64) - np.asarray(resp_runner_up, dtype=np.float64)
    d = d[np.isfinite(d)]
    if d.size < 2:
        return math.nan
    mean = float(d.mean())
    se = float(d.std(ddof=1)) / math.sqrt(d.size)
    if se <= 1e-12 * max(1.0, abs(mean)):
        return math.inf if mean > 0 else (-math.inf if mean < 0 else 0.0)
    return mean / se


def decide(
    poses: NDArray[np.float64],
    scores: NDArray[np.float64],
    n_returns: int,
    rule: DecisionRule,
    lead: float = math.inf,
) -> Decision:
    """The decision for one scan from its refined, scored candidates (see the module docstring).

    Args:
        poses: ``(K, 3)`` refined candidate poses.
        scores: ``(K,)`` their scores in ``[0, 1]``.
        n_returns: beams of the scan with a usable return.
        rule: the thresholds.
        lead: :func:`lead_z` of the best over the runner-up (``inf``: no runner-up, or not
            computed; NaN counts as no lead).
    """
    empty = np.zeros(0, dtype=np.intp)
    if n_returns < rule.min_returns:
        return Decision(empty, False, f"too few returns ({n_returns} < {rule.min_returns})", False, False)
    order = distinct(poses, scores, rule)
    if order.size == 0:
        return Decision(empty, False, "no candidate pose in the free space", False, False)
    best = float(scores[order[0]])
    if best < rule.min_score:
        return Decision(
            order, False, f"nothing matches: the best pose explains {best:.0%} of the beams", False, False
        )
    runner = float(scores[order[1]]) if order.size > 1 else 0.0
    gap = best - runner
    ambiguous = order.size > 1 and gap < rule.ambiguity_gap
    leads = bool(lead >= rule.confident_lead_z) if rule.confident_lead_z > 0 else True
    confident = (not ambiguous) and best >= rule.confident_score and gap >= rule.confident_gap and leads
    return Decision(order, True, "", bool(ambiguous), bool(confident))


def reason_kind(reason: str) -> str:
    """The kind of a not-localized reason, its figures left out, for counting:
    ``"too few returns (12 < 20)"`` -> ``"too few returns"``,
    ``"nothing matches: the best pose explains 20% of the beams"`` -> ``"nothing matches"``
    (``""`` stays ``""``)."""
    return re.split(r" \(|:", reason, maxsplit=1)[0].strip()
