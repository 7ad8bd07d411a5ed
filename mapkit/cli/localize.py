"""``mapkit localize``: every scan of a recording localized with nothing but the map."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from mapkit.cli.common import (
    Parser,
    add_recordings_arguments,
    add_run_options,
    add_sensor_profile_option,
    given_or_recorded,
    help_formatter,
    positive_int,
    say,
)
from mapkit.recordings.window import add_window_options, window_from_args

__all__ = ["add_parser", "default_output"]

EXAMPLES = """examples:
  mapkit localize run.mcap                                  # the cleaned map in mapkit.yaml -> run_localized/
  mapkit localize intel.mcap --map intel_clean.yaml -o out/intel
  mapkit localize intel.mcap --map intel_clean.yaml --limit 50 -o try/ --force
  mapkit localize intel.mcap --map intel_clean.yaml --from 0.5 -o out/test    # the second half only
  mapkit localize intel.mcap --map intel_clean.yaml --until 120s -o out/first # the first two minutes
  mapkit localize intel.mcap --map intel_clean.yaml --from 0.5 --limit 20 -o try/  # 20 scans after half-way
  mapkit localize intel.mcap --map intel_clean.yaml --calibration out/intel/calibration.json -o out/again
  mapkit index intel_clean.yaml --scanner-from intel.mcap && mapkit localize intel.mcap --map intel_clean.yaml
  mapkit localize robot_bag/ --scan-topic /scan_front --base-frame base_footprint --threads 2 -o out/
  mapkit localize intel.mcap --map intel_clean.yaml --method net --model intel_full.pt -o out/net
  mapkit localize intel.mcap --map intel_clean.yaml --method hybrid --model intel_full.pt -o out/hybrid
  mapkit localize intel.mcap --map intel_clean.yaml --method retrieval -o out/retrieval  # nothing trained
  mapkit localize intel.mcap --map intel_clean.yaml --frame clean --initialpose all -o out/clean_frame
  mapkit localize intel.mcap --map intel_clean.yaml --track -o out/tracked      # hypotheses across scans
  mapkit localize robot_bag/ --map map_clean.yaml --track --motion odom --from 0.3 -o out/kidnapped
  mapkit localize runs/ --map map_clean.yaml -o out/fleet                   # every recording in runs/
  mapkit localize a.mcap b.mcap --map map_clean.yaml --cluster local:2 -o out/two    # 2 workers here
  mapkit localize runs/ --map map_clean.yaml --cluster tcp://10.0.0.5:8786 -o out/fleet  # a Dask cluster
"""


def default_output(bag: Path) -> Path:
    """The output directory when ``-o`` is not given: ``BAGNAME_localized`` in the working directory."""
    name = bag.expanduser().resolve().name or "recording"
    stem = name[: -len(bag.suffix)] if bag.suffix in (".mcap", ".bag") else name
    return Path(f"{stem}_localized")


def _cmd_localize(args: argparse.Namespace) -> int:
    from mapkit.errors import UsageError
    from mapkit.localize.run import LocalizeOptions, format_summary, localize_recording

    opts = LocalizeOptions(  # refuses --method net, --until before --from and others before any work
        method=args.method,
        model=args.model,
        scan_topic=args.scan_topic,
        base_frame=args.base_frame,
        surface=args.surface,
        calibration=args.calibration,
        calibration_scans=args.calibration_scans,
        threads=args.threads,
        seed=args.seed,
        window=window_from_args(args),
        allow_trained_scans=args.allow_trained_scans,
        sensor_profile=args.sensor_profile,
        frame=args.frame,
        initialpose=args.initialpose,
        track=args.track,
        motion=args.motion,
        index=args.index,
    )
    map_path = given_or_recorded(args.map, ("clean_map",), "map", "mapkit localize BAG --map map_clean.yaml")
    from mapkit.localize.fleet import localize_recordings, one_recording

    bags: list[Path] = args.bag
    if not one_recording(bags) or args.cluster is not None:  # many recordings: one task each
        if args.output is None:
            raise UsageError("several recordings (or --cluster) need -o OUT: a folder for all their outputs")
        fleet = localize_recordings(
            bags, map_path, args.output, options=opts, cluster=args.cluster, force=args.force, info=say
        )
        t = fleet.summary["totals"]
        say(
            f"wrote    {fleet.out_dir}/ ({len(fleet.recordings)} recordings and summary.json): {t['localized']} "
            f"of {t['scans']} scans localized, {t['confident']} confident, in {fleet.summary['seconds']:.1f} s"
        )
        return 0
    out: Path = args.output if args.output is not None else default_output(bags[0])
    res = localize_recording(
        bags[0], map_path, out, options=opts, force=args.force, progress=not args.quiet, info=say,
        warn=lambda msg: print(msg, file=sys.stderr, flush=True),
    )  # fmt: skip
    say(format_summary(res.summary, res.out_dir))
    return 0


def add_parser(sub: argparse._SubParsersAction[Parser]) -> None:
    p = sub.add_parser(
        "localize",
        help="localize every scan of a recording in a map (no heading, no odometry, nothing trained)",
        description="Localize every sensor_msgs/LaserScan of a recording (ROS 1 .bag, ROS 2 bag directory "
        "or bare .mcap) in a map, from each scan alone: global correlative search over the map's free "
        "space, refinement against the map, a score, and a decision (confident, ambiguous, or not "
        "localized with a reason). The confident rule is calibrated first on synthetic scans of the map "
        "(or loaded with --calibration). Ground truth in the recording is not needed and not used. "
        "--from, --until and --limit pick a part of the recording (--until 0.5 and --from 0.5 share no "
        "scan: a model trained on one part can be tried on the other). "
        "Writes one directory: poses.csv (one row per scan: pose, score, confident, ambiguous, runner-up, "
        "covariance, reason), poses.tum (localized scans, for evo), initialpose.mcap (the confident "
        "fixes, or every localized scan with --initialpose all, as geometry_msgs/PoseWithCovarianceStamped "
        "on /initialpose, for nav2's AMCL), calibration.json (reuse it with --calibration) and summary.json (counts, calibration, "
        "timings, options). Poses are in the frame of the map the robot uses: a map written by mapkit "
        "clean records the source map it was cleaned from, and poses are written in that source map's "
        "frame (--frame clean keeps the cleaned map's).",
        epilog=EXAMPLES,
        formatter_class=help_formatter(),
    )
    add_recordings_arguments(p, "localize", "over all")
    p.add_argument(
        "--map", type=Path, help="map YAML to localize in (default: the cleaned map in mapkit.yaml)"
    )
    p.add_argument(
        "-o",
        "--output",
        type=Path,
        help="output directory (default: BAGNAME_localized in the working directory)",
    )
    p.add_argument("--force", action="store_true", help="replace an existing output directory")
    add_run_options(p, "worker processes at most, one per 100 scans")
    g = p.add_argument_group("recording")
    g.add_argument("--scan-topic", help="LaserScan topic (default: the only one)")
    g.add_argument(
        "--base-frame",
        help="robot base frame in /tf_static; poses are of this frame (refused when the recording has "
        "no transform from it to the laser; default: base_link where the recording has it, else the laser)",
    )
    add_window_options(g)
    g3 = p.add_argument_group("output")
    g3.add_argument(
        "--frame",
        choices=["auto", "source", "clean"],
        default="auto",
        help="the frame of every pose written: source (auto's choice): the map mapkit clean cleaned "
        "the --map from, the one nav2 runs on (for a map that is not a cleaned one, its own); clean: "
        "the cleaned map's (default %(default)s)",
    )
    g3.add_argument(
        "--initialpose",
        choices=["confident", "all"],
        default="confident",
        help="which fixes initialpose.mcap holds: the confident ones, or every localized scan (an "
        "ambiguous one with a covariance that spans its hypotheses) (default %(default)s)",
    )
    g4 = p.add_argument_group("tracking (--track)")
    g4.add_argument(
        "--track",
        action="store_true",
        help="carry the hypotheses across the scans while the robot moves: poses.csv gains state "
        "(searching, fixed, lost), track_score and the tracked pose; initialpose.mcap holds one pose "
        "each time the state turns fixed; summary.json the time to the first fix. Starts cold at "
        "--from, knowing nothing before",
    )
    g4.add_argument(
        "--motion",
        choices=["auto", "odom", "scan"],
        default="auto",
        help="with --track, the motion between scans: odom (the recording's nav_msgs/Odometry, or the "
        "/tf chain odom -> base; refused without), scan (scan-to-scan matching), auto: odometry where "
        "the recording has it, else scans (default %(default)s)",
    )
    g2 = p.add_argument_group("localizing")
    g2.add_argument(
        "--method",
        default="correlative",
        metavar="METHOD",
        help="correlative: global correlative matching in the map, needs nothing trained; net: the "
        "full-pose network's proposals, refined, scored and decided like the correlative ones; "
        "hybrid: the network, and the correlative search for the scans it leaves unconfident; "
        "retrieval: the scan matched against scans rendered from the map on a lattice, nothing "
        "trained (default %(default)s)",
    )
    g2.add_argument(
        "--model",
        type=Path,
        metavar="MODEL.pt",
        help="for --method net and hybrid: a full-pose model (mapkit train on a --heading uniform dataset)",
    )
    g2.add_argument(
        "--allow-trained-scans",
        action="store_true",
        help="localize scans the --model was trained on (mapkit train --real) anyway, with a warning; "
        "without it they are refused (pick others with --from/--until)",
    )
    g2.add_argument(
        "--surface",
        choices=["auto", "centre", "boundary"],
        default="auto",
        help="where the map's walls lie for refinement: centre of the occupied cells (maps made from "
        "real scans), boundary (scans raycast by mapkit); auto: boundary for a recording of mapkit "
        "simulate, else centre (default %(default)s)",
    )
    g2.add_argument(
        "--calibration",
        type=Path,
        metavar="FILE",
        help="reuse a calibration.json of an earlier run with the same map and scanner (default: "
        "calibrate now)",
    )
    g2.add_argument(
        "--calibration-scans",
        type=positive_int,
        default=400,
        metavar="N",
        help="synthetic scans of the map to calibrate the confident rule on, at least 20 "
        "(default %(default)s)",
    )
    add_sensor_profile_option(g2, " for the confident rule's calibration scans")
    g2.add_argument(
        "--index",
        default="auto",
        metavar="auto|none|FILE",
        help="start from a map index (mapkit index): auto takes MAP.mapkit-index.npz beside the map "
        "when it was built for this map, scanner, method, surface and calibration (one that was not "
        "is said and not used); none builds and calibrates now; a FILE must match (default %(default)s)",
    )
    p.set_defaults(func=_cmd_localize)
