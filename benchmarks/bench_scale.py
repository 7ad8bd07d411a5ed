"""How start-up and per-scan localization grow with the map (issue 20): the map index, the search.

Maps, smallest first: "campuses" of ``k x k`` distinct generated apartments side by side
(``mapkit generate``: 12 x 16 m, 6 rooms, a seed each; k = 1, 3, 6, 9, 11, 12, the two largest
over 20,000 m² of free floor), then the real pairs of ``../shared/data`` (Intel, CSAIL; cleaned with
``mapkit clean`` defaults, their recordings' scanners). For each map, in this one run:

* **the index** (:func:`mapkit.localize.index.build_index`, what ``mapkit index`` does): the
  fields' and the calibration's seconds (400 calibration scans, 2 worker processes), the
  file's size; then **start-up from it** in a fresh process (load the index, make the
  localizer: seconds and the process's peak RSS) against building the fields there;
* **per-scan localization**, one thread, heading unknown: ``N_SCANS`` scans simulated at random
  free poses of the map (the calibration's sensor effects) for the generated maps, the
  recording's first ``N_SCANS`` scans for the real pairs: median and p99 ms a scan, and the
  share right (0.25 m, 5°) where the truth is known.

Writes benchmarks/results/scale.json and docs/img/scale/time_vs_area.png.
``python benchmarks/bench_scale.py 1 3`` runs some campus sizes only (and no real pairs), replacing
their rows in scale.json and keeping the others.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path.insert(0, str(HERE))
from realpairs import PAIRS, cleaned  # noqa: E402  (benchmarks/ is not a package)

SIZES = (1, 3, 6, 9, 11, 12)
N_SCANS = 30
CAL_SCANS = 400
APARTMENT_M = (12.0, 16.0)
OUT_JSON = HERE / "results" / "scale.json"
OUT_PNG = ROOT / "docs" / "img" / "scale" / "time_vs_area.png"

_STARTUP = r"""
import json, sys, time
t0 = time.perf_counter()
from mapkit.occupancy.occmap import load_map
from mapkit.localize.index import load_index
from mapkit.localize.setup import build_localizer
from mapkit.recordings.laserscans import scanner_from_bag
from mapkit.scans.scanner import scanner_preset
m = load_map(sys.argv[1])
scanner = scanner_from_bag(sys.argv[3]) if sys.argv[3] != "-" else scanner_preset("rplidar-a1")
t1 = time.perf_counter()
if sys.argv[2] == "index":
    ix = load_index(sys.argv[4])
    loc = build_localizer(m, scanner, surface=ix.key.surface, fields=ix.fields).with_rule(ix.calibration.rule)
else:
    loc = build_localizer(m, scanner, surface="centre" if sys.argv[3] != "-" else "boundary")
t2 = time.perf_counter()
# VmHWM: this process's own peak (getrusage's ru_maxrss carries the parent's across exec)
hwm = next(int(x.split()[1]) for x in open("/proc/self/status") if x.startswith("VmHWM:"))
print(json.dumps({"load_map_s": t1 - t0, "localizer_s": t2 - t1, "peak_rss_gb": hwm / 1e6}))
"""


def campus(k: int) -> Any:
    """``k x k`` generated apartments side by side, each its own seed (no two alike)."""
    from mapkit.geometry import Pose2D
    from mapkit.occupancy.generate import generate_apartment
    from mapkit.occupancy.occmap import OccupancyMap

    rows = []
    for i in range(k):
        row = [generate_apartment(6, size_m=APARTMENT_M, seed=100 * i + j).grid for j in range(k)]
        rows.append(np.hstack(row))
    return OccupancyMap(grid=np.vstack(rows), resolution_m=0.05, origin=Pose2D())


def startup(map_yaml: Path, how: str, bag: Path | None, index: Path | None) -> dict[str, float]:
    """Start-up in a fresh process (the way a command starts): from the index, or building."""
    args = [sys.executable, "-c", _STARTUP, str(map_yaml), how, str(bag) if bag else "-", str(index or "-")]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "NUMBA_NUM_THREADS": "1"}
    out = subprocess.run(args, check=True, capture_output=True, text=True, env=env).stdout
    return dict(json.loads(out.strip().splitlines()[-1]))


def measure(name: str, m: Any, map_yaml: Path, scanner: Any, surface: str, bag: Path | None,
            scans: np.ndarray | None, truth: np.ndarray | None) -> dict[str, Any]:  # fmt: skip
    from mapkit.geometry import wrap_angle
    from mapkit.localize.index import build_index, index_path
    from mapkit.threads import start_sampling

    start_sampling()
    free_m2 = float(m.free_mask.sum() * m.resolution_m**2)
    out = index_path(map_yaml)
    t0 = time.perf_counter()
    path, ix, took = build_index(m, scanner, out, surface=surface, calibration_scans=CAL_SCANS, workers=2)
    built_s = time.perf_counter() - t0
    from_index = startup(map_yaml, "index", bag, path)
    building = startup(map_yaml, "build", bag, None)
    from mapkit.localize.setup import build_localizer

    loc = build_localizer(m, scanner, surface=surface, fields=ix.fields).with_rule(ix.calibration.rule)  # type: ignore[arg-type]
    if scans is None:  # simulated at random free poses, with the calibration's effects
        from mapkit.scans.effects import deployment_effects
        from mapkit.scans.sampling import sample_poses
        from mapkit.scans.synth import ScanMaker

        rng = np.random.default_rng(1)
        truth = sample_poses(m, N_SCANS, rng, clearance_m=0.3, heading="uniform")
        maker = ScanMaker(m, scanner, deployment_effects(), unknown="no_return", threads=1)
        scans = maker.scans_at(scanner.laser_poses(truth), rng, encode=False).astype(np.float64)
    ms = []
    best = np.full((scans.shape[0], 3), np.nan)
    for i in range(scans.shape[0]):
        t = time.perf_counter()
        h = loc.localize(scans[i : i + 1])
        ms.append(1e3 * (time.perf_counter() - t))
        best[i] = h.best()[0]
    right = None
    if truth is not None:
        ok = np.all(np.isfinite(truth), axis=1)
        d = np.hypot(*(best[:, :2] - truth[:, :2]).T)
        a = np.degrees(np.abs(wrap_angle(best[:, 2] - truth[:, 2])))
        right = float(np.mean(((d <= 0.25) & (a <= 5.0))[ok])) if ok.any() else None
    row = {
        "map": name, "free_m2": free_m2, "cells": [int(m.grid.shape[1]), int(m.grid.shape[0])],
        "index": {"fields_s": took["fields"], "calibration_s": took["calibration"], "total_s": built_s,
                  "file_mb": path.stat().st_size / 1e6, "calibration_workers": 2},
        "startup_from_index": from_index, "startup_building_fields": building,
        "per_scan_ms_one_thread": {"median": float(np.median(ms)), "p99": float(np.percentile(ms, 99)),
                                   "scans": len(ms), "scans_per_s": float(1e3 / np.mean(ms))},
        "right": right,
    }  # fmt: skip
    print(
        f"{name}: {free_m2:,.0f} m2; index {built_s:.1f} s (fields {took['fields']:.1f}, calibration "
        f"{took['calibration']:.1f}); start-up from it {from_index['localizer_s']:.2f} s "
        f"(building {building['localizer_s']:.2f} s), peak {from_index['peak_rss_gb']:.2f} GB; "
        f"{row['per_scan_ms_one_thread']['median']:.0f} ms a scan (p99 "
        f"{row['per_scan_ms_one_thread']['p99']:.0f}), right {right}",
        flush=True,
    )
    out.unlink(missing_ok=True)
    return row


def plot(rows: list[dict[str, Any]]) -> None:
    from matplotlib.figure import Figure

    fig = Figure(figsize=(7.5, 4.2), layout="constrained")
    ax = fig.subplots()
    gen = [r for r in rows if r["map"].startswith("campus")]
    real = [r for r in rows if not r["map"].startswith("campus")]
    for key, label, colour in (("median", "median", "#1f77b4"), ("p99", "p99", "#ff7f0e")):
        ax.plot([r["free_m2"] for r in gen], [r["per_scan_ms_one_thread"][key] for r in gen], "o-",
                color=colour, label=f"generated campuses, {label}")  # fmt: skip
        ax.plot([r["free_m2"] for r in real], [r["per_scan_ms_one_thread"][key] for r in real], "s",
                color=colour, mfc="none", label=f"Intel, CSAIL, {label}")  # fmt: skip
    ax.axhline(50, color="#2ca02c", ls="--", lw=1, label="target median 50 ms")
    ax.axhline(200, color="#d62728", ls="--", lw=1, label="target p99 200 ms")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("free area of the map (m²)")
    ax.set_ylabel("global localization, ms a scan (one thread)")
    ax.set_title("Per-scan search time against map size (heading unknown)", fontsize=10)
    ax.legend(fontsize=7)
    OUT_PNG.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(OUT_PNG, dpi=110)


def main() -> None:
    from mapkit import __version__
    from mapkit.fileio import atomic_write_text
    from mapkit.occupancy.occmap import save_map
    from mapkit.scans.scanner import scanner_preset

    only = [int(a) for a in sys.argv[1:]]
    rows: list[dict[str, Any]] = []
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        for k in only or SIZES:
            m = campus(k)
            y = save_map(m, tmp / f"campus{k}.yaml", force=True)[0]
            rows.append(measure(f"campus {k}x{k}", m, y, scanner_preset("rplidar-a1"), "boundary", None, None,
                                None))  # fmt: skip
        if not only:
            for name in PAIRS:
                p = cleaned(name, tmp)
                if p is None:
                    continue
                gt = p.ground_truth_base()[:N_SCANS]
                r = p.scans.ranges_m[:N_SCANS].astype(np.float64)
                rows.append(measure(name, p.map, p.clean, p.scans.scanner, "centre", p.bag, r, gt))
    if only and OUT_JSON.exists():  # some sizes: the other rows kept from the last run
        mine = {r["map"] for r in rows}
        rows = [r for r in json.loads(OUT_JSON.read_text())["maps"] if r["map"] not in mine] + rows
        rows.sort(key=lambda r: (not r["map"].startswith("campus"), r["free_m2"]))
    result = {
        "tool": f"mapkit {__version__}",
        "targets": {"per_scan": "median <= 50 ms, p99 <= 200 ms at every size, one thread",
                    "startup_from_index_s": "<= 1 s", "index_build_20000_m2_s": "<= 60 s",
                    "peak_rss_20000_m2_gb": "<= 2 GB"},
        "maps": rows,
        "bench_wall_s": time.perf_counter() - t0,
    }
    atomic_write_text(OUT_JSON, json.dumps(result, indent=2) + "\n")
    plot(rows)
    print(f"wrote {OUT_JSON} and {OUT_PNG}", file=sys.stderr)


if __name__ == "__main__":
    main()
