"""Training accuracy in a CPU time budget (the paper's setting), and inference speed.

1. Dataset: the bundled 12 x 16 m apartment, the paper's scanner (360 beams), heading known,
   50,000 noise-free scans, seed 0 (40,000 train / 10,000 validation): the paper's setting,
   where it reached 2.8 cm mean, 6.5 cm p90, 11.2 cm p99 after 500 epochs on a Tesla T4.
2. `fast` preset, a time budget (default 15 min, ``MAPKIT_BENCH_TRAIN_MIN``), on the random
   split and then on the spatially disjoint split; the time (training seconds at the end of
   the epoch) at which mean <= 2.8 cm, p99 <= 11.2 cm and both were first reached.
3. Inference on CPU through the Localizer (raw ranges in metres -> pose, preprocessing
   included): one scan at a time (median, p99 over 1,000 calls) and batches of 4,096, for
   PyTorch and for the exported ONNX model in onnxruntime.

Environment: ``MAPKIT_BENCH_TRAIN_MIN`` (budget, default 15), ``MAPKIT_BENCH_TRAIN_SPLITS``
(default ``random,spatial``), ``MAPKIT_BENCH_TRAIN_THREADS`` (default: the idle cores),
``MAPKIT_BENCH_TRAIN_OUT`` (file name under results/, default train.json).

Threads: training uses the idle cores (``mapkit.threads.choose_threads``; recorded with the
1-minute load before and after), single-scan latency one thread, batched inference the same
threads as training. Writes benchmarks/results/train.json.
"""

from __future__ import annotations

import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from mapkit import __version__
from mapkit.fileio import atomic_write_text
from mapkit.occupancy.generate import bundled_map_path
from mapkit.occupancy.occmap import load_map
from mapkit.scans.scanner import scanner_preset
from mapkit.scans.synth import SynthOptions, synthesize
from mapkit.threads import choose_threads
from mapkit.train.export import export_onnx
from mapkit.train.infer import NetLocalizer
from mapkit.train.loop import TrainConfig, train

HERE = Path(__file__).resolve().parent
TARGET_MEAN_M, TARGET_P99_M = 0.028, 0.112  # the paper, Table 1 (residual net, 500 epochs)
PAPER = {"mean_m": 0.028, "p90_m": 0.065, "p99_m": 0.112, "epochs": 500, "hardware": "Tesla T4"}


def first_time(history: list[dict[str, Any]], ok: Any) -> float | None:
    for rec in history:
        if ok(rec):
            return float(rec["elapsed_s"])
    return None


def train_run(ds: Path, out: Path, split: str, minutes: float, threads: int) -> dict[str, Any]:
    cfg = TrainConfig.preset_config(
        "fast", time_budget_min=minutes, split=split, threads=threads, device="cpu"
    )
    load0 = os.getloadavg()[0]
    res = train(ds, out, cfg, progress=False)
    best = min(res.history, key=lambda r: r["val_mean_m"])
    hist = res.history
    row = {
        "split": split,
        "config": {k: v for k, v in cfg.__dict__.items() if k != "augment"},
        "threads": threads,
        "load_1min_before": load0,
        "load_1min_after": os.getloadavg()[0],
        "epochs": res.epochs,
        "train_seconds": res.seconds,
        "samples_per_s": res.samples_per_s,
        "best_epoch": best["epoch"],
        "best": {k: best[k] for k in ("val_mean_m", "val_median_m", "val_p90_m", "val_p99_m")},
        "final": {k: res.final[k] for k in ("val_mean_m", "val_median_m", "val_p90_m", "val_p99_m")},
        "seconds_to_mean_target": first_time(hist, lambda r: r["val_mean_m"] <= TARGET_MEAN_M),
        "seconds_to_p99_target": first_time(hist, lambda r: r["val_p99_m"] <= TARGET_P99_M),
        "seconds_to_both_targets": first_time(
            hist, lambda r: r["val_mean_m"] <= TARGET_MEAN_M and r["val_p99_m"] <= TARGET_P99_M
        ),
        "history": [
            {k: r[k] for k in ("epoch", "elapsed_s", "val_mean_m", "val_p90_m", "val_p99_m")} for r in hist
        ],
    }
    b = row["best"]
    print(
        f"{split}: {res.epochs} epochs in {res.seconds / 60:.1f} min, {res.samples_per_s:.0f} samples/s, "
        f"{threads} threads; best epoch {best['epoch']}: mean {b['val_mean_m'] * 100:.2f} cm, "
        f"p90 {b['val_p90_m'] * 100:.2f} cm, p99 {b['val_p99_m'] * 100:.2f} cm; "
        f"both targets at {row['seconds_to_both_targets']} s",
        flush=True,
    )
    return row


def latency(fn: Any, x: Any, calls: int) -> dict[str, float]:
    for _ in range(20):
        fn(x)
    t: list[float] = []
    for _ in range(calls):
        t0 = time.perf_counter()
        fn(x)
        t.append(time.perf_counter() - t0)
    t.sort()
    return {"median_ms": statistics.median(t) * 1e3, "p99_ms": t[int(0.99 * (len(t) - 1))] * 1e3}


def throughput(fn: Any, x: Any, seconds: float = 5.0) -> float:
    fn(x)
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        fn(x)
        n += len(x[0]) if isinstance(x, tuple) else len(x)
    return n / (time.perf_counter() - t0)


def inference(ckpt: Path, ds: Path, threads: int) -> dict[str, Any]:
    import onnxruntime as ort

    from mapkit.scans.dataset import open_dataset

    d = open_dataset(ds)
    ranges = np.asarray(d.ranges_m[:4096], dtype=np.float32)
    yaw = np.asarray(d.poses[:4096, 2], dtype=np.float64)
    loc = NetLocalizer.from_checkpoint(ckpt)
    out: dict[str, Any] = {"batch": len(ranges), "batch_threads": threads}
    torch.set_num_threads(1)
    out["torch_single_scan"] = latency(
        lambda a: loc.localize(a[0], yaw_rad=a[1]), (ranges[:1], yaw[:1]), 1000
    )
    torch.set_num_threads(threads)
    out["torch_batched_scans_per_s"] = throughput(lambda a: loc.localize(a[0], yaw_rad=a[1]), (ranges, yaw))
    onnx_path = export_onnx(ckpt, ckpt.with_suffix(".onnx"), force=True)
    so1 = ort.SessionOptions()
    so1.intra_op_num_threads = 1
    s1 = ort.InferenceSession(str(onnx_path), so1, providers=["CPUExecutionProvider"])
    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    sb = ort.InferenceSession(str(onnx_path), so, providers=["CPUExecutionProvider"])
    y32 = yaw.astype(np.float32)
    out["onnx_single_scan"] = latency(
        lambda a: s1.run(None, {"ranges": a[0], "yaw_rad": a[1]}), (ranges[:1], y32[:1]), 1000
    )
    out["onnx_batched_scans_per_s"] = throughput(
        lambda a: sb.run(None, {"ranges": a[0], "yaw_rad": a[1]}), (ranges, y32)
    )
    print(
        f"inference: torch one scan {out['torch_single_scan']['median_ms']:.2f} ms median "
        f"(p99 {out['torch_single_scan']['p99_ms']:.2f}), "
        f"batched {out['torch_batched_scans_per_s']:.0f} scans/s; "
        f"onnxruntime one scan {out['onnx_single_scan']['median_ms']:.2f} ms, "
        f"batched {out['onnx_batched_scans_per_s']:.0f} scans/s",
        flush=True,
    )
    return out


def main() -> None:
    minutes = float(os.environ.get("MAPKIT_BENCH_TRAIN_MIN", "15"))
    splits = os.environ.get("MAPKIT_BENCH_TRAIN_SPLITS", "random,spatial").split(",")
    threads = int(os.environ.get("MAPKIT_BENCH_TRAIN_THREADS", "0")) or choose_threads(None)
    result: dict[str, Any] = {
        "tool": f"mapkit {__version__}",
        "torch": torch.__version__,
        "cpu_cores": os.cpu_count(),
        "budget_min": minutes,
        "dataset": "bundled apartment (12 x 16 m), paper scanner (360 beams, 0-30 m), heading known, "
        "50,000 noise-free scans, seed 0, 40,000 / 10,000",
        "paper": PAPER,
        "targets": {
            "cpu_15min": {"mean_m": TARGET_MEAN_M, "p99_m": TARGET_P99_M},
            "inference": {"single_scan_median_ms": 2.0, "batched_scans_per_s": 5000},
        },
        "runs": [],
    }
    with tempfile.TemporaryDirectory() as tmp:
        m = load_map(bundled_map_path("apartment"))
        ds = synthesize(m, scanner_preset("paper"), Path(tmp) / "ds", SynthOptions(n=50_000, seed=0)).path
        for split in splits:
            result["runs"].append(train_run(ds, Path(tmp) / f"{split}.pt", split, minutes, threads))
        result["inference"] = inference(Path(tmp) / f"{splits[0]}.pt", ds, threads)
    r0 = result["runs"][0]
    inf = result["inference"]
    result["pass"] = {
        f"cpu_{r0['split']}_mean": r0["best"]["val_mean_m"] <= TARGET_MEAN_M,
        f"cpu_{r0['split']}_p99": r0["best"]["val_p99_m"] <= TARGET_P99_M,
        "single_scan_2ms": inf["torch_single_scan"]["median_ms"] <= 2.0,
        "batched_5000": inf["torch_batched_scans_per_s"] >= 5000,
    }
    (HERE / "results").mkdir(exist_ok=True)
    out = HERE / "results" / os.environ.get("MAPKIT_BENCH_TRAIN_OUT", "train.json")
    atomic_write_text(out, json.dumps(result, indent=1) + "\n")
    print(f"wrote {out}", flush=True)


if __name__ == "__main__":
    sys.exit(main())
