"""The proposal stage chosen by measurement on real scans (issue 17, part 3): retrieval
(:mod:`mapkit.localize.retrieval`) against the network's classifier and the correlative search,
on the second half of each real recording.

For each real pair (Intel, CSAIL), with the map cleaned by ``mapkit clean``:

1. ``evaluate BAG --map CLEAN --from 0.5 --method correlative,retrieval --threads 1``: every
   figure of both methods on the same held-out scans (success within 0.25 m and 5 deg,
   confident coverage and precision, median latency one scan at a time, one thread, every
   stage included); the ground truth of those scans from its ``errors.csv``;
2. the retrieval proposals' recall on those scans (the true laser pose within 0.3 m and 10 deg
   of one of the first K = 1 / 4 / 16 proposals, as the network's is measured by
   ``bench_real.py``), the share whose truth is anywhere in the L1 shortlist, the index's
   build time and memory and the proposal stage's time per scan, for the default parameters
   and the variants that chose them: the sector median instead of the 0.2 quantile, the
   sectors instead of the beams re-ranking, the exact (flat) index instead of IVF;
3. beside them, the network's recall on the same halves from ``results/real_world.json``
   (``bench_real.py``: trained 15 CPU minutes).

Writes benchmarks/results/retrieval.json. Needs ../shared/data (skipped without it).

    python benchmarks/bench_retrieval.py
    python benchmarks/bench_retrieval.py --pairs intel --work /tmp/bench_retrieval
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
from bench_real import PAIRS, REACH_XY_M, REACH_YAW_DEG, SHARED, VENV_BIN, _run  # noqa: E402

VARIANTS: dict[str, dict[str, Any]] = {
    "default": {},
    "median": {"quantile": 0.5},
    "sector_rerank": {"rerank": "sectors"},
    "flat_index": {"index": "flat"},
}


def evaluate_pair(name: str, work: Path) -> tuple[dict[str, Any], Path, Path]:
    """Clean the map, evaluate both methods on the second half; -> (comparison, clean map, errors.csv)."""
    bag, map_yaml = PAIRS[name]
    d = work / name
    d.mkdir(parents=True, exist_ok=True)
    clean = d / f"{name}_clean.yaml"
    if not clean.exists():
        _run([str(VENV_BIN / "mapkit"), "clean", str(map_yaml), "-o", str(clean), "--force"], d / "clean.log")
    out = d / "held_out"
    cmd = [str(VENV_BIN / "evaluate"), str(bag), "--map", str(clean), "--method", "correlative,retrieval",
           "--from", "0.5", "-o", str(out), "--threads", "1", "--force", "--quiet"]  # fmt: skip
    _run(cmd, d / "evaluate.log")
    return json.loads((out / "comparison.json").read_text()), clean, out / "retrieval" / "errors.csv"


def proposal_figures(bag: Path, clean: Path, errors_csv: Path, params: dict[str, Any]) -> dict[str, Any]:
    """Recall at K = 1/4/16, truth in the shortlist, build time, memory, time per scan."""
    import faiss

    from mapkit.evaluate.report import read_errors_csv
    from mapkit.geometry import se2_compose
    from mapkit.localize.retrieval import RetrievalParams, RetrievalProposer, describe
    from mapkit.occupancy.occmap import load_map
    from mapkit.recordings.laserscans import read_scans
    from mapkit.train.proposer import proposal_recall

    m = load_map(clean)
    scans = read_scans(bag)
    sc = scans.scanner
    table = read_errors_csv(errors_csv)
    with_gt = np.isfinite(table.gt_poses[:, 0])
    at = {int(s): i for i, s in enumerate(scans.stamp_ns)}
    ranges = scans.ranges_m[[at[int(s)] for s in table.stamp_ns[with_gt]]]
    truth = se2_compose(table.gt_poses[with_gt], sc.T_base_laser.as_array())  # laser poses
    t0 = time.perf_counter()
    prop = RetrievalProposer(m, sc, RetrievalParams(**params))
    build_s = time.perf_counter() - t0
    prop.propose(np.zeros((0, 2)), None, ranges[0])  # warm
    per_scan = []
    cands = []
    for r in ranges:
        t = time.perf_counter()
        cands.append(prop.propose(np.zeros((0, 2)), None, r))
        per_scan.append(time.perf_counter() - t)
    stacked = np.full((len(cands), 16, 3), np.nan)
    for i, c in enumerate(cands):
        stacked[i, : min(16, len(c))] = c[:16]
    rec = proposal_recall(stacked, truth, (1, 4, 16), xy_m=REACH_XY_M, yaw_rad=math.radians(REACH_YAW_DEG))
    ix = prop.index
    faiss.omp_set_num_threads(1)
    q = describe(ranges, sc, ix.sectors, ix.range_cap_m, ix.params.quantile)
    _, nn = ix._index().search(q, min(ix.params.shortlist, len(ix.descriptors)))
    P = ix.poses[np.maximum(nn, 0)]
    d_xy = np.hypot(P[..., 0] - truth[:, None, 0], P[..., 1] - truth[:, None, 1])
    d_yaw = np.abs(np.angle(np.exp(1j * (P[..., 2] - truth[:, None, 2]))))
    hit = (d_xy <= REACH_XY_M) & (d_yaw <= math.radians(REACH_YAW_DEG)) & (nn >= 0)
    return {
        "params": params,
        "scans": len(ranges),
        "recall": {f"K={k}": v for k, v in rec.items()},
        "truth_in_shortlist": float(hit.any(axis=1).mean()),
        "build_s": build_s,
        "index_mb": ix.nbytes / 1e6,
        "lattice": {"positions": ix.positions, "headings": ix.params.headings, "sectors": ix.sectors},
        "proposal_ms_median": 1000 * float(np.median(per_scan)),
        "proposal_ms_p99": 1000 * float(np.percentile(per_scan, 99)),
        "scans_per_s": len(ranges) / float(np.sum(per_scan)),
    }


def network_figures(name: str) -> dict[str, Any]:
    """The network's recall on the same half, from bench_real.py's results (its own machine)."""
    path = HERE / "results" / "real_world.json"
    if not path.exists():
        return {}
    doc = json.loads(path.read_text())
    rows = {}
    for e in doc.get("models", doc.get("results", [])):
        if e.get("pair") == name:
            key = f"{e.get('row')}_s{e.get('seed', 0)}"
            rows[key] = {
                "recall": e.get("proposal_recall_real_scans"),
                "success": e.get("methods", {}).get("net", {}).get("success_0.25_m_5_deg"),
            }
    return rows


def main() -> None:
    from mapkit import __version__
    from mapkit.fileio import atomic_write_text
    from mapkit.threads import other_load

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--pairs", default="intel,csail")
    tmp = Path(os.environ.get("TMPDIR", "/tmp"))
    ap.add_argument("--work", type=Path, default=tmp / "mapkit_bench_retrieval")
    ap.add_argument("--output", type=Path, default=HERE / "results" / "retrieval.json")
    args = ap.parse_args()
    if not SHARED.exists():
        print(f"skipped: {SHARED} is missing")
        return
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    load_before = {"load_1min": os.getloadavg()[0], "other_busy_cores": other_load()}
    pairs: dict[str, Any] = {}
    for name in [p for p in args.pairs.split(",") if p]:
        comparison, clean, errors_csv = evaluate_pair(name, args.work)
        bag = PAIRS[name][0]
        variants = {k: proposal_figures(bag, clean, errors_csv, v) for k, v in VARIANTS.items()}
        pairs[name] = {"methods": comparison["methods"], "agreement": comparison.get("agreement"),
                       "proposals": variants, "network": network_figures(name)}  # fmt: skip
        ret, cor = comparison["methods"]["retrieval"], comparison["methods"]["correlative"]
        rec = variants["default"]["recall"]
        print(
            f"{name}: retrieval {100 * ret['success_0.25_m_5_deg']:.1f} % (correlative "
            f"{100 * cor['success_0.25_m_5_deg']:.1f} %), confident "
            f"{100 * ret['confident_coverage']:.1f} % at "
            f"{100 * ret['confident_precision']:.2f} %, {ret['latency_median_ms']:.1f} ms against "
            f"{cor['latency_median_ms']:.1f} ms; recall K=1/4/16 "
            + " / ".join(f"{100 * v:.1f}" for v in rec.values()),
            flush=True,
        )
    doc = {
        "issue": 17,
        "what": "the proposal stage chosen by measurement on the real recordings' held-out halves",
        "mapkit_version": __version__,
        "reach": {"xy_m": REACH_XY_M, "yaw_deg": REACH_YAW_DEG},
        "threads": 1,
        "load_before": load_before,
        "cpu": _cpu(),
        "pairs": pairs,
    }
    args.output.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(args.output, json.dumps(doc, indent=2) + "\n")
    print(f"wrote {args.output}")


def _cpu() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return "unknown"


if __name__ == "__main__":
    main()
