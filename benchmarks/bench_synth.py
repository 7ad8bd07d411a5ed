"""`mapkit synth` end to end, and memory while synthesizing 1,000,000 scans.

1. `mapkit synth --n 50000` as a user runs it (bundled apartment, paper scanner), wall time.
2. 1,000,000 scans x 360 beams through the library with tracemalloc: the peak of traced
   allocations, against the size of one chunk of rays and of the whole ranges array.
Writes benchmarks/results/synth.json.
"""

from __future__ import annotations

import json
import os
import resource
import subprocess
import sys
import tempfile
import time
import tracemalloc
from pathlib import Path

from mapkit import __version__
from mapkit.fileio import atomic_write_text
from mapkit.occupancy.generate import bundled_map_path
from mapkit.occupancy.occmap import load_map
from mapkit.scans.scanner import scanner_preset
from mapkit.scans.synth import CHUNK_SCANS, SynthOptions, synthesize

HERE = Path(__file__).resolve().parent


def main() -> None:
    exe = Path(sys.executable).parent / "mapkit"
    with tempfile.TemporaryDirectory() as tmp:
        load_before = os.getloadavg()[0]
        t0 = time.perf_counter()
        subprocess.run(
            [str(exe), "synth", "--n", "50000", "--quiet", "-o", "ds"],
            cwd=tmp,
            check=True,
            capture_output=True,
        )
        wall_50k = time.perf_counter() - t0
        meta = json.loads((Path(tmp) / "ds" / "meta.json").read_text())
        print(
            f"mapkit synth --n 50000: {wall_50k:.1f} s end to end "
            f"({meta['timing']['rays_per_s'] / 1e6:.1f} M rays/s raycasting)",
            flush=True,
        )

        m = load_map(bundled_map_path("apartment"))
        scanner = scanner_preset("paper")
        n = 1_000_000
        tracemalloc.start()
        t0 = time.perf_counter()
        res = synthesize(m, scanner, Path(tmp) / "big", SynthOptions(n=n, seed=0))
        big_s = time.perf_counter() - t0
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
    chunk_bytes = CHUNK_SCANS * scanner.beam_count * 4
    all_bytes = n * scanner.beam_count * 4
    doc = {
        "tool": f"mapkit {__version__}",
        "loadavg_1min": load_before,
        "synth_50000_end_to_end_s": wall_50k,
        "synth_50000_scans_per_s": 50000 / wall_50k,
        "synth_50000_raycast_rays_per_s": meta["timing"]["rays_per_s"],
        "synth_1M_s": big_s,
        "synth_1M_scans_per_s": n / big_s,
        "synth_1M_traced_peak_bytes": peak,
        "one_chunk_of_ranges_bytes": chunk_bytes,
        "all_ranges_bytes": all_bytes,
        "poses_bytes": n * 3 * 8,
        "max_rss_bytes": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024,
        "note": "traced peak = Python/numpy heap; ranges.npy is a file-backed memmap written chunk by chunk",
    }
    print(
        f"1,000,000 scans: {big_s:.1f} s ({res.rays_per_s / 1e6:.1f} M rays/s); traced peak "
        f"{peak / 1e6:.0f} MB vs one chunk {chunk_bytes / 1e6:.0f} MB, all ranges {all_bytes / 1e6:.0f} MB"
    )
    out = HERE / "results" / "synth.json"
    out.parent.mkdir(exist_ok=True)
    atomic_write_text(out, json.dumps(doc, indent=2) + "\n")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
