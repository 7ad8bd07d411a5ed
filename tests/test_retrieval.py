"""Retrieval proposals (`--method retrieval`): the descriptor, the distinct places, the proposals
on synthetic scans, the localizer built on them, and the command."""

from __future__ import annotations

import contextlib
import csv
import io
import json
import math
from pathlib import Path

import numpy as np
import pytest

from mapkit.cli import main
from mapkit.errors import UsageError
from mapkit.geometry import Pose2D, wrap_angle
from mapkit.localize.pipeline import LocalizerOptions, MapLocalizer
from mapkit.localize.retrieval import (
    RetrievalIndex,
    RetrievalParams,
    RetrievalProposer,
    describe,
    distinct_places,
    lattice_positions,
)
from mapkit.localize.setup import build_localizer
from mapkit.occupancy.generate import generate_apartment
from mapkit.occupancy.occmap import OccupancyMap, save_map
from mapkit.recordings.simulate import SimulateOptions, simulate
from mapkit.scans.effects import SensorEffects
from mapkit.scans.sampling import sample_poses
from mapkit.scans.scanner import ScannerModel
from mapkit.scans.synth import ScanMaker
from mapkit.train.proposer import proposal_recall

# a SICK-like 180 degree scanner, as on the real recordings, mounted ahead of the base
SICK = ScannerModel.from_increment(
    "sick180", -math.pi / 2, math.radians(1.0), 181, 0.05, 30.0, T_base_laser=Pose2D(0.1, 0.0, 0.0)
)


@pytest.fixture(scope="module")
def apartment() -> OccupancyMap:
    return generate_apartment(rooms=3, seed=5, size_m=(8.0, 10.0))


@pytest.fixture(scope="module")
def proposer(apartment: OccupancyMap) -> RetrievalProposer:
    return RetrievalProposer(apartment, SICK)


def _scans(
    m: OccupancyMap, n: int, seed: int, effects: SensorEffects | None = None
) -> tuple[np.ndarray, ...]:
    rng = np.random.default_rng(seed)
    poses = sample_poses(m, n, rng, clearance_m=0.3, heading="uniform")
    maker = ScanMaker(m, SICK, effects=effects, threads=1)
    return poses, maker.scans_at(SICK.laser_poses(poses), rng, encode=False)


def test_describe_is_the_log_median_of_each_sector_and_the_cap_where_nothing_returns() -> None:
    rng = np.random.default_rng(0)
    r = rng.uniform(0.1, 40.0, (20, SICK.beam_count))
    r[rng.random(r.shape) < 0.3] = np.inf  # no returns are left out of the median
    r[:2, :60] = np.nan  # sectors with no return at all
    d = describe(r, SICK, 30, 25.0)
    assert d.shape == (20, 30) and d.dtype == np.float32
    edges = np.linspace(0, SICK.beam_count, 31).round().astype(int)
    for j in range(30):
        part = r[:, edges[j] : edges[j + 1]]
        valid = np.where(np.isfinite(part) & (part < SICK.range_max_m), np.clip(part, 0.2, 25.0), np.nan)
        with np.errstate(all="ignore"), __import__("warnings").catch_warnings():
            __import__("warnings").simplefilter("ignore", RuntimeWarning)
            ref = np.log(np.where(np.isnan(np.nanmedian(valid, axis=1)), 25.0, np.nanmedian(valid, axis=1)))
        np.testing.assert_allclose(d[:, j], ref, atol=1e-5)
    assert np.all(d[:2, :9] == np.float32(math.log(25.0)))
    with pytest.raises(UsageError, match=r"\(N, 181\)"):
        describe(r[:, :90], SICK, 30, 25.0)


def test_distinct_places_keeps_the_best_of_each_place_in_order() -> None:
    poses = np.array(
        [[0, 0, 0], [0.1, 0, 0.05], [0, 0, math.pi], [2, 0, 0], [0.2, 0.1, 0], [2.1, 0, 0.1], [5, 5, 0]],
        float,
    )
    out = distinct_places(poses, 10, 0.5, math.radians(20))
    np.testing.assert_array_equal(out, poses[[0, 2, 3, 6]])  # the turned one is another hypothesis
    np.testing.assert_array_equal(distinct_places(poses, 2, 0.5, math.radians(20)), poses[[0, 2]])
    assert distinct_places(poses[:0], 4, 0.5, 0.3).shape == (0, 3)


def test_the_lattice_covers_the_free_space_within_the_refinements_reach(apartment: OccupancyMap) -> None:
    xy = lattice_positions(apartment, 0.25, 0.15)
    rng = np.random.default_rng(1)
    poses = sample_poses(apartment, 300, rng, clearance_m=0.3)
    nearest = np.min(np.hypot(poses[:, None, 0] - xy[None, :, 0], poses[:, None, 1] - xy[None, :, 1]), axis=1)
    assert nearest.max() <= 0.25 * math.sqrt(2) / 2 + 0.05  # half a lattice diagonal, and a cell
    with pytest.raises(UsageError, match="clearance"):
        RetrievalIndex(apartment, SICK, RetrievalParams(clearance_m=50.0))


def test_proposals_hold_the_true_pose_of_noisy_scans_anywhere_with_any_heading(
    apartment: OccupancyMap, proposer: RetrievalProposer
) -> None:
    effects = SensorEffects(noise_sigma_m=0.02, dropout_prob=0.05)
    poses, scans = _scans(apartment, 60, seed=2, effects=effects)
    cand = proposer.propose_batch(scans.astype(np.float64), None)
    assert all(c.shape[1] == 3 and 0 < c.shape[0] <= 16 for c in cand)
    k = max(c.shape[0] for c in cand)
    stacked = np.full((len(cand), k, 3), np.nan)
    for i, c in enumerate(cand):
        stacked[i, : len(c)] = c
    rec = proposal_recall(stacked, SICK.laser_poses(poses), (1, 4, 16), xy_m=0.3, yaw_rad=math.radians(10))
    assert rec[16] >= 0.9 and rec[4] >= 0.8, rec
    # one scan at a time answers as the batch does, and a known heading keeps the proposals near it
    one = proposer.propose(np.zeros((0, 2)), None, scans[0].astype(np.float64))
    np.testing.assert_array_equal(one, cand[0])
    yaw = float(SICK.laser_poses(poses[:1])[0, 2])
    near = proposer.propose(np.zeros((0, 2)), yaw, scans[0].astype(np.float64))
    assert np.all(np.abs(wrap_angle(near[:, 2] - yaw)) <= math.radians(5.0) + 1e-9)


def test_the_index_is_deterministic_and_rebuilt_the_same_after_pickling(
    apartment: OccupancyMap, proposer: RetrievalProposer
) -> None:
    import pickle

    _, scans = _scans(apartment, 8, seed=4)
    again = pickle.loads(pickle.dumps(proposer))
    a = proposer.propose_batch(scans.astype(np.float64), None)
    b = again.propose_batch(scans.astype(np.float64), None)
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x, y)
    flat = RetrievalProposer(apartment, SICK, RetrievalParams(index="flat"))
    assert flat.index.descriptors.shape == proposer.index.descriptors.shape
    with pytest.raises(UsageError, match="divide 360"):
        RetrievalParams(heading_step_deg=7.0)
    with pytest.raises(UsageError, match="index"):
        RetrievalParams(index="hnsw")


def test_the_localizer_on_retrieval_proposals_finds_noisy_scans(apartment: OccupancyMap) -> None:
    loc = build_localizer(apartment, SICK, method="retrieval", surface="boundary")
    assert isinstance(loc, MapLocalizer) and loc.method == "retrieval"
    effects = SensorEffects(noise_sigma_m=0.02, dropout_prob=0.05)
    gt, scans = _scans(apartment, 30, seed=6, effects=effects)
    hyp = loc.localize(scans)
    best = hyp.best()
    ok = (np.hypot(best[:, 0] - gt[:, 0], best[:, 1] - gt[:, 1]) < 0.1) & (
        np.abs(wrap_angle(best[:, 2] - gt[:, 2])) < math.radians(2)
    )
    # 26 of 30 measured; the correlative search gets 27: the misses of both are look-alikes of a
    # 180 degree view (turned 90-180 deg, metres away, scoring as well as the truth)
    assert ok.mean() >= 0.8, ok.mean()
    with pytest.raises(UsageError, match="needs only the map"):
        build_localizer(apartment, SICK, method="retrieval", model="x.pt")
    assert MapLocalizer(apartment, SICK, RetrievalProposer(apartment, SICK), LocalizerOptions()).top_k == 4


def test_mapkit_localize_method_retrieval_writes_poses_near_the_truth(
    apartment: OccupancyMap, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    map_yaml = save_map(apartment, tmp_path / "apt.yaml")[0]
    sim = simulate(apartment, SICK, tmp_path / "sim.mcap", SimulateOptions(n_scans=16, seed=2), threads=1)
    out = tmp_path / "out"
    buf = io.StringIO()
    argv = ["localize", str(sim.path), "--map", str(map_yaml), "--method", "retrieval", "-o", str(out),
            "--calibration-scans", "40", "--threads", "1", "--quiet"]  # fmt: skip
    with contextlib.redirect_stdout(buf):
        assert main(argv) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["method"] == "retrieval"
    with (out / "poses.csv").open(newline="") as f:
        rows = list(csv.DictReader(f))
    est = np.array([[float(r["x_m"]), float(r["y_m"])] for r in rows])
    gt = sim.trajectory.T_map_base[:, :2]
    assert np.median(np.hypot(*(est - gt).T)) < 0.05
    # a model is for the network's methods: one line, exit 2, nothing written
    capsys.readouterr()
    rc = main([*argv[:6], "-o", str(tmp_path / "again"), "--model", str(map_yaml), "--quiet"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "needs only the map" in err[0], err
    assert not (tmp_path / "again").exists()
