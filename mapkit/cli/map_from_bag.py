"""``mapkit map-from-bag``: an occupancy map from a recording's scans at their known poses."""

from __future__ import annotations

import argparse
from pathlib import Path

from mapkit.cli.common import (
    Parser,
    help_formatter,
    non_negative_float,
    positive_float,
    positive_int,
    say,
)

__all__ = ["add_parser", "default_output"]

EXAMPLES = """examples:
  mapkit map-from-bag intel.mcap                          # -> intel_from_bag.yaml + .pgm here
  mapkit map-from-bag intel.mcap -o maps/intel.yaml --resolution 0.05
  mapkit map-from-bag robot_bag/ --pose-topic /mocap/pose --max-dt 0.02 -o lab.yaml
  mapkit map-from-bag run.bag --pose-topic /tf --gt-frame odom_corrected -o run.yaml --force
  mapkit map-from-bag run.mcap --miss-clear 4 -o run.yaml  # misses are open space: clear 4 m
"""


def default_output(bag: Path) -> Path:
    """The map YAML when ``-o`` is not given: ``BAGNAME_from_bag.yaml`` in the working directory."""
    name = bag.expanduser().resolve().name or "recording"
    stem = name[: -len(bag.suffix)] if bag.suffix in (".mcap", ".bag") else name
    return Path(f"{stem}_from_bag.yaml")


def _cmd_map_from_bag(args: argparse.Namespace) -> int:
    from mapkit.occupancy.logodds import LogOddsOptions
    from mapkit.recordings.mapping import MapFromBagOptions, map_from_bag_file
    from mapkit.workspace import record

    opts = MapFromBagOptions(  # refuses bad values before any work
        scan_topic=args.scan_topic,
        pose_topic=args.pose_topic,
        gt_frame=args.gt_frame,
        base_frame=args.base_frame,
        max_dt_s=args.max_dt,
        limit=args.limit,
        logodds=LogOddsOptions(
            resolution_m=args.resolution,
            max_range_m=args.max_range,
            miss_clear_m=args.miss_clear,
            margin_m=args.margin,
        ),
    )
    out: Path = args.output if args.output is not None else default_output(args.bag)
    say(f"bag     {args.bag}")
    res = map_from_bag_file(args.bag, out, opts, force=args.force, progress=not args.quiet, info=say)
    m = res.map
    say(
        f"map     {m.width_px} x {m.height_px} px, {m.occupied_mask.sum()} occupied, {m.free_mask.sum()} free, "
        f"{m.unknown_mask.sum()} unknown cells; frame {res.frame_id} ({res.seconds:.2f} s)"
    )
    say(f"wrote   {res.yaml_path}, {res.image_path.name if res.image_path else ''}")
    ws = record(map=res.yaml_path or out)
    say(f"recorded map in {ws.path}")
    return 0


def add_parser(sub: argparse._SubParsersAction[Parser]) -> None:
    from mapkit.occupancy.logodds import LogOddsOptions

    d = LogOddsOptions()
    p = sub.add_parser(
        "map-from-bag",
        help="an occupancy map from a recording's scans at known poses (motion capture, SLAM)",
        description="Build an occupancy map from every sensor_msgs/LaserScan of a recording (ROS 1 .bag, "
        "ROS 2 bag directory or bare .mcap) at its known pose: the ground truth as evaluate finds it "
        "(a pose topic named like ground truth in --gt-frame, or the only one, else the /tf chain to "
        "the laser), or --pose-topic. Each beam frees the cells it crosses and hits the cell it ends "
        f"in (log-odds {d.l_free:+g} / {d.l_occ:+g}, clamped to [{d.l_min:g}, {d.l_max:g}], one update "
        "per cell per scan); beams without a return clear nothing unless --miss-clear says how far. "
        f"Written as a trinary map_server map (occupied p > {d.occupied_thresh:g}, free p < "
        f"{d.free_thresh:g}) in the poses' frame, so the recording's poses are poses in the map. "
        "A grid too large for memory is refused before any is allocated.",
        epilog=EXAMPLES,
        formatter_class=help_formatter(),
    )
    p.add_argument("bag", type=Path, help="the recording (.bag, .mcap, ROS 2 bag directory)")
    p.add_argument(
        "-o",
        "--output",
        type=Path,
        help="output map YAML; the PGM goes beside it (default: BAGNAME_from_bag.yaml in the working directory)",
    )
    p.add_argument("--force", action="store_true", help="overwrite an existing map (never the recording)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    g = p.add_argument_group("grid")
    g.add_argument(
        "--resolution",
        type=positive_float,
        default=d.resolution_m,
        metavar="M",
        help="cell size (m, default %(default)s)",
    )
    g.add_argument(
        "--margin",
        type=non_negative_float,
        default=d.margin_m,
        metavar="M",
        help="unknown border around what the scans reach (m, default %(default)s)",
    )
    g.add_argument(
        "--max-range",
        type=positive_float,
        metavar="M",
        help="returns beyond this free the cells up to it and mark nothing (m, default: the scanner's range_max)",
    )
    g.add_argument(
        "--miss-clear",
        type=non_negative_float,
        default=d.miss_clear_m,
        metavar="M",
        help="beams without a return free this far (m, default %(default)s: not at all; a miss may be "
        "glass or a dark surface)",
    )
    g = p.add_argument_group("recording")
    g.add_argument("--scan-topic", help="LaserScan topic (default: the only one)")
    g.add_argument(
        "--pose-topic",
        metavar="TOPIC",
        help="pose topic to map with (PoseStamped, PoseWithCovarianceStamped, Odometry, TransformStamped; "
        "/tf for the transform tree) (default: the ground truth, found as evaluate finds it)",
    )
    g.add_argument(
        "--gt-frame",
        default="map",
        metavar="FRAME",
        help="the frame the poses are in, and the map will be (default %(default)s)",
    )
    g.add_argument(
        "--base-frame",
        default="base_link",
        help="robot base frame in /tf_static, for poses of the base (default %(default)s)",
    )
    g.add_argument(
        "--max-dt",
        type=non_negative_float,
        default=0.05,
        metavar="S",
        help="a scan takes the pose interpolated between the samples around it when both are "
        "within this (s, default %(default)s); scans without one are left out",
    )
    g.add_argument("--limit", type=positive_int, metavar="N", help="map only the first N scans (to try it)")
    p.set_defaults(func=_cmd_map_from_bag)
