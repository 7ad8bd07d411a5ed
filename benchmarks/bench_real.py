"""Datasets that train for the real world (issue 17): the network against the search on the
second half of each real recording, trained on the map and the first half.

For each real pair (Intel, CSAIL), with the map cleaned by ``mapkit clean``:

1. ``mapkit fit-sensor BAG --map CLEAN --until 0.5``: the sensor profile of the first half
   (no ground truth read);
2. ``mapkit label BAG --map CLEAN --until 0.5``: its confident fixes as a dataset of real scans;
3. ``mapkit synth --n 100000 --heading uniform``: the synthetic dataset (noise-free; training
   adds the effects on the fly);
4. ``mapkit train`` for ``TRAIN_MIN`` minutes on one thread (15 CPU minutes), fresh poses every
   epoch, one row each:

   * ``hand``: today's hand-chosen training effects (``training_effects``), synthetic only;
   * ``profile``: the fitted profile (``--sensor-profile``), synthetic only;
   * ``real``: the fitted profile and the labelled first half (``--real``, ``--real-ratio``);

   CSAIL's rows for three seeds where ``--csail-seeds`` says so (default: all three for every row);
5. ``evaluate --from 0.5 --method correlative,net`` on the second half only, every figure side
   by side with the correlative method on the same scans; the proposals' recall on those real
   scans (true pose within 0.3 m and 10 deg of one of the first K) and the ratio of real to
   synthetic-validation recall at K = 16; latency one scan per call, one thread, every stage.

Writes benchmarks/results/real_world.json (and, as it goes, one JSON per model in the work
directory, so a run that is stopped keeps what it measured; rerun with the same ``--work`` to
continue: steps whose outputs exist are not redone). Needs ../shared/data.

    python benchmarks/bench_real.py                     # everything (hours on 2 cores)
    python benchmarks/bench_real.py --pairs intel --rows real --work /tmp/bench_real
    python benchmarks/bench_real.py --rows real,profile,hand --csail-seeds 0   # then, same --work:
    python benchmarks/bench_real.py --pairs csail --rows real,profile --csail-seeds 1,2
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))  # bench_localize: the one proposal-recall measurement
ROOT = HERE.parent
SHARED = ROOT.parent / "shared" / "data"
VENV_BIN = Path(sys.executable).parent
PAIRS = {
    "intel": (SHARED / "intel" / "intel.mcap", SHARED / "intel" / "intel_map.yaml"),
    "csail": (SHARED / "bags" / "csail_ros1.bag", SHARED / "bags" / "csail_map.yaml"),
}
TRAIN_MIN = float(os.environ.get("MAPKIT_BENCH_TRAIN_MIN", "15"))
REACH_XY_M, REACH_YAW_DEG = 0.3, 10.0
ROWS = ("hand", "profile", "real")
SPLIT = "0.5"


def _run(cmd: list[str], log: Path) -> None:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "NUMBA_NUM_THREADS": "1"}
    with log.open("w") as f:
        rc = subprocess.run(cmd, stdout=f, stderr=subprocess.STDOUT, env=env, check=False).returncode
    if rc != 0:
        raise SystemExit(f"{' '.join(cmd)} failed ({rc}); see {log}")


def _mapkit(*args: str) -> list[str]:
    return [str(VENV_BIN / "mapkit"), *args]


def prepare(name: str, work: Path) -> dict[str, Path]:
    """Clean, fit the profile, label the first half, synthesize: the inputs of every row."""
    bag, map_yaml = PAIRS[name]
    d = work / name
    d.mkdir(parents=True, exist_ok=True)
    clean = d / f"{name}_clean.yaml"
    if not clean.exists():
        _run(_mapkit("clean", str(map_yaml), "-o", str(clean), "--force"), d / "clean.log")
    sensor = d / "sensor.yaml"
    if not sensor.exists():
        _run(
            _mapkit(
                "fit-sensor",
                str(bag),
                "--map",
                str(clean),
                "--until",
                SPLIT,
                "-o",
                str(sensor),
                "--threads",
                "1",
                "--quiet",
            ),
            d / "fit_sensor.log",
        )
    label = d / "label"
    if not label.exists():
        _run(
            _mapkit(
                "label",
                str(bag),
                "--map",
                str(clean),
                "--until",
                SPLIT,
                "-o",
                str(label),
                "--threads",
                "1",
                "--quiet",
            ),
            d / "label.log",
        )
    uni = d / "uniform"
    if not uni.exists():
        _run(
            _mapkit(
                "synth",
                "--map",
                str(clean),
                "--scanner-from",
                str(bag),
                "--n",
                "100000",
                "--heading",
                "uniform",
                "-o",
                str(uni),
                "--threads",
                "1",
                "--quiet",
            ),
            d / "synth.log",
        )
    return {"bag": bag, "clean": clean, "sensor": sensor, "label": label, "uniform": uni, "dir": d}


def train_cmd(inputs: dict[str, Path], row: str, seed: int, out: Path) -> list[str]:
    cmd = _mapkit(
        "train",
        str(inputs["uniform"]),
        "-o",
        str(out),
        "--fresh-poses",
        "--time-budget-min",
        f"{TRAIN_MIN:g}",
        "--threads",
        "1",
        "--seed",
        str(seed),
        "--quiet",
        "--force",
    )
    if row in ("profile", "real"):
        cmd += ["--sensor-profile", str(inputs["sensor"])]
    if row == "real":
        cmd += ["--real", str(inputs["label"])]
    return cmd


def _load() -> dict[str, float]:
    from mapkit.threads import other_load

    return {"load_1min": os.getloadavg()[0], "other_busy_cores": other_load()}


def train_all(jobs: list[tuple[str, dict[str, Path], str, int]], parallel: int) -> None:
    """Train every model whose checkpoint is missing, ``parallel`` at a time (one thread each)."""
    pending = [j for j in jobs if not _model_path(j).exists()]
    running: list[tuple[subprocess.Popen[bytes], Any, tuple[str, dict[str, Path], str, int]]] = []
    while pending or running:
        while pending and len(running) < parallel:
            job = pending.pop(0)
            name, inputs, row, seed = job
            out = _model_path(job)
            log = out.with_suffix(".log").open("w")
            env = {**os.environ, "OMP_NUM_THREADS": "1", "NUMBA_NUM_THREADS": "1"}
            cmd = train_cmd(inputs, row, seed, out)
            print(f"train {name} {row} seed {seed}: {' '.join(cmd)}", flush=True)
            running.append((subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=env), log, job))
        time.sleep(5)
        for item in list(running):
            proc, log, job = item
            if proc.poll() is not None:
                log.close()
                running.remove(item)
                if proc.returncode != 0:
                    raise SystemExit(f"training {job[0]} {job[2]} seed {job[3]} failed; see {log.name}")


def _model_path(job: tuple[str, dict[str, Path], str, int]) -> Path:
    _name, inputs, row, seed = job
    return inputs["dir"] / f"{row}_s{seed}.pt"


def _model_for(method: str, model: Any) -> Any:
    """The model for the methods that take one (the map-only methods refuse one)."""
    return model if method in ("net", "hybrid") else None


def _latency(loc: Any, ranges: np.ndarray) -> dict[str, float]:
    loc.localize(ranges[:2])
    lat = []
    for i in range(ranges.shape[0]):
        t0 = time.perf_counter()
        loc.localize(ranges[i : i + 1])
        lat.append(time.perf_counter() - t0)
    ms = np.asarray(lat) * 1e3
    return {
        "scans": int(ranges.shape[0]),
        "median_ms": float(np.median(ms)),
        "p99_ms": float(np.percentile(ms, 99)),
        "scans_per_s_one_thread": float(1e3 / ms.mean()),
    }


def evaluate_model(name: str, inputs: dict[str, Path], row: str, seed: int) -> dict[str, Any]:
    import torch
    from bench_localize import _proposal_recall

    from mapkit.evaluate.compare import compare_methods
    from mapkit.evaluate.run import EvaluateOptions
    from mapkit.localize.setup import build_localizer
    from mapkit.occupancy.occmap import load_map
    from mapkit.recordings.laserscans import read_scans
    from mapkit.recordings.window import ScanWindow
    from mapkit.train.checkpoint import load_checkpoint

    torch.set_num_threads(1)
    model = _model_path((name, inputs, row, seed))
    out_json = model.with_suffix(".json")
    if out_json.exists():
        done: dict[str, Any] = json.loads(out_json.read_text())
        return done
    doc = load_checkpoint(model)
    hist = doc.get("history", [])
    best = max(hist, key=lambda r: r.get("val_recall_at_1", 0.0)) if hist else {}
    window = ScanWindow.parse(SPLIT, None)
    cmp_dir = inputs["dir"] / f"cmp_{row}_s{seed}"
    cmp = compare_methods(
        inputs["bag"],
        model,
        cmp_dir,
        ["correlative", "net"],
        map_path=inputs["clean"],
        options=lambda meth: EvaluateOptions(method=meth, threads=1, window=window),
        progress=False,
        force=True,
    )
    entry: dict[str, Any] = {
        "pair": name,
        "row": row,
        "seed": seed,
        "model": str(model),
        "training": {
            "epochs": doc.get("epoch"),
            "train_seconds": (doc.get("extra") or {}).get("train_seconds"),
            "best_epoch": best.get("epoch"),
            "synthetic_val_recall": {k: v for k, v in best.items() if k.startswith("val_recall")},
            "real_val_recall": {k: v for k, v in best.items() if k.startswith("real_val_recall")},
            "real_scans_trained_on": sum(int(r.get("n", 0)) for r in doc.get("real_scans", []) or []),
        },
        "methods": cmp.figures,
    }
    rec = _proposal_recall(model, inputs["bag"], cmp_dir / "net" / "errors.csv")
    entry["proposal_recall_real_scans"] = rec
    syn16 = entry["training"]["synthetic_val_recall"].get("val_recall_at_16")
    entry["sim_to_real_recall_ratio_at_16"] = rec["K=16"] / syn16 if syn16 else None
    scans = read_scans(inputs["bag"])
    idx = window.select(scans.stamp_ns)
    pick = idx[np.linspace(0, idx.size - 1, min(200, idx.size)).astype(int)]
    r = scans.ranges_m[pick].astype(np.float64)
    m = load_map(inputs["clean"])
    lat = {
        meth: _latency(build_localizer(m, scans.scanner, method=meth, model=_model_for(meth, model)), r)
        for meth in ("correlative", "net")
    }
    lat["net_speedup_median"] = lat["correlative"]["median_ms"] / lat["net"]["median_ms"]
    entry["latency_one_scan_one_thread"] = lat
    entry["load_after"] = _load()
    out_json.write_text(json.dumps(entry, indent=1) + "\n")
    return entry


def main() -> None:
    from mapkit import __version__
    from mapkit.fileio import atomic_write_text

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--pairs", default="intel,csail")
    ap.add_argument("--rows", default=",".join(ROWS))
    ap.add_argument("--csail-seeds", default="0,1,2", help="seeds of CSAIL's rows (Intel: seed 0)")
    ap.add_argument("--parallel", type=int, default=2, help="trainings at once, one thread each")
    ap.add_argument("--work", type=Path, default=Path(os.environ.get("TMPDIR", "/tmp")) / "mapkit_bench_real")
    ap.add_argument("--output", type=Path, default=HERE / "results" / "real_world.json")
    args = ap.parse_args()
    if not SHARED.exists():
        print(f"skipped: {SHARED} is missing")
        return
    rows = [r for r in args.rows.split(",") if r]
    pairs = [p for p in args.pairs.split(",") if p]
    t0 = time.perf_counter()
    inputs = {name: prepare(name, args.work) for name in pairs}
    jobs = []
    for name in pairs:
        seeds = [int(s) for s in args.csail_seeds.split(",")] if name == "csail" else [0]
        jobs += [(name, inputs[name], row, seed) for seed in seeds for row in rows]
    load_before = _load()
    train_all(jobs, args.parallel)
    for job in jobs:
        evaluate_model(*job)
    # every model measured in this work directory, this run's and earlier runs' (other rows, seeds)
    results = [
        json.loads(p.read_text())
        for name in pairs
        for row in ROWS
        for p in sorted((args.work / name).glob(f"{row}_s*.json"))
        if p.stem.removeprefix(f"{row}_s").isdigit()
    ]
    prep = {}
    for name in pairs:
        prof = json.loads(json.dumps(__import__("yaml").safe_load(inputs[name]["sensor"].read_text())))
        label_meta = json.loads((inputs[name]["label"] / "meta.json").read_text())
        prep[name] = {
            "profile_effects": prof["effects"],
            "profile_fitted_from": prof["fitted_from"],
            "labelled": label_meta.get("real", {}).get("counts"),
        }
    doc = {
        "issue": 17,
        "mapkit_version": __version__,
        "train_min_one_thread": TRAIN_MIN,
        "split": SPLIT,
        "reach": {"xy_m": REACH_XY_M, "yaw_deg": REACH_YAW_DEG},
        "load_before_training": load_before,
        "seconds": time.perf_counter() - t0,
        "inputs": prep,
        "models": results,
    }
    args.output.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(args.output, json.dumps(doc, indent=1) + "\n")
    for e in results:
        c, n = e["methods"]["correlative"], e["methods"]["net"]
        lat = e["latency_one_scan_one_thread"]
        print(
            f"{e['pair']:6s} {e['row']:8s} seed {e['seed']}: net {100 * n['success_0.25_m_5_deg']:.1f} % "
            f"(correlative {100 * c['success_0.25_m_5_deg']:.1f} %), "
            f"confident {100 * (n['confident_coverage'] or 0):.1f} % "
            f"at {100 * (n['confident_precision'] or 0):.2f} %, "
            f"recall@4 {100 * e['proposal_recall_real_scans']['K=4']:.1f} %, "
            f"{lat['net']['median_ms']:.2f} ms ({lat['net_speedup_median']:.1f}x)"
        )
    print(f"wrote {args.output}")


if __name__ == "__main__":
    main()
