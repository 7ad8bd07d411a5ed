"""Training: a tiny run beats a constant predictor, checkpoints, resume, determinism, bad input."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from mapkit.cli import main
from mapkit.errors import DatasetError, OutputExistsError
from mapkit.occupancy.generate import generate_apartment
from mapkit.occupancy.occmap import load_map, save_map
from mapkit.scans.dataset import open_dataset
from mapkit.scans.scanner import scanner_preset
from mapkit.scans.synth import SynthOptions, synthesize
from mapkit.train.checkpoint import CheckpointError, load_checkpoint, load_model
from mapkit.train.data import PoseBatches
from mapkit.train.loop import TrainConfig, TrainResult, history_path, last_path, train
from mapkit.train.preprocess import preprocess_ranges

torch.set_num_threads(1)

# A small network and batch so a few epochs take seconds on one thread.
TINY = TrainConfig(epochs=4, batch_size=64, lr=3e-3, blocks_per_stage=1, threads=1, device="cpu")


def _dataset(root: Path, n: int) -> Path:
    m = load_map(save_map(generate_apartment(2, size_m=(8.0, 6.0), seed=0), root / "apt.yaml")[0])
    return synthesize(m, scanner_preset("lds-01"), root / "ds", SynthOptions(n=n, seed=0), threads=1).path


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return _dataset(tmp_path_factory.mktemp("train_ds"), 3000)


@pytest.fixture(scope="module")
def small_dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return _dataset(tmp_path_factory.mktemp("train_small"), 600)


@pytest.fixture(scope="module")
def trained(dataset: Path, tmp_path_factory: pytest.TempPathFactory) -> TrainResult:
    return train(dataset, tmp_path_factory.mktemp("run") / "model.pt", TINY, progress=False)


def test_tiny_run_beats_constant_predictor(dataset: Path, trained: TrainResult) -> None:
    ds = open_dataset(dataset)
    train_xy = ds.poses[ds.split == 0, :2]
    val_xy = ds.poses[ds.split == 1, :2]
    constant_m = float(np.linalg.norm(val_xy - train_xy.mean(axis=0), axis=1).mean())
    assert trained.epochs == TINY.epochs and len(trained.history) == TINY.epochs
    assert trained.best_val_m < 0.5 * constant_m, (trained.best_val_m, constant_m)
    rec = trained.final
    assert rec["val_median_m"] <= rec["val_p90_m"] <= rec["val_p99_m"]
    hist = json.loads(history_path(trained.best_path).read_text())
    assert [r["epoch"] for r in hist["epochs"]] == [1, 2, 3, 4]
    assert trained.last_path.exists() and trained.best_path.exists()


def test_checkpoint_round_trip_and_load_model(dataset: Path, trained: TrainResult) -> None:
    doc = load_checkpoint(trained.best_path)
    assert doc["format"] == "mapkit-checkpoint" and doc["format_version"] == 1
    assert doc["best_val_m"] == pytest.approx(trained.best_val_m)
    assert doc["train_config"]["batch_size"] == 64 and doc["heading"] == "known"
    assert doc["dataset_meta"]["map"]["grid_sha256"] and doc["optimizer_state"]["state"]
    net, spec, norm, meta = load_model(trained.best_path)
    assert not net.training and meta["best_val_m"] == pytest.approx(trained.best_val_m)
    ds = open_dataset(dataset)
    val = np.flatnonzero(ds.split == 1)
    x = torch.from_numpy(preprocess_ranges(ds.ranges_m[val], spec, yaw_rad=ds.poses[val, 2]))
    with torch.no_grad():
        xy = norm.denormalize(net(x).numpy())
    err = np.linalg.norm(xy - ds.poses[val, :2], axis=1)
    assert float(err.mean()) == pytest.approx(trained.best_val_m, rel=1e-4)
    # the same predictions through the training data path
    data = PoseBatches.from_dataset(ds, "val", spec=spec, norm=norm)
    xb, _ = data.load(val[:50])
    with torch.no_grad():
        assert torch.equal(net(xb), net(x[:50]))


def test_resume_continues_epoch_count(small_dataset: Path, tmp_path: Path) -> None:
    out = tmp_path / "m.pt"
    cfg = TrainConfig(**{**TINY.__dict__, "epochs": 1})
    first = train(small_dataset, out, cfg, progress=False)
    assert first.epochs == 1 and last_path(out).exists()
    again = train(
        small_dataset, out, TrainConfig(**{**TINY.__dict__, "epochs": 2}), resume=True, progress=False
    )
    assert again.epochs == 2 and [r["epoch"] for r in again.history] == [1, 2]
    assert load_checkpoint(last_path(out))["epoch"] == 2


def test_deterministic_for_a_seed(small_dataset: Path, tmp_path: Path) -> None:
    cfg = TrainConfig(**{**TINY.__dict__, "epochs": 1})
    a = train(small_dataset, tmp_path / "a.pt", cfg, progress=False)
    b = train(small_dataset, tmp_path / "b.pt", cfg, progress=False)
    sa, sb = load_checkpoint(a.last_path)["model_state"], load_checkpoint(b.last_path)["model_state"]
    assert all(torch.equal(sa[k], sb[k]) for k in sa)
    c = train(small_dataset, tmp_path / "c.pt", TrainConfig(**{**cfg.__dict__, "seed": 1}), progress=False)
    sc = load_checkpoint(c.last_path)["model_state"]
    assert not all(torch.equal(sa[k], sc[k]) for k in sa)


def test_bad_inputs_one_line(tmp_path: Path) -> None:
    with pytest.raises(DatasetError, match="no such dataset"):
        train(tmp_path / "nope", tmp_path / "m.pt", TINY, progress=False)
    with pytest.raises(CheckpointError, match="no such checkpoint"):
        load_model(tmp_path / "missing.pt")
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="not a mapkit checkpoint") as info:
        load_model(junk)
    assert "\n" not in str(info.value)
    other = tmp_path / "other.pt"
    torch.save({"weights": torch.zeros(2)}, other)
    with pytest.raises(CheckpointError, match="format is not"):
        load_checkpoint(other)


def test_cli_train(
    small_dataset: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.chdir(tmp_path)
    assert main(["train", "-o", "m.pt"]) == 2
    assert "no dataset given" in capsys.readouterr().err
    assert main(["train", str(tmp_path / "nope"), "-o", "m.pt", "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "no such dataset" in err and err.count("\n") == 1
    common = [str(small_dataset), "-o", "m.pt", "--threads", "1", "--device", "cpu", "--quiet"]
    args = [*common, "--epochs", "1"]
    assert main(["train", *args]) == 0
    out = capsys.readouterr().out
    assert "dataset" in out and "m.pt" in out
    assert "model: m.pt" in (tmp_path / "mapkit.yaml").read_text()
    assert main(["train", *args]) == 2
    assert "already exists" in capsys.readouterr().err
    # --resume reads the last checkpoint once (its config is printed and trained from)
    reads: list[str] = []
    real_load = torch.load

    def counting_load(f, *a, **k):  # type: ignore[no-untyped-def]
        reads.append(Path(f).name)
        return real_load(f, *a, **k)

    monkeypatch.setattr(torch, "load", counting_load)
    assert main(["train", *common, "--epochs", "2", "--resume"]) == 0
    monkeypatch.undo()
    assert reads.count("m.last.pt") == 1, reads
    assert load_checkpoint(tmp_path / "m.last.pt")["epoch"] == 2
    # --threads 0 is refused by argparse, as every bad number of every command
    with pytest.raises(SystemExit) as info:
        main(["train", *common, "--threads", "0"])
    assert info.value.code == 2
    assert "argument --threads: must be a whole number >= 1" in capsys.readouterr().err


def test_library_refuses_an_existing_checkpoint_without_force(
    small_dataset: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    out = tmp_path / "runs" / "a" / "m.pt"  # missing parent directories are made
    cfg = TrainConfig(**{**TINY.__dict__, "epochs": 1})
    train(small_dataset, out, cfg, progress=False)
    stamps = {p.name: p.stat().st_mtime_ns for p in out.parent.iterdir()}
    assert {"m.pt", "m.last.pt", "m.history.json"} <= set(stamps)
    import mapkit.train.loop as loop_mod

    real_open = loop_mod.open_dataset
    opened: list[object] = []
    monkeypatch.setattr(loop_mod, "open_dataset", lambda p: opened.append(p) or real_open(p))
    with pytest.raises(OutputExistsError, match=r"m\.pt: already exists .*--force"):
        train(small_dataset, out, cfg, progress=False)
    assert opened == []  # refused before any work
    assert {p.name: p.stat().st_mtime_ns for p in out.parent.iterdir()} == stamps
    out.unlink()  # the .last.pt alone is a run too
    with pytest.raises(OutputExistsError):
        train(small_dataset, out, cfg, progress=False)
    assert train(small_dataset, out, cfg, force=True, progress=False).epochs == 1
    # resuming writes over the run's own files without force
    cfg2 = TrainConfig(**{**TINY.__dict__, "epochs": 2})
    assert train(small_dataset, out, cfg2, resume=True, progress=False).epochs == 2


def test_paper_preset_trains_the_papers_exact_network(small_dataset: Path, tmp_path: Path) -> None:
    cfg = TrainConfig.preset_config("paper", epochs=1, threads=1, device="cpu")
    assert (cfg.batch_size, cfg.optimizer, cfg.lr, cfg.schedule, cfg.in_channels) == (
        50,
        "adam",
        1e-3,
        "constant",
        1,
    )
    res = train(small_dataset, tmp_path / "paper.pt", cfg, progress=False)
    net, spec, _, _ = load_model(res.best_path)
    assert spec.channels == 1 and net.config.in_channels == 1
    assert net.num_trainable_parameters() == 651_538  # Keras 652,946 incl. batch-norm moving statistics
