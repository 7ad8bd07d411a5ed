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
