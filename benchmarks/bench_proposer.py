"""The full-pose network's proposal stage: PyTorch against onnxruntime, paired in one run (issue 17).

Writes benchmarks/results/proposer.json. The workload: a proposal network of Intel's size
(``ProposalNet`` with the default 1.5 m x 12 place grid over
``../shared/data/intel/intel_map.yaml`` as given, the fast preset's body, 256 hidden units,
Intel's 180-beam scanner read from ``intel.mcap``), untrained but with random heading and
offset tables (latency does not depend on the weights; random tables leave no ties in the
ranking), saved as a proposer checkpoint and run through
:class:`mapkit.train.infer.NetProposer` with ``backend="torch"`` and ``backend="onnx"``:

* **construction**: the torch proposer (checkpoint load), the first onnx one in this process
  (the same + export to an in-memory graph, torch's exporter importing onnx, + the session),
  a second onnx one of the same checkpoint (the graph from the in-memory cache), an export
  alone, and ``import onnx`` in a fresh interpreter;
* **one scan per call**, one thread: ``NetProposer.proposals`` (preprocessing, forward pass
  and decoding: what the localizer calls) on the recording's real scans, both backends
  alternating on the same scan, :data:`CALLS` timed calls each after :data:`WARMUP`;
  median, p90, p99, scans/s (1 / mean);
* **by batch size**: milliseconds per scan with 1 to 256 scans per call, one thread (where
  ``backend="auto"`` switches, :data:`mapkit.train.infer.ONNX_MAX_BATCH`);
* **parity** on all of the recording's scans: largest differences of probability, position
  and heading over the scans whose proposals come in the same order, that share, and for the
  others how close the places at the cut of the ``k`` best were (a tie within float32);
* **the whole ``--method net``** per scan (proposal + refinement + scoring + decision,
  ``MapLocalizer.localize`` one scan per call) on :data:`PIPELINE_SCANS` synthetic scans
  (raycast at random free poses), paired the same way. With untrained weights every one of
  the 8 proposals is kept and refined, more than a trained model's few.

Needs ../shared/data/intel (skipped, and says so, without it). About 30-60 s.
"""

from __future__ import annotations

import json
import os
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from mapkit import __version__
from mapkit.fileio import atomic_write_text

HERE = Path(__file__).resolve().parent
SHARED = HERE.parent.parent / "shared" / "data"
INTEL_MAP = SHARED / "intel" / "intel_map.yaml"
INTEL_BAG = SHARED / "intel" / "intel.mcap"
WARMUP = 30
CALLS = 400
PIPELINE_SCANS = 300
SEED = 0


def _load() -> dict[str, float]:
    from mapkit.threads import other_load

    return {"load_1min": os.getloadavg()[0], "other_busy_cores": other_load()}


def _stats(seconds: list[float]) -> dict[str, float]:
    ms = np.asarray(seconds) * 1e3
    return {
        "calls": len(ms),
        "median_ms": float(np.median(ms)),
        "p90_ms": float(np.percentile(ms, 90)),
        "p99_ms": float(np.percentile(ms, 99)),
        "mean_ms": float(ms.mean()),
        "scans_per_s": float(1e3 / ms.mean()),
    }


def _paired(fns: dict[str, Callable[[int], Any]], n: int, warmup: int) -> dict[str, dict[str, float]]:
    """Each function on call ``i`` (the same input for all), alternating which goes first."""
    names = list(fns)
    for i in range(warmup):
        for name in names:
            fns[name](i)
    lat: dict[str, list[float]] = {name: [] for name in names}
    for i in range(n):
        for name in names if i % 2 == 0 else names[::-1]:
            t0 = time.perf_counter()
            fns[name](i)
            lat[name].append(time.perf_counter() - t0)
    return {name: _stats(v) for name, v in lat.items()}


def _intel_size_checkpoint(path: Path) -> tuple[Any, Any, dict[str, Any]]:
    """An untrained proposer of Intel's size saved at ``path``; (map, scanner, its description)."""
    import torch

    from mapkit.occupancy.occmap import load_map
    from mapkit.recordings.laserscans import read_scans
    from mapkit.train.loop import TrainConfig
    from mapkit.train.preprocess import InputSpec
    from mapkit.train.proposer import PlaceGrid, ProposalNet, ProposerConfig, save_proposer

    m = load_map(INTEL_MAP)
    scans = read_scans(INTEL_BAG)
    scanner = scans.scanner
    spec = InputSpec.from_scanner_meta(scanner.as_dict())
    pc, cfg = ProposerConfig(), TrainConfig()
    grid = PlaceGrid.for_map(m, pc.cell_m, pc.headings)
    torch.manual_seed(SEED)
    net = ProposalNet(cfg.model_config(spec.ring_beams), grid, pc.hidden).eval()
    with torch.no_grad():
        for table in net.sparse_parameters():  # zeros after init: every heading would tie
            table.normal_(0.0, 0.05)
    save_proposer(
        path, net=net, optimizer=None, input_spec=spec, train_config={},
        dataset_meta={"scanner": scanner.as_dict()}, epoch=0, best_val=float("nan"), history=[],
    )  # fmt: skip
    desc = {
        "map": str(INTEL_MAP), "beams": scanner.beam_count, "ring_beams": spec.ring_beams,
        "places": grid.n_cells, "headings": grid.headings, "classes": grid.n_classes,
        "parameters": int(sum(p.numel() for p in net.parameters())),
        "checkpoint_mb": path.stat().st_size / 1e6, "weights": "untrained (random heading/offset tables)",
    }  # fmt: skip
    return m, scans, desc


def construction(path: Path, scanner: Any) -> dict[str, Any]:
    import subprocess

    from mapkit.train import infer

    code = "import time; t = time.perf_counter(); import onnx; print(time.perf_counter() - t)"
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    out: dict[str, Any] = {
        "import_onnx_fresh_interpreter_s": float(run.stdout.split()[-1]),  # torch's exporter needs it
        "onnx_imported_before": "onnx" in sys.modules,
    }
    t0 = time.perf_counter()
    infer.NetProposer(path, scanner, backend="torch")
    out["torch_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    prop = infer.NetProposer(path, scanner, backend="onnx")
    out["onnx_first_in_process_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    infer.NetProposer(path, scanner, backend="onnx")
    out["onnx_graph_cached_s"] = time.perf_counter() - t0
    from mapkit.train.export import proposer_graph

    t0 = time.perf_counter()
    graph = proposer_graph(prop.net, prop.spec, prop.k)
    out["export_alone_s"] = time.perf_counter() - t0
    out["graph_mb"] = len(graph) / 1e6
    return out


def parity(props: dict[str, Any], ranges: np.ndarray) -> dict[str, Any]:
    import torch

    from mapkit.geometry import wrap_angle
    from mapkit.train.preprocess import preprocess_ranges

    (pt, ct), (po, co) = (props[b].proposals(ranges) for b in ("torch", "onnx"))
    d_xy = np.hypot(ct[..., 0] - co[..., 0], ct[..., 1] - co[..., 1])
    same = np.all(d_xy < 1e-4, axis=1)
    out: dict[str, Any] = {
        "scans": int(ranges.shape[0]),
        "k": int(pt.shape[1]),
        "same_order_share": float(same.mean()),
        "max_probability_diff": float(np.abs(pt - po)[same].max()),
        "max_position_diff_m": float(d_xy[same].max()),
        "max_heading_diff_rad": float(np.abs(wrap_angle(ct[..., 2] - co[..., 2]))[same].max()),
    }
    other = np.flatnonzero(~same)
    if other.size:  # the places ranked k and k + 1 by torch: how far apart
        net, spec, k = props["torch"].net, props["torch"].spec, props["torch"].k
        with torch.inference_mode():
            logits, _ = net(torch.from_numpy(preprocess_ranges(ranges[other], spec)))
            top = torch.softmax(logits, 1).sort(dim=1, descending=True).values.numpy()
        gap = (top[:, k - 1] - top[:, k]) / top[:, k - 1]
        out["differing_scans"] = other.tolist()
        out["differing_place_cut_relative_gap"] = gap.tolist()
    return out


def by_batch(props: dict[str, Any], ranges: np.ndarray) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for n in (1, 4, 16, 32, 64, 256):
        reps = max(12, 600 // n)
        fns = {
            b: (lambda i, p=p, n=n: p.proposals(ranges[(i * n) % 600 : (i * n) % 600 + n]))
            for b, p in props.items()
        }
        res = _paired(fns, reps, 3)
        out[str(n)] = {f"{b}_ms_per_scan": v["median_ms"] / n for b, v in res.items()}
    return out


def pipeline(path: Path, m: Any, scanner: Any) -> dict[str, Any]:
    from mapkit.localize.pipeline import MapLocalizer
    from mapkit.scans.raycast import Raycaster
    from mapkit.scans.sampling import sample_poses
    from mapkit.train.infer import NetProposer

    rng = np.random.default_rng(SEED)
    poses = sample_poses(m, PIPELINE_SCANS, rng, clearance_m=0.3, heading="uniform")
    rc = Raycaster(m, unknown="occupied")
    r = np.asarray(
        rc.cast(scanner.laser_poses(poses), scanner.angles_array(), scanner.range_max_m, threads=1),
        dtype=np.float64,
    )
    base = MapLocalizer(m, scanner, NetProposer(path, scanner, backend="torch"))
    locs = {b: base.stages(NetProposer(path, scanner, backend=b)) for b in ("torch", "onnx")}
    fns = {b: (lambda i, loc=loc: loc.localize(r[i % len(r) : i % len(r) + 1])) for b, loc in locs.items()}
    res: dict[str, Any] = {"scans": PIPELINE_SCANS, "synthetic": "raycast at random free poses, any heading"}
    res.update(_paired(fns, PIPELINE_SCANS, 10))
    res["saved_median_ms"] = res["torch"]["median_ms"] - res["onnx"]["median_ms"]
    res["speedup_median"] = res["torch"]["median_ms"] / res["onnx"]["median_ms"]
    return res


def main() -> None:
    import torch

    out_path = HERE / "results" / "proposer.json"
    if not INTEL_MAP.exists() or not INTEL_BAG.exists():
        print(f"skipped: {INTEL_MAP} or {INTEL_BAG} is missing")
        return
    torch.set_num_threads(1)
    t_all = time.perf_counter()
    result: dict[str, Any] = {
        "tool": f"mapkit {__version__}",
        "machine": {"cpu": os.uname().machine, "cores": os.cpu_count(), "threads": 1},
        "versions": {"torch": torch.__version__},
        "load_before": _load(),
        "anchor": "issue 17: 0.8 ms onnxruntime against 1.5 ms torch per forward pass",
    }
    from mapkit.train.infer import NetProposer

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "intel_size.pt"
        m, scans, result["model"] = _intel_size_checkpoint(path)
        result["construction"] = construction(path, scans.scanner)
        import onnxruntime

        result["versions"]["onnxruntime"] = onnxruntime.__version__
        props = {b: NetProposer(path, scans.scanner, backend=b, threads=1) for b in ("torch", "onnx")}
        r = np.asarray(scans.ranges_m, dtype=np.float32)
        one = {b: (lambda i, p=p: p.proposals(r[i % len(r) : i % len(r) + 1])) for b, p in props.items()}
        single: dict[str, Any] = _paired(one, CALLS, WARMUP)
        single["speedup_median"] = single["torch"]["median_ms"] / single["onnx"]["median_ms"]
        result["one_scan_per_call"] = single
        auto = NetProposer(path, scans.scanner, backend="auto", threads=1)
        result["by_batch_size"] = by_batch({**props, "auto": auto}, r)
        result["parity"] = parity(props, r)
        result["method_net_per_scan"] = pipeline(path, m, scans.scanner)
    result["load_after"] = _load()
    result["bench_wall_s"] = time.perf_counter() - t_all
    atomic_write_text(out_path, json.dumps(result, indent=2, default=float) + "\n")
    print(json.dumps(result, indent=2, default=float))
    print(f"wrote {out_path}")


if __name__ == "__main__":
    main()
