"""Summary numbers of an evaluation: position and heading errors, success rates, counts, latency.

Everything here is numpy on per-scan arrays; no plotting, no bags, no torch.

The input is one :class:`ScanResults` (what localizing a recording produced, scan by scan);
:func:`summarize` turns it into an :class:`EvaluationSummary`, a tree of frozen dataclasses
whose ``to_dict()`` is the metrics part of ``summary.json``.

Definitions
-----------
* A scan is **read** when it is in the input, **localized** when its skip reason is ``""``
  (it has ground truth and an estimate) and **skipped** otherwise; the reasons are counted.
* Position error: Euclidean distance in the map frame between estimated and ground-truth
  ``(x, y)``, in metres. Statistics (:class:`ErrorStats`) are over the localized scans.
* Heading error: ``wrap(est_yaw - gt_yaw)`` in degrees, in ``[-180, 180)``; its statistics
  are over the absolute value. Only when the model estimates heading (heading mode other
  than ``"gt"``); with ``"gt"`` the heading came from ground truth and there is nothing to
  measure.
* Success rate within a threshold: the fraction of **localized** scans whose error is at
  most the threshold (``error <= threshold``).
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

__all__ = [
    "HEADING_FROM_GT",
    "HEADING_SUCCESS_DEG",
    "POSITION_SUCCESS_M",
    "ErrorStats",
    "EvaluationSummary",
    "LatencyStats",
    "NoLocalizedScansError",
    "ScanCounts",
    "ScanResults",
    "SuccessRate",
    "heading_errors_deg",
    "latency_stats",
    "position_errors_m",
    "success_rates",
    "summarize",
]

#: Success thresholds for the position error (metres).
POSITION_SUCCESS_M: tuple[float, ...] = (0.1, 0.25, 0.5, 1.0)
#: Success threshold for the heading error (degrees).
HEADING_SUCCESS_DEG: tuple[float, ...] = (5.0,)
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


def success_rates(errors: ArrayLike, thresholds: Sequence[float], unit: str) -> tuple[SuccessRate, ...]:
    """One :class:`SuccessRate` per threshold for the finite ``(K,)`` errors (absolute values)."""
    e = np.abs(np.asarray(errors, dtype=np.float64).reshape(-1))
    if not np.isfinite(e).all():
        raise ValueError("errors must be finite (drop the scans without an error first)")
    t = np.asarray(thresholds, dtype=np.float64)
    counts = (e[None, :] <= t[:, None]).sum(axis=1)
    return tuple(
        SuccessRate(threshold=float(th), unit=unit, count=int(c), total=int(e.size))
        for th, c in zip(t, counts, strict=True)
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


@dataclass(frozen=True, eq=False)
class ScanResults:
    """What localizing a recording produced, one entry per scan read (``N`` scans).

    Attributes:
        stamps_ns: ``(N,)`` int64 scan stamps (integer nanoseconds).
        gt_poses: ``(N, 3)`` float64 ``[x_m, y_m, yaw_rad]`` ground-truth pose of the scan
            in the map frame; NaN rows where there is no ground truth.
        est_poses: ``(N, 3)`` float64 estimated ``[x_m, y_m, yaw_rad]`` in the map frame;
            NaN rows where the scan was not localized, yaw NaN where heading is not estimated.
        skip_reasons: ``N`` strings; ``""`` for a localized scan (ground truth and estimate
            present), else why it was skipped (e.g. ``"no ground truth within 0.05 s"``).
        heading_mode: ``"gt"`` when each scan's heading was taken from ground truth (then
            no heading error is measured), else the name of the mode in which the model
            estimated heading (e.g. ``"model"``).
        latency_s: optional ``(N,)`` float64 inference time per scan in seconds (NaN where
            the scan was not run through the model); for batched inference, batch time over
            batch size.
        total_inference_s: optional total inference time in seconds over the scans that have
            an estimate; gives the throughput when set.

    A localized scan must have finite ground truth and estimated ``x, y`` (and yaw, when
    heading is estimated); :class:`ValueError` otherwise. The arrays are copied read-only.
    """

    stamps_ns: NDArray[np.int64]
    gt_poses: FloatArray
    est_poses: FloatArray
    skip_reasons: tuple[str, ...]
    heading_mode: str = HEADING_FROM_GT
    latency_s: FloatArray | None = None
    total_inference_s: float | None = None
    _localized: NDArray[np.bool_] = field(init=False, repr=False)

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
        localized = np.array([r == "" for r in reasons], dtype=bool).reshape(n)
        bad_gt = localized & ~np.isfinite(gt[:, :2]).all(axis=1)
        bad_est = localized & ~np.isfinite(est[:, :2]).all(axis=1)
        for what, bad in (("ground truth x, y", bad_gt), ("an estimated x, y", bad_est)):
            if bad.any():
                i = int(np.flatnonzero(bad)[0])
                raise ValueError(
                    f"{int(bad.sum())} scans have no skip reason but lack {what} (first: index {i}); "
                    "give them a skip reason"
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

    # ---------------------------------------------------------------- derived per scan
    @property
    def n_scans(self) -> int:
        return int(self.stamps_ns.shape[0])

    @property
    def localized(self) -> NDArray[np.bool_]:
        """``(N,)`` True where the scan was localized (empty skip reason)."""
        return self._localized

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
    """How many scans were read, localized and skipped, and why they were skipped."""

    read: int
    localized: int
    skipped: int
    skipped_reasons: tuple[tuple[str, int], ...]  # (reason, count), most frequent first

    def to_dict(self) -> dict[str, Any]:
        return {
            "read": self.read,
            "localized": self.localized,
            "skipped": self.skipped,
            "skipped_reasons": dict(self.skipped_reasons),
        }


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

    @property
    def heading_estimated(self) -> bool:
        return self.heading_error_deg is not None

    def to_dict(self) -> dict[str, Any]:
        success: dict[str, float | None] = {s.key: s.rate for s in self.position_success}
        if self.heading_success:
            success.update({s.key: s.rate for s in self.heading_success})
        else:
            success.update({f"within_{t:g}_deg": None for t in HEADING_SUCCESS_DEG})
        return {
            "scans": self.counts.to_dict(),
            "heading_mode": self.heading_mode,
            "heading_estimated": self.heading_estimated,
            "position_error_m": self.position_error_m.to_dict(),
            "heading_error_deg": None if self.heading_error_deg is None else self.heading_error_deg.to_dict(),
            "success_rate": success,
            "latency": None if self.latency is None else self.latency.to_dict(),
        }


def _reason_counts(reasons: Sequence[str]) -> tuple[tuple[str, int], ...]:
    counts = Counter(r for r in reasons if r)
    return tuple(sorted(counts.items(), key=lambda kv: (-kv[1], kv[0])))


def summarize(results: ScanResults) -> EvaluationSummary:
    """The summary numbers of ``results``.

    Raises :class:`NoLocalizedScansError` (one clear sentence, with the skip reasons) when no
    scan was read or every scan was skipped.
    """
    reasons = _reason_counts(results.skip_reasons)
    n = results.n_scans
    n_loc = int(results.localized.sum())
    if n == 0:
        raise NoLocalizedScansError("no scans to evaluate: the recording gave no scans")
    if n_loc == 0:
        why = "; ".join(f"{r}: {c}" for r, c in reasons)
        raise NoLocalizedScansError(f"no scan could be evaluated: all {n} scans read were skipped ({why})")
    err_m = results.error_m[results.localized]
    heading_stats: ErrorStats | None = None
    heading_success: tuple[SuccessRate, ...] = ()
    if results.heading_estimated:
        err_deg = results.heading_error_deg[results.localized]
        heading_stats = ErrorStats.from_errors(err_deg)
        heading_success = success_rates(err_deg, HEADING_SUCCESS_DEG, "deg")
    latency = latency_stats(
        results.latency_s,
        total_s=results.total_inference_s,
        scans=int(results.has_estimate.sum()) if results.total_inference_s is not None else None,
    )
    return EvaluationSummary(
        counts=ScanCounts(read=n, localized=n_loc, skipped=n - n_loc, skipped_reasons=reasons),
        heading_mode=results.heading_mode,
        position_error_m=ErrorStats.from_errors(err_m),
        position_success=success_rates(err_m, POSITION_SUCCESS_M, "m"),
        heading_error_deg=heading_stats,
        heading_success=heading_success,
        latency=latency,
    )
