"""``mapkit simulate``: a recorded drive with ground truth, without a robot."""

from __future__ import annotations

import argparse
import math
from pathlib import Path
from typing import NoReturn

from mapkit.cli.common import (
    Parser,
    add_effect_options,
    add_run_options,
    add_scanner_options,
    effects_from_args,
    finite_float,
    help_formatter,
    map_or_default,
    non_negative_int,
    positive_float,
    positive_int,
    say,
    scanner_from_args,
)
from mapkit.errors import UsageError

__all__ = ["add_parser"]


def parse_xy(text: str) -> tuple[float, float]:
    """argparse type of ``--start``: ``"X,Y"`` in metres -> ``(x_m, y_m)``."""
    try:
        x, y = (finite_float(v) for v in text.replace(" ", "").split(","))
    except (ValueError, argparse.ArgumentTypeError):
        raise argparse.ArgumentTypeError(
            f"expected X,Y in metres (map frame), e.g. 2.5,3.0, got {text!r}"
        ) from None
    return x, y


def _cmd_simulate(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from mapkit.fileio import check_writable
    from mapkit.occupancy.occmap import load_map
    from mapkit.recordings.simulate import SimulateOptions, simulate

    out: Path = args.output
    if out.suffix != ".mcap":
        raise UsageError(f"{out}: the recording is a bare MCAP file; name it *.mcap")
    check_writable(out, force=args.force)
    map_path = map_or_default(args.map)
    scanner = scanner_from_args(args)
    effects = effects_from_args(args, scanner)
    options = SimulateOptions(
        duration_s=args.duration,
        n_scans=args.scans,
        rate_hz=args.rate,
        speed_m_s=args.speed,
        clearance_m=args.clearance,
        unknown=args.unknown,
        start_xy=args.start,
        people=args.people,
        boxes=args.boxes,
        effects=effects,
        seed=args.seed,
    )
    m = load_map(map_path)
    say(f"map     {map_path}")
    say(
        f"scanner {scanner.name}: {scanner.beam_count} beams over {math.degrees(scanner.fov_rad):.1f} deg, "
        f"{scanner.range_min_m:g}-{scanner.range_max_m:g} m"
    )
    say(
        f"drive   {options.n} scans at {options.rate_hz:g} Hz ({options.n / options.rate_hz:.1f} s), "
        f"{options.speed_m_s:g} m/s, clearance {options.clearance_m:g} m, seed {options.seed} -> {out}"
    )
    bars: dict[str, tqdm[NoReturn]] = {}

    def progress(stage: str, done: int, total: int) -> None:
        bar = bars.get(stage)
        if bar is None:
            for other in bars.values():
                other.close()
            bar = bars[stage] = tqdm(total=total, unit="scan", desc=stage, disable=args.quiet, leave=False)
        bar.update(done - bar.n)

    try:
        res = simulate(m, scanner, out, options, force=args.force, threads=args.threads, progress=progress)
    finally:
        for bar in bars.values():
            bar.close()
    say(
        f"drove   {res.length_m:.1f} m in {res.duration_s:.1f} s"
        + (
            f", {res.obstacles_placed} unmapped obstacles standing"
            + (f" ({res.obstacles_unplaced} found no room)" if res.obstacles_unplaced else "")
            if options.people or options.boxes
            else ""
        )
    )
    say(
        f"wrote   {res.path} (/scan {res.n} x {res.beams}, /ground_truth, /tf, /tf_static) in {res.seconds:.1f} s"
    )
    return 0


def add_parser(sub: argparse._SubParsersAction[Parser]) -> None:
    p = sub.add_parser(
        "simulate",
        help="drive a simulated robot through a map and record a bag (.mcap)",
        description="Drive a smooth random route through the free space of a map (never closer than "
        "--clearance to a wall), raycast a LaserScan at a fixed rate for your LiDAR, and record the run as "
        "one bare MCAP file (ROS 2): /scan (sensor_msgs/LaserScan), /ground_truth (geometry_msgs/PoseStamped, "
        "the base pose in the map frame), /tf (map -> base_link) and /tf_static (base_link -> laser, the "
        "scanner's mount). The same map, options and seed give the same recording. See docs/simulate.md.",
        epilog="examples:\n"
        "  mapkit simulate -o run.mcap                       # the map in mapkit.yaml (else the bundled apartment), 60 s\n"
        "  mapkit simulate --map clean.yaml --scanner-from real.mcap --duration 300 -o run.mcap\n"
        "  mapkit simulate --map clean.yaml --scanner hokuyo-utm-30lx --noise-sigma 0.01 --people 5 --boxes 3 -o busy.mcap\n"
        "  mapkit simulate --scans 200 --rate 5 --speed 0.3 --clearance 0.4 --seed 7 -o short.mcap --force",
        formatter_class=help_formatter(),
    )
    p.add_argument(
        "--map",
        type=Path,
        help="map YAML (default: the cleaned map in mapkit.yaml, else the bundled apartment)",
    )
    p.add_argument(
        "-o", "--output", type=Path, default=Path("run.mcap"), help="output .mcap file (default %(default)s)"
    )
    p.add_argument("--force", action="store_true", help="overwrite an existing output")
    add_run_options(p, "raycasting threads")
    add_scanner_options(p)
    g = p.add_argument_group("the drive")
    when = g.add_mutually_exclusive_group()
    when.add_argument(
        "--duration",
        type=positive_float,
        default=60.0,
        metavar="S",
        help="length of the recording (default %(default)s s)",
    )
    when.add_argument(
        "--scans", type=positive_int, metavar="N", help="number of scans (instead of --duration)"
    )
    g.add_argument(
        "--rate", type=positive_float, default=10.0, metavar="HZ", help="scan rate (default %(default)s Hz)"
    )
    g.add_argument(
        "--speed",
        type=positive_float,
        default=0.5,
        metavar="M_S",
        help="driving speed (default %(default)s m/s)",
    )
    g.add_argument(
        "--clearance",
        type=positive_float,
        default=0.3,
        metavar="M",
        help="the robot never comes closer to a wall or unknown cell (default %(default)s m)",
    )
    g.add_argument(
        "--start",
        type=parse_xy,
        metavar="X,Y",
        help="start here (map frame, metres; default: a random spot of the largest free region)",
    )
    g.add_argument(
        "--unknown", choices=["occupied", "free"], default="occupied", help="how rays treat unknown cells"
    )
    g = p.add_argument_group("sensor effects and unmapped obstacles (all off by default)")
    add_effect_options(
        g, "fraction of scans with random unmapped people and boxes near the robot (as in synth)"
    )
    g.add_argument(
        "--people",
        type=non_negative_int,
        default=0,
        metavar="N",
        help="people standing near the route for the whole run",
    )
    g.add_argument(
        "--boxes",
        type=non_negative_int,
        default=0,
        metavar="N",
        help="boxes standing near the route for the whole run",
    )
    p.set_defaults(func=_cmd_simulate)
