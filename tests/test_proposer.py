"""The full-pose network (issue 11): classes, training, heading from the scan, several places,
the shared stages behind it, the hybrid fallback, ONNX export, and the commands."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from numpy.typing import NDArray

from mapkit.cli import main
from mapkit.geometry import Pose2D, wrap_angle
from mapkit.localize.pipeline import CorrelativeProposer, LocalizerOptions, MapLocalizer
from mapkit.occupancy.occmap import FREE, OCCUPIED, UNKNOWN, OccupancyMap, load_map, save_map
from mapkit.scans.raycast import Raycaster
from mapkit.scans.sampling import sample_poses
from mapkit.scans.scanner import ScannerModel, scanner_preset
from mapkit.scans.synth import SynthOptions, synthesize
from mapkit.train.checkpoint import load_checkpoint
from mapkit.train.infer import NetProposer
from mapkit.train.loop import TrainConfig, train
from mapkit.train.proposer import PlaceGrid, ProposerConfig, load_proposer, proposal_recall
from tests.conftest import fill_world_rect

torch.set_num_threads(1)

RES = 0.05
#: about 20 s of training on this machine: enough for a small room
QUICK = TrainConfig(epochs=25, batch_size=64, lr=3e-3, threads=1, device="cpu", seed=0)


def _walls(w_m: float, h_m: float) -> tuple[OccupancyMap, NDArray[np.int8]]:
    m = OccupancyMap(
        grid=np.full((round(h_m / RES), round(w_m / RES)), UNKNOWN, np.int8),
        resolution_m=RES,
        origin=Pose2D(),
    )
    return m, m.grid.copy()


def _room(g: NDArray[np.int8], m: OccupancyMap, x0: float, y0: float, x1: float, y1: float) -> None:
    fill_world_rect(m, g, x0, y0, x1, y1, OCCUPIED)
    fill_world_rect(m, g, x0 + 0.1, y0 + 0.1, x1 - 0.1, y1 - 0.1, FREE)


def odd_room() -> OccupancyMap:
    """A 6 x 4 m room with a box, a pillar and a notch: every pose looks different."""
    m, g = _walls(6.4, 4.4)
    _room(g, m, 0.2, 0.2, 6.2, 4.2)
    fill_world_rect(m, g, 1.2, 0.9, 1.8, 1.3, OCCUPIED)  # a box
    fill_world_rect(m, g, 4.4, 2.9, 4.6, 3.1, OCCUPIED)  # a pillar
    fill_world_rect(m, g, 5.2, 0.2, 6.2, 1.4, OCCUPIED)  # a notch in one corner
    return m.with_grid(g)


def twin_rooms() -> OccupancyMap:
    """Two closed 3 x 3 m rooms, the same box in the same place of each: scans cannot tell them apart."""
    m, g = _walls(7.0, 3.6)
    for x0 in (0.2, 3.6):
        _room(g, m, x0, 0.2, x0 + 3.2, 3.4)
        fill_world_rect(m, g, x0 + 0.6, 0.6, x0 + 1.2, 1.0, OCCUPIED)
        fill_world_rect(m, g, x0 + 2.2, 2.3, x0 + 2.4, 2.5, OCCUPIED)
    return m.with_grid(g)


def _train(root: Path, m: OccupancyMap, scanner: ScannerModel, cfg: ProposerConfig | None = None) -> Path:
    yaml_path = save_map(m, root / "map.yaml")[0]
    opts = SynthOptions(n=3000, seed=0, heading="uniform")
    ds = synthesize(load_map(yaml_path), scanner, root / "ds", opts, threads=1).path
    return train(
        ds, root / "full.pt", QUICK, progress=False, proposer=cfg or ProposerConfig(cell_m=0.5)
    ).best_path


def _scans(m: OccupancyMap, scanner: ScannerModel, poses: NDArray[np.float64]) -> NDArray[np.float64]:
    rc = Raycaster(m, unknown="occupied")
    r = rc.cast(scanner.laser_poses(poses), scanner.angles_array(), scanner.range_max_m, threads=1)
    return np.asarray(r, dtype=np.float64)


SCANNER_360 = scanner_preset("lds-01")
SCANNER_180 = ScannerModel(
    name="half", angles_rad=tuple(np.radians(np.arange(-90.0, 90.0, 1.0))), range_min_m=0.05, range_max_m=8.0
)


@pytest.fixture(scope="module")
def odd(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("proposer_odd")
    return {"model": _train(root, odd_room(), SCANNER_360), "map": root / "map.yaml", "root": root}


@pytest.fixture(scope="module")
def odd180(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("proposer_odd180")
    return {"model": _train(root, odd_room(), SCANNER_180), "map": root / "map.yaml", "root": root}


# ------------------------------------------------------------------------------------ the classes


def test_place_grid_round_trips_poses_and_covers_only_free_space() -> None:
    m = odd_room()
    g = PlaceGrid.for_map(m, 0.5, 16)
    poses = sample_poses(m, 500, np.random.default_rng(0), clearance_m=0.0, heading="uniform")
    cls, off = g.encode(poses)
    assert (cls >= 0).all() and cls.max() < g.n_classes
    assert np.all(np.abs(off) <= 0.5 + 1e-6)
    back = g.decode(cls, off)
    np.testing.assert_allclose(back[:, :2], poses[:, :2], atol=1e-5)
    assert np.abs(wrap_angle(back[:, 2] - poses[:, 2])).max() < 1e-5
    # a 6.4 x 4.4 m map of 0.5 m cells: only the cells over the room's free space are classes
    assert g.n_cells <= 12 * 8 and g.n_classes == g.n_cells * 16
    assert g.encode(np.array([[-5.0, -5.0, 0.0]]))[0][0] == -1
    assert PlaceGrid.from_dict(json.loads(json.dumps(g.to_dict()))) == g


def test_recall_counts_a_hit_among_the_first_k() -> None:
    truth = np.zeros((2, 3))
    poses = np.array([[[1.0, 0, 0], [0.1, 0, 0.05]], [[0.0, 0, 1.0], [2.0, 0, 0]]])
    rec = proposal_recall(poses, truth, (1, 2), xy_m=0.3, yaw_rad=math.radians(10))
    assert rec == {1: 0.0, 2: 0.5}


# ------------------------------------------------------------------------ trained: heading from the scan


def _localize_rotated(
    model: Path, map_yaml: Path, scanner: ScannerModel
) -> tuple[NDArray, NDArray, MapLocalizer]:
    m = load_map(map_yaml)
    loc = MapLocalizer(m, scanner, NetProposer(model, scanner), LocalizerOptions(surface="boundary"))
    rng = np.random.default_rng(7)
    base = sample_poses(m, 20, rng, clearance_m=0.4, heading="uniform")
    # the same places, turned to other headings: the network must estimate each heading
    poses = np.concatenate([base, base + np.array([0.0, 0.0, 2.1]), base + np.array([0.0, 0.0, -1.3])])
    poses[:, 2] = wrap_angle(poses[:, 2])
    hyp = loc.localize(_scans(m, scanner, poses))
    return poses, hyp.best(), loc


@pytest.mark.parametrize("which", ["odd", "odd180"])
def test_heading_is_estimated_from_rotated_scans(which: str, request: pytest.FixtureRequest) -> None:
    d = request.getfixturevalue(which)
    scanner = SCANNER_360 if which == "odd" else SCANNER_180
    poses, est, _ = _localize_rotated(d["model"], d["map"], scanner)
    err_xy = np.hypot(*(est[:, :2] - poses[:, :2]).T)
    err_yaw = np.degrees(np.abs(wrap_angle(est[:, 2] - poses[:, 2])))
    ok = (err_xy < 0.05) & (err_yaw < 1.0)
    assert ok.mean() >= 0.85, (which, ok.mean(), np.median(err_xy), np.median(err_yaw))


def test_the_proposals_are_poses_with_probabilities(odd: dict[str, Path]) -> None:
    prop = NetProposer(odd["model"], SCANNER_360, k=8, min_ratio=0.0)
    m = load_map(odd["map"])
    poses = sample_poses(m, 30, np.random.default_rng(3), clearance_m=0.3, heading="uniform")
    prob, cand = prop.proposals(_scans(m, SCANNER_360, poses))
    assert prob.shape == (30, 8) and cand.shape == (30, 8, 3)
    assert np.all(np.diff(prob, axis=1) <= 1e-7) and np.all((prob >= 0) & (prob <= 1))
    # a random proposer would put about 0.5 % of these within reach
    assert proposal_recall(cand, poses, (8,), xy_m=0.3, yaw_rad=math.radians(10))[8] >= 0.6
    ck = load_checkpoint(odd["model"])
    assert ck["kind"] == "proposer" and ck["heading"] == "estimated"


def test_two_identical_rooms_give_both_places(tmp_path: Path) -> None:
    m = twin_rooms()
    model = _train(tmp_path, m, SCANNER_360)
    loc = MapLocalizer(load_map(tmp_path / "map.yaml"), SCANNER_360, NetProposer(model, SCANNER_360, k=16),
                       LocalizerOptions(surface="boundary"))  # fmt: skip
    poses = np.array([[1.5, 2.4, 0.3], [2.4, 1.5, -2.0], [1.2, 1.9, 1.4]])
    hyp = loc.localize(_scans(m, SCANNER_360, poses))
    for i in range(3):
        ok = np.isfinite(hyp.poses[i, :, 0])
        assert ok.sum() >= 2, hyp.poses[i]
        xs = hyp.poses[i, ok, 0]
        # the true room and its twin 3.4 m east (or west), both explaining the scan
        assert (xs < 3.5).any() and (xs > 3.5).any(), hyp.poses[i]
        assert hyp.scores[i, 1] > 0.9 * hyp.scores[i, 0]
    assert hyp.ambiguous is not None and hyp.ambiguous.all()


# ------------------------------------------------------------------------------------------- hybrid


class _Counting:
    """A proposal stage that returns fixed laser poses and counts its calls."""

    def __init__(self, poses: NDArray[np.float64]) -> None:
        self.poses, self.calls = poses, 0

    def propose(self, points: NDArray, yaw: float | None, ranges: NDArray) -> NDArray[np.float64]:
        self.calls += 1
        return self.poses


def test_hybrid_asks_the_fallback_only_for_scans_left_unconfident() -> None:
    m = odd_room()
    truth = np.array([[2.5, 2.5, 0.4]])
    scans = _scans(m, SCANNER_360, truth)
    rule = LocalizerOptions().rule.with_confidence(0.5, 0.0)
    opts = LocalizerOptions(surface="boundary", rule=rule)
    wrong = _Counting(np.array([[4.0, 1.0, 2.0]]))  # the network's answer far off: not confident
    fallback = CorrelativeProposer(m)
    calls: list[int] = []
    real = fallback.propose
    fallback.propose = lambda *a: (calls.append(1), real(*a))[1]  # type: ignore[method-assign]
    hyp = MapLocalizer(m, SCANNER_360, wrong, opts, fallback=fallback).localize(scans)
    best = hyp.best()[0]
    assert calls == [1] and np.hypot(*(best[:2] - truth[0, :2])) < 0.02
    assert hyp.confident is not None and hyp.confident[0]
    # a right first answer is confident: the fallback is not asked
    right = _Counting(np.array([[2.52, 2.47, 0.42]]))
    calls.clear()
    hyp = MapLocalizer(m, SCANNER_360, right, opts, fallback=fallback).localize(scans)
    assert calls == [] and right.calls == 1 and hyp.confident is not None and hyp.confident[0]


def test_a_hybrid_keeps_its_fallback_and_rules_in_worker_processes() -> None:
    """Workers get the localizer pickled: the fallback, its rule and the method must travel."""
    import pickle

    m = odd_room()
    rule = LocalizerOptions().rule.with_confidence(0.6, 0.05)
    fb_rule = LocalizerOptions().rule.with_confidence(0.3, 0.01)
    loc = MapLocalizer(m, SCANNER_360, _Counting(np.zeros((1, 3))), fallback=CorrelativeProposer(m))
    loc = loc.with_rule(rule, fb_rule)
    loc.method, loc.model_sha256 = "hybrid", "abc"
    back = pickle.loads(pickle.dumps(loc))
    assert isinstance(back.fallback, CorrelativeProposer) and back.fallback_rule == fb_rule
    assert back.options.rule == rule and (back.method, back.model_sha256) == ("hybrid", "abc")


# --------------------------------------------------------------------------------------------- export


def test_onnx_export_of_the_full_pose_model_matches_torch(odd: dict[str, Path], tmp_path: Path) -> None:
    ort = pytest.importorskip("onnxruntime")
    from mapkit.train.export import export_onnx

    out = export_onnx(odd["model"], tmp_path / "full.onnx", proposals=6)
    m = load_map(odd["map"])
    poses = sample_poses(m, 16, np.random.default_rng(5), clearance_m=0.3, heading="uniform")
    r = _scans(m, SCANNER_360, poses).astype(np.float32)
    r[0, :10] = np.inf  # no returns are part of the input
    sess = ort.InferenceSession(str(out))
    got_poses, got_scores = sess.run(None, {"ranges": r})
    prob, cand = NetProposer(odd["model"], SCANNER_360, k=6).proposals(r)
    np.testing.assert_allclose(got_scores, prob, atol=1e-4)
    np.testing.assert_allclose(got_poses[..., :2], cand[..., :2], atol=1e-4)
    assert np.abs(wrap_angle(got_poses[..., 2] - cand[..., 2])).max() < 1e-4
    import onnx

    props = {p.key: p.value for p in onnx.load(str(out)).metadata_props}
    assert props["heading"] == "estimated" and props["inputs"] == "ranges"


# ----------------------------------------------------------------------------- onnxruntime backend


def _check_same_proposals(a: tuple[NDArray, NDArray], b: tuple[NDArray, NDArray]) -> None:
    """Same proposals in the same order: poses within 1e-4 m and 1e-5 rad, probabilities within 1e-4."""
    (pa, ca), (pb, cb) = a, b
    assert pa.shape == pb.shape and ca.shape == cb.shape
    np.testing.assert_allclose(pa, pb, atol=1e-4, rtol=0)
    np.testing.assert_allclose(ca[..., :2], cb[..., :2], atol=1e-4, rtol=0)
    assert np.abs(wrap_angle(ca[..., 2] - cb[..., 2])).max() < 1e-5


def test_onnx_and_torch_backends_give_the_same_proposals(odd: dict[str, Path]) -> None:
    pytest.importorskip("onnxruntime")
    m = load_map(odd["map"])
    poses = sample_poses(m, 24, np.random.default_rng(11), clearance_m=0.3, heading="uniform")
    r = _scans(m, SCANNER_360, poses)
    r[0, :30] = np.inf  # no returns, and a NaN, go into the graph as they are
    r[1, 5] = np.nan
    by = {b: NetProposer(odd["model"], SCANNER_360, k=8, min_ratio=0.0, backend=b) for b in ("torch", "onnx")}
    assert by["torch"].backend == "torch" and by["onnx"].backend == "onnx"
    auto = NetProposer(odd["model"], SCANNER_360)  # onnxruntime for small calls, torch for large ones
    assert auto.backend == "auto" and auto.engine_for(1) == "onnx" and auto.engine_for(1000) == "torch"
    _check_same_proposals(by["torch"].proposals(r), by["onnx"].proposals(r))
    for i in (0, 5):  # one scan per call, the pipeline's case
        _check_same_proposals(by["torch"].proposals(r[i : i + 1]), by["onnx"].proposals(r[i : i + 1]))
    # the kept laser poses (min_ratio, near duplicates dropped) are the same too
    kept = {b: NetProposer(odd["model"], SCANNER_360, backend=b).propose_batch(r, None) for b in by}
    for t, o in zip(kept["torch"], kept["onnx"], strict=True):
        assert t.shape == o.shape
        np.testing.assert_allclose(t[:, :2], o[:, :2], atol=1e-4)
    empty = by["onnx"].proposals(np.zeros((0, SCANNER_360.beam_count)))
    assert empty[0].shape == (0, 8) and empty[1].shape == (0, 8, 3)


def test_onnx_backend_without_onnxruntime_is_a_one_line_error(
    odd: dict[str, Path], monkeypatch: pytest.MonkeyPatch
) -> None:
    import sys

    from mapkit.errors import UsageError

    monkeypatch.setitem(sys.modules, "onnxruntime", None)  # `import onnxruntime` raises ImportError
    with pytest.raises(UsageError, match="needs onnxruntime") as info:
        NetProposer(odd["model"], SCANNER_360, backend="onnx")
    assert "\n" not in str(info.value)
    auto = NetProposer(odd["model"], SCANNER_360)
    assert auto.backend == "torch" and auto.engine_for(1) == "torch"  # auto falls back
    with pytest.raises(UsageError, match="one of auto, torch, onnx"):
        NetProposer(odd["model"], SCANNER_360, backend="tensorrt")


def _worker_proposals(prop: NetProposer, r: NDArray) -> tuple[str, bool, tuple[NDArray, NDArray]]:
    """In a spawned worker: where the unpickled proposer runs these scans, whether it had to
    export (torch's exporter imports onnx), its proposals."""
    import sys

    return prop.engine_for(len(r)), "onnx" in sys.modules, prop.proposals(r)


def test_the_onnx_backend_survives_pickling_into_a_worker(odd: dict[str, Path]) -> None:
    import multiprocessing
    import pickle
    from concurrent.futures import ProcessPoolExecutor

    pytest.importorskip("onnxruntime")
    prop = NetProposer(odd["model"], SCANNER_360, k=6, min_ratio=0.0, mass=0.9)  # backend auto
    back = pickle.loads(pickle.dumps(prop))
    assert (back.backend, back.k, back.min_ratio, back.mass, back.threads) == ("auto", 6, 0.0, 0.9, 1)
    m = load_map(odd["map"])
    poses = sample_poses(m, 8, np.random.default_rng(2), clearance_m=0.3, heading="uniform")
    r = _scans(m, SCANNER_360, poses)
    want = NetProposer(odd["model"], SCANNER_360, k=6, backend="torch").proposals(r)
    with ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn")) as pool:
        engine, exported, got = pool.submit(_worker_proposals, prop, r).result(timeout=120)
    # the graph travelled with the proposer: the worker built its session without exporting
    assert engine == "onnx" and not exported
    _check_same_proposals(want, got)


# ------------------------------------------------------------------------------------------ commands


def test_train_on_a_uniform_dataset_makes_the_full_pose_model_by_default(tmp_path: Path) -> None:
    yaml_path = save_map(odd_room(), tmp_path / "map.yaml")[0]
    ds = tmp_path / "ds"
    assert main(["synth", "--map", str(yaml_path), "--n", "600", "--heading", "uniform", "-o", str(ds),
                 "--quiet", "--threads", "1"]) == 0  # fmt: skip
    out = tmp_path / "m.pt"
    assert main(["train", str(ds), "-o", str(out), "--epochs", "1", "--quiet", "--threads", "1"]) == 0
    assert load_checkpoint(out)["kind"] == "proposer"
    net, spec, _ = load_proposer(out)
    assert net.grid.cell_m == 1.5 and net.grid.headings == 12 and spec.beams == 360
    fixed = tmp_path / "fixed"
    assert main(["synth", "--map", str(yaml_path), "--n", "600", "--heading", "fixed", "-o", str(fixed),
                 "--quiet", "--threads", "1"]) == 0  # fmt: skip
    assert main(["train", str(fixed), "-o", str(tmp_path / "k.pt"), "--epochs", "1", "--quiet"]) == 0
    assert load_checkpoint(tmp_path / "k.pt").get("kind") is None  # the paper's known-heading model
    assert main(["train", str(ds), "-o", str(tmp_path / "k2.pt"), "--epochs", "1", "--quiet",
                 "--heading", "known"]) == 0  # fmt: skip
    assert load_checkpoint(tmp_path / "k2.pt").get("kind") is None


def test_localize_and_evaluate_with_the_network(odd: dict[str, Path], tmp_path: Path) -> None:
    from mapkit.recordings.simulate import SimulateOptions, simulate

    m = load_map(odd["map"])
    bag = tmp_path / "drive.mcap"
    simulate(m, SCANNER_360, bag, SimulateOptions(n_scans=30, seed=2), threads=1)
    out = tmp_path / "loc"
    args = ["localize", str(bag), "--map", str(odd["map"]), "--method", "net", "--model", str(odd["model"])]
    assert main([*args, "-o", str(out), "--quiet", "--calibration-scans", "40", "--threads", "1"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["method"] == "net" and summary["counts"]["localized"] >= 27
    cal = json.loads((out / "calibration.json").read_text())
    assert cal["method"] == "net" and cal["model_sha256"]
    # a model of another map is refused before any work
    other = save_map(twin_rooms(), tmp_path / "twins.yaml")[0]
    wrong = ["localize", str(bag), "--map", str(other), "--method", "net", "--model", str(odd["model"])]
    assert main([*wrong, "-o", str(tmp_path / "w"), "--quiet"]) == 2 and not (tmp_path / "w").exists()
    # a calibration of the network is refused for the correlative method
    again = ["localize", str(bag), "--map", str(odd["map"]), "--calibration", str(out / "calibration.json")]
    assert main([*again, "-o", str(tmp_path / "x"), "--quiet"]) == 2
    assert not (tmp_path / "x").exists()

    from mapkit.evaluate.cli import main as evaluate_main

    rep = tmp_path / "cmp"
    argv = [str(bag), "--map", str(odd["map"]), "--model", str(odd["model"]), "--method", "net,correlative",
            "--calibration-scans", "40", "--threads", "1", "-o", str(rep), "--quiet"]  # fmt: skip
    assert evaluate_main(argv) == 0
    doc = json.loads((rep / "comparison.json").read_text())
    assert set(doc["methods"]) == {"net", "correlative"}
    for f in doc["methods"].values():
        assert f["success_0.25_m_5_deg"] >= 0.9 and f["latency_median_ms"] > 0
    assert doc["methods"]["correlative"]["speedup_vs_correlative"] == pytest.approx(1.0)
    assert (rep / "methods_cdf.png").stat().st_size > 1000 and (rep / "net" / "index.html").exists()
    assert "net/index.html" in (rep / "index.html").read_text()
