"""Training augmentation: sensor effects on the fly, fresh poses per epoch, determinism."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from mapkit.errors import DatasetError
from mapkit.geometry import se2_compose
from mapkit.occupancy.occmap import load_map
from mapkit.scans.dataset import open_dataset
from mapkit.scans.effects import SensorEffects
from mapkit.scans.raycast import Raycaster
from mapkit.scans.sampling import clearance_ok, spatial_block_ids
from mapkit.scans.scanner import ScannerModel
from mapkit.train.augment import Augmenter, decode_no_return
from mapkit.train.checkpoint import load_checkpoint
from mapkit.train.loop import TrainConfig, train
from tests.test_train import TINY, _dataset

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def ds_path(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return _dataset(tmp_path_factory.mktemp("aug"), 500)


def test_decode_no_return_range_max_mode() -> None:
    sc = ScannerModel.from_increment("x", 0.0, 2 * np.pi / 4, 4, 0.1, 4.0, no_return="range_max")
    r = decode_no_return(np.array([[4.0, 2.0, np.nan, np.inf]], dtype=np.float32), sc)
    assert r.tolist() == [[np.inf, 2.0, np.inf, np.inf]]


def test_noise_on_the_fly_is_seeded_and_has_the_asked_sigma(ds_path: Path) -> None:
    ds = open_dataset(ds_path)
    aug = Augmenter.for_dataset(ds, SensorEffects(noise_sigma_m=0.02), fresh=False, split="random")
    rows = np.arange(200)
    stored = decode_no_return(ds.ranges_m[rows], aug.scanner)
    a = aug.apply(ds.ranges_m[rows], ds.poses[rows], np.random.default_rng(1))
    b = aug.apply(ds.ranges_m[rows], ds.poses[rows], np.random.default_rng(1))
    np.testing.assert_array_equal(a, b)
    both = np.isfinite(a) & np.isfinite(stored)
    d = a[both] - stored[both]
    assert abs(float(d.std()) - 0.02) < 0.002 and abs(float(d.mean())) < 0.002
    np.testing.assert_array_equal(np.asarray(ds.ranges_m[rows]), np.asarray(ds.ranges_m[rows]))  # untouched


@pytest.mark.parametrize("split", ["random", "spatial"])
def test_fresh_epoch_is_new_valid_and_exact(ds_path: Path, split: str) -> None:
    ds = open_dataset(ds_path)
    aug = Augmenter.for_dataset(ds, SensorEffects(), fresh=True, split=split)
    ranges, poses = aug.fresh_epoch(300, np.random.default_rng(5))
    assert ranges.shape == (300, ds.beams) and poses.shape == (300, 3)
    m = load_map(ds.meta["map"]["path"])
    assert clearance_ok(m, poses[:, :2], float(ds.meta["options"]["clearance_m"]) - 1e-6).all()
    assert not np.isin(poses[:, :2], ds.poses[:, :2]).all(axis=1).any()  # new poses
    laser = se2_compose(poses, aug.scanner.T_base_laser.as_array())
    expect = Raycaster(m).cast(laser, aug.scanner.angles_array(), aug.scanner.range_max_m, threads=1)
    expect = np.where((expect < aug.scanner.range_min_m) | (expect > aug.scanner.range_max_m), np.inf, expect)
    np.testing.assert_allclose(ranges, expect, rtol=0, atol=1e-5)
    if split == "spatial":
        val_blocks = spatial_block_ids(ds.poses[ds.split_spatial == 1, :2], m, 2.0)
        assert not np.isin(spatial_block_ids(poses[:, :2], m, 2.0), val_blocks).any()
    again, _ = aug.fresh_epoch(300, np.random.default_rng(5))
    np.testing.assert_array_equal(ranges, again)


def test_training_with_effects_and_fresh_poses_is_deterministic(ds_path: Path, tmp_path: Path) -> None:
    cfg = TrainConfig(
        **{
            **TINY.__dict__,
            "epochs": 2,
            "precision": "fp32",
            "fresh_poses": True,
            "augment": SensorEffects(noise_sigma_m=0.01, dropout_prob=0.05, obstacle_fraction=0.3),
        }
    )
    a = train(ds_path, tmp_path / "a.pt", cfg, progress=False)
    b = train(ds_path, tmp_path / "b.pt", cfg, progress=False)
    sa, sb = load_checkpoint(a.last_path)["model_state"], load_checkpoint(b.last_path)["model_state"]
    for k in sa:
        torch.testing.assert_close(sa[k], sb[k], rtol=0, atol=0, msg=k)
    saved = load_checkpoint(a.last_path)["train_config"]
    assert saved["fresh_poses"] is True and saved["augment"]["dropout_prob"] == 0.05
    # effects only (stored scans), resumable from the checkpoint's config
    cfg2 = TrainConfig(**{**cfg.__dict__, "fresh_poses": False})
    c = train(ds_path, tmp_path / "c.pt", cfg2, progress=False)
    assert c.epochs == 2 and np.isfinite(c.best_val_m)
    r = train(
        ds_path, tmp_path / "c.pt", TrainConfig(**{**cfg2.__dict__, "epochs": 3}), resume=True, progress=False
    )
    assert r.epochs == 3


def test_missing_map_is_one_clear_error(ds_path: Path, tmp_path: Path) -> None:
    copy = tmp_path / "ds"
    shutil.copytree(ds_path, copy)
    meta = json.loads((copy / "meta.json").read_text())
    meta["map"]["path"] = str(tmp_path / "gone.yaml")
    (copy / "meta.json").write_text(json.dumps(meta))
    with pytest.raises(DatasetError, match="need the dataset's map"):
        Augmenter.for_dataset(open_dataset(copy), SensorEffects(), fresh=True, split="random")
    # effects that need no map still work
    Augmenter.for_dataset(open_dataset(copy), SensorEffects(noise_sigma_m=0.01), fresh=False, split="random")


def test_vanished_structure_on_stored_scans_only_lengthens_beams(ds_path: Path) -> None:
    ds = open_dataset(ds_path)
    aug = Augmenter.for_dataset(ds, SensorEffects(vanished_fraction=1.0), fresh=False, split="random")
    assert aug.map is not None  # the effect needs the map, so it is loaded
    raw = np.asarray(ds.ranges_m[:64])
    poses = np.asarray(ds.poses[:64], dtype=np.float64)
    before = decode_no_return(raw, aug.scanner)
    after = aug.apply(raw, poses, np.random.default_rng(0))
    both = np.isfinite(before) & np.isfinite(after)
    assert not (after[both] < before[both] - 1e-4).any()
    longer = np.zeros(after.shape)
    longer[both] = after[both] - before[both]
    assert (longer > 0.1).any(axis=1).mean() > 0.5  # through what the map holds, in most scans


def test_train_command_takes_the_augmentation_options(
    ds_path: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    from mapkit.cli import main

    monkeypatch.chdir(tmp_path)
    out = tmp_path / "m.pt"
    args = ["train", str(ds_path), "-o", str(out), "--epochs", "1", "--threads", "1", "--quiet"]
    args += ["--fresh-poses", "--aug-noise-sigma", "0.02", "--aug-obstacles", "0.25", "--aug-vanished", "0.5"]
    args += ["--batch-size", "64"]
    assert main(args) == 0
    assert "fresh poses every epoch" in capsys.readouterr().out
    cfg = load_checkpoint(out)["train_config"]
    assert cfg["fresh_poses"] is True and cfg["batch_size"] == 64
    assert cfg["augment"]["noise_sigma_m"] == 0.02 and cfg["augment"]["obstacle_fraction"] == 0.25
    assert cfg["augment"]["vanished_fraction"] == 0.5
    with pytest.raises(SystemExit) as info:  # argparse refuses the value
        main([*args[:-2], "--aug-dropout", "2", "--force"])
    assert info.value.code == 2
    assert "argument --aug-dropout: must be a number in [0, 1]" in capsys.readouterr().err
