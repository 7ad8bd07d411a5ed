"""The decision: distinct places, not localized with a reason, ambiguous, confident."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mapkit.errors import UsageError
from mapkit.localize.decide import DecisionRule, decide, distinct

RULE = DecisionRule()


def test_near_duplicates_are_suppressed_but_other_headings_are_kept() -> None:
    poses = np.array([[1.0, 1.0, 0.0], [1.1, 1.0, 0.05], [1.0, 1.0, math.pi], [5.0, 5.0, 0.0], [np.nan] * 3])
    scores = np.array([0.9, 0.95, 0.5, 0.7, 0.99])
    assert distinct(poses, scores, RULE).tolist() == [1, 3, 2]


def test_a_clear_winner_is_confident() -> None:
    poses = np.array([[1.0, 1.0, 0.0], [4.0, 1.0, 0.0]])
    d = decide(poses, np.array([0.95, 0.6]), 150, RULE)
    assert d.localized and d.confident and not d.ambiguous and d.order.tolist() == [0, 1]


def test_two_places_that_explain_the_scan_alike_are_ambiguous_and_not_confident() -> None:
    poses = np.array([[1.0, 1.0, 0.0], [4.0, 1.0, 0.0]])
    d = decide(poses, np.array([0.95, 0.94]), 150, RULE)
    assert d.localized and d.ambiguous and not d.confident


def test_too_few_returns_and_no_match_are_not_localized_with_a_reason() -> None:
    poses = np.array([[1.0, 1.0, 0.0]])
    d = decide(poses, np.array([0.95]), 5, RULE)
    assert not d.localized and "too few returns" in d.reason
    d = decide(poses, np.array([0.1]), 150, RULE)
    assert not d.localized and "nothing matches" in d.reason
    d = decide(np.full((2, 3), np.nan), np.full(2, np.nan), 150, RULE)
    assert not d.localized and d.reason


def test_a_calibrated_rule_round_trips_and_bad_thresholds_are_refused() -> None:
    r = RULE.with_confidence(0.7, 0.1)
    assert r.calibrated and DecisionRule.from_dict(r.as_dict()) == r
    with pytest.raises(UsageError, match="confident_gap"):
        DecisionRule(confident_gap=1.5)
    with pytest.raises(UsageError, match="unknown keys"):
        DecisionRule.from_dict({"bogus": 1})


def test_calibration_keeps_the_strictest_of_equally_good_threshold_pairs() -> None:
    """Every pair of thresholds up to the lowest score of the good scans flags the same scans;
    the calibration takes the strictest of them (issue 18: it took the loosest)."""
    from mapkit.localize.calibrate import choose_thresholds

    best = np.array([0.9, 0.91, 0.92, 0.93, 0.5, 0.55])
    gap = np.array([0.3, 0.3, 0.3, 0.3, 0.01, 0.02])
    correct = np.array([True, True, True, True, False, False])
    s, g, reached = choose_thresholds(best, gap, correct, np.ones(6, dtype=bool), 0.99)
    assert reached
    flag = (best >= s) & (gap >= g)
    assert flag.tolist() == [True] * 4 + [False] * 2
    assert s > 0.85 and g > 0.2  # not a threshold that only just excludes the wrong ones


# ------------------------------------------------------------------ the lead


def test_the_lead_counts_how_many_beams_carry_the_difference() -> None:
    """Two runner-ups 0.05 behind in score: one explains every beam a little worse (a lead
    carried by the whole scan), the other explains the scan as well as the best except for a
    few beams (a look-alike): the first lead is large, the second small."""
    from mapkit.localize.decide import lead_z

    rng = np.random.default_rng(0)
    best = np.clip(0.9 + 0.02 * rng.standard_normal(180), 0, 1)
    broad = best - 0.05 + 0.01 * rng.standard_normal(180)
    few = best.copy()
    few[:9] -= 1.0  # 9 of 180 beams: 0.05 of the score
    assert best.mean() - broad.mean() == pytest.approx(0.05, abs=0.005)
    assert best.mean() - few.mean() == pytest.approx(0.05, abs=1e-9)
    assert lead_z(best, broad) > 20.0
    assert 2.0 < lead_z(best, few) < 4.0
    assert lead_z(best, best) == 0.0 and lead_z(best, best - 0.1) == math.inf
    assert lead_z(best, best + 0.1) == -math.inf and math.isnan(lead_z(best[:1], best[:1]))
    assert lead_z(np.r_[best, np.nan], np.r_[broad, 0.0]) == pytest.approx(lead_z(best, broad))


def test_a_look_alike_runner_up_is_not_confident_where_a_clear_winner_is() -> None:
    """The same scores (gap 0.1, well above the ambiguity gap): confident when the lead is
    carried by the whole scan, not when it rests on a few beams (the look-alike runner-up)."""
    rule = RULE.with_confidence(0.5, 0.0, 3.0)
    poses = np.array([[1.0, 1.0, 0.0], [9.0, 1.0, 0.0]])
    scores = np.array([0.9, 0.8])
    assert decide(poses, scores, 150, rule, lead=25.0).confident
    look_alike = decide(poses, scores, 150, rule, lead=2.1)
    assert look_alike.localized and not look_alike.ambiguous and not look_alike.confident
    assert not decide(poses, scores, 150, rule, lead=math.nan).confident
    assert decide(poses[:1], scores[:1], 150, rule).confident  # no runner-up: nothing to lead
    assert decide(poses, scores, 150, RULE, lead=0.1).confident  # an uncalibrated rule ignores it
    # a low score still lowers confidence, whatever the lead
    assert not decide(poses, np.array([0.45, 0.2]), 150, rule, lead=50.0).confident


def test_the_lead_threshold_round_trips_and_old_rules_load() -> None:
    r = RULE.with_confidence(0.4, 0.0, 2.5)
    assert r.confident_lead_z == 2.5 and DecisionRule.from_dict(r.as_dict()) == r
    old = {k: v for k, v in r.as_dict().items() if k != "confident_lead_z"}
    assert DecisionRule.from_dict(old).confident_lead_z == 0.0  # a calibration file from before
    assert "lead over the runner-up >= 2.50 standard errors" in r.confidence_text()
    for bad in (-1.0, math.inf, math.nan):
        with pytest.raises(UsageError, match="confident_lead_z"):
            DecisionRule(confident_lead_z=bad)


def test_choose_thresholds_takes_infinite_leads_and_ignores_nan() -> None:
    from mapkit.localize.calibrate import choose_thresholds

    best = np.array([0.9, 0.8, 0.85, 0.7, 0.6])
    lead = np.array([math.inf, 12.0, 8.0, 1.5, math.nan])
    correct = np.array([True, True, True, False, False])
    s, z, reached = choose_thresholds(best, lead, correct, np.ones(5, dtype=bool), 0.99)
    flag = (best >= s) & (lead >= z)
    assert reached and flag.tolist() == [True, True, True, False, False] and z > 1.5
