"""Many recordings on a cluster (issue 20, part 3): Dask against Ray, one worker against two.

Eight simulated recordings of the bundled apartment (``mapkit simulate``: 60 s at 2 Hz, RPLIDAR A1,
seeds 0-7), each localized as ``mapkit localize`` does (calibration included, one thread a
recording), in this one run:

* on this machine one after another (the default, no cluster);
* on a local Dask cluster (:func:`mapkit.localize.fleet.localize_recordings`, ``local:1`` and
  ``local:2``: the cluster's start-up counted);
* the same tasks (:func:`mapkit.localize.fleet._one`) as Ray remote functions, ``ray.init`` with
  1 and 2 CPUs (start-up counted; skipped with the reason when Ray is not installed: it is not a
  mapkit dependency);
* the start-up of each engine alone (a cluster with no task), and whether every ``poses.csv`` is
  the same as on this machine.

Writes benchmarks/results/fleet.json.
"""

from __future__ import annotations

import json
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
N_RECORDINGS = 8
DURATION_S, RATE_HZ = 60.0, 2.0


def _recordings(tmp: Path) -> tuple[list[Path], Path]:
    from mapkit.occupancy.occmap import load_map
    from mapkit.recordings.simulate import SimulateOptions, simulate
    from mapkit.scans.scanner import scanner_preset

    map_yaml = ROOT / "maps" / "apartment.yaml"
    m = load_map(map_yaml)
    bags = []
    for seed in range(N_RECORDINGS):
        out = tmp / f"run{seed}.mcap"
        simulate(
            m,
            scanner_preset("rplidar-a1"),
            out,
            SimulateOptions(duration_s=DURATION_S, rate_hz=RATE_HZ, seed=seed),
        )
        bags.append(out)
    return bags, map_yaml


def _poses(out: Path) -> dict[str, bytes]:
    return {p.parent.name: p.read_bytes() for p in sorted(out.glob("*/poses.csv"))}


def _ray(bags: list[Path], map_yaml: Path, cpus: int, opts: Any) -> tuple[float, float, dict[str, bytes]]:
    import ray

    from mapkit.localize.fleet import _one

    t0 = time.perf_counter()
    ray.init(num_cpus=cpus, include_dashboard=False, log_to_driver=False, configure_logging=False)
    started = time.perf_counter() - t0
    try:
        task = ray.remote(num_cpus=1)(_one)
        results = ray.get([task.remote(str(b), str(map_yaml), opts) for b in bags])
    finally:
        ray.shutdown()
    return time.perf_counter() - t0, started, {name: files["poses.csv"] for name, files, _s in results}


def main() -> None:
    from dataclasses import replace

    from mapkit import __version__
    from mapkit.fileio import atomic_write_text
    from mapkit.localize.fleet import connect, localize_recordings
    from mapkit.localize.run import LocalizeOptions

    opts = replace(LocalizeOptions(), threads=1)
    result: dict[str, Any] = {
        "tool": f"mapkit {__version__}",
        "recordings": N_RECORDINGS,
        "each": {"seconds": DURATION_S, "rate_hz": RATE_HZ, "scans": int(DURATION_S * RATE_HZ)},
        "target": "2 workers >= 1.7x 1 worker, the same poses.csv as one machine",
        "runs": {},
    }
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        bags, map_yaml = _recordings(tmp)
        t0 = time.perf_counter()
        localize_recordings(bags, map_yaml, tmp / "here", options=opts)
        result["runs"]["this machine"] = {"seconds": time.perf_counter() - t0}
        ref = _poses(tmp / "here")
        for n in (1, 2):
            t0 = time.perf_counter()
            client = connect(f"local:{n}")
            started = time.perf_counter() - t0
            client.close()
            client.cluster.close()
            t0 = time.perf_counter()
            localize_recordings(bags, map_yaml, tmp / f"dask{n}", options=opts, cluster=f"local:{n}")
            result["runs"][f"dask local:{n}"] = {
                "seconds": time.perf_counter() - t0, "engine_startup_s": started,
                "same_poses": _poses(tmp / f"dask{n}") == ref,
            }  # fmt: skip
        try:
            import ray  # noqa: F401

            for n in (1, 2):
                total, started, poses = _ray(bags, map_yaml, n, opts)
                result["runs"][f"ray {n} cpus"] = {
                    "seconds": total, "engine_startup_s": started, "same_poses": poses == ref,
                }  # fmt: skip
        except ImportError:
            result["runs"]["ray"] = {"skipped": "ray is not installed (not a mapkit dependency)"}
    runs = result["runs"]
    result["dask_speedup_2_over_1"] = runs["dask local:1"]["seconds"] / runs["dask local:2"]["seconds"]
    if "ray 1 cpus" in runs:
        result["ray_speedup_2_over_1"] = runs["ray 1 cpus"]["seconds"] / runs["ray 2 cpus"]["seconds"]
    for k, v in runs.items():
        print(f"{k}: {json.dumps(v)}", flush=True)
    print(f"dask 2 over 1: {result['dask_speedup_2_over_1']:.2f}x", flush=True)
    out = HERE / "results" / "fleet.json"
    atomic_write_text(out, json.dumps(result, indent=2) + "\n")
    print(f"wrote {out}", file=sys.stderr)


if __name__ == "__main__":
    main()
