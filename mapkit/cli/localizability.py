"""``mapkit localizability``: where in a map one scan localizes, before the robot goes there."""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path
from typing import Any

from mapkit.cli.common import (
    Parser,
    add_effect_options,
    add_run_options,
    add_scanner_options,
    effects_from_args,
    given_or_recorded,
    help_formatter,
    non_negative_float,
    positive_float,
    positive_int,
    say,
    scanner_from_args,
)

__all__ = ["add_parser"]

EXAMPLES = """examples:
  mapkit localizability intel_clean.yaml --scanner-from intel.mcap -o out/intel_loc
  mapkit localizability map.yaml --step 0.5 --headings 16 -o out/fine           # more detail, longer
  mapkit localizability map.yaml --method net --model full.pt -o out/net        # the full-pose network
  mapkit localizability map.yaml --noise-sigma 0.02 --obstacles 0.5 -o out/busy # other sensor effects
  mapkit localizability intel_clean.yaml --scanner-from intel.mcap --errors report/errors.csv -o out/check
  mapkit localizability map.yaml --poses route.tum --repeats 8 -o out/route      # along a route to drive
"""

PNG = "localizability.png"
JSON = "localizability.json"
AGAINST_PNG = "against_recording.png"


def _read_errors(path: Path) -> tuple[Any, Any, Any]:
    """evaluate's errors.csv -> ``(N, 3)`` ground-truth poses, ``(N,)`` position and heading
    errors (NaN: not localized), for the rows with a ground truth."""
    import numpy as np

    from mapkit.errors import UsageError
    from mapkit.evaluate.report import read_errors_csv

    t = read_errors_csv(path)
    keep = np.isfinite(t.gt_poses).all(axis=1)
    if not keep.any():
        raise UsageError(f"--errors {path}: no scan with a ground-truth pose")
    return t.gt_poses[keep], t.error_m[keep], t.heading_error_deg[keep]


def _comparison_line(a: dict[str, Any]) -> str:
    """One line of compare_with_errors' figures."""

    def f(v: Any, fmt: str = ".2f") -> str:
        return "n/a" if v is None else format(v, fmt)

    if a.get("note"):
        return f"{a['note']} ({a.get('cells', 0)} regions)"
    share = a.get("real_misses_where_predicted_bad")
    where = a.get("scans_where_predicted_bad")
    return (
        f"{a['cells']} regions of {a['region_m']:g} m, {a['scans']} scans: share wrong r = "
        f"{f(a['wrong_pearson'])} (exact prediction: {f(a['wrong_pearson_if_prediction_exact'])}), "
        f"log error r = {f(a['error_pearson_log'])}; per scan AUC {f(a['scan_auc'])}; "
        f"{a['real_misses']} real misses, {f(None if share is None else 100 * share, '.0f')} % of them "
        f"where predicted bad ({f(None if where is None else 100 * where, '.0f')} % of the scans)"
    )


def _cmd(args: argparse.Namespace) -> int:
    from functools import partial

    import numpy as np
    from tqdm import tqdm

    from mapkit.errors import UsageError
    from mapkit.fileio import atomic_directory, check_writable
    from mapkit.formats import json_safe
    from mapkit.localize.calibrate import CalibrationOptions
    from mapkit.localize.index import find_index, index_key
    from mapkit.localize.localizability import (
        LocalizabilityOptions,
        against_recording_png,
        compare_with_errors,
        localizability,
        localizability_at,
        localizability_png,
        worst_regions,
        wrong_scans,
    )
    from mapkit.localize.refine import Surface
    from mapkit.localize.run import check_proposer_model
    from mapkit.localize.setup import prepare_localizer
    from mapkit.occupancy.occmap import load_map
    from mapkit.progress import bar_to
    from mapkit.scans.effects import SensorEffects, deployment_effects
    from mapkit.threads import choose_threads

    if args.method not in ("correlative", "net", "hybrid"):
        raise UsageError(f"--method must be correlative, net or hybrid, got {args.method!r}")
    if args.method != "correlative":
        if args.model is None:
            raise UsageError(f"--method {args.method} needs --model (a full-pose model from mapkit train)")
        check_proposer_model(args.model, args.method)
    elif args.model is not None:
        raise UsageError("--model is for --method net or hybrid; correlative needs only the map")
    map_path = given_or_recorded(args.map, ("clean_map",), "map", "mapkit localizability MAP.yaml -o out/")
    out: Path = args.output
    check_writable(out, force=args.force)
    if args.poses is not None and args.errors is not None:
        raise UsageError("--errors predicts at the recording's own poses already; give --poses or --errors")
    recording = _read_errors(args.errors) if args.errors is not None else None
    route = None
    if args.poses is not None:
        from mapkit.formats import read_tum

        route = read_tum(args.poses)[1]
    scanner = scanner_from_args(args)
    effects = effects_from_args(args, scanner)
    if args.sensor_profile is not None and args.no_effects:
        raise UsageError("--no-effects and --sensor-profile contradict each other; give one")
    if args.sensor_profile is not None:
        pass  # the fitted effects, for the scans and the calibration alike
    elif effects.is_noop() and not args.no_effects:
        effects = deployment_effects()  # what real scans bring, as the calibration assumes
    elif args.no_effects:
        effects = SensorEffects()
    opts = LocalizabilityOptions(step_m=args.step, headings=args.headings, clearance_m=args.clearance,
                                 effects=effects, seed=args.seed)  # fmt: skip
    m = load_map(map_path)
    if route is not None:  # a scan from inside a wall or off the map says nothing: refuse before the work
        rows, cols = m.world_to_cell(route[:, :2])
        inside = m.in_bounds(rows, cols)
        free = np.zeros(route.shape[0], bool)
        free[inside] = m.free_mask[rows[inside], cols[inside]]
        if not free.all():
            k = int(np.flatnonzero(~free)[0])
            raise UsageError(
                f"--poses {args.poses}: {int((~free).sum())} of its {route.shape[0]} poses are not in the map's "
                f"free space (the first: pose {k + 1}, at x {route[k, 0]:.2f} m, y {route[k, 1]:.2f} m)"
            )
    workers = choose_threads(args.threads)
    cal_opts = CalibrationOptions(n_scans=args.calibration_scans, seed=args.seed)
    if args.sensor_profile is not None:  # the calibration scans get the fitted effects too
        cal_opts = dataclasses.replace(cal_opts, effects=effects)
    say(f"map     {map_path}: {m.grid.shape[1]} x {m.grid.shape[0]} cells of {m.resolution_m:g} m")
    say(f"scanner {scanner.name}: {scanner.beam_count} beams, {scanner.range_max_m:g} m")
    surface: Surface = "centre" if args.surface == "centre" else "boundary"
    key = partial(
        index_key, m, scanner, method=args.method, surface=surface, calibration_scans=args.calibration_scans,
        seed=args.seed, sensor_profile=args.sensor_profile, model=args.model,
    )  # fmt: skip
    index = find_index(m, args.index, key, say)
    with tqdm(
        total=args.calibration_scans, unit="scan", desc="calibrate", disable=args.quiet or index is not None,
        leave=False,
    ) as bar:  # fmt: skip
        loc, cal = prepare_localizer(
            m, scanner, surface=surface, calibration_options=cal_opts,
            workers=workers, progress=bar_to(bar), method=args.method,
            model=args.model, index=index,
        )  # fmt: skip
    say(f"calib   {100 * cal.coverage:.1f} % confident at {100 * cal.precision:.1f} % on {cal.n_scans} scans")
    with tqdm(unit="scan", desc="localize", disable=args.quiet, leave=False) as bar:
        if route is None:
            res = localizability(loc, opts, workers=workers, progress=bar_to(bar))
        else:
            res = localizability_at(loc, route, repeats=args.repeats, effects=effects, seed=args.seed,
                                    region_m=args.step, workers=workers, progress=bar_to(bar))  # fmt: skip
    regions = worst_regions(res)
    doc: dict[str, Any] = {
        "map": str(map_path),
        "scanner": scanner.name,
        "options": {"step_m": opts.step_m, "headings": opts.headings, "clearance_m": opts.clearance_m,
                    "effects": opts.effects.as_dict(), "seed": opts.seed, "method": args.method,
                    "model": None if args.model is None else str(args.model),
                    "poses": None if args.poses is None else str(args.poses), "repeats": args.repeats},
        "summary": res.summary(),
        "worst_regions": [r.as_dict() for r in regions],
        "positions": [
            {"x_m": float(x), "y_m": float(y), **{k: float(v[i]) for k, v in res.figures.items()}}
            for i, (x, y) in enumerate(res.positions_xy_m.tolist())
        ],
    }  # fmt: skip
    extra: dict[str, bytes] = {}
    if recording is not None:
        gt, err, head = recording
        real_wrong = wrong_scans(err, head)
        against: dict[str, Any] = {"errors_csv": str(args.errors), **compare_with_errors(
            res, gt[:, :2], err, heading_error_deg=head)}  # fmt: skip
        # the same prediction at the recording's own poses and headings
        with tqdm(unit="scan", desc="at the recording's poses", disable=args.quiet, leave=False) as bar:
            at = localizability_at(loc, gt, repeats=args.repeats, effects=effects, seed=args.seed,
                                   region_m=args.step, workers=workers, progress=bar_to(bar))  # fmt: skip
        against["at_recording_poses"] = compare_with_errors(
            at, gt[:, :2], err, heading_error_deg=head, region_m=args.step
        )
        doc["against_recording"] = against
        extra[AGAINST_PNG] = against_recording_png(
            res, at, gt[:, :2], real_wrong, m, region_m=args.step,
            title=f"{Path(map_path).name}: prediction ({args.method}) and {args.errors}",
        )  # fmt: skip
    png = localizability_png(res, m, title=f"{Path(map_path).name}, {scanner.name}")
    with atomic_directory(out, force=args.force) as tmp:
        (tmp / PNG).write_bytes(png)
        (tmp / JSON).write_text(json.dumps(json_safe(doc), indent=1) + "\n")
        for name, data in extra.items():
            (tmp / name).write_bytes(data)
    s = res.summary()
    per = f"poses x {s['repeats']} scans" if route is not None else f"positions x {s['headings']} headings"
    say(
        f"{s['positions']} {per}: {100 * s['wrong']:.1f} % wrong, "
        f"{100 * s['ambiguous']:.1f} % ambiguous, {100 * s['confident_wrong']:.2f} % confident and wrong"
    )
    for r in regions:
        say(f"  {r.describe()}")
    if "against_recording" in doc:
        a = doc["against_recording"]
        say(f"against {args.errors}:")
        say(f"  lattice: {_comparison_line(a)}")
        say(f"  at the recording's poses: {_comparison_line(a['at_recording_poses'])}")
    say(f"wrote   {', '.join(str(out / n) for n in (PNG, JSON, *extra))}")
    return 0


def add_parser(sub: argparse._SubParsersAction[Parser]) -> None:
    p = sub.add_parser(
        "localizability",
        help="where in a map one scan localizes: expected error, wrong, ambiguous and confident-wrong shares",
        description="Synthesize scans on a lattice of positions over the map's free space (every position at "
        "--headings headings, the chosen scanner, sensor effects), localize each with a method of the "
        "shared stages (calibrated as mapkit localize calibrates it) and map, per position, the median "
        "position error, the share of wrong answers (not within 0.25 m and 5 deg), the share flagged "
        "ambiguous and the share flagged confident that are wrong. Writes OUT/localizability.png (a panel "
        "per figure over the map) and OUT/localizability.json (summary, the worst regions, every position); "
        "prints the worst regions. --errors compares with a real recording's errors (evaluate's errors.csv).",
        epilog=EXAMPLES,
        formatter_class=help_formatter(),
    )
    p.add_argument("map", nargs="?", type=Path, help="map YAML (default: the cleaned map in mapkit.yaml)")
    p.add_argument("-o", "--output", type=Path, default=Path("localizability"), help="output directory")
    p.add_argument("--force", action="store_true", help="replace an existing output directory")
    add_run_options(p, "worker processes")
    add_scanner_options(p)
    g = p.add_argument_group("lattice")
    g.add_argument("--step", type=positive_float, default=1.0, metavar="M", help="lattice step (default 1 m)")
    g.add_argument("--headings", type=positive_int, default=8, metavar="N", help="headings per position (8)")
    g.add_argument(
        "--clearance", type=non_negative_float, default=0.3, metavar="M", help="from walls (0.3 m)"
    )
    g.add_argument("--poses", type=Path, metavar="TUM",
                   help="predict at these base poses instead (a route to drive: TUM trajectory, map frame); "
                   "--step is then the size of the regions")  # fmt: skip
    g.add_argument("--repeats", type=positive_int, default=4, metavar="N",
                   help="scans per pose for --poses and at the poses of --errors (4)")  # fmt: skip
    g = p.add_argument_group("sensor effects (default: the calibration's, 2 cm noise, 2 % dropouts, people)")
    add_effect_options(g, "fraction of scans with unmapped people or a box")
    g.add_argument("--no-effects", action="store_true", help="noise-free scans")
    g = p.add_argument_group("method")
    g.add_argument("--method", default="correlative", help="correlative (default), net or hybrid")
    g.add_argument("--model", type=Path, help="full-pose model for --method net and hybrid")
    g.add_argument("--surface", choices=["centre", "boundary"], default="boundary",
                   help="refinement surface: boundary (scans raycast by mapkit, the default here) or centre")  # fmt: skip
    g.add_argument("--calibration-scans", type=positive_int, default=400, metavar="N", help="(default 400)")
    g.add_argument(
        "--index", default="auto", metavar="auto|none|FILE",
        help="start from a map index (mapkit index) built for this map, scanner and calibration (default auto: "
        "MAP.mapkit-index.npz beside the map when it matches)",
    )  # fmt: skip
    g.add_argument(
        "--errors", type=Path, metavar="CSV",
        help="evaluate's errors.csv of a real recording to compare with (also predicts at its poses; "
        "writes OUT/against_recording.png)",
    )  # fmt: skip
    p.set_defaults(func=_cmd)
