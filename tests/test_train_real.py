"""Real scans in training: `mapkit train SYNTH --real LABELLED`, what the checkpoint records,
and the refusals (another map, another scanner, not a labelled dataset, the known-heading model).

A simulated drive labelled by `mapkit label` stands in for a real recording (its ground truth
is known); one epoch on a few hundred synthetic scans.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from mapkit.cli import main
from mapkit.geometry import Pose2D
from mapkit.localize.label import LabelOptions, label_recording
from mapkit.occupancy.generate import generate_apartment
from mapkit.occupancy.occmap import FREE, OCCUPIED, OccupancyMap, load_map, save_map
from mapkit.recordings.laserscans import read_scans
from mapkit.recordings.simulate import SimulateOptions, simulate
from mapkit.recordings.window import ScanWindow
from mapkit.scans.dataset import open_dataset
from mapkit.scans.scanids import scan_ids
from mapkit.scans.scanner import ScannerModel
from mapkit.scans.synth import SynthOptions, synthesize
from mapkit.train.checkpoint import load_checkpoint
from mapkit.train.loop import TrainConfig, train
from mapkit.train.proposer import ProposerConfig

torch.set_num_threads(1)

MOUNTED = ScannerModel.from_increment(
    "mounted", -math.radians(135), math.radians(1.5), 181, 0.05, 12.0, T_base_laser=Pose2D(0.15, 0.05, 0.2)
)
N_SCANS = 40
ONE_EPOCH = ["--epochs", "1", "--batch-size", "32", "--threads", "1", "--device", "cpu", "--quiet",
             "--place-cell", "1.0"]  # fmt: skip
QUICK = TrainConfig(epochs=1, batch_size=32, threads=1, device="cpu", seed=0)


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """An apartment, a drive through it labelled by mapkit label (whole and first half), and a
    --heading uniform synthetic dataset of the same map and scanner."""
    d = tmp_path_factory.mktemp("train_real")
    m = generate_apartment(rooms=3, seed=3, size_m=(8.0, 10.0))
    map_yaml = save_map(m, d / "apt.yaml")[0]
    sim = simulate(m, MOUNTED, d / "drive.mcap", SimulateOptions(n_scans=N_SCANS, seed=2), threads=1)
    fast = dict(calibration_scans=40, threads=1)
    label = label_recording(sim.path, map_yaml, d / "label", options=LabelOptions(**fast)).out_dir  # type: ignore[arg-type]
    half = label_recording(
        sim.path, map_yaml, d / "label_half",
        options=LabelOptions(window=ScanWindow.parse(None, "0.5"), **fast),  # type: ignore[arg-type]
    ).out_dir  # fmt: skip
    scanner = read_scans(sim.path).scanner  # the bag's, as mapkit synth --scanner-from reads it
    syn = synthesize(
        load_map(map_yaml), scanner, d / "syn", SynthOptions(n=400, heading="uniform"), threads=1
    )
    return {"dir": d, "map_yaml": map_yaml, "bag": sim.path, "label": label, "half": half, "syn": syn.path}


def _run(argv: list[str]) -> int:
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        try:
            return main(argv)
        except SystemExit as exit_:  # argparse's own refusals
            return int(exit_.code or 0)


def one_line_error(capsys: pytest.CaptureFixture[str], rc: int, *needles: str) -> str:
    err = capsys.readouterr().err
    assert rc == 2, err
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1, err
    assert "Traceback" not in err
    for n in needles:
        assert n in lines[0], lines[0]
    return lines[0]


def test_train_with_real_scans_records_the_scans_it_trained_on(
    world: dict[str, Path], tmp_path: Path
) -> None:
    out = tmp_path / "real.pt"
    assert _run(["train", str(world["syn"]), "-o", str(out), *ONE_EPOCH, "--real", str(world["label"]),
                 "--real-ratio", "0.25"]) == 0  # fmt: skip
    doc = load_checkpoint(out)
    lab = open_dataset(world["label"])
    assert lab.scan_ids is not None and lab.stamps_ns is not None
    train_rows = np.flatnonzero(np.asarray(lab.split) == 0)
    (rec,) = doc["real_scans"]
    assert rec["dataset"] == str(world["label"].resolve())
    assert rec["bag"] == str(world["bag"].resolve()) and rec["topic"] == "/scan"
    # 320 synthetic training scans, 8 real + 24 synthetic per batch: 13 steps, 104 real draws,
    # shuffled passes over the ~30 real training scans: every one of them used, none of validation
    assert rec["n"] == train_rows.size == len(rec["scan_ids"])
    assert sorted(rec["scan_ids"]) == sorted(int(v) for v in lab.scan_ids[train_rows])
    assert rec["first_stamp_ns"] == int(lab.stamps_ns[train_rows].min())
    assert rec["last_stamp_ns"] == int(lab.stamps_ns[train_rows].max())
    # the ids are those of the scans as read from the bag
    scans = read_scans(world["bag"])
    assert set(rec["scan_ids"]) <= {int(v) for v in scan_ids(scans.stamp_ns, scans.ranges_m)}
    assert doc["train_config"]["real"] == [str(world["label"])] and doc["train_config"]["real_ratio"] == 0.25
    (epoch,) = doc["history"]
    n_val = int((np.asarray(lab.split) == 1).sum())
    assert (
        n_val > 0 and epoch["real_val_scans"] == n_val and epoch["real_train_scans_used"] == train_rows.size
    )
    for k in (1, 4, 16):
        assert 0.0 <= epoch[f"real_val_recall_at_{k}"] <= 1.0 and 0.0 <= epoch[f"val_recall_at_{k}"] <= 1.0
    assert epoch["real_val_recall_at_1"] <= epoch["real_val_recall_at_16"]
    assert math.isfinite(epoch["real_val_top1_median_m"])


def test_only_the_real_scans_used_are_recorded(world: dict[str, Path], tmp_path: Path) -> None:
    lab = open_dataset(world["label"])
    assert lab.scan_ids is not None
    train_ids = {int(v) for v in lab.scan_ids[np.asarray(lab.split) == 0]}
    pc = ProposerConfig(cell_m=1.0)
    # 2 real scans in each of 10 batches: 20 draws from ~30 real training scans
    cfg = dataclasses.replace(QUICK, real=(str(world["label"]),), real_ratio=0.05)
    doc = load_checkpoint(
        train(world["syn"], tmp_path / "few.pt", cfg, progress=False, proposer=pc).best_path
    )
    (rec,) = doc["real_scans"]
    assert rec["n"] == len(rec["scan_ids"]) == len(set(rec["scan_ids"])) == 20 < len(train_ids)
    assert set(rec["scan_ids"]) <= train_ids
    # --real-ratio 0: validated on the real scans, trained on none of them
    cfg0 = dataclasses.replace(QUICK, real=(str(world["label"]),), real_ratio=0.0)
    doc0 = load_checkpoint(
        train(world["syn"], tmp_path / "none.pt", cfg0, progress=False, proposer=pc).best_path
    )
    assert doc0["real_scans"] == [] and "real_val_recall_at_1" in doc0["history"][0]
    # synthetic scans only: nothing recorded
    plain = load_checkpoint(
        train(world["syn"], tmp_path / "syn.pt", QUICK, progress=False, proposer=pc).best_path
    )
    assert plain["real_scans"] == [] and "real_val_recall_at_1" not in plain["history"][0]


def test_several_real_datasets_are_recorded_each(world: dict[str, Path], tmp_path: Path) -> None:
    out = tmp_path / "two.pt"
    argv = ["train", str(world["syn"]), "-o", str(out), *ONE_EPOCH, "--real", str(world["label"]),
            "--real", str(world["half"]), "--real-ratio", "0.5"]  # fmt: skip
    assert _run(argv) == 0
    recs = load_checkpoint(out)["real_scans"]
    assert [r["dataset"] for r in recs] == [str(world["label"].resolve()), str(world["half"].resolve())]
    half = open_dataset(world["half"])
    assert half.scan_ids is not None
    assert set(recs[1]["scan_ids"]) <= {int(v) for v in half.scan_ids[np.asarray(half.split) == 0]}


# ------------------------------------------------------------------ refusals


def _hall(d: Path) -> Path:
    g = np.full((160, 160), OCCUPIED, np.int8)
    g[10:150, 10:150] = FREE
    return save_map(OccupancyMap(grid=g, resolution_m=0.05, origin=Pose2D()), d / "hall.yaml")[0]


def _other_map(d: Path, w: dict[str, Path]) -> list[str]:
    scanner = read_scans(w["bag"]).scanner
    ds = synthesize(
        load_map(_hall(d)), scanner, d / "hall_ds", SynthOptions(n=60, heading="uniform"), threads=1
    )
    return [str(ds.path), "--real", str(w["label"])]


def _other_scanner(d: Path, w: dict[str, Path]) -> list[str]:
    narrow = ScannerModel.from_increment(
        "narrow", -math.radians(90), math.radians(2.0), 91, 0.05, 12.0, T_base_laser=Pose2D(0.15, 0.05, 0.2)
    )
    ds = synthesize(load_map(w["map_yaml"]), narrow, d / "narrow_ds", SynthOptions(n=60, heading="uniform"),
                    threads=1)  # fmt: skip
    return [str(ds.path), "--real", str(w["label"])]


BAD = {
    "a real dataset of another map": (_other_map, "labelled in another map"),
    "a real dataset of another scanner": (_other_scanner, "recorded with another scanner (181 beams"),
    "a synthetic dataset as --real": (
        lambda d, w: [str(w["syn"]), "--real", str(w["syn"])],
        "not a labelled real dataset",
    ),
    "no such real dataset": (lambda d, w: [str(w["syn"]), "--real", str(d / "none")], "no such dataset"),
    "the known-heading model": (
        lambda d, w: [str(w["syn"]), "--real", str(w["label"]), "--heading", "known"],
        "--real is for the full-pose model",
    ),
    "a ratio of 1": (lambda d, w: [str(w["syn"]), "--real", str(w["label"]), "--real-ratio", "1"], "[0, 1)"),
    "a negative ratio": (
        lambda d, w: [str(w["syn"]), "--real", str(w["label"]), "--real-ratio", "-0.1"],
        "[0, 1]",
    ),
}


@pytest.mark.parametrize("case", list(BAD))
def test_bad_real_input_is_one_line_exit_2_and_writes_nothing(
    case: str, world: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    make, needle = BAD[case]
    args = make(tmp_path, world)  # type: ignore[operator]
    before = sorted(p.name for p in tmp_path.iterdir())
    capsys.readouterr()
    rc = _run(["train", *args, "-o", str(tmp_path / "m.pt"), *ONE_EPOCH])
    one_line_error(capsys, rc, needle)
    assert sorted(p.name for p in tmp_path.iterdir()) == before


# ------------------------------------------------------------------ no scoring on the scans trained on


@pytest.fixture(scope="module")
def models(world: dict[str, Path]) -> dict[str, Path]:
    """One epoch with the whole labelled drive, one with its first half only."""
    out = {}
    for name in ("label", "half"):
        path = world["dir"] / f"{name}.pt"
        assert (
            _run(["train", str(world["syn"]), "-o", str(path), *ONE_EPOCH, "--real", str(world[name])]) == 0
        )
        out[name] = path
    return out


def _localize(world: dict[str, Path], model: Path, out: Path, *extra: str) -> list[str]:
    return ["localize", str(world["bag"]), "--map", str(world["map_yaml"]), "--method", "net",
            "--model", str(model), "-o", str(out), "--calibration-scans", "40", "--threads", "1",
            "--quiet", *extra]  # fmt: skip


def _evaluate(world: dict[str, Path], model: Path, out: Path, *extra: str) -> int:
    from mapkit.evaluate.cli import main as evaluate_main

    argv = [str(world["bag"]), "--map", str(world["map_yaml"]), "--model", str(model), "--method", "net",
            "--calibration-scans", "40", "--threads", "1", "-o", str(out), "--quiet", *extra]  # fmt: skip
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        try:
            return evaluate_main(argv)
        except SystemExit as exit_:
            return int(exit_.code or 0)


def test_localize_and_evaluate_refuse_the_scans_a_model_trained_on(
    world: dict[str, Path], models: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    model = models["label"]
    (rec,) = load_checkpoint(model)["real_scans"]
    n = rec["n"]
    bag = str(world["bag"].resolve())
    needle = f"--model {model} was trained on {n} of these scans (labelled from {bag})"
    capsys.readouterr()
    rc = _run(_localize(world, model, tmp_path / "loc"))
    line = one_line_error(capsys, rc, needle, "--from/--until", "--allow-trained-scans")
    assert line.startswith("mapkit: error: --model") and not (tmp_path / "loc").exists()
    rc = _evaluate(world, model, tmp_path / "rep")
    one_line_error(capsys, rc, needle, "--allow-trained-scans")
    assert not (tmp_path / "rep").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == []
    # --allow-trained-scans: scored anyway, with a warning, and the summary says so
    assert _run(_localize(world, model, tmp_path / "loc", "--allow-trained-scans")) == 0
    err = capsys.readouterr().err
    assert "WARNING" in err and f"trained on {n} of these" in err
    s = json.loads((tmp_path / "loc" / "summary.json").read_text())
    assert s["trained_scans"] == {"trained_on": n, "scans": N_SCANS, "bags": [bag], "allowed": True}
    assert s["options"]["allow_trained_scans"] is True
    assert _evaluate(world, model, tmp_path / "rep", "--allow-trained-scans") == 0
    assert "WARNING" in capsys.readouterr().err
    s = json.loads((tmp_path / "rep" / "summary.json").read_text())
    assert s["options"]["trained_scans"] == {
        "trained_on": n,
        "scans": N_SCANS,
        "bags": [bag],
        "allowed": True,
    }
    assert s["options"]["allow_trained_scans"] is True
    # several methods: refused before the first one (the correlative search) localizes anything
    rc = _evaluate(world, model, tmp_path / "cmp", "--method", "correlative,net")
    one_line_error(capsys, rc, needle)
    assert not (tmp_path / "cmp").exists()


def test_a_model_trained_on_the_first_half_is_scored_on_the_second(
    world: dict[str, Path], models: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    model = models["half"]
    assert _run(_localize(world, model, tmp_path / "second", "--from", "0.5")) == 0
    s = json.loads((tmp_path / "second" / "summary.json").read_text())
    assert s["trained_scans"]["trained_on"] == 0 and s["trained_scans"]["allowed"] is False
    assert _evaluate(world, model, tmp_path / "rep", "--from", "0.5") == 0
    s = json.loads((tmp_path / "rep" / "summary.json").read_text())
    assert s["options"]["trained_scans"]["trained_on"] == 0
    capsys.readouterr()
    rc = _run(_localize(world, model, tmp_path / "all"))  # the whole drive holds the first half
    one_line_error(capsys, rc, "was trained on")
    # a model of synthetic scans only is never refused and records nothing overlapping
    plain = tmp_path / "plain.pt"
    assert _run(["train", str(world["syn"]), "-o", str(plain), *ONE_EPOCH]) == 0
    assert _run(_localize(world, plain, tmp_path / "plain")) == 0
    s = json.loads((tmp_path / "plain" / "summary.json").read_text())
    assert s["trained_scans"]["trained_on"] == 0
