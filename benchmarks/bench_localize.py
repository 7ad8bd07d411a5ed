"""Global localization with nothing but the map (issue 10), side by side in one run.

Writes benchmarks/results/localize.json:

* **real recordings**, heading unknown, nothing trained, against maps cleaned by
  ``mapkit clean`` (defaults) and, for comparison, the maps as given: the Intel Research Lab
  (``../shared/data/intel/intel.mcap``, 910 scans of 180 beams) and MIT CSAIL
  (``../shared/data/bags/csail_ros1.bag``, 406 scans of 361 beams), each through
  ``evaluate --method correlative`` (the library call): success within 0.25 m and 5 deg,
  median errors, confident coverage and precision, ambiguous count, the constant offset
  between map and ground truth;
* **latency** on the Intel lab: one scan per call, one thread, search + refine + score;
* ``mapkit localize`` on the whole Intel recording (both cores), start-up included;
* **branch and bound against exhaustive search** on the same Intel scans: same answers, and
  the speed-up;
* the **bundled apartment**: a ``mapkit simulate`` drive with people, and noise-free scans at
  random poses with uniform headings (refinement accuracy).

Needs ../shared/data for the real parts (they are skipped, and say so, without it).
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from mapkit import __version__
from mapkit.fileio import atomic_write_text
from mapkit.geometry import wrap_angle
from mapkit.threads import choose_threads

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
SHARED = ROOT.parent / "shared" / "data"
VENV_BIN = Path(sys.executable).parent
PAIRS = {
    "intel": (SHARED / "intel" / "intel.mcap", SHARED / "intel" / "intel_map.yaml"),
    "csail": (SHARED / "bags" / "csail_ros1.bag", SHARED / "bags" / "csail_map.yaml"),
}


def _load() -> dict[str, float]:
    from mapkit.threads import other_load

    return {"load_1min": os.getloadavg()[0], "other_busy_cores": other_load()}


def _summary(report_dir: Path) -> dict[str, Any]:
    data: dict[str, Any] = json.loads((report_dir / "summary.json").read_text())
    return data


def _evaluate(bag: Path, map_yaml: Path, out: Path, threads: int) -> dict[str, Any]:
    from mapkit.evaluate.run import EvaluateOptions, evaluate_recording

    t0 = time.perf_counter()
    evaluate_recording(
        bag, None, out, map_path=map_yaml, options=EvaluateOptions(method="correlative", threads=threads),
        progress=False,
    )  # fmt: skip
    s = _summary(out)
    s["evaluate_wall_s"] = time.perf_counter() - t0
    return s


def _clean(src: Path, out: Path) -> Path:
    from mapkit.occupancy.clean import clean_map_file

    clean_map_file(src, out, force=True)
    return out


def real_recordings(tmp: Path, threads: int) -> dict[str, Any]:
    res: dict[str, Any] = {}
    for name, (bag, map_yaml) in PAIRS.items():
        if not bag.exists():
            res[name] = {"skipped": f"{bag} is missing"}
            continue
        cleaned = _clean(map_yaml, tmp / f"{name}_clean" / f"{name}_clean.yaml")
        res[name] = {
            "bag": str(bag.relative_to(SHARED)),
            "load_before": _load(),
            "cleaned_map": _evaluate(bag, cleaned, tmp / f"{name}_eval_clean", threads),
            "given_map": _evaluate(bag, map_yaml, tmp / f"{name}_eval_given", threads),
        }
    return res


def intel_latency_and_search(tmp: Path) -> dict[str, Any]:
    """One scan per call on one thread; branch and bound vs exhaustive on the same scans."""
    from mapkit.localize.correlative import match_bnb, match_exhaustive
    from mapkit.localize.setup import prepare_localizer
    from mapkit.occupancy.occmap import load_map
    from mapkit.recordings.laserscans import read_scans

    bag, map_yaml = PAIRS["intel"]
    if not bag.exists():
        return {"skipped": f"{bag} is missing"}
    m = load_map(_clean(map_yaml, tmp / "lat" / "intel_clean.yaml"))
    scans = read_scans(bag)
    loc, _ = prepare_localizer(m, scans.scanner, workers=2)
    r = scans.ranges_m.astype(np.float64)
    idx = np.linspace(0, len(r) - 1, 300).astype(int)
    loc.localize(r[:2])  # the first call loads the compiled kernels
    lat = []
    for i in idx:
        t0 = time.perf_counter()
        loc.localize(r[i : i + 1])
        lat.append(time.perf_counter() - t0)
    lat_ms = np.asarray(lat) * 1e3
    proposer = loc.proposer
    smap = proposer.search_map  # type: ignore[attr-defined]
    same = 0
    t_bnb, t_ex = [], []
    sub = idx[::30]
    for i in sub:
        pts = loc.endpoints(r[i])
        a = match_bnb(smap, pts)
        b = match_exhaustive(smap, pts)
        t_bnb.append(a.time_s)
        t_ex.append(b.time_s)
        same += int(
            np.array_equal(a.bucket_keys, b.bucket_keys) and np.array_equal(a.poses_xyyaw, b.poses_xyyaw)
        )
    return {
        "latency_one_scan_one_thread_ms": {
            "scans": len(idx), "median": float(np.median(lat_ms)), "p90": float(np.percentile(lat_ms, 90)),
            "p99": float(np.percentile(lat_ms, 99)), "max": float(lat_ms.max()),
            "scans_per_s_one_thread": float(1e3 / np.mean(lat_ms)),
        },
        "bnb_vs_exhaustive": {
            "scans": len(sub), "same_answers": same, "bnb_median_ms": float(np.median(t_bnb) * 1e3),
            "exhaustive_median_ms": float(np.median(t_ex) * 1e3),
            "speedup_median": float(np.median(np.asarray(t_ex) / np.asarray(t_bnb))),
        },
    }  # fmt: skip


def localize_command(tmp: Path) -> dict[str, Any]:
    bag, map_yaml = PAIRS["intel"]
    if not bag.exists():
        return {"skipped": f"{bag} is missing"}
    cleaned = _clean(map_yaml, tmp / "cmd" / "intel_clean.yaml")
    load = _load()
    t0 = time.perf_counter()
    out = tmp / "cmd_out"
    cmd = [str(VENV_BIN / "mapkit"), "localize", str(bag), "--map", str(cleaned), "-o", str(out), "--quiet"]
    subprocess.run(cmd, check=True, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    summary = json.loads((tmp / "cmd_out" / "summary.json").read_text())
    n = int(summary.get("counts", {}).get("scans", 910))
    return {"command": "mapkit localize intel.mcap --map intel_clean.yaml", "load_before": load,
            "wall_s": wall, "scans": n, "wall_ms_per_scan": wall / n * 1e3, "summary": summary}  # fmt: skip


def apartment(tmp: Path, threads: int) -> dict[str, Any]:
    from mapkit.localize.pipeline import LocalizerOptions, MapLocalizer
    from mapkit.occupancy.generate import bundled_map_path
    from mapkit.occupancy.occmap import load_map
    from mapkit.recordings.simulate import SimulateOptions, simulate
    from mapkit.scans.sampling import sample_poses
    from mapkit.scans.scanner import scanner_preset
    from mapkit.scans.synth import ScanMaker

    yaml_path = bundled_map_path("apartment")
    m = load_map(yaml_path)
    scanner = scanner_preset("paper")
    bag = tmp / "apartment_people.mcap"
    simulate(m, scanner, bag, SimulateOptions(n_scans=600, people=5, seed=0))
    drive = _evaluate(bag, yaml_path, tmp / "apartment_eval", threads)
    # noise-free scans at random poses, heading unknown: the refinement's accuracy
    rng = np.random.default_rng(7)
    poses = sample_poses(m, 500, rng, clearance_m=0.2, heading="uniform")
    scans = ScanMaker(m, scanner, threads=1).scans_at(scanner.laser_poses(poses), rng, encode=False)
    loc = MapLocalizer(m, scanner, options=LocalizerOptions(surface="boundary"))
    hyp = loc.localize_parallel(scans, workers=threads)
    est = hyp.best()
    d = np.hypot(est[:, 0] - poses[:, 0], est[:, 1] - poses[:, 1])
    dyaw = np.degrees(np.abs(wrap_angle(est[:, 2] - poses[:, 2])))
    ok = (d <= 0.25) & (dyaw <= 5.0)
    return {
        "drive_with_people": drive,
        "noise_free_random_poses": {
            "scans": len(poses), "success_0.25m_5deg": float(ok.mean()),
            "position_mean_cm": float(np.nanmean(d[ok]) * 100),
            "position_p99_cm": float(np.nanpercentile(d[ok], 99) * 100),
            "heading_p99_deg": float(np.nanpercentile(dyaw[ok], 99)),
            "position_mean_all_cm": float(np.nanmean(d) * 100),
        },
    }  # fmt: skip


# ------------------------------------------------------------------ issue 11: the full-pose network

#: Training budget of each full-pose model: minutes on one thread (= CPU minutes) of this machine.
TRAIN_MIN = float(os.environ.get("MAPKIT_BENCH_TRAIN_MIN", "15"))
#: "Within the refinement's reach" for the proposal figures.
REACH_XY_M, REACH_YAW_DEG = 0.3, 10.0


def _train_full_pose(m_yaml: Path, scanner: Any, out_dir: Path, minutes: float, n: int) -> dict[str, Any]:
    from mapkit.occupancy.occmap import load_map
    from mapkit.scans.synth import SynthOptions, synthesize
    from mapkit.train.loop import TrainConfig, train

    ds = synthesize(load_map(m_yaml), scanner, out_dir / "ds", SynthOptions(n=n, heading="uniform", seed=0))
    cfg = TrainConfig.preset_config("fast", time_budget_min=minutes, fresh_poses=True, threads=1)
    t0 = time.perf_counter()
    res = train(ds.path, out_dir / "full.pt", cfg, progress=False)
    return {
        "model": str(res.best_path), "train_min_budget": minutes, "train_wall_s": time.perf_counter() - t0,
        "epochs": res.epochs, "samples_per_s": res.samples_per_s, "threads": 1,
        "val_recall": {k: v for k, v in res.final.items() if k.startswith("val_recall")},
    }  # fmt: skip


def _proposal_recall(model: Path, bag: Path, errors_csv: Path) -> dict[str, float]:
    """Share of the real scans whose ground truth lies within reach of one of the first K proposals."""
    from mapkit.evaluate.report import read_errors_csv
    from mapkit.recordings.laserscans import read_scans
    from mapkit.train.infer import NetProposer
    from mapkit.train.proposer import proposal_recall

    scans = read_scans(bag)
    table = read_errors_csv(errors_csv)
    with_gt = np.isfinite(table.gt_poses[:, 0])
    at = {int(s): i for i, s in enumerate(scans.stamp_ns)}
    idx = [at[int(s)] for s in table.stamp_ns[with_gt]]
    gt = table.gt_poses[with_gt]
    _, cand = NetProposer(model, scans.scanner, k=16, min_ratio=0.0).proposals(scans.ranges_m[idx])
    rec = proposal_recall(cand, gt, (1, 4, 16), xy_m=REACH_XY_M, yaw_rad=math.radians(REACH_YAW_DEG))
    return {f"K={k}": v for k, v in rec.items()}


def _model_for(method: str, model: Any) -> Any:
    """The model for the methods that take one (the map-only methods refuse one)."""
    return model if method in ("net", "hybrid") else None


def _latency(loc: Any, ranges: np.ndarray, idx: np.ndarray) -> dict[str, float]:
    loc.localize(ranges[:2])
    lat = []
    for i in idx:
        t0 = time.perf_counter()
        loc.localize(ranges[i : i + 1])
        lat.append(time.perf_counter() - t0)
    ms = np.asarray(lat) * 1e3
    return {"scans": len(idx), "median_ms": float(np.median(ms)), "p99_ms": float(np.percentile(ms, 99)),
            "scans_per_s_one_thread": float(1e3 / ms.mean())}  # fmt: skip


def network(tmp: Path, threads: int, models: dict[str, Path]) -> dict[str, Any]:
    """Per real pair: a full-pose model trained on the cleaned map (or the one given), then
    correlative, net and hybrid on the same scans in one comparison, latency side by side and
    the proposals' recall; the apartment: noise-free accuracy after refinement."""
    import torch

    from mapkit.evaluate.compare import compare_methods
    from mapkit.evaluate.run import EvaluateOptions
    from mapkit.localize.setup import build_localizer
    from mapkit.occupancy.occmap import load_map
    from mapkit.recordings.laserscans import read_scans

    torch.set_num_threads(1)
    res: dict[str, Any] = {"train_min": TRAIN_MIN, "reach": {"xy_m": REACH_XY_M, "yaw_deg": REACH_YAW_DEG}}
    for name, (bag, map_yaml) in PAIRS.items():
        if not bag.exists():
            res[name] = {"skipped": f"{bag} is missing"}
            continue
        d = tmp / f"net_{name}"
        cleaned = _clean(map_yaml, d / f"{name}_clean.yaml")
        scans = read_scans(bag)
        entry: dict[str, Any] = {"load_before": _load()}
        if name in models:
            entry["training"] = {"model": str(models[name]), "given": True}
            model = models[name]
        else:
            entry["training"] = _train_full_pose(cleaned, scans.scanner, d, TRAIN_MIN, 100_000)
            model = Path(entry["training"]["model"])
        cmp = compare_methods(
            bag, model, d / "cmp", ["correlative", "net", "hybrid"], map_path=cleaned,
            options=lambda meth: EvaluateOptions(method=meth, threads=threads), progress=False,
        )  # fmt: skip
        entry["methods"] = cmp.figures
        entry["comparison"] = json.loads((d / "cmp" / "comparison.json").read_text())["agreement"]
        entry["proposal_recall_real_scans"] = _proposal_recall(model, bag, d / "cmp" / "net" / "errors.csv")
        # one scan per call, one thread, the same scans for both (search or network + refine + score)
        r = scans.ranges_m.astype(np.float64)
        idx = np.linspace(0, len(r) - 1, 200).astype(int)
        m = load_map(cleaned)
        locs = {meth: build_localizer(m, scans.scanner, method=meth, model=_model_for(meth, model))
                for meth in ("correlative", "net")}  # fmt: skip
        lat = {meth: _latency(loc, r, idx) for meth, loc in locs.items()}
        lat["net_speedup_median"] = lat["correlative"]["median_ms"] / lat["net"]["median_ms"]
        entry["latency_one_scan_one_thread"] = lat
        res[name] = entry
    res["apartment"] = _apartment_network(tmp / "net_apartment", threads, models.get("apartment"))
    return res


def _apartment_network(d: Path, threads: int, model: Path | None) -> dict[str, Any]:
    from mapkit.localize.setup import build_localizer
    from mapkit.occupancy.generate import bundled_map_path
    from mapkit.occupancy.occmap import load_map
    from mapkit.scans.sampling import sample_poses
    from mapkit.scans.scanner import scanner_preset
    from mapkit.scans.synth import ScanMaker
    from mapkit.train.infer import NetProposer
    from mapkit.train.proposer import proposal_recall

    yaml_path = bundled_map_path("apartment")
    m = load_map(yaml_path)
    scanner = scanner_preset("paper")
    out: dict[str, Any] = {}
    if model is None:
        out["training"] = _train_full_pose(yaml_path, scanner, d, min(TRAIN_MIN, 10.0), 50_000)
        model = Path(out["training"]["model"])
    else:
        out["training"] = {"model": str(model), "given": True}
    rng = np.random.default_rng(7)
    poses = sample_poses(m, 500, rng, clearance_m=0.2, heading="uniform")
    scans = ScanMaker(m, scanner, threads=1).scans_at(scanner.laser_poses(poses), rng, encode=False)
    loc = build_localizer(m, scanner, method="net", model=model, surface="boundary")
    est = loc.localize_parallel(scans, workers=threads).best()
    dist = np.hypot(est[:, 0] - poses[:, 0], est[:, 1] - poses[:, 1])
    dyaw = np.degrees(np.abs(wrap_angle(est[:, 2] - poses[:, 2])))
    _, cand = NetProposer(model, scanner, k=16, min_ratio=0.0).proposals(scans)
    rec = proposal_recall(cand, poses, (1, 4, 16), xy_m=REACH_XY_M, yaw_rad=math.radians(REACH_YAW_DEG))
    with np.errstate(invalid="ignore"):
        ok = (dist <= 0.25) & (dyaw <= 5.0)
    out["noise_free_random_poses"] = {
        "scans": len(poses), "success_0.25m_5deg": float(ok.mean()),
        "position_mean_cm": float(np.nanmean(dist) * 100),
        "position_p99_cm": float(np.nanpercentile(dist, 99) * 100),
        "heading_p99_deg": float(np.nanpercentile(dyaw, 99)), "not_localized": int(np.isnan(dist).sum()),
        "proposal_recall": {f"K={k}": v for k, v in rec.items()},
    }  # fmt: skip
    return out


def main() -> None:
    import argparse

    ap = argparse.ArgumentParser(description="localization benchmark (issues 10 and 11)")
    for name in (*PAIRS, "apartment"):
        ap.add_argument(
            f"--model-{name}", type=Path, help=f"a full-pose model for {name} (default: train one)"
        )
    ap.add_argument("--only-network", action="store_true", help="run the network section alone")
    args = ap.parse_args()
    models = {n: getattr(args, f"model_{n}") for n in (*PAIRS, "apartment") if getattr(args, f"model_{n}")}
    threads = choose_threads(None)
    t_all = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp_s:
        tmp = Path(tmp_s)
        result: dict[str, Any] = {
            "tool": f"mapkit {__version__}",
            "threads": threads,
            "load_before": _load(),
            "anchors": {
                "network_heading_given_intel": "median 0.69 m, 12 % within 0.25 m (docs/evaluation.md)",
                "two_level_exhaustive_intel": "97.3 % within 0.25 m and 5 deg, median 4.0 cm, 0.83 s/scan "
                "(150 scans, 1 thread); 910 scans 97.8 %, 0.51 s/scan on 2 threads (issue 10)",
            },
        }
        out = HERE / "results" / "localize.json"
        if args.only_network and out.exists():  # keep the other sections of the last full run
            result = {**json.loads(out.read_text()), **result}
        else:
            result["real"] = real_recordings(tmp, threads)
            result["intel_latency_and_search"] = intel_latency_and_search(tmp)
            result["localize_command"] = localize_command(tmp)
            result["apartment"] = apartment(tmp, threads)
        result["network"] = network(tmp, threads, models)
    result["bench_wall_s"] = time.perf_counter() - t_all
    atomic_write_text(out, json.dumps(result, indent=2, default=float) + "\n")
    print(json.dumps(result, indent=2, default=float)[:4000])
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
