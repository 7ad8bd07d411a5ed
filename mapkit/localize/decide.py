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
   to be trusted: ``score >= confident_score`` and ``score - runner_up >= confident_gap``.

The two ``confident_*`` thresholds come from a calibration on synthetic scans of the map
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
from numpy.typing import NDArray

from mapkit.errors import UsageError
from mapkit.geometry import wrap_angle

__all__ = ["Decision", "DecisionRule", "decide", "distinct", "reason_kind"]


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

    def with_confidence(self, score: float, gap: float) -> DecisionRule:
        return replace(self, confident_score=float(score), confident_gap=float(gap), calibrated=True)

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
        if kept:
            k = np.asarray(kept)
            d = np.hypot(poses[k, 0] - poses[i, 0], poses[k, 1] - poses[i, 1])
            dyaw = np.abs(wrap_angle(poses[k, 2] - poses[i, 2]))
            if np.any((d <= rule.nms_radius_m) & (dyaw <= rule.nms_yaw_rad)):
                continue
        kept.append(int(i))
    return np.asarray(kept, dtype=np.intp)


def decide(
    poses: NDArray[np.float64], scores: NDArray[np.float64], n_returns: int, rule: DecisionRule
) -> Decision:
    """The decision for one scan from its refined, scored candidates (see the module docstring).

    Args:
        poses: ``(K, 3)`` refined candidate poses.
        scores: ``(K,)`` their scores in ``[0, 1]``.
        n_returns: beams of the scan with a usable return.
        rule: the thresholds.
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
    confident = (not ambiguous) and best >= rule.confident_score and gap >= rule.confident_gap
    return Decision(order, True, "", bool(ambiguous), bool(confident))


def reason_kind(reason: str) -> str:
    """The kind of a not-localized reason, its figures left out, for counting:
    ``"too few returns (12 < 20)"`` -> ``"too few returns"``,
    ``"nothing matches: the best pose explains 20% of the beams"`` -> ``"nothing matches"``
    (``""`` stays ``""``)."""
    return re.split(r" \(|:", reason, maxsplit=1)[0].strip()
