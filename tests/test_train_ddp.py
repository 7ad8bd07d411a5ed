"""DistributedDataParallel: ``torchrun --nproc_per_node 2 -m mapkit.train`` on the gloo backend.

The check that cannot pass by accident: the shallow model has no batch norm, so two
processes that each take half of every batch and average their gradients (DDP) must end
with the same weights as one process taking the whole batch (up to float summation order).
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from mapkit.train.checkpoint import load_checkpoint
from mapkit.train.loop import TrainConfig, train
from tests.test_train import _dataset

torch.set_num_threads(1)

ARGS = ["--epochs", "2", "--batch-size", "32", "--lr", "1e-3", "--threads", "1", "--device", "cpu"]


def _torchrun(tmp: Path, dataset: Path, out: Path, *extra: str) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "OMP_NUM_THREADS": "1"}  # mapkit.yaml lands in cwd = tmp
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2"]
    cmd += ["-m", "mapkit.train", str(dataset), "-o", str(out), "--quiet", *ARGS, *extra]
    return subprocess.run(cmd, cwd=tmp, env=env, capture_output=True, text=True, timeout=300)


def test_two_gloo_processes_match_one_process(tmp_path: Path) -> None:
    ds = _dataset(tmp_path, 400)
    out = tmp_path / "ddp.pt"
    # the shallow model at width 8: no batch norm, so DDP must reproduce the single process exactly
    run = _torchrun(tmp_path, ds, out, "--arch", "shallow", "--filters", "8", "--precision", "fp32")
    assert run.returncode == 0, run.stderr[-3000:]
    doc = load_checkpoint(out.with_suffix(".last.pt"))
    assert doc["extra"]["processes"] == 2 and doc["epoch"] == 2
    cfg = TrainConfig(
        epochs=2,
        batch_size=32,
        lr=1e-3,
        threads=1,
        device="cpu",
        arch="shallow",
        filters=(8,),
        precision="fp32",
    )
    single = train(ds, tmp_path / "single.pt", cfg, progress=False)
    ref = load_checkpoint(single.last_path)["model_state"]
    got = doc["model_state"]
    assert ref.keys() == got.keys()
    for k in ref:
        torch.testing.assert_close(got[k], ref[k], atol=2e-5, rtol=1e-4, msg=k)
    assert doc["history"][-1]["val_mean_m"] == pytest.approx(single.final["val_mean_m"], rel=1e-3)


def test_ddp_resnet_trains_and_only_rank0_writes(tmp_path: Path) -> None:
    ds = _dataset(tmp_path, 400)
    out = tmp_path / "ddp.pt"
    run = _torchrun(tmp_path, ds, out, "--blocks-per-stage", "1")
    assert run.returncode == 0, run.stderr[-3000:]
    assert run.stdout.count("trained 2 epochs") == 1  # one report, from rank 0
    doc = load_checkpoint(out)
    assert doc["extra"]["processes"] == 2 and len(doc["history"]) == 2
    assert sorted(p.name for p in tmp_path.glob("ddp*")) == [
        "ddp.curves.png",
        "ddp.history.json",
        "ddp.last.pt",
        "ddp.pt",
        "ddp.worst.png",
    ]


def test_batch_must_split_across_processes(tmp_path: Path) -> None:
    ds = _dataset(tmp_path, 200)
    run = _torchrun(tmp_path, ds, tmp_path / "m.pt", "--batch-size", "3")
    # each worker says one line and exits 2; torchrun then reports its failed workers itself
    assert run.returncode != 0 and "(exitcode: 2)" in run.stderr
    line = "mapkit: error: batch size 3 must split into 2 process shares of >= 2 samples\n"
    assert run.stderr.startswith(line * 2)
