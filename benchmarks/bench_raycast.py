"""Raycasting speed and exactness: mapkit's Raycaster against the naive numpy baseline.

The issue's workload: the bundled 240 x 320 px apartment (``generate_apartment()``),
50,000 uniform free-space poses with 0.2 m wall clearance and uniform headings, 360 beams,
range_max 30 m. Both casters are timed in this one run (the naive one on a 2,000-pose
subset, scaled to rays/s), mapkit's ranges are checked against the exact float64
reference on a random ~20,000-ray subset, and the numbers go to
benchmarks/results/raycast.json.
"""

from __future__ import annotations

import json
import math
import os
import platform
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from mapkit import __version__
from mapkit.fileio import atomic_write_text
from mapkit.occupancy.generate import generate_apartment
from mapkit.occupancy.occmap import OccupancyMap
from mapkit.scans.raycast import Raycaster, naive_raycast, reference_raycast
from mapkit.threads import available_cores, choose_threads

HERE = Path(__file__).resolve().parent
N_POSES = 50_000
N_BEAMS = 360
RANGE_MAX_M = 30.0
CLEARANCE_M = 0.2
NAIVE_POSES = 2_000
EXACT_RAYS = 20_000
SEED = 0
TARGETS = {
    "rays_per_s": 20e6,
    "ratio_to_naive": 18.0,
    "mean_abs_error_m": 1e-4,
    "fraction_within_1mm": 0.9999,
}


def sample_poses(m: OccupancyMap, n: int, clearance_m: float, rng: np.random.Generator) -> np.ndarray:
    """``(n, 3)`` map-frame poses uniform over the free space at least ``clearance_m`` from walls.

    A cell qualifies when its centre is ``clearance + sqrt(2)`` cells (centre-to-centre
    distance transform, minus both half-diagonals) from every non-free cell, so every point
    in it keeps the clearance; the position is uniform in the cell, the heading in [0, 2 pi).
    """
    free = m.free_mask.astype(np.uint8)
    dist_cells = cv2.distanceTransform(free, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    ok = (dist_cells - math.sqrt(2.0)) * m.resolution_m >= clearance_m
    rows, cols = np.nonzero(ok)
    pick = rng.integers(0, rows.size, n)
    uv = np.c_[cols[pick] + rng.random(n), rows[pick] + rng.random(n)]
    return np.c_[m.grid_to_world(uv), rng.uniform(0.0, 2.0 * math.pi, n)]


def best_of(runs: int, fn: Callable[[], Any]) -> tuple[float, list[float], Any]:
    times, result = [], None
    for _ in range(runs):
        t0 = time.perf_counter()
        result = fn()
        times.append(time.perf_counter() - t0)
    return min(times), times, result


def load() -> float:
    return round(os.getloadavg()[0], 2)


def main() -> None:
    t_start = time.perf_counter()
    rng = np.random.default_rng(SEED)
    m = generate_apartment()
    poses = sample_poses(m, N_POSES, CLEARANCE_M, rng)
    angles = np.deg2rad(np.arange(N_BEAMS, dtype=np.float64) * (360.0 / N_BEAMS))
    rays = N_POSES * N_BEAMS
    load_before = load()

    t0 = time.perf_counter()
    caster = Raycaster(m)
    build_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    caster.cast(poses[:16], angles, RANGE_MAX_M)  # compile, or load numba's cache
    warmup_s = time.perf_counter() - t0

    # Pinned to the cores this process may use (the target is "2 cores"), not chosen by
    # load: the 1-minute load average lags, so work that just ended (a previous benchmark)
    # would make choose_threads() pick one thread. What choose_threads() would pick now is
    # recorded beside it, and 1- and 2-thread rates are measured below in any case.
    threads = available_cores()
    auto_threads = choose_threads()
    load_at = load()
    best, runs, ranges = best_of(3, lambda: caster.cast(poses, angles, RANGE_MAX_M, threads=threads))
    mapkit_rps = rays / best
    by_threads: dict[str, float] = {}
    for k in sorted({1, available_cores()}):
        b, _, _ = best_of(2, lambda k=k: caster.cast(poses, angles, RANGE_MAX_M, threads=k))
        by_threads[str(k)] = rays / b

    # the naive baseline, same run, on a subset
    sub = poses[:NAIVE_POSES]
    naive_best, naive_runs, naive = best_of(3, lambda: naive_raycast(m, sub, angles, RANGE_MAX_M))
    naive_rps = NAIVE_POSES * N_BEAMS / naive_best
    naive_err = naive.astype(np.float64) - ranges[:NAIVE_POSES].astype(np.float64)
    numpy_caster = Raycaster(m, backend="numpy")
    np_best, _, np_ranges = best_of(1, lambda: numpy_caster.cast(sub, angles, RANGE_MAX_M))
    numpy_rps = NAIVE_POSES * N_BEAMS / np_best
    numpy_max_diff = float(np.max(np.abs(np_ranges - ranges[:NAIVE_POSES])))

    # exactness against the float64 reference on random (pose, beam) pairs: each pair is
    # cast as a pose turned by the beam angle with one beam straight ahead
    pi = rng.integers(0, N_POSES, EXACT_RAYS)
    bj = rng.integers(0, N_BEAMS, EXACT_RAYS)
    turned = poses[pi].copy()
    turned[:, 2] = turned[:, 2] + angles[bj]
    t0 = time.perf_counter()
    ref = reference_raycast(m, turned, [0.0], RANGE_MAX_M)[:, 0]
    ref_s = time.perf_counter() - t0
    got = ranges[pi, bj].astype(np.float64)
    same_miss = bool(np.array_equal(np.isinf(got), np.isinf(ref)))
    fin = np.isfinite(ref) & np.isfinite(got)
    err = np.abs(got[fin] - ref[fin])
    exact = {
        "rays": EXACT_RAYS,
        "same_no_return_rays": same_miss,
        "mean_abs_error_m": float(err.mean()),
        "p99_99_abs_error_m": float(np.quantile(err, 0.9999)),
        "max_abs_error_m": float(err.max()),
        "fraction_within_1mm": float(np.mean(err <= 1e-3)) if same_miss else 0.0,
        "reference_s": ref_s,
    }
    ratio = mapkit_rps / naive_rps
    meets = {
        "rays_per_s": mapkit_rps >= TARGETS["rays_per_s"],
        "ratio_to_naive": ratio >= TARGETS["ratio_to_naive"],
        "mean_abs_error_m": exact["mean_abs_error_m"] < TARGETS["mean_abs_error_m"],
        "fraction_within_1mm": exact["fraction_within_1mm"] >= TARGETS["fraction_within_1mm"],
    }
    doc = {
        "tool": f"mapkit {__version__}",
        "workload": {
            "map": "generate_apartment() (the bundled apartment)",
            "size_px": [m.width_px, m.height_px],
            "resolution_m": m.resolution_m,
            "poses": N_POSES,
            "beams": N_BEAMS,
            "rays": rays,
            "range_max_m": RANGE_MAX_M,
            "clearance_m": CLEARANCE_M,
            "headings": "uniform",
            "seed": SEED,
            "mean_range_m": float(np.mean(ranges[np.isfinite(ranges)])),
        },
        "machine": {
            "cpu": platform.processor() or platform.machine(),
            "cores_available": available_cores(),
            "loadavg_1min_before": load_before,
            "loadavg_1min_at_timing": load_at,
            "loadavg_1min_after": load(),
        },
        "mapkit": {
            "backend": caster.backend,
            "threads": threads,
            "threads_policy": "pinned to the available cores",
            "threads_choose_threads_would_pick": auto_threads,
            "rays_per_s": mapkit_rps,
            "best_s": best,
            "runs_s": runs,
            "build_s": build_s,
            "warmup_s": warmup_s,
            "rays_per_s_by_threads": by_threads,
        },
        "naive": {
            "what": "naive_raycast: vectorized numpy fixed-step marching, step = resolution / 2",
            "poses": NAIVE_POSES,
            "rays": NAIVE_POSES * N_BEAMS,
            "rays_per_s": naive_rps,
            "best_s": naive_best,
            "runs_s": naive_runs,
            "mean_error_m": float(np.mean(np.abs(naive_err[np.isfinite(naive_err)]))),
            "p99_error_m": float(np.quantile(np.abs(naive_err[np.isfinite(naive_err)]), 0.99)),
        },
        "numpy_backend": {
            "what": "Raycaster(backend='numpy'), the fallback without numba",
            "poses": NAIVE_POSES,
            "rays_per_s": numpy_rps,
            "max_abs_diff_to_numba_m": numpy_max_diff,
        },
        "ratio_mapkit_to_naive": ratio,
        "exactness": exact,
        "targets": TARGETS,
        "meets_targets": meets,
        "bench_s": time.perf_counter() - t_start,
    }
    out = HERE / "results" / "raycast.json"
    out.parent.mkdir(exist_ok=True)
    atomic_write_text(out, json.dumps(doc, indent=2) + "\n")
    print(
        f"mapkit  {mapkit_rps / 1e6:6.1f} M rays/s ({caster.backend}, {threads} thread(s), load {load_at}; "
        + ", ".join(f"{k} thr {v / 1e6:.1f} M" for k, v in by_threads.items())
        + ")"
    )
    print(f"naive   {naive_rps / 1e6:6.2f} M rays/s, mean error {doc['naive']['mean_error_m'] * 100:.2f} cm")
    print(f"numpy   {numpy_rps / 1e6:6.2f} M rays/s (fallback backend, max diff {numpy_max_diff:.1e} m)")
    print(
        f"ratio   {ratio:6.1f} x; exactness on {EXACT_RAYS} rays: mean {exact['mean_abs_error_m']:.1e} m, "
        f"p99.99 {exact['p99_99_abs_error_m']:.1e} m, within 1 mm {exact['fraction_within_1mm'] * 100:.3f} %"
    )
    print(f"targets {meets}; wrote {out} in {doc['bench_s']:.0f} s")


if __name__ == "__main__":
    main()
