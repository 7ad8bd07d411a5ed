"""``mapkit index``: build what a map needs before localizing (fields, calibration) into one file."""

from __future__ import annotations

import argparse
from pathlib import Path

from mapkit.cli.common import (
    Parser,
    add_run_options,
    add_scanner_options,
    help_formatter,
    positive_int,
    say,
    scanner_from_args,
)

__all__ = ["add_parser"]

EXAMPLES = """examples:
  mapkit index intel_clean.yaml --scanner-from intel.mcap        # -> intel_clean.mapkit-index.npz
  mapkit localize intel.mcap --map intel_clean.yaml              # starts from it (--index auto)
  mapkit index map.yaml --scanner rplidar-a1 --surface boundary  # for simulated recordings
  mapkit index map.yaml --scanner-from run.mcap -o /tmp/map.mapkit-index.npz --force
"""


def _cmd(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from mapkit.errors import UsageError
    from mapkit.fileio import check_writable
    from mapkit.localize.index import build_index, index_path
    from mapkit.localize.setup import surface_for
    from mapkit.occupancy.occmap import load_map
    from mapkit.progress import bar_to
    from mapkit.threads import choose_threads

    m = load_map(args.map)
    out: Path = args.output if args.output is not None else index_path(args.map)
    if out.suffix != ".npz":
        raise UsageError(f"-o {out}: a map index is an .npz file")
    check_writable(out, force=args.force)  # before the long work
    scanner = scanner_from_args(args)
    simulated = False
    if args.scanner_from is not None:
        from mapkit.recordings.trajectories import read_map_frame

        simulated = read_map_frame(args.scanner_from) is not None
    surface = surface_for(args.surface, simulated)
    workers = choose_threads(args.threads)
    say(f"map      {args.map}: {m.grid.shape[1]} x {m.grid.shape[0]} cells of {m.resolution_m:g} m")
    say(f"scanner  {scanner.name}: {scanner.beam_count} beams; method {args.method}, surface {surface}")
    with tqdm(total=args.calibration_scans, unit="scan", desc="calibrate", disable=args.quiet, leave=False) as bar:
        path, ix, took = build_index(
            m, scanner, out, method=args.method, surface=surface, calibration_scans=args.calibration_scans,
            seed=args.seed, sensor_profile=args.sensor_profile, workers=workers, progress=bar_to(bar),
            about={"map": str(args.map)},
        )  # fmt: skip
    cal = ix.calibration
    say(
        f"index    {path}: fields in {took['fields']:.1f} s, calibration on {cal.n_scans} scans in "
        f"{took['calibration']:.1f} s ({100 * cal.coverage:.1f} % confident at {100 * cal.precision:.1f} % "
        f"precision); localize, evaluate and label start from it"
    )
    return 0


def add_parser(sub: argparse._SubParsersAction[Parser]) -> None:
    from mapkit.cli.common import add_sensor_profile_option

    p = sub.add_parser(
        "index",
        help="build a map's fields and calibration once, into MAP.mapkit-index.npz",
        description="Build what localizing in a map needs at start-up (the refinement's distance "
        "fields, the search's pyramid, the scorer's tables, the confident rule's calibration on "
        "synthetic scans) into one file beside the map, keyed by the map's checksum, the scanner, the "
        "method, the surface and the calibration. mapkit localize finds it there (--index auto) and "
        "starts in well under a second; an index of another map or scanner is never used.",
        epilog=EXAMPLES,
        formatter_class=help_formatter(),
    )
    p.add_argument("map", type=Path, metavar="MAP", help="the map's YAML (a cleaned one: mapkit clean)")
    p.add_argument("-o", "--output", type=Path, help="the index file (default: MAP.mapkit-index.npz beside MAP)")
    add_scanner_options(p)
    p.add_argument(
        "--method", choices=["correlative", "retrieval"], default="correlative",
        help="the proposal stage localize will use (default %(default)s)",
    )  # fmt: skip
    p.add_argument(
        "--surface", choices=["auto", "centre", "boundary"], default="auto",
        help="the refinement's wall surface as in mapkit localize (auto: boundary when --scanner-from is a "
        "recording of mapkit simulate, else centre; default %(default)s)",
    )  # fmt: skip
    p.add_argument(
        "--calibration-scans", type=positive_int, default=400, metavar="N",
        help="synthetic scans to calibrate the confident rule on, as in localize (default %(default)s)",
    )  # fmt: skip
    add_sensor_profile_option(p, " for the calibration scans")
    p.add_argument("--force", action="store_true", help="replace an existing index file")
    add_run_options(p, "worker processes for the calibration")
    p.set_defaults(func=_cmd)
