"""Robustness to unmapped obstacles (issue 11, section 3): every method on the same drives.

Writes benchmarks/results/robustness.json and docs/img/robustness/success_vs_people.png
(see docs/robustness.md):

* the **bundled apartment** (``maps/apartment.yaml``, the 360-beam ``paper`` scanner), one
  ``mapkit simulate`` drive (the same route for every condition: the route's seed does not
  depend on the obstacles), 1 cm range noise;
* **conditions**: 0, 2, 5 and 10 static unmapped people; *boxes added* (4 boxes in the world
  that the map does not have: ``SimulateOptions(boxes=4)``, localized in the original map);
  *boxes removed* (the drive of the 0-people condition, scan for scan, localized in a copy of
  the map with 4 boxes of 0.4-0.8 m drawn into free space near the route: furniture the map
  has and the world no longer has);
* **methods**: ``correlative`` (the map alone), ``net`` and ``hybrid`` (a full-pose model:
  ``--model PATH``, else trained here on a uniform-heading dataset of the apartment for
  ``--train-min`` minutes). For *boxes removed* the model stays the one trained on the
  original map (a model for the furnished map would need its own training);
* each (method, condition) through ``evaluate_recording`` (the library call of ``evaluate``),
  one thread; the confident rule calibrated once per (method, map) on 200 synthetic scans
  (``prepare_localizer``) and loaded by every evaluation of that pair.

``python benchmarks/bench_robustness.py [--model M.pt] [--scans N] [--train-min T] [--quick]``:
``--quick`` (40 scans, a 0.5-minute model unless ``--model``, two conditions) writes to a
temporary folder instead, for development; ``--replot`` only redraws the figure from the JSON.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from mapkit import __version__
from mapkit.fileio import atomic_write_bytes, atomic_write_text

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
RESULT = HERE / "results" / "robustness.json"
FIGURE = ROOT / "docs" / "img" / "robustness" / "success_vs_people.png"

METHODS = ("correlative", "net", "hybrid")
PEOPLE = (0, 2, 5, 10)
BOXES_ADDED = 4  # boxes in the world, not in the map
BOXES_REMOVED = 4  # boxes in the map, not in the world
BOX_SIDE_M = (0.4, 0.8)
DRIVE_SEED = 0
NOISE_SIGMA_M = 0.01  # range noise of every drive
CALIBRATION_SCANS = 200
THREADS = 1
SCANS_DEFAULT = 600  # 60 s at 10 Hz
TRAIN_MIN_DEFAULT = 10.0
SYNTH_N = 50_000
QUICK_CONDITIONS = ("people_2", "boxes_removed")


@dataclass(frozen=True)
class Condition:
    name: str
    people: int  # static unmapped people in the world
    boxes: int  # static unmapped boxes in the world
    furnished_map: bool  # localized in the map with boxes the world does not have

    @property
    def drive_key(self) -> tuple[int, int]:
        return (self.people, self.boxes)


CONDITIONS = (
    *(Condition(f"people_{p}", p, 0, False) for p in PEOPLE),
    Condition("boxes_added", 0, BOXES_ADDED, False),
    Condition("boxes_removed", 0, 0, True),
)


def _load() -> dict[str, float]:
    from mapkit.threads import other_load

    return {"load_1min": os.getloadavg()[0], "other_busy_cores": other_load()}


# ============================================================ inputs


def _furnish(
    m: Any, route_xy: NDArray[np.float64], n_boxes: int, seed: int
) -> tuple[Any, list[dict[str, Any]]]:
    """A copy of ``m`` with ``n_boxes`` axis-aligned occupied rectangles (sides in
    :data:`BOX_SIDE_M`) in free space: clear of walls by 0.1 m, of the route by the robot's
    0.35 m, and within 3 m of it (so the drive sees them). Returns the map and the boxes."""
    from mapkit.scans.sampling import clearance_ok

    rng = np.random.default_rng(seed)
    grid = np.array(m.grid, copy=True)
    free_r, free_c = np.nonzero(m.free_mask)
    placed: list[dict[str, Any]] = []
    taken: list[tuple[NDArray[np.float64], float]] = []
    for _ in range(5000):
        if len(placed) == n_boxes:
            break
        half = 0.5 * rng.uniform(*BOX_SIDE_M, size=2)
        bound_m = float(np.hypot(*half))
        k = int(rng.integers(free_r.size))
        xy = m.cell_centers_world(free_r[k], free_c[k])
        if not clearance_ok(m, xy[None], bound_m + 0.1)[0]:
            continue
        near_m = float(np.min(np.hypot(*(route_xy - xy).T)))
        if not bound_m + 0.35 < near_m <= 3.0 or any(
            np.hypot(*(xy - c)) < bound_m + b + 0.3 for c, b in taken
        ):
            continue
        r0, c0 = m.world_to_cell(xy - half)
        r1, c1 = m.world_to_cell(xy + half)
        rows = np.arange(min(r0, r1), max(r0, r1) + 1)
        cols = np.arange(min(c0, c1), max(c0, c1) + 1)
        rr, cc = np.meshgrid(rows, cols, indexing="ij")
        centre = m.cell_centers_world(rr, cc)
        inside = np.all(np.abs(centre - xy) <= half, axis=-1)
        grid[rr[inside], cc[inside]] = 100
        taken.append((xy, bound_m))
        placed.append(
            {
                "x_m": float(xy[0]),
                "y_m": float(xy[1]),
                "size_m": [float(2 * half[0]), float(2 * half[1])],
                "route_distance_m": near_m,
            }
        )
    return m.with_grid(grid), placed


def _drives(
    m: Any, scanner: Any, tmp: Path, conditions: list[Condition], n_scans: int
) -> dict[tuple[int, int], Any]:
    from mapkit.recordings.simulate import SimulateOptions, simulate
    from mapkit.scans.effects import SensorEffects

    out: dict[tuple[int, int], Any] = {}
    for c in conditions:
        if c.drive_key in out:
            continue
        opts = SimulateOptions(
            n_scans=n_scans,
            people=c.people,
            boxes=c.boxes,
            seed=DRIVE_SEED,
            effects=SensorEffects(noise_sigma_m=NOISE_SIGMA_M),
        )
        bag = tmp / f"drive_p{c.people}_b{c.boxes}.mcap"
        out[c.drive_key] = simulate(m, scanner, bag, opts, threads=THREADS)
    return out


def _train_model(m: Any, scanner: Any, tmp: Path, minutes: float, n: int) -> tuple[Path, dict[str, Any]]:
    from mapkit.scans.effects import training_effects
    from mapkit.scans.synth import SynthOptions, synthesize
    from mapkit.train.loop import TrainConfig, train

    t0 = time.perf_counter()
    ds = tmp / "apartment_uniform_ds"
    synthesize(m, scanner, ds, SynthOptions(n=n, heading="uniform", seed=0), threads=THREADS)
    synth_s = time.perf_counter() - t0
    augment = training_effects()  # the full-pose model's default
    cfg = TrainConfig.preset_config(
        "fast", time_budget_min=minutes, threads=THREADS, fresh_poses=True, augment=augment
    )
    out = tmp / "apartment_full_pose.pt"
    r = train(ds, out, cfg, progress=False)
    return out, {
        "trained_here": True,
        "dataset_scans": n,
        "dataset_heading": "uniform",
        "synth_s": synth_s,
        "preset": "fast",
        "time_budget_min": minutes,
        "fresh_poses": True,
        "augment": augment.as_dict(),
        "epochs": r.epochs,
        "stopped": r.stopped,
        "train_s": r.seconds,
        "samples_per_s": r.samples_per_s,
        "best_val": r.best_val_m,
        "final": r.final,
    }


def _calibrate(method: str, m: Any, scanner: Any, model: Path | None, out: Path) -> dict[str, Any]:
    from mapkit.localize.calibrate import CalibrationOptions
    from mapkit.localize.setup import prepare_localizer

    t0 = time.perf_counter()
    _, cal = prepare_localizer(
        m,
        scanner,
        surface="boundary",
        workers=THREADS,
        method=method,
        model=model,
        calibration_options=CalibrationOptions(n_scans=CALIBRATION_SCANS, seed=0),
    )
    cal.save(out)
    return {
        "scans": cal.n_scans,
        "correct": cal.correct,
        "coverage": cal.coverage,
        "precision": cal.precision,
        "reached": cal.reached,
        "confident_score": cal.rule.confident_score,
        "confident_gap": cal.rule.confident_gap,
        "confident_lead_z": cal.rule.confident_lead_z,
        "calibrate_s": time.perf_counter() - t0,
    }


# ============================================================ one evaluation


def _figures(s: dict[str, Any]) -> dict[str, Any]:
    """The benchmark's figures out of an evaluation's summary.json."""
    conf = s.get("confidence", {})
    lat = s.get("latency", {})
    pos = s.get("position_error_m", {})
    yaw = s.get("heading_error_deg", {})
    return {
        "scans": s["scans"]["evaluated"],
        "not_localized": s["scans"]["not_localized"],
        "success_0.25m_5deg": s["success_rate"]["within_0.25_m_and_5_deg"],
        "success_0.25m": s["success_rate"]["within_0.25_m"],
        "position_median_m": pos.get("median"),
        "position_p90_m": pos.get("p90"),
        "heading_median_deg": yaw.get("median"),
        "confident_coverage": conf.get("coverage"),
        "confident_precision": conf.get("precision"),
        "latency_median_ms": lat.get("median_ms"),
        "latency_p99_ms": lat.get("p99_ms"),
        "scans_per_s": lat.get("scans_per_s"),
    }


def _evaluate(
    bag: Path, method: str, model: Path | None, map_yaml: Path, cal: Path, out: Path, furnished: bool
) -> dict[str, Any]:
    from mapkit.evaluate.run import EvaluateOptions, evaluate_recording

    opts = EvaluateOptions(
        method=method,
        threads=THREADS,
        calibration=cal,
        calibration_scans=CALIBRATION_SCANS,
        # the furnished map is another grid in the same frame: the model (trained on the
        # original map) is used knowingly, and the ground truth is in the map's frame
        check_map=not furnished,
        gt_in="map" if furnished else "auto",
    )
    t0 = time.perf_counter()
    evaluate_recording(
        bag,
        model if method != "correlative" else None,
        out,
        map_path=map_yaml,
        options=opts,
        progress=False,
        force=True,
    )
    wall = time.perf_counter() - t0
    summary = json.loads((out / "summary.json").read_text())
    return {**_figures(summary), "evaluate_wall_s": wall}


def _line(method: str, condition: str, fig: dict[str, Any]) -> str:
    pct = {
        k: 100 * (fig[k] if fig[k] is not None else math.nan)
        for k in ("success_0.25m_5deg", "confident_coverage", "confident_precision")
    }
    median_cm = 100 * (fig["position_median_m"] if fig["position_median_m"] is not None else math.nan)
    return (
        f"{method:12s} {condition:14s} success {pct['success_0.25m_5deg']:5.1f} %  "
        f"median {median_cm:6.2f} cm  "
        f"confident {pct['confident_coverage']:5.1f} % at {pct['confident_precision']:5.1f} %  "
        f"latency {fig['latency_median_ms']:6.1f} ms  ({fig['evaluate_wall_s']:.0f} s)"
    )


# ============================================================ the figure


def _mm(error_m: float | None) -> float:
    """Metres -> millimetres for the error axis (no value: NaN)."""
    return math.nan if error_m is None else 1000 * error_m


def _plot(results: dict[str, dict[str, dict[str, Any]]], title: str) -> bytes:
    """Success and confident coverage vs people, position error vs people, and the moved
    furniture; methods side by side (slightly apart where their figures coincide)."""
    import io

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    colours = {"correlative": "tab:blue", "net": "tab:orange", "hybrid": "tab:green"}
    fig, axes = plt.subplots(2, 2, figsize=(12, 8))
    (a_succ, a_conf), (a_err, a_furn) = axes
    furniture = [
        ("people_0", "as mapped"),
        ("boxes_added", f"+{BOXES_ADDED} boxes\n(world only)"),
        ("boxes_removed", f"-{BOXES_REMOVED} boxes\n(map only)"),
    ]
    width = 0.8 / len(METHODS)
    errors: list[float] = []
    for j, method in enumerate(METHODS):
        per = results.get(method, {})
        c = colours[method]
        people = [p for p in PEOPLE if f"people_{p}" in per]
        x = [p + (j - 1) * 0.15 for p in people]
        rows = [per[f"people_{p}"] for p in people]
        if rows:
            a_succ.plot(x, [100 * r["success_0.25m_5deg"] for r in rows], "o-", color=c, label=method)
            a_conf.plot(x, [100 * (r["confident_coverage"] or 0) for r in rows], "o-", color=c, label=method)
            med = [_mm(r["position_median_m"]) for r in rows]
            p90 = [_mm(r["position_p90_m"]) for r in rows]
            errors += med + p90
            a_err.plot(x, med, "o-", color=c, label=f"{method} median")
            a_err.plot(x, p90, "s--", color=c, alpha=0.6, label=f"{method} p90")
        xs = [i + (j - 1) * width for i, (k, _) in enumerate(furniture) if k in per]
        succ = [100 * per[k]["success_0.25m_5deg"] for k, _ in furniture if k in per]
        conf = [100 * (per[k]["confident_coverage"] or 0) for k, _ in furniture if k in per]
        a_furn.bar(xs, succ, width, color=c, alpha=0.35, edgecolor=c)
        a_furn.bar(xs, conf, width * 0.5, color=c, label=method)
    success = "success within 0.25 m and 5° (%)"
    a_succ.set(xlabel="unmapped people", ylabel=success, ylim=(0, 102), xticks=PEOPLE, title="success")
    a_conf.set(xlabel="unmapped people", ylabel="scans flagged confident (%)", ylim=(0, 102), xticks=PEOPLE,
               title="confident coverage (calibrated rule)")  # fmt: skip
    finite = [e for e in errors if math.isfinite(e) and e > 0]
    log = bool(finite) and max(finite) > 20 * min(finite)
    a_err.set(xlabel="unmapped people", ylabel="position error (mm)", xticks=PEOPLE,
              yscale="log" if log else "linear", title="position error (median, p90)")  # fmt: skip
    if not log:
        a_err.set_ylim(bottom=0)
    a_furn.set(ylabel="%: success (light), confident (dark)", ylim=(0, 102), xticks=range(len(furniture)),
               xticklabels=[t for _, t in furniture], title="moved furniture (no people)")  # fmt: skip
    for ax in axes.flat:
        ax.grid(alpha=0.3)
    a_succ.legend(loc="lower left", fontsize=8)
    a_conf.legend(loc="lower left", fontsize=8)
    a_err.legend(loc="lower right", fontsize=7, ncol=3)
    a_furn.legend(loc="lower right", fontsize=8)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    plt.close(fig)
    return buf.getvalue()


def _title(n_scans: int, model: dict[str, Any]) -> str:
    src = (
        f"a model trained here for {model['time_budget_min']:g} min"
        if model.get("trained_here")
        else f"model {Path(model['path']).name}"
    )
    return f"bundled apartment, {n_scans} scans per condition, {src}; one thread"


def replot(path: Path, out_png: Path) -> None:
    """Draw the figure again from a written robustness.json (no measuring)."""
    result = json.loads(path.read_text())
    atomic_write_bytes(
        out_png, _plot(result["methods"], _title(result["scans_per_condition"], result["model"]))
    )


# ============================================================ main


def _parse(argv: list[str]) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0] if __doc__ else None)
    p.add_argument("--model", type=Path, help="a full-pose model of the apartment (default: train one here)")
    p.add_argument("--scans", type=int, help=f"scans per drive (default {SCANS_DEFAULT}, quick 40)")
    p.add_argument(
        "--train-min", type=float, help=f"training budget in minutes (default {TRAIN_MIN_DEFAULT}, quick 0.5)"
    )
    p.add_argument("--quick", action="store_true", help="small and fast, written to a temporary folder")
    p.add_argument("--replot", action="store_true", help=f"only redraw {FIGURE.name} from {RESULT.name}")
    a = p.parse_args(argv)
    if a.scans is not None and a.scans < 10:
        p.error(f"--scans must be at least 10, got {a.scans}")
    if a.train_min is not None and not a.train_min > 0:
        p.error(f"--train-min must be > 0, got {a.train_min}")
    if a.model is not None and not a.model.is_file():
        p.error(f"--model {a.model}: no such file")
    return a


def main(argv: list[str]) -> int:
    from mapkit.evaluate.run import is_proposer
    from mapkit.occupancy.generate import bundled_map_path
    from mapkit.occupancy.occmap import load_map, save_map
    from mapkit.recordings.laserscans import read_scans
    from mapkit.scans.scanner import scanner_preset

    args = _parse(argv)
    if args.replot:
        if not RESULT.is_file():
            print(f"error: --replot: {RESULT} does not exist (run the benchmark first)", file=sys.stderr)
            return 2
        replot(RESULT, FIGURE)
        print(f"wrote {FIGURE}")
        return 0
    if args.model is not None and not is_proposer(args.model):
        print(
            f"error: --model {args.model}: not a full-pose model (train on a --heading uniform dataset)",
            file=sys.stderr,
        )
        return 2
    n_scans = args.scans or (40 if args.quick else SCANS_DEFAULT)
    train_min = args.train_min or (0.5 if args.quick else TRAIN_MIN_DEFAULT)
    conditions = [c for c in CONDITIONS if not args.quick or c.name in QUICK_CONDITIONS]
    t_all = time.perf_counter()
    map_yaml = bundled_map_path("apartment")
    m = load_map(map_yaml)
    result: dict[str, Any] = {
        "tool": f"mapkit {__version__}",
        "threads": THREADS,
        "load_before": _load(),
        "quick": args.quick,
        "map": str(map_yaml.relative_to(ROOT)) if map_yaml.is_relative_to(ROOT) else str(map_yaml),
        "scanner": "paper (360 beams)",
        "scans_per_condition": n_scans,
        "drive_seed": DRIVE_SEED,
        "drive_noise_sigma_m": NOISE_SIGMA_M,
        "calibration_scans": CALIBRATION_SCANS,
        "success": "within 0.25 m and 5 deg; a scan given no pose counts as a miss",
    }
    keep = Path(tempfile.gettempdir()) / "mapkit_robustness_quick" if args.quick else None
    with tempfile.TemporaryDirectory() as tmp_s:
        tmp = Path(tmp_s)
        scanner = scanner_preset("paper")
        t0 = time.perf_counter()
        drives = _drives(m, scanner, tmp, conditions, n_scans)
        first = next(iter(drives.values()))
        result["drives"] = {
            f"people_{p}_boxes_{b}": {
                "scans": d.n,
                "length_m": d.length_m,
                "duration_s": d.duration_s,
                "obstacles_placed": d.obstacles_placed,
                "obstacles_unplaced": d.obstacles_unplaced,
            }
            for (p, b), d in drives.items()
        }
        result["simulate_s"] = time.perf_counter() - t0
        route_xy = first.trajectory.T_map_base[:, :2]
        furnished, boxes = _furnish(m, route_xy, BOXES_REMOVED, seed=1)
        furnished_yaml, _ = save_map(furnished, tmp / "apartment_furnished.yaml")
        result["furnished_map"] = {
            "boxes": boxes,
            "note": "localized with the model trained on the original map",
        }
        # the scanner as the recordings state it (what the calibration must match)
        rec_scanner = read_scans(first.path).scanner
        if args.model is not None:
            model: Path = args.model
            result["model"] = {"trained_here": False, "path": str(model)}
        else:
            t0 = time.perf_counter()
            model, result["model"] = _train_model(
                m, scanner, tmp, train_min, 5_000 if args.quick else SYNTH_N
            )
            result["model"]["synth_and_train_s"] = time.perf_counter() - t0
        maps = {False: (m, Path(map_yaml)), True: (furnished, furnished_yaml)}
        result["calibration"] = {}
        figures: dict[str, dict[str, dict[str, Any]]] = {}
        for method in METHODS:
            mdl = None if method == "correlative" else model
            figures[method] = {}
            cals: dict[bool, Path] = {}
            for c in conditions:
                if c.furnished_map not in cals:
                    cal = tmp / f"cal_{method}_{'furnished' if c.furnished_map else 'original'}.json"
                    key = f"{method}/{'furnished' if c.furnished_map else 'original'}"
                    result["calibration"][key] = _calibrate(
                        method, maps[c.furnished_map][0], rec_scanner, mdl, cal
                    )
                    cals[c.furnished_map] = cal
                out = tmp / f"eval_{method}_{c.name}"
                fig = _evaluate(
                    drives[c.drive_key].path,
                    method,
                    mdl,
                    maps[c.furnished_map][1],
                    cals[c.furnished_map],
                    out,
                    c.furnished_map,
                )
                figures[method][c.name] = fig
                print(_line(method, c.name, fig), flush=True)
        result["methods"] = figures
        png = _plot(figures, _title(n_scans, result["model"]))
    result["bench_wall_s"] = time.perf_counter() - t_all
    out_json, out_png = (
        (keep / "robustness.json", keep / "success_vs_people.png") if keep else (RESULT, FIGURE)
    )
    atomic_write_bytes(out_png, png)
    result["figure"] = str(out_png.relative_to(ROOT)) if out_png.is_relative_to(ROOT) else str(out_png)
    atomic_write_text(out_json, json.dumps(result, indent=2, default=float) + "\n")
    print(f"wrote {out_json} and {out_png} in {result['bench_wall_s']:.0f} s")
    return 0


if __name__ == "__main__":
    # `make bench` runs this through benchmarks/run.py (runpy): its arguments are benchmark
    # names, and a SystemExit would end the benchmarks after this one, so exit only on failure
    own = Path(sys.argv[0]).name == Path(__file__).name
    rc = main(sys.argv[1:] if own else [])
    if rc:
        sys.exit(rc)
