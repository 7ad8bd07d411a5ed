"""Summary numbers of an evaluation on hand-made arrays with known answers."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from mapkit.errors import MapkitError
from mapkit.evaluate.metrics import (
    ErrorStats,
    NoLocalizedScansError,
    ScanResults,
    heading_errors_deg,
    latency_stats,
    position_errors_m,
    success_rates,
    summarize,
)

NAN = math.nan


def results(
    gt: list[list[float]],
    est: list[list[float]],
    reasons: list[str] | None = None,
    **kwargs: object,
) -> ScanResults:
    n = len(gt)
    return ScanResults(
        stamps_ns=np.arange(n, dtype=np.int64) * 100_000_000,
        gt_poses=np.array(gt, dtype=np.float64).reshape(n, 3),
        est_poses=np.array(est, dtype=np.float64).reshape(n, 3),
        skip_reasons=reasons if reasons is not None else [""] * n,
        **kwargs,  # type: ignore[arg-type]
    )


# ----------------------------------------------------------------------------- per-scan errors


def test_position_error_is_euclidean_in_metres() -> None:
    gt = np.array([[0.0, 0.0, 0.0], [1.0, 1.0, 2.0], [NAN, NAN, NAN]])
    est = np.array([[3.0, 4.0, 1.0], [1.0, 1.0, -2.0], [0.0, 0.0, 0.0]])
    np.testing.assert_allclose(position_errors_m(gt, est), [5.0, 0.0, NAN])


def test_heading_error_wraps_around_plus_minus_180() -> None:
    gt = np.radians([179.0, -170.0, 0.0, 90.0, 10.0])
    est = np.radians([-179.0, 170.0, 360.0, -90.0, 10.0 + 720.0 - 3.0])
    e = heading_errors_deg(gt, est)
    np.testing.assert_allclose(e, [2.0, -20.0, 0.0, -180.0, -3.0], atol=1e-9)
    assert ((e >= -180.0) & (e < 180.0)).all()


def test_error_stats_known_values() -> None:
    s = ErrorStats.from_errors([0.0, 1.0, 2.0, 3.0, 4.0])
    assert s.mean == pytest.approx(2.0)
    assert s.median == pytest.approx(2.0)
    assert s.rmse == pytest.approx(math.sqrt(6.0))
    assert s.p90 == pytest.approx(3.6)  # linear interpolation, numpy's default
    assert s.p99 == pytest.approx(3.96)
    assert s.max == 4.0
    assert s.count == 5
    assert set(s.to_dict()) == {"mean", "median", "rmse", "p90", "p99", "max"}


def test_error_stats_refuses_empty_and_nan() -> None:
    with pytest.raises(ValueError, match="empty"):
        ErrorStats.from_errors([])
    with pytest.raises(ValueError, match="finite"):
        ErrorStats.from_errors([1.0, NAN])


def test_success_rate_counts_errors_at_the_threshold() -> None:
    rates = success_rates([0.05, 0.1, 0.2, 0.3, 2.0], (0.1, 0.25, 0.5, 1.0), "m")
    assert [r.count for r in rates] == [2, 3, 4, 4]
    assert [r.rate for r in rates] == pytest.approx([0.4, 0.6, 0.8, 0.8])
    assert [r.key for r in rates] == ["within_0.1_m", "within_0.25_m", "within_0.5_m", "within_1_m"]


# ----------------------------------------------------------------------------- the summary


def test_summary_with_skipped_scans() -> None:
    gt = [[0, 0, 0], [0, 0, 0], [NAN, NAN, NAN], [1, 1, 0], [2, 2, 0], [NAN, NAN, NAN]]
    est = [[0.05, 0, NAN], [0.3, 0.4, NAN], [NAN, NAN, NAN], [NAN, NAN, NAN], [2, 4, NAN], [NAN, NAN, NAN]]
    reasons = ["", "", "no ground truth", "too few returns", "", "no ground truth"]
    s = summarize(results(gt, est, reasons, heading_mode="gt"))
    assert (s.counts.read, s.counts.localized, s.counts.skipped) == (6, 3, 3)
    assert s.counts.skipped_reasons == (("no ground truth", 2), ("too few returns", 1))
    assert s.position_error_m.mean == pytest.approx((0.05 + 0.5 + 2.0) / 3)
    assert s.position_error_m.max == pytest.approx(2.0)
    assert [r.count for r in s.position_success] == [1, 1, 2, 2]
    assert s.heading_error_deg is None and s.heading_success == ()
    d = s.to_dict()
    json.dumps(d, allow_nan=False)
    assert d["scans"] == {
        "read": 6,
        "localized": 3,
        "skipped": 3,
        "skipped_reasons": {"no ground truth": 2, "too few returns": 1},
    }
    assert d["heading_error_deg"] is None
    assert d["success_rate"]["within_5_deg"] is None
    assert d["success_rate"]["within_0.5_m"] == pytest.approx(2 / 3)
    assert set(d["position_error_m"]) == {"mean", "median", "rmse", "p90", "p99", "max"}


def test_summary_heading_statistics_use_the_wrapped_error() -> None:
    gt = [[0, 0, math.radians(179.0)], [0, 0, math.radians(-90.0)], [0, 0, 0.0]]
    est = [[0, 0, math.radians(-179.0)], [0, 0, math.radians(-100.0)], [0, 0, math.radians(6.0)]]
    s = summarize(results(gt, est, heading_mode="model"))
    assert s.heading_error_deg is not None
    assert s.heading_error_deg.max == pytest.approx(10.0)
    assert s.heading_error_deg.mean == pytest.approx((2.0 + 10.0 + 6.0) / 3)
    assert s.heading_error_deg.median == pytest.approx(6.0)
    (h,) = s.heading_success
    assert (h.key, h.count, h.total) == ("within_5_deg", 1, 3)
    assert s.to_dict()["success_rate"]["within_5_deg"] == pytest.approx(1 / 3)


def test_all_skipped_raises_a_clear_error() -> None:
    gt = [[NAN, NAN, NAN]] * 3
    r = results(gt, gt, ["no ground truth within 0.05 s"] * 3)
    with pytest.raises(
        NoLocalizedScansError, match=r"all 3 scans .* skipped .*no ground truth within 0.05 s: 3"
    ):
        summarize(r)
    assert issubclass(NoLocalizedScansError, MapkitError)  # one line and exit 2 in the CLI


def test_no_scans_raises_a_clear_error() -> None:
    r = ScanResults(np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros((0, 3)), [])
    with pytest.raises(NoLocalizedScansError, match="no scans"):
        summarize(r)


def test_inconsistent_inputs_are_refused() -> None:
    with pytest.raises(ValueError, match="no skip reason but lack an estimated"):
        results([[0, 0, 0]], [[NAN, NAN, NAN]])
    with pytest.raises(ValueError, match="no skip reason but lack ground truth"):
        results([[NAN, NAN, NAN]], [[0, 0, 0]])
    with pytest.raises(ValueError, match="heading is estimated"):
        results([[0, 0, 0]], [[0, 0, NAN]], heading_mode="model")
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        ScanResults(np.zeros(2, np.int64), np.zeros((2, 2)), np.zeros((2, 3)), ["", ""])
    with pytest.raises(ValueError, match="integer nanoseconds"):
        ScanResults(np.zeros(1), np.zeros((1, 3)), np.zeros((1, 3)), [""])
    with pytest.raises(ValueError, match="skip_reasons"):
        ScanResults(np.zeros(2, np.int64), np.zeros((2, 3)), np.zeros((2, 3)), [""])


def test_inputs_are_copied_read_only() -> None:
    gt = np.zeros((2, 3))
    r = ScanResults(np.arange(2, dtype=np.int64), gt, gt, ["", ""])
    gt[0, 0] = 5.0
    assert r.gt_poses[0, 0] == 0.0
    with pytest.raises(ValueError):
        r.gt_poses[0, 0] = 1.0


# ----------------------------------------------------------------------------- latency


def test_latency_from_per_scan_times() -> None:
    lat = np.array([0.001, 0.002, 0.003, NAN, 0.004])
    s = latency_stats(lat)
    assert s is not None and s.per_scan_measured
    assert s.scans == 4
    assert s.median_ms == pytest.approx(2.5)
    assert s.p99_ms == pytest.approx(3.97)
    assert s.mean_ms == pytest.approx(2.5)
    assert s.scans_per_s == pytest.approx(4 / 0.010)


def test_latency_from_a_total_only() -> None:
    gt = [[0, 0, 0], [1, 0, 0], [NAN, NAN, NAN]]
    est = [[0, 0, NAN], [1, 0, NAN], [NAN, NAN, NAN]]
    s = summarize(results(gt, est, ["", "", "no ground truth"], total_inference_s=0.5))
    assert s.latency is not None
    assert not s.latency.per_scan_measured
    assert s.latency.median_ms is None and s.latency.p99_ms is None
    assert s.latency.scans == 2
    assert s.latency.mean_ms == pytest.approx(250.0)
    assert s.latency.scans_per_s == pytest.approx(4.0)
    assert latency_stats(None) is None
    assert summarize(results(gt, est, ["", "", "x"])).latency is None
