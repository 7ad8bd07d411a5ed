"""Summary numbers of an evaluation on hand-made arrays with known answers."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest

from mapkit.errors import MapkitError
from mapkit.evaluate.metrics import (
    CalibrationFigures,
    ErrorStats,
    LocalizerDecisions,
    NoLocalizedScansError,
    ScanResults,
    heading_errors_deg,
    latency_stats,
    mean_error_vector,
    pose_success_mask,
    position_errors_m,
    precision_coverage_curve,
    success_rates,
    summarize,
)
from mapkit.localize.decide import reason_kind
from mapkit.localize.interface import Hypotheses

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
        "evaluated": 3,
        "localized": 3,
        "not_localized": 0,
        "not_localized_reasons": {},
        "skipped": 3,
        "skipped_reasons": {"no ground truth": 2, "too few returns": 1},
    }
    assert d["confidence"] is None  # a localizer that does not decide
    assert d["success_rate"]["within_0.25_m_and_5_deg"] is None  # heading not estimated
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


# ----------------------------------------------------------------------------- a localizer that decides


def decisions(
    n: int,
    *,
    score: list[float],
    confident: list[bool],
    ambiguous: list[bool] | None = None,
    reasons: list[str] | None = None,
) -> LocalizerDecisions:
    return LocalizerDecisions(
        score=np.array(score, dtype=np.float64),
        runner_up_poses=np.full((n, 3), NAN),
        runner_up_score=np.full(n, NAN),
        covariance=np.full((n, 3, 3), NAN),
        confident=np.array(confident),
        ambiguous=np.array(ambiguous if ambiguous is not None else [False] * n),
        reasons=reasons if reasons is not None else [""] * n,
    )


def test_pose_success_needs_position_and_heading() -> None:
    err_m = [0.1, 0.1, 0.3, 0.3, NAN, 0.25]
    err_deg = [1.0, -6.0, 1.0, 9.0, NAN, -5.0]
    np.testing.assert_array_equal(pose_success_mask(err_m, err_deg), [True, False, False, False, False, True])
    np.testing.assert_array_equal(pose_success_mask(err_m, None), [True, True, False, False, False, True])


def test_not_localized_scans_are_misses_in_every_success_rate() -> None:
    """Five scans with ground truth: two good, one off by 8 degrees, one 0.3 m off, one not
    localized; one more without ground truth (skipped, not counted)."""
    d = math.radians
    gt = [[0, 0, 0]] * 5 + [[NAN, NAN, NAN]]
    est = [
        [0.1, 0, d(1.0)],
        [0, 0.2, d(-2.0)],
        [0, 0, d(8.0)],
        [0.3, 0, 0],
        [NAN, NAN, NAN],
        [NAN, NAN, NAN],
    ]
    dec = decisions(
        6,
        score=[0.9, 0.8, 0.7, 0.6, NAN, NAN],
        confident=[True, True, True, False, False, False],
        ambiguous=[False, False, False, True, False, False],
        reasons=["", "", "", "", "too few returns (5 < 20)", ""],
    )
    r = results(gt, est, [""] * 5 + ["no ground truth"], heading_mode="model", decisions=dec)
    np.testing.assert_array_equal(r.localized, [True, True, True, True, False, False])
    np.testing.assert_array_equal(r.not_localized, [False, False, False, False, True, False])
    s = summarize(r)
    c = s.counts
    assert (c.read, c.evaluated, c.localized, c.not_localized, c.skipped) == (6, 5, 4, 1, 1)
    assert c.not_localized_reasons == (("too few returns", 1),)
    # over the 5 evaluated scans: the not-localized one is a miss everywhere
    assert [(r.count, r.total) for r in s.position_success] == [(2, 5), (3, 5), (4, 5), (4, 5)]
    assert [(h.count, h.total) for h in s.heading_success] == [(3, 5)]
    assert s.pose_success is not None
    assert (s.pose_success.key, s.pose_success.count, s.pose_success.total) == (
        "within_0.25_m_and_5_deg",
        2,
        5,
    )
    # the error statistics are over the localized scans only
    assert s.position_error_m.count == 4
    assert s.heading_error_deg is not None
    assert s.heading_error_deg.median == pytest.approx(1.5)
    assert s.heading_error_deg.p99 == pytest.approx(np.percentile([1, 2, 8, 0], 99))
    # confidence: 3 of 5 flagged, 2 of them a pose success (the third is 8 degrees off)
    conf = s.confidence
    assert conf is not None
    assert (conf.confident, conf.confident_correct, conf.ambiguous) == (3, 2, 1)
    assert conf.coverage == pytest.approx(3 / 5) and conf.precision == pytest.approx(2 / 3)
    doc = s.to_dict()
    json.dumps(doc, allow_nan=False)
    assert doc["success_rate"]["within_0.25_m_and_5_deg"] == pytest.approx(0.4)
    assert doc["success_rate"]["within_0.25_m"] == pytest.approx(0.6)
    assert doc["scans"]["not_localized_reasons"] == {"too few returns": 1}
    assert doc["confidence"]["coverage"] == pytest.approx(0.6)
    assert doc["confidence"]["precision"] == pytest.approx(2 / 3)
    assert doc["confidence"]["ambiguous"] == 1
    assert doc["confidence"]["calibration"] is None


def test_all_not_localized_is_a_clear_error() -> None:
    gt = [[0, 0, 0]] * 2
    dec = decisions(2, score=[NAN, NAN], confident=[False, False], reasons=["nothing matches: 3%", "x"])
    with pytest.raises(NoLocalizedScansError, match=r"no scan was localized: all 2 .*nothing matches: 1"):
        summarize(results(gt, [[NAN] * 3] * 2, heading_mode="model", decisions=dec))


def test_precision_coverage_curve_by_hand() -> None:
    score = [0.9, 0.8, 0.8, 0.7, NAN, 0.5]
    correct = [True, True, False, True, False, False]
    c = precision_coverage_curve(score, correct, total=6)
    np.testing.assert_allclose(c.threshold, [0.9, 0.8, 0.7, 0.5])  # equal scores flagged together
    np.testing.assert_allclose(c.coverage, [1 / 6, 3 / 6, 4 / 6, 5 / 6])
    np.testing.assert_allclose(c.precision, [1.0, 2 / 3, 3 / 4, 3 / 5])
    assert np.all(np.diff(c.coverage) > 0) and np.all(np.diff(c.threshold) < 0)
    assert c.best_coverage(0.7) == pytest.approx(4 / 6)
    assert c.best_coverage(1.0) == pytest.approx(1 / 6)
    rng = np.random.default_rng(0)
    s = rng.random(500)
    big = precision_coverage_curve(s, rng.random(500) < s, total=600)
    assert np.all(np.diff(big.coverage) >= 0) and big.coverage[-1] == pytest.approx(500 / 600)
    assert precision_coverage_curve([NAN], [False], total=1).coverage.size == 0


def test_mean_error_vector_over_the_scans_within_a_quarter_metre() -> None:
    gt = np.zeros((4, 3))
    est = np.array([[0.02, -0.01, 0], [0.04, 0.03, 0], [1.0, 1.0, 0], [NAN, NAN, NAN]])
    v = mean_error_vector(gt, est)
    assert (v.x_cm, v.y_cm, v.scans) == (pytest.approx(3.0), pytest.approx(1.0), 2)
    assert v.to_dict() == {"x": pytest.approx(3.0), "y": pytest.approx(1.0), "scans": 2, "within_m": 0.25}
    assert mean_error_vector(gt[:1], est[2:3]).scans == 0
    s = summarize(results(gt.tolist(), est.tolist(), ["", "", "", "no ground truth"]))
    assert s.to_dict()["mean_error_vector_cm"]["x"] == pytest.approx(3.0)


def test_decisions_from_hypotheses_are_scattered_to_their_scans() -> None:
    poses = np.array(
        [
            [[1.0, 2.0, 0.1], [5.0, 5.0, 0.0]],
            [[NAN, NAN, NAN], [NAN, NAN, NAN]],
        ]
    )
    hyp = Hypotheses(
        poses,
        np.array([[0.9, 0.4], [NAN, NAN]]),
        True,
        covariance=np.stack([np.eye(3) * 1e-4, np.full((3, 3), NAN)]),
        confident=np.array([True, False]),
        ambiguous=np.array([False, False]),
        reasons=("", "too few returns (3 < 20)"),
    )
    cal = CalibrationFigures(400, 0.98, 0.95, 0.997, True, 0.995, 0.6, 0.05, "calibrated now")
    d = LocalizerDecisions.from_hypotheses(hyp, [3, 1], 4, calibration=cal)
    np.testing.assert_allclose(d.score, [NAN, NAN, NAN, 0.9])
    np.testing.assert_allclose(d.runner_up_poses[3], [5.0, 5.0, 0.0])
    assert d.runner_up_score[3] == 0.4
    np.testing.assert_array_equal(d.confident, [False, False, False, True])
    assert d.reasons == ("", "too few returns (3 < 20)", "", "")
    assert d.covariance[3, 0, 0] == pytest.approx(1e-4) and np.isnan(d.covariance[0]).all()
    assert d.calibration is cal
    with pytest.raises(ValueError, match="1 rows for 2 scans"):
        LocalizerDecisions.from_hypotheses(hyp, [1], 4)


def test_misses_whose_ground_truth_explains_the_scan_worse_are_counted() -> None:
    """Three scans localized: one right, two misses; the ground truth of the second miss scores
    0.5 below its estimate (a lagging ground truth), the first miss's ground truth scores higher
    (the localizer is wrong)."""
    gt = [[0.0, 0.0, 0.0]] * 3
    est = [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 0.5]]
    dec = decisions(3, score=[0.9, 0.6, 0.9], confident=[True, False, True])
    dec = dataclasses.replace(dec, gt_score=np.array([0.9, 0.8, 0.4]))
    s = summarize(results(gt, est, ["", "", ""], heading_mode="model", decisions=dec))
    assert s.confidence is not None
    assert s.confidence.misses_gt_worse == 1 and s.confidence.confident_misses_gt_worse == 1
    doc = s.to_dict()["confidence"]
    assert doc["misses_where_ground_truth_scores_lower"] == 1 and doc["ground_truth_lower_by"] == 0.1
    assert (
        summarize(
            results(
                gt,
                est,
                ["", "", ""],
                heading_mode="model",
                decisions=decisions(3, score=[0.9, 0.6, 0.9], confident=[True, False, True]),
            )
        ).confidence.misses_gt_worse
        is None
    )
    with pytest.raises(ValueError, match="gt_score"):
        dataclasses.replace(dec, gt_score=np.zeros(2))


def test_reason_kinds_leave_the_figures_out() -> None:
    assert reason_kind("too few returns (12 < 20)") == "too few returns"
    assert reason_kind("nothing matches: the best pose explains 20% of the beams") == "nothing matches"
    assert reason_kind("no candidate pose in the free space") == "no candidate pose in the free space"
