"""``mapkit label``: a recording's confidently localized scans as a training dataset."""

from __future__ import annotations

import argparse
from pathlib import Path

from mapkit.cli.common import Parser, add_run_options, given_or_recorded, help_formatter, positive_int, say

__all__ = ["add_parser"]

EXAMPLES = """examples:
  mapkit label intel.mcap --map intel_clean.yaml -o data/intel_label
  mapkit label intel.mcap --map intel_clean.yaml --until 0.5 -o data/intel_first_half   # train on the first half
  mapkit train data/intel_uniform -o intel_real.pt --fresh-poses --real data/intel_first_half
  evaluate intel.mcap --map intel_clean.yaml --model intel_real.pt --method net --from 0.5 -o report/  # test on the rest
  mapkit label run.bag --map map.yaml --from 120s --limit 500 --calibration out/calibration.json -o data/run
  mapkit label robot_bag/ --map map.yaml --scan-topic /scan_front --base-frame base_footprint -o data/robot
"""


def _cmd_label(args: argparse.Namespace) -> int:
    from mapkit.fileio import check_writable
    from mapkit.localize.label import LabelOptions, format_label_summary, label_recording
    from mapkit.recordings.window import window_from_args

    out: Path = args.output
    check_writable(out, force=args.force)  # an existing output: one line, before anything is read
    map_path = given_or_recorded(
        args.map, ("clean_map",), "map", "mapkit label BAG --map map_clean.yaml -o DATASET"
    )
    opts = LabelOptions(
        window=window_from_args(args),
        scan_topic=args.scan_topic,
        base_frame=args.base_frame,
        calibration=args.calibration,
        calibration_scans=args.calibration_scans,
        threads=args.threads,
        seed=args.seed,
    )
    res = label_recording(
        args.bag, map_path, out, options=opts, force=args.force, progress=not args.quiet, info=say
    )
    say(format_label_summary(res))
    return 0


def add_parser(sub: argparse._SubParsersAction[Parser]) -> None:
    from mapkit.recordings.window import add_window_options

    p = sub.add_parser(
        "label",
        help="a recording's confidently localized scans as a dataset, to train on real scans",
        description="Localize every sensor_msgs/LaserScan of a recording (or of a window of it: --from, "
        "--until, --limit) in a map exactly as mapkit localize does (correlative search, refinement, "
        "score, the confident rule calibrated on synthetic scans of the map), and keep the scans whose fix "
        "is confident: they become a dataset directory in mapkit synth's format (ranges.npy with the "
        "recorded ranges, poses.npy with the fixes as T_map_base, split.npy, split_spatial.npy, meta.json) "
        "plus stamps_ns.npy, scores.npy and scan_ids.npy (each scan's identity). mapkit train DATASET --real "
        "LABELLED mixes them into the full-pose model's training, and mapkit localize and evaluate refuse to "
        "score that model on the scans it trained on. A recording with no confident fix is refused.",
        epilog=EXAMPLES,
        formatter_class=help_formatter(),
    )
    p.add_argument("bag", type=Path, help="the recording (.bag, .mcap, ROS 2 bag directory)")
    p.add_argument(
        "--map",
        type=Path,
        help="map YAML to localize in, the map you train in (default: the cleaned map in mapkit.yaml)",
    )
    p.add_argument(
        "-o", "--output", type=Path, required=True, metavar="DATASET", help="dataset directory to write"
    )
    p.add_argument("--force", action="store_true", help="replace an existing dataset directory")
    add_run_options(p, "worker processes at most, one per 100 scans")
    g = p.add_argument_group("recording")
    add_window_options(g)
    g.add_argument("--scan-topic", help="LaserScan topic (default: the only one)")
    g.add_argument(
        "--base-frame",
        default="base_link",
        help="robot base frame in /tf_static; poses are of this frame (default %(default)s)",
    )
    g2 = p.add_argument_group("calibration of the confident rule")
    g2.add_argument(
        "--calibration",
        type=Path,
        metavar="FILE",
        help="reuse a calibration.json of mapkit localize with the same map and scanner (default: calibrate now)",
    )
    g2.add_argument(
        "--calibration-scans",
        type=positive_int,
        default=400,
        metavar="N",
        help="synthetic scans of the map to calibrate the confident rule on, at least 20 (default %(default)s)",
    )
    p.set_defaults(func=_cmd_label)
