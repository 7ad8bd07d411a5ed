"""``mapkit fit-sensor``: a sensor profile fitted from a robot's own unlabelled drive."""

from __future__ import annotations

import argparse
from pathlib import Path

from mapkit.cli.common import (
    Parser,
    add_run_options,
    given_or_recorded,
    help_formatter,
    positive_int,
    say,
)
from mapkit.recordings.window import add_window_options, window_from_args

__all__ = ["add_parser"]

EXAMPLES = """examples:
  mapkit fit-sensor intel.mcap --map intel_clean.yaml -o intel_sensor.yaml
  mapkit fit-sensor intel.mcap --map intel_clean.yaml --until 0.5 -o sensor.yaml   # the first half only
  mapkit fit-sensor run.mcap --map map_clean.yaml --use-ground-truth -o sensor.yaml --force
  mapkit synth --map intel_clean.yaml --scanner-from intel.mcap --heading uniform --sensor-profile intel_sensor.yaml -o data/intel
  mapkit train data/intel -o intel_full.pt --sensor-profile intel_sensor.yaml
"""


def _cmd(args: argparse.Namespace) -> int:
    from mapkit.localize.fitsensor import FitOptions, fit_sensor

    opts = FitOptions(
        scan_topic=args.scan_topic,
        base_frame=args.base_frame,
        window=window_from_args(args),
        calibration=args.calibration,
        calibration_scans=args.calibration_scans,
        threads=args.threads,
        seed=args.seed,
        use_ground_truth=args.use_ground_truth,
    )
    map_path = given_or_recorded(args.map, ("clean_map",), "map", "mapkit fit-sensor BAG --map map_clean.yaml")
    res = fit_sensor(args.bag, map_path, args.output, options=opts, force=args.force, progress=not args.quiet, info=say)
    e = res.profile.effects
    st = res.measurement.stats
    sh = st["shares_of_beams_with_map_surface"]
    say(
        f"measured {res.n_fixes} fixes, {st['beams_with_map_surface']} beams with a map surface: "
        f"{100 * sh['agree']:.1f} % agree, {100 * sh['no_return']:.1f} % no return, "
        f"{100 * sh['longer']:.1f} % longer (vanished), {100 * sh['shorter']:.1f} % shorter (objects)"
    )
    say(
        f"fitted   noise {100 * e.noise_sigma_m:.1f} cm + {100 * e.noise_sigma_rel:.2f} % of the range, bias "
        f"{100 * e.range_bias_m:+.1f} cm; objects in {100 * e.obstacle_fraction:.0f} % of scans (up to "
        f"{e.people_max}), vanished structure in {100 * e.vanished_fraction:.0f} % (up to {e.vanished_max} "
        f"sectors); no-return table {len(e.dropout_table)} ranges x {len(e.dropout_table[0])} incidences"
    )
    mount = res.profile.measured.get("mount", {})
    if mount.get("observable"):
        say(
            f"truth    the fixes sit {100 * mount['x_m']:+.1f} cm, {100 * mount['y_m']:+.1f} cm, "
            f"{mount['yaw_deg']:+.2f} deg from the ground truth in the laser frame (median; median error "
            f"{100 * mount['position_error_median_m']:.1f} cm)"
        )
    say(f"wrote    {res.path}, {res.picture} in {res.seconds:.1f} s")
    return 0


def add_parser(sub: argparse._SubParsersAction[Parser]) -> None:
    p = sub.add_parser(
        "fit-sensor",
        help="fit a sensor profile (how real scans depart from the map) from an unlabelled recording",
        description="Localize a recording with the correlative method (no ground truth read), keep its "
        "confident fixes, raycast the map there and measure how the real beams depart from it: range "
        "noise and bias by range, no-return rate by range and angle of incidence, beams longer than the "
        "map allows (vanished structure: rate, sectors, widths, depth) and shorter (objects the map "
        "lacks: rate, sizes, distances), spurious returns, returns past the map's walls, max-range "
        "behaviour, the residual by beam angle. Writes a small YAML profile that mapkit synth, simulate, "
        "train, localizability and the localizer's calibration (localize, evaluate) take with "
        "--sensor-profile, and a picture beside it (real and synthetic scans at the same poses, the "
        "fitted distributions against the measured ones). A recording with no confident fix in the map "
        "is refused.",
        epilog=EXAMPLES,
        formatter_class=help_formatter(),
    )
    p.add_argument("bag", type=Path, help="the recording (.bag, .mcap, ROS 2 bag directory)")
    p.add_argument("--map", type=Path, help="map YAML (default: the cleaned map in mapkit.yaml)")
    p.add_argument(
        "-o",
        "--output",
        type=Path,
        default=Path("sensor.yaml"),
        help="the profile (default %(default)s; the picture goes beside it as .png)",
    )
    p.add_argument("--force", action="store_true", help="replace an existing profile and picture")
    add_run_options(p, "worker processes for the localization")
    g = p.add_argument_group("recording")
    g.add_argument("--scan-topic", help="LaserScan topic (default: the only one)")
    g.add_argument(
        "--base-frame", default="base_link", help="robot base frame in /tf_static (default %(default)s)"
    )
    add_window_options(g)
    g2 = p.add_argument_group("fitting")
    g2.add_argument(
        "--calibration", type=Path, metavar="FILE", help="reuse a calibration.json of mapkit localize"
    )
    g2.add_argument(
        "--calibration-scans",
        type=positive_int,
        default=400,
        metavar="N",
        help="synthetic scans to calibrate the confident rule on (default %(default)s)",
    )
    g2.add_argument(
        "--use-ground-truth",
        action="store_true",
        help="also read the recording's ground truth, for the comparison only: the fixes' offset from "
        "it (the scanner's mount and angular offset, which scans alone cannot show) goes into the "
        "profile's measured block; the fit itself never uses it",
    )
    p.set_defaults(func=_cmd)
