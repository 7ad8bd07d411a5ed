"""`evaluate BAG`: localize a recording's scans (a trained model, or the map alone) and report
against ground truth."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

from mapkit.cli.common import (
    Parser,
    add_recordings_arguments,
    add_sensor_profile_option,
    given_or_recorded,
    help_formatter,
    non_negative_float,
    non_negative_int,
    positive_int,
    run,
    say,
)
from mapkit.errors import UsageError
from mapkit.recordings.window import add_window_options, window_from_args

EXAMPLES = """examples:
  evaluate run.mcap                                        # the model in mapkit.yaml, its map; report/ here
  evaluate intel.mcap --model intel.pt --map intel_clean.yaml -o report/intel
  evaluate intel.mcap --map intel_clean.yaml -o report/corr   # correlative: no model, heading unknown
  evaluate intel.mcap --map intel_clean.yaml --model full.pt --method net,correlative,hybrid -o report/all
  evaluate runs/ --map map_clean.yaml --cluster local:2 -o report/fleet   # every recording in runs/
  evaluate sim.mcap --map apt.yaml --calibration-scans 100 -o report/sim
  evaluate intel.mcap --map intel_clean.yaml --from 0.5 -o report/test    # the second half only
  evaluate intel.mcap --model intel.pt --until 120s -o report/first       # the first two minutes
  evaluate intel.mcap --map intel_clean.yaml --from 0.5 --limit 50 -o report/try
  evaluate intel.mcap --map intel_clean.yaml --calibration out/intel/calibration.json -o report/again
  evaluate robot_bag/ --scan-topic /scan_front --gt-topic /amcl_pose --max-dt 0.1 -o report/amcl
  evaluate run.bag --gt-topic /tf --gt-frame map -o report/tf --force

method: --method net (the network from mapkit train) when --model is given or when neither
--model nor --map is (the model recorded in mapkit.yaml, as before); --method correlative
(global correlative matching in the map, nothing trained) when --map is given without --model.

scans: --from F and --until F keep a part of the recording (F: a fraction of it, 0.5, or
seconds from its first scan, 120s; --until 0.5 and --from 0.5 share no scan), --limit N the
first N scans from --from; chosen on the LaserScan stamps, so evaluate --from 0.5 scores the
scans mapkit localize --from 0.5 localizes.
"""

#: Options that only the correlative method takes: (attribute, flag).
_CORRELATIVE_ONLY = (
    ("surface", "--surface"),
    ("calibration", "--calibration"),
    ("calibration_scans", "--calibration-scans"),
    ("sensor_profile", "--sensor-profile"),
    ("index", "--index"),
)


def pick_method(method: str | None, model: Path | None, map_path: Path | None) -> str:
    """The method of ``evaluate``: ``--method`` when given, else ``net`` when ``--model`` is given
    or neither ``--model`` nor ``--map`` is (the model in mapkit.yaml), else ``correlative``."""
    if method is not None:
        return method
    return "net" if model is not None or map_path is None else "correlative"


def _methods(text: str | None, model: Path | None, map_path: Path | None) -> list[str]:
    """``--method`` as a list: one method, or several separated by commas (compared in one report)."""
    from mapkit.evaluate.run import METHODS

    if text is None:
        return [pick_method(None, model, map_path)]
    names = [t.strip() for t in text.split(",") if t.strip()]
    bad = [n for n in names if n not in METHODS]
    if not names or bad:
        raise UsageError(f"--method: {', '.join(bad) or repr(text)} is not one of {', '.join(METHODS)}")
    if len(set(names)) != len(names):
        raise UsageError(f"--method names a method twice: {text}")
    return names


def _cmd(args: argparse.Namespace) -> int:
    from mapkit.evaluate.report import format_summary
    from mapkit.evaluate.run import EvaluateOptions, evaluate_recording, is_proposer

    window = window_from_args(args)  # --until before --from: one line, before any work
    methods = _methods(args.method, args.model, args.map)
    model: Path | None = None
    map_path: Path | None = args.map
    needs_model = [m for m in methods if m in ("net", "hybrid")]
    if needs_model:
        model = given_or_recorded(
            args.model,
            ("model",),
            "model",
            f"--method {needs_model[0]} needs one: evaluate BAG --model model.pt",
        )
        if not is_proposer(model):  # the paper's known-heading network: nothing of the shared stages
            given = [flag for attr, flag in _CORRELATIVE_ONLY if getattr(args, attr) is not None]
            if given:
                raise UsageError(f"{', '.join(given)}: not for a known-heading model")
            if len(methods) > 1 or methods != ["net"]:
                raise UsageError(
                    f"{model}: a known-heading model runs alone (--method net); train a full-pose model "
                    "to compare or combine it with the correlative method"
                )
        # map_path None: the map the model was trained on (recorded in the checkpoint)
    elif args.model is not None:
        raise UsageError(f"--model is for --method net or hybrid; {methods[0]} needs only --map")
    map_only = [m for m in methods if m in ("correlative", "retrieval")]
    if map_only or (map_path is None and len(methods) > 1):
        map_path = given_or_recorded(
            args.map, ("clean_map",), "map",
            f"--method {(map_only or methods)[0]} needs one: evaluate BAG --map map.yaml",
        )  # fmt: skip
    if args.batch_size < 1:
        raise UsageError(f"--batch-size must be >= 1, got {args.batch_size}")
    if args.threads is not None and args.threads < 1:
        raise UsageError(f"--threads must be >= 1, got {args.threads}")

    def options(method: str) -> EvaluateOptions:
        return EvaluateOptions(
            method=method,
            scan_topic=args.scan_topic,
            gt_topic=args.gt_topic,
            gt_frame=args.gt_frame,
            base_frame=args.base_frame,
            max_dt_s=args.max_dt,
            heading=args.heading,
            gt_in=args.gt_in,
            device=args.device,
            batch_size=args.batch_size,
            threads=args.threads,
            check_map=not args.ignore_map_mismatch,
            surface=args.surface or "auto",
            calibration=args.calibration,
            calibration_scans=args.calibration_scans or 400,
            seed=args.seed,
            window=window,
            allow_trained_scans=args.allow_trained_scans,
            sensor_profile=args.sensor_profile,
            index=args.index or "auto",
        )

    def warn(msg: str) -> None:
        print(msg, file=sys.stderr, flush=True)

    from mapkit.localize.fleet import one_recording

    bags: list[Path] = args.bag
    if not one_recording(bags) or args.cluster is not None:  # many recordings: one task each
        from mapkit.localize.fleet import evaluate_recordings

        if len(methods) > 1:
            raise UsageError("several recordings (or --cluster) take one --method; compare methods on one")
        fleet = evaluate_recordings(
            bags, map_path, args.output, model=model, options=options(methods[0]), cluster=args.cluster,
            force=args.force, info=say,
        )  # fmt: skip
        pooled = fleet.summary["pooled"]
        share = pooled["within_0.25_m_and_5_deg"]
        say(
            f"wrote   {fleet.out_dir}/ ({len(fleet.recordings)} reports and summary.json): "
            f"{pooled['scans_evaluated']} scans evaluated, "
            + ("none" if share is None else f"{100 * share:.1f} % within 0.25 m and 5°")
        )
        return 0
    say(f"bag     {bags[0]}" + (f"\nmodel   {model}" if model is not None else ""))
    if len(methods) == 1:
        rep = evaluate_recording(
            bags[0],
            model,
            args.output,
            map_path=map_path,
            options=options(methods[0]),
            force=args.force,
            progress=not args.quiet,
            warn=warn,
            info=say,
        )
        say(format_summary(rep.summary, report_dir=rep.out_dir))
        return 0
    from mapkit.evaluate.compare import compare_methods

    if args.calibration is not None:
        raise UsageError("--calibration belongs to one method; compare methods with calibrations made now")
    cmp = compare_methods(
        bags[0], model, args.output, methods, map_path=map_path, options=options,
        force=args.force, progress=not args.quiet, warn=warn, info=say,
    )  # fmt: skip
    say(cmp.text)
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = Parser(
        prog="evaluate",
        description="Localize every scan of a recorded bag (ROS 1 .bag, ROS 2 bag directory with SQLite "
        "or MCAP, or a bare .mcap file) with a model from `mapkit train` (--method net) or with nothing "
        "but the map (--method correlative: global correlative matching, refinement, a score and a "
        "calibrated confident flag; heading unknown), compare with the ground truth "
        "in the bag, and write a report directory: summary.json, errors.csv, trajectory_est.tum and "
        "trajectory_gt.tum (for evo), pictures and index.html (correlative: also the confidence "
        "figures, precision_coverage.png and worst_hypotheses.png). Ground truth: a PoseStamped, "
        "PoseWithCovarianceStamped or Odometry topic, or the /tf chain from --gt-frame to the laser; "
        "found automatically unless --gt-topic is given. Poses recorded in the source map's frame are "
        "carried into a cleaned map's frame with the transform `mapkit clean` stored; a recording from "
        "`mapkit simulate` says which map's frame its ground truth is in (see --gt-in).",
        epilog=EXAMPLES,
        formatter_class=help_formatter(),
    )
    add_recordings_arguments(p, "evaluate", "pooled over all")
    p.add_argument(
        "--model",
        type=Path,
        help="checkpoint from mapkit train, for --method net (default: the one in mapkit.yaml)",
    )
    p.add_argument(
        "--allow-trained-scans",
        action="store_true",
        help="score scans the --model was trained on (mapkit train --real) anyway, with a warning; "
        "without it they are refused (pick others with --from/--until)",
    )
    p.add_argument(
        "--map",
        type=Path,
        help="the map YAML to evaluate in (default: net: the one the model was trained on; "
        "correlative: the cleaned map in mapkit.yaml)",
    )
    p.add_argument(
        "-o", "--output", type=Path, default=Path("report"), help="report directory (default %(default)s)"
    )
    p.add_argument("--force", action="store_true", help="replace an existing report directory")
    g = p.add_argument_group("recording")
    g.add_argument("--scan-topic", help="LaserScan topic (default: the only one)")
    g.add_argument("--gt-topic", help="ground truth topic, or /tf (default: found automatically)")
    g.add_argument("--gt-frame", default="map", help="frame of the ground truth (default %(default)s)")
    g.add_argument(
        "--gt-in",
        choices=["auto", "source", "map"],
        default="auto",
        help="the map frame the ground truth is in: map (the --map's own: no transform), source (the map "
        "the --map was cleaned from: carried with its T_clean_source), auto: what the recording says "
        "(mapkit simulate says it), else source (default)",
    )
    g.add_argument(
        "--base-frame", default="base_link", help="robot base frame in /tf_static (default %(default)s)"
    )
    g.add_argument(
        "--max-dt",
        type=non_negative_float,
        default=0.05,
        metavar="S",
        help="largest time to a ground truth sample, seconds (default %(default)s)",
    )
    add_window_options(g)
    g2 = p.add_argument_group("localizing")
    g2.add_argument(
        "--method",
        metavar="METHOD[,METHOD...]",
        help="net: the network from mapkit train (needs --model or one in mapkit.yaml; a full-pose model's "
        "proposals are refined, scored and decided like the correlative ones); correlative: global "
        "correlative matching in the map, nothing trained; hybrid: the full-pose network, and the "
        "correlative search for the scans it leaves unconfident; retrieval: the scan matched against "
        "scans rendered from the map on a lattice, nothing trained. Several, comma-separated "
        "(net,correlative): each on the same scans, one report comparing them (default: net when "
        "--model is given or neither --model nor --map is, correlative when --map is given without --model)",
    )
    g2.add_argument(
        "--heading",
        choices=["auto", "gt", "model"],
        default="auto",
        help="gt: the ground-truth yaw is given (net: each scan rotated with it, the paper's known "
        "heading; correlative: the search looks near it); model: estimated from the scan; auto: what "
        "the method needs: estimated (heading unknown) for every method that can, gt for a network "
        "trained with the heading known (default)",
    )
    g2.add_argument(
        "--device",
        choices=["auto", "cpu", "cuda"],
        default="auto",
        help="where the model runs; auto: cuda when available, else cpu (default %(default)s)",
    )
    g2.add_argument(
        "--batch-size", type=positive_int, default=256, help="scans per inference call (default %(default)s)"
    )
    g2.add_argument(
        "--threads",
        type=positive_int,
        help="net: torch CPU threads for batched inference; correlative: worker processes at most, one "
        "per 100 scans (default: the idle cores)",
    )
    g2.add_argument(
        "--ignore-map-mismatch",
        action="store_true",
        help="evaluate even when the model was trained on another map (a warning instead of an error)",
    )
    g3 = p.add_argument_group("correlative method")
    g3.add_argument(
        "--surface",
        choices=["auto", "centre", "boundary"],
        help="where the map's walls lie for refinement: centre of the occupied cells (maps made from "
        "real scans), boundary (scans raycast by mapkit); auto: boundary for a recording of mapkit "
        "simulate, else centre (default auto)",
    )
    cal = g3.add_mutually_exclusive_group()
    cal.add_argument(
        "--calibration",
        type=Path,
        metavar="FILE",
        help="reuse a calibration.json (from mapkit localize) of the same map and scanner (default: "
        "calibrate the confident rule now)",
    )
    cal.add_argument(
        "--calibration-scans",
        type=positive_int,
        metavar="N",
        help="synthetic scans of the map to calibrate the confident rule on, at least 20 (default 400)",
    )
    add_sensor_profile_option(g3, " for the confident rule's calibration scans")
    g3.add_argument(
        "--index",
        metavar="auto|none|FILE",
        help="start from a map index (mapkit index): auto takes MAP.mapkit-index.npz beside the map when "
        "it was built for this map, scanner, method, surface and calibration; none calibrates now; a FILE "
        "must match (default auto)",
    )
    g3.add_argument(
        "--seed", type=non_negative_int, default=0, help="seed of the calibration scans (default %(default)s)"
    )
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=_cmd)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    return run(argv, build_parser(), "evaluate")


if __name__ == "__main__":
    sys.exit(main())
