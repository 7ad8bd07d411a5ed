"""Summary numbers of an evaluation: position and heading errors, success rates, counts, latency.

Everything here is numpy on per-scan arrays; no plotting, no bags, no torch.

The input is one :class:`ScanResults` (what localizing a recording produced, scan by scan);
:func:`summarize` turns it into an :class:`EvaluationSummary`, a tree of frozen dataclasses
whose ``to_dict()`` is the metrics part of ``summary.json``.

Definitions
-----------
* A scan is **read** when it is in the input; **skipped** when it has a skip reason (no
  ground truth: it is not evaluated at all); **evaluated** otherwise. An evaluated scan is
  **localized** when it has an estimate, and **not localized** when the localizer gave it
  no pose (its reason, e.g. ``"too few returns (12 < 20)"``, is in
  :attr:`LocalizerDecisions.reasons`); both kinds of reasons are counted.
* Position error: Euclidean distance in the map frame between estimated and ground-truth
  ``(x, y)``, in metres. Statistics (:class:`ErrorStats`) are over the localized scans.
* Heading error: ``wrap(est_yaw - gt_yaw)`` in degrees, in ``[-180, 180)``; its statistics
  are over the absolute value. Only when the model estimates heading (heading mode other
  than ``"gt"``); with ``"gt"`` the heading came from ground truth and there is nothing to
  measure.
* Success rate within a threshold: the fraction of **evaluated** scans that are localized
  with an error of at most the threshold (``error <= threshold``): a scan not localized is
  a miss in every success rate. The pose success (:data:`POSE_SUCCESS`) asks for both
  ``<= 0.25 m`` and ``<= 5°`` (position alone when the heading is not estimated).
* Mean error vector: the mean of ``est - gt`` in ``x`` and ``y`` (map frame, cm) over the
  localized scans within 0.25 m: a constant offset between the map and the ground truth
  (a map rasterised half a cell of 5 cm off shows up as about 2.5 cm).
* Confidence (localizers that decide, such as the correlative one): **coverage** is the
  share of evaluated scans flagged ``confident``, **precision** the share of those that are
  a pose success; ``ambiguous`` scans are counted. The **precision-versus-coverage curve**
  (:func:`precision_coverage_curve`) is what flagging every localized scan whose best score
  is at least a threshold would give, as the threshold moves from the highest score down.
* Latency: per-scan inference time over the scans that have an estimate; scans per second
  is that number of scans over the total inference time.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from mapkit.errors import MapkitError
from mapkit.geometry import wrap_angle
from mapkit.localize.decide import reason_kind
from mapkit.localize.interface import Hypotheses

__all__ = [
    "HEADING_FROM_GT",
    "HEADING_SUCCESS_DEG",
    "POSE_SUCCESS",
    "POSITION_SUCCESS_M",
    "CalibrationFigures",
    "ConfidenceStats",
    "CovarianceStats",
    "ErrorStats",
    "ErrorVector",
    "EvaluationSummary",
    "LatencyStats",
    "LocalizerDecisions",
    "NoLocalizedScansError",
    "PoseSuccess",
    "PrecisionCoverage",
    "ScanCounts",
    "ScanResults",
    "SuccessRate",
    "chi2_cdf",
    "heading_errors_deg",
    "latency_stats",
    "mean_error_vector",
    "nees_by_dof",
    "pose_errors",
    "pose_success_mask",
    "position_errors_m",
    "precision_coverage_curve",
    "right_fix_errors",
    "success_rates",
    "summarize",
]

#: Success thresholds for the position error (metres).
POSITION_SUCCESS_M: tuple[float, ...] = (0.1, 0.25, 0.5, 1.0)
#: Success threshold for the heading error (degrees).
HEADING_SUCCESS_DEG: tuple[float, ...] = (5.0,)
#: A pose success: position within this many metres **and** heading within this many degrees.
POSE_SUCCESS: tuple[float, float] = (0.25, 5.0)
#: The heading mode in which the heading was taken from ground truth (not estimated).
HEADING_FROM_GT = "gt"

FloatArray = NDArray[np.float64]


class NoLocalizedScansError(MapkitError):
    """Nothing to measure: no scan was read, or every scan was skipped."""


# --------------------------------------------------------------------------- per-scan errors


def position_errors_m(gt_poses: ArrayLike, est_poses: ArrayLike) -> FloatArray:
    """``(N,)`` Euclidean position errors (m) between ``(N, 2+)`` ground truth and estimates.

    Only columns 0 and 1 (``x_m``, ``y_m``) are used; NaN where either side is NaN.
    """
    gt = np.asarray(gt_poses, dtype=np.float64)
    est = np.asarray(est_poses, dtype=np.float64)
    if gt.shape != est.shape or gt.ndim != 2 or gt.shape[1] < 2:
        raise ValueError(f"gt_poses {gt.shape} and est_poses {est.shape} must both be (N, 2) or (N, 3)")
    return np.asarray(np.hypot(est[:, 0] - gt[:, 0], est[:, 1] - gt[:, 1]), dtype=np.float64)


def heading_errors_deg(gt_yaw_rad: ArrayLike, est_yaw_rad: ArrayLike) -> FloatArray:
    """``(N,)`` signed heading errors ``est - gt`` in degrees, wrapped to ``[-180, 180)``; NaN stays NaN."""
    gt = np.asarray(gt_yaw_rad, dtype=np.float64)
    est = np.asarray(est_yaw_rad, dtype=np.float64)
    if gt.shape != est.shape:
        raise ValueError(f"gt_yaw_rad {gt.shape} and est_yaw_rad {est.shape} differ in shape")
    return np.degrees(wrap_angle(est - gt))


# --------------------------------------------------------------------------- statistics


@dataclass(frozen=True)
class ErrorStats:
    """Statistics of a set of non-negative errors (one unit, named by the field holding it)."""

    mean: float
    median: float
    rmse: float
    p90: float
    p99: float
    max: float
    count: int

    @classmethod
    def from_errors(cls, errors: ArrayLike) -> ErrorStats:
        """Statistics of ``(K,)`` errors (absolute values are taken); all must be finite, ``K >= 1``."""
        e = np.abs(np.asarray(errors, dtype=np.float64).reshape(-1))
        if e.size == 0:
            raise ValueError("no errors to summarize: the array is empty")
        if not np.isfinite(e).all():
            raise ValueError("errors must be finite (drop the scans without an error first)")
        p90, p99 = np.percentile(e, [90.0, 99.0])
        return cls(
            mean=float(e.mean()),
            median=float(np.median(e)),
            rmse=float(np.sqrt(np.mean(e * e))),
            p90=float(p90),
            p99=float(p99),
            max=float(e.max()),
            count=int(e.size),
        )

    def to_dict(self) -> dict[str, float]:
        return {
            "mean": self.mean,
            "median": self.median,
            "rmse": self.rmse,
            "p90": self.p90,
            "p99": self.p99,
            "max": self.max,
        }


@dataclass(frozen=True)
class SuccessRate:
    """Fraction of ``total`` localized scans with error ``<= threshold`` (in ``unit``)."""

    threshold: float
    unit: str  # "m" or "deg"
    count: int
    total: int

    @property
    def rate(self) -> float:
        return self.count / self.total if self.total else math.nan

    @property
    def key(self) -> str:
        """JSON key, e.g. ``within_0.25_m``, ``within_5_deg``."""
        return f"within_{self.threshold:g}_{self.unit}"

    @property
    def label(self) -> str:
        """Human label, e.g. ``≤ 0.25 m``."""
        unit = "°" if self.unit == "deg" else f" {self.unit}"
        return f"≤ {self.threshold:g}{unit}"


def success_rates(
    errors: ArrayLike, thresholds: Sequence[float], unit: str, *, total: int | None = None
) -> tuple[SuccessRate, ...]:
    """One :class:`SuccessRate` per threshold for the finite ``(K,)`` errors (absolute values).

    ``total`` (default ``K``) is the number of scans the rates are over; scans beyond the
    ``K`` with an error (not localized) count as misses. It must be at least ``K``.
    """
    e = np.abs(np.asarray(errors, dtype=np.float64).reshape(-1))
    if not np.isfinite(e).all():
        raise ValueError("errors must be finite (drop the scans without an error first)")
    n = int(e.size) if total is None else int(total)
    if n < e.size:
        raise ValueError(f"total ({n}) must be at least the number of errors ({e.size})")
    t = np.asarray(thresholds, dtype=np.float64)
    counts = (e[None, :] <= t[:, None]).sum(axis=1)
    return tuple(
        SuccessRate(threshold=float(th), unit=unit, count=int(c), total=n)
        for th, c in zip(t, counts, strict=True)
    )


@dataclass(frozen=True)
class PoseSuccess:
    """Fraction of ``total`` evaluated scans within ``threshold_m`` **and** ``threshold_deg``."""

    threshold_m: float
    threshold_deg: float
    count: int
    total: int

    @property
    def rate(self) -> float:
        return self.count / self.total if self.total else math.nan

    @property
    def key(self) -> str:
        """JSON key, e.g. ``within_0.25_m_and_5_deg``."""
        return f"within_{self.threshold_m:g}_m_and_{self.threshold_deg:g}_deg"

    @property
    def label(self) -> str:
        """Human label, e.g. ``≤ 0.25 m and 5°``."""
        return f"≤ {self.threshold_m:g} m and {self.threshold_deg:g}°"


def pose_success_mask(
    error_m: ArrayLike,
    heading_error_deg: ArrayLike | None,
    *,
    within_m: float = POSE_SUCCESS[0],
    within_deg: float = POSE_SUCCESS[1],
) -> NDArray[np.bool_]:
    """``(N,)`` True where the position error is ``<= within_m`` and (when ``heading_error_deg``
    is given) the absolute heading error ``<= within_deg``; NaN (not localized) is False."""
    e = np.asarray(error_m, dtype=np.float64).reshape(-1)
    with np.errstate(invalid="ignore"):
        ok = np.isfinite(e) & (np.abs(e) <= within_m)
        if heading_error_deg is not None:
            h = np.asarray(heading_error_deg, dtype=np.float64).reshape(-1)
            if h.shape != e.shape:
                raise ValueError(f"heading_error_deg {h.shape} and error_m {e.shape} differ in shape")
            ok &= np.isfinite(h) & (np.abs(h) <= within_deg)
    return np.asarray(ok)


@dataclass(frozen=True)
class ErrorVector:
    """Mean of ``est - gt`` (map frame, cm) over the ``scans`` localized scans within ``within_m``."""

    x_cm: float
    y_cm: float
    scans: int
    within_m: float

    def to_dict(self) -> dict[str, Any]:
        return {"x": self.x_cm, "y": self.y_cm, "scans": self.scans, "within_m": self.within_m}


def mean_error_vector(
    gt_poses: ArrayLike, est_poses: ArrayLike, *, within_m: float = POSE_SUCCESS[0]
) -> ErrorVector:
    """The mean error vector of ``(N, 2+)`` estimates against ground truth, over the rows whose
    position error is finite and at most ``within_m`` (NaN components when there is none)."""
    gt = np.asarray(gt_poses, dtype=np.float64)
    est = np.asarray(est_poses, dtype=np.float64)
    err = position_errors_m(gt, est)
    with np.errstate(invalid="ignore"):
        sel = np.isfinite(err) & (err <= within_m)
    if not sel.any():
        return ErrorVector(math.nan, math.nan, 0, within_m)
    d = (est[sel, :2] - gt[sel, :2]).mean(axis=0) * 100.0
    return ErrorVector(float(d[0]), float(d[1]), int(sel.sum()), within_m)


@dataclass(frozen=True, eq=False)
class PrecisionCoverage:
    """The precision-versus-coverage curve of a score threshold (:func:`precision_coverage_curve`).

    ``threshold``, ``coverage`` and ``precision`` are ``(T,)``: flagging every localized scan
    whose score is ``>= threshold[t]`` flags ``coverage[t]`` of the evaluated scans, of which
    ``precision[t]`` are a pose success. Thresholds go down, so coverage goes up.
    """

    threshold: FloatArray
    coverage: FloatArray
    precision: FloatArray

    def best_coverage(self, min_precision: float) -> float:
        """The largest coverage whose precision is at least ``min_precision`` (0 when none)."""
        ok = self.precision >= min_precision
        return float(self.coverage[ok].max()) if ok.any() else 0.0


def precision_coverage_curve(scores: ArrayLike, correct: ArrayLike, total: int) -> PrecisionCoverage:
    """The curve of :class:`PrecisionCoverage` from ``(N,)`` best scores (NaN: not localized) and
    ``(N,)`` pose successes, over ``total`` evaluated scans (the coverage's denominator).

    One point per distinct finite score, highest first (scans with equal scores are flagged
    together); empty arrays when no score is finite.
    """
    s = np.asarray(scores, dtype=np.float64).reshape(-1)
    c = np.asarray(correct, dtype=bool).reshape(-1)
    if s.shape != c.shape:
        raise ValueError(f"scores {s.shape} and correct {c.shape} differ in shape")
    if total < 1:
        raise ValueError(f"total must be >= 1, got {total}")
    ok = np.isfinite(s)
    s, c = s[ok], c[ok]
    if s.size == 0:
        empty = np.zeros(0)
        return PrecisionCoverage(empty, empty.copy(), empty.copy())
    order = np.argsort(-s, kind="stable")
    s, c = s[order], c[order]
    flagged = np.arange(1, s.size + 1, dtype=np.float64)
    good = np.cumsum(c, dtype=np.float64)
    last = np.r_[s[1:] != s[:-1], True]  # the last of each run of equal scores
    return PrecisionCoverage(
        threshold=_frozen(s[last]),
        coverage=_frozen(flagged[last] / total),
        precision=_frozen(good[last] / flagged[last]),
    )


@dataclass(frozen=True)
class LatencyStats:
    """Inference time per scan and throughput.

    ``median_ms`` and ``p99_ms`` are ``None`` when only a total time was measured
    (``per_scan_measured`` false); ``mean_ms`` is always there.
    """

    scans: int
    total_s: float
    mean_ms: float
    median_ms: float | None
    p99_ms: float | None
    scans_per_s: float
    per_scan_measured: bool

    def to_dict(self) -> dict[str, Any]:
        return {
            "scans": self.scans,
            "total_s": self.total_s,
            "mean_ms": self.mean_ms,
            "median_ms": self.median_ms,
            "p99_ms": self.p99_ms,
            "scans_per_s": self.scans_per_s,
            "per_scan_measured": self.per_scan_measured,
        }


def latency_stats(
    latency_s: ArrayLike | None = None,
    *,
    total_s: float | None = None,
    scans: int | None = None,
) -> LatencyStats | None:
    """Latency from per-scan times ``(N,)`` in seconds (NaN = not run) and/or a total time.

    With ``latency_s``, median and p99 come from its finite entries; ``scans`` defaults to
    their number. With ``total_s`` (seconds over ``scans`` scans), throughput is
    ``scans / total_s``; without it, ``scans / sum(latency_s)``. Returns ``None`` when
    neither is given or nothing was inferred.
    """
    per: FloatArray | None = None
    if latency_s is not None:
        a = np.asarray(latency_s, dtype=np.float64).reshape(-1)
        per = a[np.isfinite(a)]
        if (per < 0).any():
            raise ValueError("latency_s must not be negative")
        if scans is None:
            scans = int(per.size)
    if total_s is not None and not (math.isfinite(total_s) and total_s >= 0):
        raise ValueError(f"total_s must be a non-negative number, got {total_s}")
    if per is None and total_s is None:
        return None
    n = int(scans or 0)
    if n <= 0:
        return None
    total = float(total_s) if total_s is not None else float(per.sum()) if per is not None else 0.0
    median_ms: float | None = None
    p99_ms: float | None = None
    mean_ms = total / n * 1e3
    measured = False
    if per is not None and per.size > 0:
        measured = True
        median_ms = float(np.median(per)) * 1e3
        p99_ms = float(np.percentile(per, 99.0)) * 1e3
        if total_s is None:
            mean_ms = float(per.mean()) * 1e3
    return LatencyStats(
        scans=n,
        total_s=total,
        mean_ms=mean_ms,
        median_ms=median_ms,
        p99_ms=p99_ms,
        scans_per_s=n / total if total > 0 else math.inf,
        per_scan_measured=measured,
    )


# --------------------------------------------------------------------------- inputs


def _frozen(a: NDArray[Any]) -> NDArray[Any]:
    a = np.array(a, copy=True)
    a.setflags(write=False)
    return a


@dataclass(frozen=True)
class CalibrationFigures:
    """What the localizer's ``confident`` rule achieved on the synthetic scans it was calibrated
    on (:class:`mapkit.localize.calibrate.Calibration`), and the rule's thresholds."""

    n_scans: int
    correct: float
    coverage: float
    precision: float
    reached: bool
    target_precision: float
    confident_score: float
    confident_gap: float
    source: str  # "calibrated now" or the calibration file it was loaded from
    confident_lead_z: float = 0.0

    @classmethod
    def from_calibration(cls, cal: Any, source: str) -> CalibrationFigures:
        """From a :class:`~mapkit.localize.calibrate.Calibration`."""
        return cls(
            n_scans=int(cal.n_scans),
            correct=float(cal.correct),
            coverage=float(cal.coverage),
            precision=float(cal.precision),
            reached=bool(cal.reached),
            target_precision=float(cal.target_precision),
            confident_score=float(cal.rule.confident_score),
            confident_gap=float(cal.rule.confident_gap),
            source=source,
            confident_lead_z=float(cal.rule.confident_lead_z),
        )

    def to_dict(self) -> dict[str, Any]:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}


@dataclass(frozen=True, eq=False)
class LocalizerDecisions:
    """What a deciding localizer (the correlative one) says about each of ``N`` scans, beyond the
    best pose (:class:`~mapkit.localize.interface.Hypotheses`); NaN / False / ``""`` for scans
    it did not run on (no ground truth).

    Attributes:
        score: ``(N,)`` score of the best pose in ``[0, 1]`` (NaN: no pose).
        runner_up_poses: ``(N, 3)`` ``[x_m, y_m, yaw_rad]`` of the runner-up (another place;
            NaN when there is none).
        runner_up_score: ``(N,)`` its score.
        runner_up_lead_z: ``(N,)`` the best's lead over it, beam by beam in standard errors
            (:func:`mapkit.localize.decide.lead_z`; NaN without a runner-up or not computed).
        covariance: ``(N, 3, 3)`` covariance of the best pose (m², rad²; NaN: no pose).
        confident: ``(N,)`` the localizer's calibrated rule trusts the best pose.
        ambiguous: ``(N,)`` the runner-up explains the scan nearly as well.
        reasons: ``N`` strings: why the localizer gave no pose (``""`` where it gave one or
            did not run).
        calibration: the calibration's own figures, when the rule was calibrated.
        gt_score: optional ``(N,)`` score of the *ground-truth* pose under the same beam model
            (NaN where there is none): a miss whose ground truth explains the scan clearly
            worse than the estimate points at the ground truth, not the localizer.
    """

    score: FloatArray
    runner_up_poses: FloatArray
    runner_up_score: FloatArray
    covariance: FloatArray
    confident: NDArray[np.bool_]
    ambiguous: NDArray[np.bool_]
    reasons: tuple[str, ...]
    calibration: CalibrationFigures | None = None
    gt_score: FloatArray | None = None
    runner_up_lead_z: FloatArray | None = None

    def __post_init__(self) -> None:
        score = np.asarray(self.score, dtype=np.float64).reshape(-1)
        n = score.shape[0]
        shapes = {
            "runner_up_poses": (n, 3),
            "runner_up_score": (n,),
            "covariance": (n, 3, 3),
            "confident": (n,),
            "ambiguous": (n,),
        }
        for name, shape in shapes.items():
            if np.shape(getattr(self, name)) != shape:
                raise ValueError(f"{name} must be {shape}, got {np.shape(getattr(self, name))}")
        reasons = tuple(str(r) for r in self.reasons)
        if len(reasons) != n:
            raise ValueError(f"reasons has {len(reasons)} entries for {n} scans")
        object.__setattr__(self, "score", _frozen(score))
        if self.gt_score is not None and np.shape(self.gt_score) != (n,):
            raise ValueError(f"gt_score must be {(n,)}, got {np.shape(self.gt_score)}")
        for name in ("runner_up_poses", "runner_up_score", "covariance"):
            object.__setattr__(self, name, _frozen(np.asarray(getattr(self, name), dtype=np.float64)))
        if self.gt_score is not None:
            object.__setattr__(self, "gt_score", _frozen(np.asarray(self.gt_score, dtype=np.float64)))
        lead = np.full(n, np.nan) if self.runner_up_lead_z is None else self.runner_up_lead_z
        if np.shape(lead) != (n,):
            raise ValueError(f"runner_up_lead_z must be {(n,)}, got {np.shape(lead)}")
        object.__setattr__(self, "runner_up_lead_z", _frozen(np.asarray(lead, dtype=np.float64)))
        for name in ("confident", "ambiguous"):
            object.__setattr__(self, name, _frozen(np.asarray(getattr(self, name), dtype=bool)))
        object.__setattr__(self, "reasons", reasons)

    @property
    def n_scans(self) -> int:
        return int(self.score.shape[0])

    @classmethod
    def from_hypotheses(
        cls,
        hyp: Hypotheses,
        rows: ArrayLike,
        n_scans: int,
        *,
        calibration: CalibrationFigures | None = None,
        gt_score: ArrayLike | None = None,
    ) -> LocalizerDecisions:
        """Scatter :class:`~mapkit.localize.interface.Hypotheses` of the scans ``rows`` (``(M,)``
        indices, one per hypothesis row) into ``n_scans`` rows; ``gt_score`` (``(M,)``, the
        ground-truth poses' scores) likewise."""
        idx = np.asarray(rows, dtype=np.intp).reshape(-1)
        if idx.shape[0] != hyp.n:
            raise ValueError(f"{idx.shape[0]} rows for {hyp.n} scans of hypotheses")
        n = int(n_scans)
        score = np.full(n, np.nan)
        runner = np.full((n, 3), np.nan)
        runner_score = np.full(n, np.nan)
        cov = np.full((n, 3, 3), np.nan)
        conf = np.zeros(n, dtype=bool)
        amb = np.zeros(n, dtype=bool)
        reasons = [""] * n
        score[idx] = hyp.scores[:, 0]
        runner[idx], runner_score[idx] = hyp.runner_up()
        lead = np.full(n, np.nan)
        if hyp.lead_z is not None:
            lead[idx] = hyp.lead_z
        if hyp.covariance is not None:
            cov[idx] = hyp.covariance
        if hyp.confident is not None:
            conf[idx] = hyp.confident
        if hyp.ambiguous is not None:
            amb[idx] = hyp.ambiguous
        for k, i in enumerate(idx.tolist()):
            reasons[i] = hyp.reason(k)
        gts = None
        if gt_score is not None:
            gts = np.full(n, np.nan)
            gts[idx] = np.asarray(gt_score, dtype=np.float64).reshape(-1)
        return cls(score, runner, runner_score, cov, conf, amb, tuple(reasons), calibration, gts, lead)


@dataclass(frozen=True, eq=False)
class ScanResults:
    """What localizing a recording produced, one entry per scan read (``N`` scans).

    Attributes:
        stamps_ns: ``(N,)`` int64 scan stamps (integer nanoseconds).
        gt_poses: ``(N, 3)`` float64 ``[x_m, y_m, yaw_rad]`` ground-truth pose of the scan
            in the map frame; NaN rows where there is no ground truth.
        est_poses: ``(N, 3)`` float64 estimated ``[x_m, y_m, yaw_rad]`` in the map frame;
            NaN rows where the scan was not localized, yaw NaN where heading is not estimated.
        skip_reasons: ``N`` strings; ``""`` for an evaluated scan (it has ground truth and
            went to the localizer), else why it was skipped (e.g. ``"no ground truth within
            0.05 s"``).
        heading_mode: ``"gt"`` when each scan's heading was taken from ground truth (then
            no heading error is measured), else the name of the mode in which the model
            estimated heading (e.g. ``"model"``).
        latency_s: optional ``(N,)`` float64 inference time per scan in seconds (NaN where
            the scan was not run through the model); for batched inference, batch time over
            batch size.
        total_inference_s: optional total inference time in seconds over the scans that have
            an estimate; gives the throughput when set.
        decisions: optional :class:`LocalizerDecisions` of a localizer that decides (scores,
            runner-up, covariance, ``confident``, ``ambiguous``, and why a scan got no pose);
            ``None`` for one that gives every scan a pose (the network).

    An evaluated scan that the localizer gave no pose (a reason in ``decisions``) is **not
    localized**: it has no error and counts as a miss in the success rates. A localized scan
    must have finite ground truth and estimated ``x, y`` (and yaw, when heading is
    estimated); :class:`ValueError` otherwise. The arrays are copied read-only.
    """

    stamps_ns: NDArray[np.int64]
    gt_poses: FloatArray
    est_poses: FloatArray
    skip_reasons: tuple[str, ...]
    heading_mode: str = HEADING_FROM_GT
    latency_s: FloatArray | None = None
    total_inference_s: float | None = None
    decisions: LocalizerDecisions | None = None
    _localized: NDArray[np.bool_] = field(init=False, repr=False)
    _evaluated: NDArray[np.bool_] = field(init=False, repr=False)

    def __post_init__(self) -> None:
        stamps = np.asarray(self.stamps_ns)
        if stamps.ndim != 1:
            raise ValueError(f"stamps_ns must be (N,), got shape {stamps.shape}")
        if stamps.size and not np.issubdtype(stamps.dtype, np.integer):
            raise ValueError(f"stamps_ns must be integer nanoseconds, got dtype {stamps.dtype}")
        n = stamps.shape[0]
        gt = np.asarray(self.gt_poses, dtype=np.float64)
        est = np.asarray(self.est_poses, dtype=np.float64)
        if n == 0:  # an empty recording: accept [] as well as (0, 3)
            gt, est = gt.reshape(0, 3), est.reshape(0, 3)
        for name, arr in (("gt_poses", gt), ("est_poses", est)):
            if arr.shape != (n, 3):
                raise ValueError(f"{name} must be (N, 3) = ({n}, 3) [x_m, y_m, yaw_rad], got {arr.shape}")
        reasons = tuple(str(r) for r in self.skip_reasons)
        if len(reasons) != n:
            raise ValueError(f"skip_reasons has {len(reasons)} entries for {n} scans")
        latency = None
        if self.latency_s is not None:
            latency = np.asarray(self.latency_s, dtype=np.float64)
            if latency.shape != (n,):
                raise ValueError(f"latency_s must be (N,) = ({n},), got {latency.shape}")
        evaluated = np.array([r == "" for r in reasons], dtype=bool).reshape(n)
        localized = evaluated.copy()
        if self.decisions is not None:
            if self.decisions.n_scans != n:
                raise ValueError(f"decisions are for {self.decisions.n_scans} scans, not {n}")
            localized &= np.array([r == "" for r in self.decisions.reasons], dtype=bool).reshape(n)
        bad_gt = evaluated & ~np.isfinite(gt[:, :2]).all(axis=1)
        bad_est = localized & ~np.isfinite(est[:, :2]).all(axis=1)
        for what, bad in (("ground truth x, y", bad_gt), ("an estimated x, y", bad_est)):
            if bad.any():
                i = int(np.flatnonzero(bad)[0])
                raise ValueError(
                    f"{int(bad.sum())} scans have no skip reason but lack {what} (first: index {i}); "
                    "give them a skip reason (or the localizer's reason for no pose)"
                )
        if self.heading_mode != HEADING_FROM_GT:
            bad = localized & ~(np.isfinite(gt[:, 2]) & np.isfinite(est[:, 2]))
            if bad.any():
                raise ValueError(
                    f"heading mode {self.heading_mode!r} says heading is estimated, but "
                    f"{int(bad.sum())} localized scans lack an estimated or ground-truth yaw "
                    f"(use heading mode {HEADING_FROM_GT!r} when the heading comes from ground truth)"
                )
        object.__setattr__(self, "stamps_ns", _frozen(stamps.astype(np.int64)))
        object.__setattr__(self, "gt_poses", _frozen(gt))
        object.__setattr__(self, "est_poses", _frozen(est))
        object.__setattr__(self, "skip_reasons", reasons)
        object.__setattr__(self, "latency_s", None if latency is None else _frozen(latency))
        object.__setattr__(self, "_localized", _frozen(localized))
        object.__setattr__(self, "_evaluated", _frozen(evaluated))

    # ---------------------------------------------------------------- derived per scan
    @property
    def n_scans(self) -> int:
        return int(self.stamps_ns.shape[0])

    @property
    def localized(self) -> NDArray[np.bool_]:
        """``(N,)`` True where the scan was localized (evaluated, and given a pose)."""
        return self._localized

    @property
    def evaluated(self) -> NDArray[np.bool_]:
        """``(N,)`` True where the scan was evaluated (empty skip reason: it has ground truth)."""
        return self._evaluated

    @property
    def not_localized(self) -> NDArray[np.bool_]:
        """``(N,)`` True where the scan was evaluated but the localizer gave it no pose."""
        return np.asarray(self._evaluated & ~self._localized)

    @property
    def not_localized_reasons(self) -> tuple[str, ...]:
        """``N`` strings: why an evaluated scan got no pose (``""`` elsewhere)."""
        if self.decisions is None:
            return ("",) * self.n_scans
        return tuple(r if e else "" for r, e in zip(self.decisions.reasons, self._evaluated, strict=True))

    @property
    def pose_success(self) -> NDArray[np.bool_]:
        """``(N,)`` localized within 0.25 m and 5° (:data:`POSE_SUCCESS`; position alone when the
        heading is not estimated)."""
        heading = self.heading_error_deg if self.heading_estimated else None
        return pose_success_mask(self.error_m, heading)

    @property
    def heading_estimated(self) -> bool:
        return self.heading_mode != HEADING_FROM_GT

    @property
    def error_m(self) -> FloatArray:
        """``(N,)`` position error in metres; NaN for skipped scans."""
        e = position_errors_m(self.gt_poses, self.est_poses)
        e[~self._localized] = np.nan
        return e

    @property
    def heading_error_deg(self) -> FloatArray:
        """``(N,)`` signed heading error in degrees in ``[-180, 180)``; NaN for skipped scans
        and everywhere when heading is not estimated."""
        if not self.heading_estimated:
            return np.full(self.n_scans, np.nan)
        e = heading_errors_deg(self.gt_poses[:, 2], self.est_poses[:, 2])
        e[~self._localized] = np.nan
        return e

    @property
    def has_estimate(self) -> NDArray[np.bool_]:
        """``(N,)`` True where an estimated ``x, y`` exists (the scans inference ran on)."""
        return np.asarray(np.isfinite(self.est_poses[:, :2]).all(axis=1))


# --------------------------------------------------------------------------- the summary


@dataclass(frozen=True)
class ScanCounts:
    """How many scans were read, evaluated, localized, not localized and skipped, and why."""

    read: int
    localized: int
    skipped: int
    skipped_reasons: tuple[tuple[str, int], ...]  # (reason, count), most frequent first
    not_localized: int = 0
    not_localized_reasons: tuple[tuple[str, int], ...] = ()  # (reason, count), most frequent first

    @property
    def evaluated(self) -> int:
        """Scans with ground truth, given to the localizer: localized + not localized."""
        return self.localized + self.not_localized

    def to_dict(self) -> dict[str, Any]:
        return {
            "read": self.read,
            "evaluated": self.evaluated,
            "localized": self.localized,
            "not_localized": self.not_localized,
            "not_localized_reasons": dict(self.not_localized_reasons),
            "skipped": self.skipped,
            "skipped_reasons": dict(self.skipped_reasons),
        }


#: A miss "points at the ground truth" when the ground-truth pose scores this much lower than
#: the estimate (scores in [0, 1], :class:`mapkit.localize.score.ScanScorer`).
GT_WORSE_BY = 0.1


@dataclass(frozen=True)
class ConfidenceStats:
    """How far a deciding localizer's flags can be trusted on this recording.

    ``coverage``: share of the ``evaluated`` scans flagged confident; ``precision``: share of
    the flagged that are a pose success (NaN when none is flagged); ``ambiguous``: scans
    flagged ambiguous. ``curve``: precision against coverage as a score threshold moves
    (:func:`precision_coverage_curve`); ``lead_curve``: the same as the threshold on the lead
    over the runner-up moves (:func:`mapkit.localize.decide.lead_z`), among the localized
    scans that are not ambiguous and reach the rule's score threshold (the curve the
    calibrated rule is one point of); ``calibration``: the rule's figures on its synthetic
    scans. ``precision_without_suspect_ground_truth``: the precision when confident misses
    whose ground-truth pose explains the scan clearly worse than the estimate
    (:data:`GT_WORSE_BY`: the ground truth, not the localizer, is suspect) are left out.
    """

    evaluated: int
    confident: int
    confident_correct: int
    ambiguous: int
    curve: PrecisionCoverage
    calibration: CalibrationFigures | None
    success_m: float = POSE_SUCCESS[0]
    success_deg: float | None = POSE_SUCCESS[1]  # None: position only (heading not estimated)
    misses_gt_worse: int | None = None  # misses whose ground truth scores GT_WORSE_BY lower
    confident_misses_gt_worse: int | None = None  # the same among the confident misses
    lead_curve: PrecisionCoverage | None = None

    @property
    def precision_without_suspect_ground_truth(self) -> float:
        k = self.confident - (self.confident_misses_gt_worse or 0)
        return self.confident_correct / k if k > 0 else math.nan

    @property
    def coverage(self) -> float:
        return self.confident / self.evaluated if self.evaluated else math.nan

    @property
    def precision(self) -> float:
        return self.confident_correct / self.confident if self.confident else math.nan

    def to_dict(self) -> dict[str, Any]:
        return {
            "confident": self.confident,
            "coverage": self.coverage,
            "precision": self.precision,
            "ambiguous": self.ambiguous,
            "success_within_m": self.success_m,
            "success_within_deg": self.success_deg,
            "precision_without_suspect_ground_truth": self.precision_without_suspect_ground_truth,
            "score_threshold_coverage_at_precision_0.995": self.curve.best_coverage(0.995),
            "lead_threshold_coverage_at_precision_0.997": (
                None if self.lead_curve is None else self.lead_curve.best_coverage(0.997)
            ),
            "calibration": None if self.calibration is None else self.calibration.to_dict(),
            "misses_where_ground_truth_scores_lower": self.misses_gt_worse,
            "confident_misses_where_ground_truth_scores_lower": self.confident_misses_gt_worse,
            "ground_truth_lower_by": GT_WORSE_BY,
        }


def _lead_curve(
    results: ScanResults, dec: LocalizerDecisions, correct: NDArray[np.bool_], n_eval: int
) -> PrecisionCoverage | None:
    """Precision against coverage of a threshold on the lead, among the localized scans that are
    not ambiguous and reach the calibrated score threshold (``None`` without leads)."""
    lead = np.asarray(dec.runner_up_lead_z, dtype=np.float64)
    if not np.isfinite(lead).any() and not np.isinf(lead).any():
        return None
    s_min = dec.calibration.confident_score if dec.calibration is not None else 0.0
    with np.errstate(invalid="ignore"):
        eligible = results.localized & ~dec.ambiguous & (dec.score >= s_min)
    # no runner-up: the largest lead; no lead computed (not localized): not flagged at any threshold
    lead = np.where(np.isposinf(lead) | (eligible & np.isnan(lead)), 1e9, lead)
    return precision_coverage_curve(np.where(eligible, lead, np.nan), correct, n_eval)


#: chi-square quantiles (50 %, 95 %) for 2 (x, y) and 3 (x, y, yaw) degrees of freedom
_CHI2 = {2: (1.3863, 5.9915), 3: (2.3660, 7.8147)}


def nees_by_dof(err: FloatArray, cov: FloatArray) -> dict[int, FloatArray]:
    """``{2: (N,), 3: (N,)}`` normalized estimation errors squared ``e^T C^-1 e`` of errors
    ``(N, 3)`` (yaw wrapped) under covariances ``(N, 3, 3)``: x, y and x, y, yaw."""
    out: dict[int, FloatArray] = {}
    for dof in (2, 3):
        e, c = err[:, :dof], cov[:, :dof, :dof]
        out[dof] = np.asarray(np.einsum("ni,nij,nj->n", e, np.linalg.pinv(c), e), dtype=np.float64)
    return out


def chi2_cdf(x: FloatArray, dof: int) -> FloatArray:
    """The chi-square CDF for 2 or 3 degrees of freedom (closed forms)."""
    x = np.maximum(np.asarray(x, dtype=np.float64), 0.0)
    if dof == 2:
        return np.asarray(1.0 - np.exp(-x / 2.0))
    if dof == 3:
        erf = np.vectorize(math.erf)
        return np.asarray(erf(np.sqrt(x / 2.0)) - np.sqrt(2.0 * x / math.pi) * np.exp(-x / 2.0))
    raise ValueError(f"chi2_cdf: 2 or 3 degrees of freedom, got {dof}")


def pose_errors(results: ScanResults) -> FloatArray:
    """``(N, 3)`` estimate minus ground truth, yaw wrapped (NaN where either is missing)."""
    err = results.est_poses - results.gt_poses
    err[:, 2] = wrap_angle(err[:, 2])
    return np.asarray(err, dtype=np.float64)


def right_fix_errors(results: ScanResults) -> tuple[FloatArray, FloatArray] | None:
    """``(errors (M, 3), covariances (M, 3, 3))`` of the right fixes (a pose success) that have a
    covariance, yaw wrapped; ``None`` when the localizer gives no covariance or heading."""
    dec = results.decisions
    if dec is None or not results.heading_estimated:
        return None
    err = pose_errors(results)
    ok = results.localized & results.pose_success
    ok &= np.isfinite(dec.covariance).all(axis=(1, 2)) & np.isfinite(err).all(axis=1)
    return err[ok], dec.covariance[ok]


@dataclass(frozen=True)
class CovarianceStats:
    """Whether the covariances hold, as estimators are measured (NEES, Bar-Shalom): of the right
    fixes (a pose success) with a covariance, the share whose error lies inside their own 50 %
    and 95 % ellipse and the mean normalized estimation error squared against its chi-square
    band, for ``x, y`` (2 dof) and ``x, y, yaw`` (3 dof); the wrong fixes are counted apart
    (a covariance cannot cover another place)."""

    right: int
    wrong: int
    inside_50: dict[int, float]
    inside_95: dict[int, float]
    mean_nees: dict[int, float]
    confident_right: int
    confident_inside_95: dict[int, float]

    @staticmethod
    def band(dof: int, n: int) -> tuple[float, float]:
        """The 95 % band of the mean NEES of ``n`` consistent fixes: ``dof +- 1.96 sqrt(2 dof / n)``."""
        half = 1.96 * math.sqrt(2.0 * dof / max(n, 1))
        return dof - half, dof + half

    @classmethod
    def from_errors(
        cls, err: FloatArray, cov: FloatArray, right: NDArray[np.bool_], wrong: NDArray[np.bool_],
        confident: NDArray[np.bool_],
    ) -> CovarianceStats | None:  # fmt: skip
        """``err`` ``(N, 3)`` estimate minus truth (yaw wrapped), ``cov`` ``(N, 3, 3)``."""
        ok = right & np.isfinite(cov).all(axis=(1, 2)) & np.isfinite(err).all(axis=1)
        if not ok.any():
            return None
        nees = nees_by_dof(err[ok], cov[ok])
        conf = confident[ok]
        return cls(
            right=int(ok.sum()),
            wrong=int(wrong.sum()),
            inside_50={d: float(np.mean(v <= _CHI2[d][0])) for d, v in nees.items()},
            inside_95={d: float(np.mean(v <= _CHI2[d][1])) for d, v in nees.items()},
            mean_nees={d: float(np.mean(v)) for d, v in nees.items()},
            confident_right=int(conf.sum()),
            confident_inside_95={
                d: float(np.mean(v[conf] <= _CHI2[d][1])) if conf.any() else math.nan for d, v in nees.items()
            },
        )

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {"right_fixes": self.right, "wrong_fixes_apart": self.wrong,
                               "confident_right_fixes": self.confident_right}  # fmt: skip
        for dof, name in ((2, "xy"), (3, "xy_yaw")):
            lo, hi = self.band(dof, self.right)
            out[name] = {
                "inside_50_percent_ellipse": self.inside_50[dof],
                "inside_95_percent_ellipse": self.inside_95[dof],
                "confident_inside_95_percent_ellipse": self.confident_inside_95[dof],
                "mean_nees": self.mean_nees[dof],
                "mean_nees_band_95": [lo, hi],
                "mean_nees_in_band": bool(lo <= self.mean_nees[dof] <= hi),
            }
        return out


@dataclass(frozen=True)
class EvaluationSummary:
    """The summary numbers of one evaluation (``to_dict()`` is the metrics part of summary.json)."""

    counts: ScanCounts
    heading_mode: str
    position_error_m: ErrorStats
    position_success: tuple[SuccessRate, ...]
    heading_error_deg: ErrorStats | None  # None when heading is not estimated
    heading_success: tuple[SuccessRate, ...]  # empty when heading is not estimated
    latency: LatencyStats | None
    pose_success: PoseSuccess | None = None  # None when heading is not estimated
    mean_error_vector: ErrorVector | None = None
    confidence: ConfidenceStats | None = None  # None for a localizer that does not decide
    covariance: CovarianceStats | None = None  # None without covariances or estimated heading

    @property
    def heading_estimated(self) -> bool:
        return self.heading_error_deg is not None

    def to_dict(self) -> dict[str, Any]:
        success: dict[str, float | None] = {s.key: s.rate for s in self.position_success}
        if self.heading_success:
            success.update({s.key: s.rate for s in self.heading_success})
        else:
            success.update({f"within_{t:g}_deg": None for t in HEADING_SUCCESS_DEG})
        joint = PoseSuccess(*POSE_SUCCESS, 0, 0).key
        success[joint] = None if self.pose_success is None else self.pose_success.rate
        vec = self.mean_error_vector
        return {
            "scans": self.counts.to_dict(),
            "heading_mode": self.heading_mode,
            "heading_estimated": self.heading_estimated,
            "position_error_m": self.position_error_m.to_dict(),
            "heading_error_deg": None if self.heading_error_deg is None else self.heading_error_deg.to_dict(),
            "success_rate": success,
            "mean_error_vector_cm": None if vec is None else vec.to_dict(),
            "confidence": None if self.confidence is None else self.confidence.to_dict(),
            "covariance": None if self.covariance is None else self.covariance.to_dict(),
            "latency": None if self.latency is None else self.latency.to_dict(),
        }


def _reason_counts(reasons: Sequence[str]) -> tuple[tuple[str, int], ...]:
    counts = Counter(r for r in reasons if r)
    return tuple(sorted(counts.items(), key=lambda kv: (-kv[1], kv[0])))


def summarize(results: ScanResults) -> EvaluationSummary:
    """The summary numbers of ``results``.

    Raises :class:`NoLocalizedScansError` (one clear sentence, with the skip reasons) when no
    scan was read or no scan was localized.
    """
    reasons = _reason_counts(results.skip_reasons)
    missed = _reason_counts([reason_kind(r) for r in results.not_localized_reasons])
    n = results.n_scans
    n_loc = int(results.localized.sum())
    n_eval = int(results.evaluated.sum())
    if n == 0:
        raise NoLocalizedScansError("no scans to evaluate: the recording gave no scans")
    if n_eval == 0:
        why = "; ".join(f"{r}: {c}" for r, c in reasons)
        raise NoLocalizedScansError(f"no scan could be evaluated: all {n} scans read were skipped ({why})")
    if n_loc == 0:
        why = "; ".join(f"{r}: {c}" for r, c in missed)
        raise NoLocalizedScansError(
            f"no scan was localized: all {n_eval} scans with ground truth failed ({why})"
        )
    err_m = results.error_m[results.localized]
    heading_stats: ErrorStats | None = None
    heading_success: tuple[SuccessRate, ...] = ()
    pose: PoseSuccess | None = None
    correct = results.pose_success
    if results.heading_estimated:
        err_deg = results.heading_error_deg[results.localized]
        heading_stats = ErrorStats.from_errors(err_deg)
        heading_success = success_rates(err_deg, HEADING_SUCCESS_DEG, "deg", total=n_eval)
        pose = PoseSuccess(*POSE_SUCCESS, count=int(correct.sum()), total=n_eval)
    latency = latency_stats(
        results.latency_s,
        total_s=results.total_inference_s,
        scans=int(results.has_estimate.sum()) if results.total_inference_s is not None else None,
    )
    confidence: ConfidenceStats | None = None
    dec = results.decisions
    if dec is not None:
        ev = results.evaluated
        flagged = dec.confident & results.localized
        score = np.where(results.localized, dec.score, np.nan)
        gt_worse = None
        if dec.gt_score is not None:
            miss = results.localized & ~correct
            with np.errstate(invalid="ignore"):
                gt_worse = miss & (dec.gt_score < dec.score - GT_WORSE_BY)
        confidence = ConfidenceStats(
            misses_gt_worse=None if gt_worse is None else int(gt_worse.sum()),
            confident_misses_gt_worse=None if gt_worse is None else int((gt_worse & flagged).sum()),
            evaluated=n_eval,
            confident=int(flagged.sum()),
            confident_correct=int((flagged & correct).sum()),
            ambiguous=int((dec.ambiguous & ev).sum()),
            curve=precision_coverage_curve(score, correct, n_eval),
            lead_curve=_lead_curve(results, dec, correct, n_eval),
            calibration=dec.calibration,
            success_deg=POSE_SUCCESS[1] if results.heading_estimated else None,
        )
    loc = results.localized
    cov_stats: CovarianceStats | None = None
    if dec is not None and results.heading_estimated:
        cov_stats = CovarianceStats.from_errors(
            pose_errors(results), dec.covariance, loc & correct, loc & ~correct, dec.confident & loc
        )
    return EvaluationSummary(
        counts=ScanCounts(
            read=n,
            localized=n_loc,
            skipped=n - n_eval,
            skipped_reasons=reasons,
            not_localized=n_eval - n_loc,
            not_localized_reasons=missed,
        ),
        heading_mode=results.heading_mode,
        position_error_m=ErrorStats.from_errors(err_m),
        position_success=success_rates(err_m, POSITION_SUCCESS_M, "m", total=n_eval),
        heading_error_deg=heading_stats,
        heading_success=heading_success,
        latency=latency,
        pose_success=pose,
        mean_error_vector=mean_error_vector(results.gt_poses[loc], results.est_poses[loc]),
        confidence=confidence,
        covariance=cov_stats,
    )
