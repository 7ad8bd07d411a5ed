"""Scoring: the share of beams the map explains, from the exact raycaster and a fixed beam model."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mapkit.errors import UsageError
from mapkit.localize.score import BeamModel, ScanScorer, beam_responsibilities
from mapkit.occupancy.generate import generate_apartment
from mapkit.scans.scanner import ScannerModel


@pytest.fixture(scope="module")
def scorer() -> ScanScorer:
    m = generate_apartment(rooms=3, seed=4, size_m=(8.0, 10.0))
    angles = tuple(np.linspace(-math.pi, math.pi, 180, endpoint=False))
    return ScanScorer(m, ScannerModel(name="t", angles_rad=angles, range_min_m=0.1, range_max_m=12.0))


def _free_pose(s: ScanScorer) -> np.ndarray:
    rows, cols = np.nonzero(s.map.free_mask)
    i = len(rows) // 2
    xy = s.map.cell_centers_world(rows[i], cols[i])
    return np.array([xy[0], xy[1], 0.4])


def test_a_noise_free_scan_at_its_pose_scores_one(scorer: ScanScorer) -> None:
    pose = _free_pose(scorer)
    scan = scorer.expected_ranges(pose[None])
    assert scorer.score(scan, pose[None, None])[0, 0] == pytest.approx(1.0, abs=1e-3)


def test_the_score_falls_away_from_the_pose(scorer: ScanScorer) -> None:
    pose = _free_pose(scorer)
    scan = scorer.expected_ranges(pose[None])
    near = pose + np.array([0.02, 0.0, 0.0])
    far = pose + np.array([0.6, 0.3, 0.5])
    s = scorer.score(scan, np.stack([pose, near, far])[None])[0]
    assert s[0] > s[1] > s[2]
    assert s[1] > 0.9 and s[2] < 0.5


def test_unmapped_obstacles_cost_their_share_of_beams(scorer: ScanScorer) -> None:
    pose = _free_pose(scorer)
    scan = scorer.expected_ranges(pose[None]).astype(np.float64)
    blocked = np.zeros(scan.shape[1], bool)
    blocked[:45] = True  # a quarter of the beams see a person 0.3 m away
    scan[0, blocked] = scan[0, blocked] / 3.0  # a person a third of the way to the wall
    s = scorer.score(scan, pose[None, None])[0, 0]
    assert s == pytest.approx(0.75, abs=0.01)


def test_no_return_agrees_only_where_the_map_predicts_none() -> None:
    z = np.array([[np.inf, np.inf, 2.0, 2.0]])
    r = np.array([[np.inf, 2.0, np.inf, 2.0]])
    resp = beam_responsibilities(z, r, ~np.isfinite(z), ~np.isfinite(r))
    assert resp[0].tolist() == pytest.approx([1.0, 0.0, 0.0, resp[0, 3]])
    assert resp[0, 3] > 0.99


def test_a_beam_counts_until_about_four_sigma_off() -> None:
    bm = BeamModel()
    z = 2.0 + np.array([[3.0, 3.8, 5.0]]) * bm.sigma_hit_m
    r = np.full_like(z, 2.0)
    resp = beam_responsibilities(z, r, np.zeros_like(z, bool), np.zeros_like(r, bool), bm)[0]
    assert resp[0] > 0.9 and 0.3 < resp[1] < 0.7 and resp[2] < 0.1


def test_nan_poses_score_nan_and_shapes_are_checked(scorer: ScanScorer) -> None:
    pose = _free_pose(scorer)
    scan = scorer.expected_ranges(pose[None])
    s = scorer.score(scan, np.stack([pose, [np.nan] * 3])[None])
    assert np.isfinite(s[0, 0]) and np.isnan(s[0, 1])
    with pytest.raises(UsageError, match="ranges must be"):
        scorer.score(scan[:, :10], pose[None, None])
    with pytest.raises(UsageError, match="poses must be"):
        scorer.score(scan, pose[None])


def test_the_beam_model_refuses_bad_parameters() -> None:
    with pytest.raises(UsageError, match="sigma_hit_m"):
        BeamModel(sigma_hit_m=0.0)
    with pytest.raises(UsageError, match="z_hit"):
        BeamModel(z_hit=0.0)
