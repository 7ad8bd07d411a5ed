"""``mapkit synth``: sample free-space poses and raycast their scans into a dataset directory."""

from __future__ import annotations

import argparse
import math
from pathlib import Path

from mapkit.cli.common import (
    Parser,
    add_effect_options,
    add_run_options,
    add_scanner_options,
    effects_from_args,
    help_formatter,
    map_or_default,
    non_negative_float,
    open_fraction,
    parse_polygon,
    positive_float,
    positive_int,
    say,
    scanner_from_args,
)
from mapkit.progress import bar_to

__all__ = ["add_parser"]


def _cmd_synth(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from mapkit.fileio import check_writable
    from mapkit.occupancy.occmap import load_map
    from mapkit.scans.sampling import region_mask_from_image, region_mask_from_polygon
    from mapkit.scans.synth import SynthOptions, synthesize
    from mapkit.workspace import record

    check_writable(args.output, force=args.force)  # before any work
    map_path = map_or_default(args.map)
    scanner = scanner_from_args(args)
    effects = effects_from_args(args, scanner)
    options = SynthOptions(
        n=args.n,
        heading=args.heading,
        clearance_m=args.clearance,
        unknown=args.unknown,
        sampling="grid" if args.grid_step is not None else "uniform",
        grid_step_m=args.grid_step,
        val_fraction=args.val_fraction,
        split_block_m=args.split_block,
        effects=effects,
        seed=args.seed,
    )
    m = load_map(map_path)
    region = None
    if args.region is not None:
        region = region_mask_from_polygon(m, parse_polygon(args.region))
    if args.region_mask is not None:
        mask = region_mask_from_image(m, args.region_mask)
        region = mask if region is None else region & mask
    say(f"map     {map_path}")
    say(
        f"scanner {scanner.name}: {scanner.beam_count} beams over {math.degrees(scanner.fov_rad):.1f} deg, "
        f"{scanner.range_min_m:g}-{scanner.range_max_m:g} m"
    )
    say(
        f"heading {options.resolved_heading(scanner)}, {options.n} scans, seed {options.seed} -> {args.output}"
    )
    with tqdm(total=options.n, unit="scan", unit_scale=True, desc="synth", disable=args.quiet) as bar:
        res = synthesize(
            m,
            scanner,
            args.output,
            options,
            region=region,
            force=args.force,
            threads=args.threads,
            progress=bar_to(bar),
        )
    say(
        f"wrote   {res.path}/ ({res.n} x {res.beams} ranges) in {res.seconds:.1f} s, "
        f"raycasting {res.rays_per_s / 1e6:.1f} M rays/s"
    )
    ws = record(dataset=res.path)
    say(f"recorded dataset in {ws.path}")
    return 0


def add_parser(sub: argparse._SubParsersAction[Parser]) -> None:
    p = sub.add_parser(
        "synth",
        help="sample free-space poses and raycast scans into a dataset",
        description="Sample poses uniformly in the free space of a map (with a clearance from walls), "
        "raycast a scan at each for your LiDAR, and write a dataset directory: ranges.npy, poses.npy, "
        "split.npy (random), split_spatial.npy (held-out blocks), meta.json and preview.png. The same map, "
        "options and seed give a byte-identical ranges.npy.",
        epilog="examples:\n"
        "  mapkit synth --n 50000                      # bundled apartment (or the map in mapkit.yaml), paper scanner\n"
        "  mapkit synth --map clean.yaml --n 50000 --scanner hokuyo-utm-30lx --heading uniform --seed 1 -o data/a\n"
        "  mapkit synth --map clean.yaml --scanner-from run.mcap --obstacles 0.5 --noise-sigma 0.01 -o data/b\n"
        "  mapkit synth --beams 720 --fov-deg 360 --range-max 12 --dropout 0.02 -o data/c",
        formatter_class=help_formatter(),
    )
    p.add_argument(
        "--map",
        type=Path,
        help="map YAML (default: the cleaned map in mapkit.yaml, else the bundled apartment)",
    )
    p.add_argument("--n", type=positive_int, default=50_000, help="number of scans (default %(default)s)")
    p.add_argument(
        "-o",
        "--output",
        type=Path,
        default=Path("dataset"),
        help="output directory, made with its missing parents (default %(default)s)",
    )
    p.add_argument("--force", action="store_true", help="replace an existing output directory")
    add_run_options(p, "raycasting threads")
    add_scanner_options(p)
    g = p.add_argument_group("poses and splits")
    g.add_argument(
        "--heading",
        choices=["auto", "fixed", "uniform"],
        default="auto",
        help="fixed (the paper's canonical orientation) or uniform yaw; auto: fixed for 360 deg "
        "scanners, uniform otherwise (default)",
    )
    g.add_argument(
        "--clearance",
        type=non_negative_float,
        default=0.2,
        metavar="M",
        help="minimum distance to walls (default %(default)s m)",
    )
    g.add_argument(
        "--unknown",
        choices=["occupied", "free", "no_return"],
        default="occupied",
        help="what a ray reaching an unknown cell measures: a return there (occupied), nothing there and "
        "it goes on (free), or no return at all (no_return: what a real scanner saw while mapping)"
    )
    g.add_argument(
        "--region", metavar="X,Y;X,Y;...", help="sample only inside this polygon (map frame, metres)"
    )
    g.add_argument(
        "--region-mask", type=Path, metavar="PNG", help="sample only where this map-sized image is non-zero"
    )
    g.add_argument(
        "--grid-step",
        type=positive_float,
        metavar="M",
        help="poses on a regular grid of this step instead of random",
    )
    g.add_argument(
        "--val-fraction",
        type=open_fraction,
        default=0.2,
        metavar="F",
        help="validation share of both splits (default %(default)s)",
    )
    g.add_argument(
        "--split-block",
        type=positive_float,
        default=2.0,
        metavar="M",
        help="block size of the spatially disjoint split (default %(default)s m)",
    )
    g = p.add_argument_group("sensor effects (all off by default)")
    add_effect_options(g, "fraction of scans with unmapped people and boxes near the robot")
    p.set_defaults(func=_cmd_synth)
