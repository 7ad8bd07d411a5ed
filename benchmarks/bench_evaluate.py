"""`evaluate` throughput: a simulated 10-minute drive (6,000 scans) through the bundled apartment.

The model is the `fast` preset's network after one epoch (its accuracy does not matter here:
the cost of reading, associating, localizing and reporting does). Reports the scans/s of the
batched inference pass and of the whole command (bag reading, association, inference,
pictures and files), and the one-scan latency. Writes benchmarks/results/evaluate.json.
"""

from __future__ import annotations

import json
import os
import sys
import tempfile
import time
from pathlib import Path

from mapkit import __version__
from mapkit.evaluate.run import evaluate_recording
from mapkit.fileio import atomic_write_text
from mapkit.occupancy.generate import bundled_map_path
from mapkit.occupancy.occmap import load_map
from mapkit.recordings.simulate import SimulateOptions, simulate
from mapkit.scans.scanner import scanner_preset
from mapkit.scans.synth import SynthOptions, synthesize
from mapkit.threads import choose_threads
from mapkit.train.loop import TrainConfig, train

HERE = Path(__file__).resolve().parent
SCANS = 6000


def main() -> None:
    threads = choose_threads(None)
    yaml_path = bundled_map_path("apartment")
    m = load_map(yaml_path)
    scanner = scanner_preset("paper")
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        ds = synthesize(m, scanner, root / "ds", SynthOptions(n=5000, seed=0)).path
        cfg = TrainConfig.preset_config("fast", epochs=1, threads=threads, device="cpu")
        model = train(ds, root / "m.pt", cfg, progress=False).best_path
        bag = root / "run.mcap"
        simulate(m, scanner, bag, SimulateOptions(n_scans=SCANS, seed=0))
        load0 = os.getloadavg()[0]
        t0 = time.perf_counter()
        rep = evaluate_recording(bag, model, root / "report", map_path=yaml_path, progress=False)
        wall = time.perf_counter() - t0
    lat = rep.summary.latency
    result = {
        "tool": f"mapkit {__version__}",
        "recording": f"mapkit simulate, bundled apartment, paper scanner, {SCANS} scans at 10 Hz",
        "model": "fast preset network, 1 epoch",
        "threads": threads,
        "load_1min_before": load0,
        "scans": SCANS,
        "evaluate_wall_s": wall,
        "evaluate_scans_per_s": SCANS / wall,
        "inference_scans_per_s": lat.scans_per_s if lat else None,
        "single_scan_median_ms": lat.median_ms if lat else None,
        "single_scan_p99_ms": lat.p99_ms if lat else None,
    }
    print(
        f"evaluate: {SCANS} scans in {wall:.1f} s end to end ({SCANS / wall:.0f} scans/s); batched inference "
        f"{result['inference_scans_per_s']:.0f} scans/s on {threads} threads; one scan "
        f"{result['single_scan_median_ms']:.2f} ms median",
        flush=True,
    )
    (HERE / "results").mkdir(exist_ok=True)
    atomic_write_text(HERE / "results" / "evaluate.json", json.dumps(result, indent=1) + "\n")


if __name__ == "__main__":
    sys.exit(main())
