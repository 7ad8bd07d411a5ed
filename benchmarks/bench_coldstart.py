"""The first command after an install, and the threads a command right after another one uses.

Issue 9's targets, measured in this one run, every command in a new process timed around
its subprocess (process start to files written):

1. ``mapkit synth --n 50000`` with default options (paper scanner: 360 beams, 18 M rays) on
   an unseen 12 x 16 m apartment (a generated one with a seed no test uses, plus diagonal
   walls and 1-2-cell chair legs drawn with OpenCV), as the **first** command after an
   install: ``python -m mapkit.warmup`` (what ``tools/install.sh`` runs) fills an empty numba
   cache (``NUMBA_CACHE_DIR`` set to a new temporary directory, so nothing compiled earlier
   on this machine helps), then synth runs with that cache. Against:

   * a naive numpy fixed-step raycast (:func:`mapkit.scans.raycast.naive_raycast`) of the
     same 18 M rays (the dataset's poses, the scanner's beams), in a subprocess that loads
     the map and poses and writes its ranges: target **>= 8x** slower than synth;
   * the same synth again twice with the same cache ("the tenth": the first run must be as
     fast);
   * the same synth with ``--threads 1``: what a process keeping the other core busy leaves
     it (the naive baseline is one thread too), also to be **>= 8x** faster than naive;
   * "cold": the same synth with ``NUMBA_CACHE_DIR`` an empty directory (numba compiles on
     the first call, as before the warm-up existed; measured before issue 9: 14.7 s cold,
     2.8-3.2 s warm).

2. ``mapkit train`` started right after ``mapkit synth`` (a 3,000-scan dataset, one epoch)
   must report and use every idle core: the thread count it prints, and
   ``torch.get_num_threads()`` after the command (run through ``mapkit.cli.main`` in the
   subprocess, which then prints it).

The children run without ``NUMBA_NUM_THREADS``/``OMP_NUM_THREADS``/``MKL_NUM_THREADS`` (as a
user's shell would), so the thread choice is the commands' own. The load before each step
(``/proc/loadavg``, and :func:`mapkit.threads.other_load` and
:func:`mapkit.threads.choose_threads` as a new process sees them) is recorded, and after
the training run: on a shared machine the figures mean little unless the other load was
near zero, and with another process keeping a core busy one thread is the right choice.
Writes benchmarks/results/coldstart.json.
"""

from __future__ import annotations

import json
import math
import os
import platform
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from mapkit import __version__
from mapkit.fileio import atomic_write_text
from mapkit.occupancy.generate import generate_apartment
from mapkit.occupancy.occmap import FREE, OCCUPIED, OccupancyMap, save_map
from mapkit.threads import available_cores

HERE = Path(__file__).resolve().parent
N_SCANS = 50_000
TRAIN_SCANS = 3_000
MAP_SEED = 2026  # a seed no test or bundled map uses
TARGET_RATIO_TO_NAIVE = 8.0
#: thread settings a developer's shell may hold; the children run without them
THREAD_ENV = ("NUMBA_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")

NAIVE_SCRIPT = """
import sys
import numpy as np
from mapkit.geometry import se2_compose
from mapkit.occupancy.occmap import load_map
from mapkit.scans.raycast import naive_raycast
from mapkit.scans.scanner import scanner_preset
map_yaml, poses_npy, out_npy = sys.argv[1:4]
m = load_map(map_yaml)
sc = scanner_preset("paper")
T_map_laser = se2_compose(np.load(poses_npy), sc.T_base_laser.as_array())
r = naive_raycast(m, T_map_laser, sc.angles_array(), sc.range_max_m)
np.save(out_npy, r)
"""

TRAIN_SCRIPT = """
import sys
from mapkit.cli import main
rc = main(sys.argv[1:])
import torch
print(f"torch.get_num_threads() {torch.get_num_threads()}", flush=True)
sys.exit(rc)
"""


def unseen_apartment() -> OccupancyMap:
    """A 12 x 16 m (240 x 320 px at 5 cm) apartment with diagonal walls and thin chair legs."""
    m = generate_apartment(5, seed=MAP_SEED)
    h, w = m.grid.shape
    walls = np.zeros((h, w), np.uint8)
    # diagonal walls (2 px = 10 cm thick) at 45, 30 and -60 degrees, each inside the outline
    for (c0, r0), (c1, r1) in [((30, 40), (90, 100)), ((150, 200), (215, 238)), ((60, 300), (100, 231))]:
        cv2.line(walls, (c0, r0), (c1, r1), 255, thickness=2, lineType=cv2.LINE_8)
    grid = m.grid.copy()
    grid[walls > 0] = OCCUPIED
    # chair legs: 1x1 and 2x2 cells, in groups of four (a chair) on free floor away from walls
    rng = np.random.default_rng(MAP_SEED)
    free = (grid == FREE).astype(np.uint8)
    dist = cv2.distanceTransform(free, cv2.DIST_L2, 3)
    rows, cols = np.nonzero(dist > 12)  # 0.6 m from anything
    placed = 0
    for i in rng.permutation(rows.size):
        r, c = int(rows[i]), int(cols[i])
        inside = 10 <= r < h - 11 and 10 <= c < w - 11
        if placed >= 8 or not inside or not (grid[r - 10 : r + 11, c - 10 : c + 11] == FREE).all():
            continue
        leg = 1 + placed % 2
        for dr, dc in ((0, 0), (0, 9), (9, 0), (9, 9)):  # a 45 cm chair
            grid[r + dr : r + dr + leg, c + dc : c + dc + leg] = OCCUPIED
        placed += 1
    return m.with_grid(grid)


def child_env(numba_cache_dir: Path) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in THREAD_ENV}
    env["NUMBA_CACHE_DIR"] = str(numba_cache_dir)
    return env


def loadavg() -> list[float]:
    with open("/proc/loadavg", encoding="ascii") as f:
        return [float(x) for x in f.read().split()[:3]]


PROBE_SCRIPT = """
from mapkit.threads import choose_threads, other_load
print(round(other_load(), 2), choose_threads())
"""


def load_now() -> dict[str, Any]:
    """The load just before a step, as a new process sees it (a fresh 0.1 s sample).

    In a new process, not here: this process's own reading would span the previous step,
    whose child counts as another process.
    """
    env = {k: v for k, v in os.environ.items() if k not in THREAD_ENV}
    out = subprocess.run([sys.executable, "-c", PROBE_SCRIPT], env=env, capture_output=True, text=True)
    busy, threads = out.stdout.split()
    return {
        "loadavg_1_5_15": loadavg(),
        "other_load_cores": float(busy),
        "choose_threads": int(threads),
    }


def timed(cmd: list[str], cwd: Path, env: dict[str, str]) -> tuple[float, str]:
    t0 = time.perf_counter()
    p = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if p.returncode != 0:
        sys.exit(f"bench_coldstart: {' '.join(cmd)} failed ({p.returncode}):\n{p.stdout}{p.stderr}")
    return wall, p.stdout + p.stderr


def main() -> None:
    t_start = time.perf_counter()
    py = sys.executable
    mapkit_exe = str(Path(py).parent / "mapkit")
    with tempfile.TemporaryDirectory() as tmp_s:
        tmp = Path(tmp_s)
        m = unseen_apartment()
        map_yaml, _ = save_map(m, tmp / "unseen.yaml")
        installed_cache = tmp / "numba_installed"
        cold_cache = tmp / "numba_cold"
        installed_cache.mkdir()
        cold_cache.mkdir()
        env = child_env(installed_cache)
        synth = [mapkit_exe, "synth", "--map", str(map_yaml), "--n", str(N_SCANS), "--quiet"]
        steps: dict[str, Any] = {}

        # 1. the install: python -m mapkit.warmup into an empty cache
        steps["warmup_install"] = {"load_before": load_now()}
        wall, out = timed([py, "-m", "mapkit.warmup"], tmp, env)
        steps["warmup_install"].update(wall_s=wall, output=out.strip())
        print(f"install: python -m mapkit.warmup {wall:.1f} s", flush=True)

        # 2. the first command after the install, then the same twice more
        for k, name in enumerate(("synth_first", "synth_second", "synth_third")):
            steps[name] = {"load_before": load_now()}
            wall, out = timed([*synth, "-o", f"ds{k}"], tmp, env)
            meta = json.loads((tmp / f"ds{k}" / "meta.json").read_text())
            steps[name].update(wall_s=wall, raycast_rays_per_s=meta["timing"]["rays_per_s"])
            print(f"{name}: mapkit synth --n {N_SCANS} {wall:.2f} s end to end", flush=True)

        # 2b. the same with one thread: what a busy neighbour on this 2-core machine leaves it
        steps["synth_one_thread"] = {"load_before": load_now()}
        wall, out = timed([*synth, "-o", "ds_one", "--threads", "1"], tmp, env)
        meta = json.loads((tmp / "ds_one" / "meta.json").read_text())
        steps["synth_one_thread"].update(wall_s=wall, raycast_rays_per_s=meta["timing"]["rays_per_s"])
        print(f"synth_one_thread: mapkit synth --n {N_SCANS} --threads 1 {wall:.2f} s end to end", flush=True)

        # 3. the naive baseline on the same 18 M rays
        steps["naive"] = {"load_before": load_now()}
        wall, _ = timed([py, "-c", NAIVE_SCRIPT, str(map_yaml), "ds0/poses.npy", "naive.npy"], tmp, env)
        naive = np.load(tmp / "naive.npy")
        ours = np.load(tmp / "ds0" / "ranges.npy")
        both = np.isfinite(naive) & np.isfinite(ours)
        diff = np.abs(naive[both].astype(np.float64) - ours[both])
        steps["naive"].update(
            wall_s=wall,
            rays=int(naive.size),
            median_abs_diff_to_mapkit_m=float(np.median(diff)),
            share_both_finite=float(both.mean()),
        )
        del naive, ours
        print(f"naive: naive_raycast of {N_SCANS * 360 / 1e6:.0f} M rays {wall:.1f} s end to end", flush=True)

        # 4. cold: no numba cache at all
        steps["synth_cold"] = {"load_before": load_now()}
        wall, _ = timed([*synth, "-o", "ds_cold"], tmp, child_env(cold_cache))
        steps["synth_cold"]["wall_s"] = wall
        print(f"cold: mapkit synth --n {N_SCANS} with an empty numba cache {wall:.1f} s", flush=True)

        # 5. mapkit train right after mapkit synth
        steps["train_after_synth"] = {"load_before_synth": load_now()}
        synth_s, _ = timed([mapkit_exe, "synth", "--map", str(map_yaml), "--n", str(TRAIN_SCANS),
                            "--quiet", "-o", "small"], tmp, env)  # fmt: skip
        la = loadavg()
        wall, out = timed([py, "-c", TRAIN_SCRIPT, "train", "small", "-o", "m.pt", "--epochs", "1",
                           "--quiet"], tmp, env)  # fmt: skip
        after = load_now()
        printed = re.search(r"(\d+) threads", out)
        torch_threads = re.search(r"torch\.get_num_threads\(\) (\d+)", out)
        steps["train_after_synth"].update(
            synth_wall_s=synth_s,
            loadavg_at_train_start=la,
            load_after_train=after,
            train_wall_s=wall,
            threads_printed=int(printed.group(1)) if printed else None,
            torch_get_num_threads=int(torch_threads.group(1)) if torch_threads else None,
            printed_lines=[ln for ln in out.splitlines() if "threads" in ln],
        )
        print(
            f"train right after synth (1-min load {la[0]:.2f}): prints "
            f"{steps['train_after_synth']['threads_printed']} threads, torch.get_num_threads() "
            f"{steps['train_after_synth']['torch_get_num_threads']}",
            flush=True,
        )

    first = steps["synth_first"]["wall_s"]
    later = [steps["synth_second"]["wall_s"], steps["synth_third"]["wall_s"]]
    ratio = steps["naive"]["wall_s"] / first
    ratio_one = steps["naive"]["wall_s"] / steps["synth_one_thread"]["wall_s"]
    cores = available_cores()
    idle = all(
        steps["train_after_synth"][k]["other_load_cores"] < 0.5
        for k in ("load_before_synth", "load_after_train")
    )
    doc: dict[str, Any] = {
        "tool": f"mapkit {__version__}",
        "workload": {
            "map": f"generate_apartment(5, seed={MAP_SEED}) + 3 diagonal walls (2 px) + 8 chairs of "
            "4 legs (1x1 or 2x2 px), 240 x 320 px at 0.05 m (12 x 16 m)",
            "command": f"mapkit synth --map unseen.yaml --n {N_SCANS} --quiet -o DIR (default options)",
            "rays": N_SCANS * 360,
            "install": "python -m mapkit.warmup into an empty NUMBA_CACHE_DIR, then the commands with it",
            "cold": "NUMBA_CACHE_DIR an empty directory (numba compiles in the command)",
            "children_env_without": list(THREAD_ENV),
        },
        "machine": {
            "cpu": platform.machine(),
            "cores_available": cores,
            "loadavg_1_5_15_at_end": loadavg(),
        },
        "steps": steps,
        "results": {
            "synth_first_after_install_s": first,
            "synth_later_runs_s": later,
            "first_over_later_median": first / float(np.median(later)),
            "synth_cold_s": steps["synth_cold"]["wall_s"],
            "cold_over_first": steps["synth_cold"]["wall_s"] / first,
            "naive_s": steps["naive"]["wall_s"],
            "ratio_naive_over_first": ratio,
            "synth_one_thread_s": steps["synth_one_thread"]["wall_s"],
            "ratio_naive_over_one_thread": ratio_one,
            "train_threads_printed": steps["train_after_synth"]["threads_printed"],
            "train_torch_get_num_threads": steps["train_after_synth"]["torch_get_num_threads"],
        },
        "targets": {
            "ratio_naive_over_first": f">= {TARGET_RATIO_TO_NAIVE:g}",
            "ratio_naive_over_one_thread": f">= {TARGET_RATIO_TO_NAIVE:g} (the naive raycast is one thread)",
            "first_as_fast_as_later": "first_over_later_median ~ 1",
            "train_threads": f"{cores} (every core of an otherwise idle machine)",
        },
        "met": {
            "ratio_naive_over_first": ratio >= TARGET_RATIO_TO_NAIVE,
            "ratio_naive_over_one_thread": ratio_one >= TARGET_RATIO_TO_NAIVE,
            # judged only when the machine was idle: with another process keeping a core
            # busy, fewer threads is the right choice (see mapkit.threads)
            "train_threads": (steps["train_after_synth"]["torch_get_num_threads"] == cores if idle else None),
        },
        "idle_around_train": idle,
        "note": "re-measure when other_load_cores is near 0 before every step; a busy neighbour "
        "makes every command choose fewer threads",
        "bench_wall_s": time.perf_counter() - t_start,
    }
    print(
        f"first synth after install {first:.2f} s (later {', '.join(f'{x:.2f}' for x in later)} s), "
        f"cold {doc['results']['synth_cold_s']:.1f} s; naive {doc['results']['naive_s']:.1f} s: "
        f"{ratio:.1f}x (target >= {TARGET_RATIO_TO_NAIVE:g}x); other processes kept "
        f"{steps['synth_first']['load_before']['other_load_cores']:.2f} cores busy before the first synth"
    )
    out_path = HERE / "results" / "coldstart.json"
    out_path.parent.mkdir(exist_ok=True)
    atomic_write_text(out_path, json.dumps(doc, indent=2, allow_nan=False) + "\n")
    print(f"wrote {out_path}")
    if not math.isfinite(ratio):
        sys.exit("bench_coldstart: no ratio")


if __name__ == "__main__":
    main()
