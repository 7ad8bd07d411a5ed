"""The ``mapkit`` command line: a thin layer over the library functions.

Every command turns a :class:`~mapkit.errors.MapkitError` into one line on stderr and exit
code 2; usage errors also exit 2 with one line. Commands print the files they read and
wrote, and record their outputs in ``mapkit.yaml`` (see :mod:`mapkit.workspace`).
"""

from __future__ import annotations

import argparse
import math
import os
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, NoReturn

from mapkit import __version__
from mapkit.errors import MapkitError, UsageError

__all__ = ["main"]

if TYPE_CHECKING:
    from mapkit.effects import SensorEffects
    from mapkit.scanner import ScannerModel as ScannerModelT

Handler = Callable[[argparse.Namespace], int]


class _Parser(argparse.ArgumentParser):
    """argparse with one-line errors and exit code 2."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message} (see '{self.prog} --help')\n")


def _fmt() -> type[argparse.RawDescriptionHelpFormatter]:
    return argparse.RawDescriptionHelpFormatter


def _say(msg: str) -> None:
    print(msg, flush=True)


def _given_or_recorded(given: Path | None, entries: tuple[str, ...], what: str, usage: str) -> Path:
    """``given``, else the first of ``entries`` recorded in mapkit.yaml, else a one-line UsageError."""
    if given is not None:
        return given
    from mapkit.workspace import load_workspace

    ws = load_workspace()
    for entry in entries:
        recorded: Path | None = getattr(ws, entry)
        if recorded is not None:
            return recorded
    raise UsageError(f"no {what} given and none recorded in mapkit.yaml: {usage}")


# ----------------------------------------------------------------- info


def _cmd_info(args: argparse.Namespace) -> int:
    from mapkit.info import map_info
    from mapkit.occmap import load_map

    path = _given_or_recorded(args.map, ("clean_map", "map"), "map", "mapkit info MAP.yaml")
    for line in map_info(load_map(path)).lines():
        _say(line)
    return 0


def _add_info(sub: argparse._SubParsersAction[_Parser]) -> None:
    p = sub.add_parser(
        "info",
        help="describe a map_server map",
        description="Print a map's size, resolution, origin, free/occupied/unknown areas, "
        "connected free regions and dominant wall direction.",
        epilog="examples:\n  mapkit info maps/apartment.yaml\n"
        "  mapkit info          # the map recorded in mapkit.yaml",
        formatter_class=_fmt(),
    )
    p.add_argument("map", nargs="?", type=Path, help="map YAML (default: the cleaned map in mapkit.yaml)")
    p.set_defaults(func=_cmd_info)


# ---------------------------------------------------------------- clean


def _cmd_clean(args: argparse.Namespace) -> int:
    from mapkit.clean import CleanOptions, clean_map_file, load_segments, parse_segment
    from mapkit.workspace import record

    src = _given_or_recorded(args.map, ("map",), "map", "mapkit clean MAP.yaml")
    segments = [parse_segment(s) for s in args.close]
    if args.doors_file is not None:
        segments.extend(load_segments(args.doors_file))
    options = CleanOptions(
        thresholds=_parse_thresholds(args.thresholds),
        denoise=not args.no_denoise,
        speck_area_m2=args.speck_area,
        hole_area_m2=args.hole_area,
        close_segments_m=tuple(segments),
        deskew=not args.no_deskew,
        deskew_deg=args.deskew_deg,
        close_doorways=not args.no_close_doorways,
        door_width_m=args.door_width,
        close_interior_doorways=args.close_interior_doorways,
        remove_leaks=not args.no_leaks,
        leak_width_m=args.leak_width,
        min_region_area_m2=args.min_region_area,
        thicken_m=args.thicken,
        crop=not args.no_crop,
        crop_margin_m=args.crop_margin,
    )
    _say(f"input   {src}")
    out = clean_map_file(
        src,
        args.output,
        options=options,
        report_path=args.report,
        picture_path=args.picture,
        force=args.force,
    )
    res = out.result
    for step in res.steps:
        _say(f"  {step.name:<15} {step.pixels_changed:>9} px changed")
    _say(
        f"deskew  {res.deskew_deg:+.2f} deg"
        + (
            f" (a second wall direction at {res.secondary_wall_deg:+.2f} deg was not aligned)"
            if res.secondary_wall_deg is not None
            else ""
        )
    )
    for d in res.doors[:5]:
        _say(
            f"door    ({d.x1_m:.2f}, {d.y1_m:.2f}) - ({d.x2_m:.2f}, {d.y2_m:.2f}) m, "
            f"{d.width_m:.2f} m wide [{d.kind}]"
        )
    if len(res.doors) > 5:
        _say(f"        ... and {len(res.doors) - 5} more doors (listed in the report)")
    t = res.T_clean_source
    _say(f"T_clean_source  [{t.x_m:.4f}, {t.y_m:.4f}, {t.yaw_rad:.6f}]  ({res.seconds:.2f} s)")
    _say(f"wrote   {out.yaml_path}, {out.image_path.name}")
    _say(f"wrote   {out.report_path}")
    _say(f"wrote   {out.picture_path}")
    ws = record(map=src, clean_map=out.yaml_path)
    _say(f"recorded map and clean_map in {ws.path}")
    return 0


def _parse_thresholds(text: str) -> str | tuple[float, float]:
    if text in ("auto", "yaml"):
        return text
    parts = text.replace(" ", "").split(",")
    try:
        occ, free = (float(v) for v in parts)
    except ValueError:
        raise UsageError(
            f"--thresholds expects auto, yaml or OCC,FREE (e.g. 0.65,0.196), got {text!r}"
        ) from None
    return occ, free


def _add_clean(sub: argparse._SubParsersAction[_Parser]) -> None:
    from mapkit.clean import CleanOptions

    d = CleanOptions()
    p = sub.add_parser(
        "clean",
        help="clean a SLAM map: noise, ray leaks, deskew, doorways, crop",
        description="Clean a map_server occupancy map (GMapping, slam_toolbox, Cartographer): remove "
        "noise, close doorways, deskew the walls onto the axes, remove free space that leaked "
        "outside the building, crop. Writes the cleaned map (YAML + PGM), a JSON report and a "
        "before/after PNG. The cleaned YAML keeps T_clean_source, the transform from the source "
        "map frame into the cleaned frame, under its 'mapkit:' key. Every step is on by default.",
        epilog="examples:\n"
        "  mapkit clean map.yaml                       # writes map_clean.yaml beside map.yaml\n"
        "  mapkit clean map.yaml -o clean.yaml --door-width 1.2\n"
        "  mapkit clean map.yaml --close 1.0,2.0,1.9,2.0 --close 4,0.5,4,1.4   # source-frame metres\n"
        "  mapkit clean map.yaml --no-deskew --thicken 0.05 --force",
        formatter_class=_fmt(),
    )
    p.add_argument("map", nargs="?", type=Path, help="input map YAML (default: the map in mapkit.yaml)")
    p.add_argument("-o", "--output", type=Path, help="output map YAML (default: <input>_clean.yaml)")
    p.add_argument("--report", type=Path, help="JSON report (default: <output>.json)")
    p.add_argument("--picture", type=Path, help="before/after PNG (default: <output>_before_after.png)")
    p.add_argument("--force", action="store_true", help="overwrite existing outputs (never the input)")
    p.add_argument(
        "--thresholds",
        default="auto",
        metavar="auto|yaml|OCC,FREE",
        help="how to read the source image: auto (default: a flat grey background is unknown, "
        "darker greys are walls), yaml (map_server's reading with the YAML thresholds), or "
        "explicit occupied,free probabilities",
    )
    g = p.add_argument_group("noise")
    g.add_argument("--no-denoise", action="store_true", help="keep specks, holes and salt")
    g.add_argument(
        "--speck-area",
        type=float,
        default=d.speck_area_m2,
        metavar="M2",
        help="occupied specks smaller than this are removed (m², default %(default)s)",
    )
    g.add_argument(
        "--hole-area",
        type=float,
        default=d.hole_area_m2,
        metavar="M2",
        help="holes/islands smaller than this are filled (m², default %(default)s)",
    )
    g = p.add_argument_group("doorways")
    g.add_argument(
        "--close",
        action="append",
        default=[],
        metavar="X1,Y1,X2,Y2",
        help="close this segment (metres, source map frame); repeatable",
    )
    g.add_argument(
        "--doors-file",
        type=Path,
        metavar="YAML",
        help="segments to close from a YAML list of [x1, y1, x2, y2]",
    )
    g.add_argument("--no-close-doorways", action="store_true", help="do not close doorways automatically")
    g.add_argument(
        "--door-width",
        type=float,
        default=d.door_width_m,
        metavar="M",
        help="wall gaps narrower than this are doorways (m, default %(default)s)",
    )
    g.add_argument(
        "--close-interior-doorways",
        action="store_true",
        help="also close doorways between rooms, not only those leading outside",
    )
    g = p.add_argument_group("deskew")
    g.add_argument("--no-deskew", action="store_true", help="keep the map's rotation")
    g.add_argument(
        "--deskew-deg",
        type=float,
        metavar="DEG",
        help="remove this wall angle instead of estimating it (degrees, map frame)",
    )
    g = p.add_argument_group("ray leaks")
    g.add_argument("--no-leaks", action="store_true", help="keep free space outside the building")
    g.add_argument(
        "--leak-width",
        type=float,
        default=d.leak_width_m,
        metavar="M",
        help="free passages narrower than this that lead outside are leaks (m, default %(default)s)",
    )
    g.add_argument(
        "--min-region-area",
        type=float,
        default=d.min_region_area_m2,
        metavar="M2",
        help="smaller free regions (other than the largest) are dropped (m², default %(default)s)",
    )
    g = p.add_argument_group("walls and extent")
    g.add_argument(
        "--thicken",
        type=float,
        default=d.thicken_m,
        metavar="M",
        help="grow walls by this much (m, default %(default)s = off)",
    )
    g.add_argument("--no-crop", action="store_true", help="keep the full image extent")
    g.add_argument(
        "--crop-margin",
        type=float,
        default=d.crop_margin_m,
        metavar="M",
        help="margin around the content when cropping (m, default %(default)s)",
    )
    p.set_defaults(func=_cmd_clean)


# ------------------------------------------------------------- generate


def _parse_size(text: str) -> tuple[float, float]:
    parts = text.lower().replace(" ", "").split("x")
    try:
        w, h = (float(v) for v in parts)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected WIDTHxHEIGHT in metres, e.g. 12x16, got {text!r}"
        ) from None
    return w, h


def _cmd_generate(args: argparse.Namespace) -> int:
    from mapkit.fileio import check_writable
    from mapkit.generate import generate_apartment
    from mapkit.occmap import save_map
    from mapkit.workspace import record

    out: Path = args.output
    check_writable(out, force=args.force)
    m = generate_apartment(
        args.rooms,
        size_m=args.size,
        seed=args.seed,
        resolution_m=args.resolution,
        wall_thickness_m=args.wall_thickness,
        door_width_m=args.door_width,
    )
    yaml_path, image_path = save_map(m, out, force=args.force)
    _say(
        f"apartment {args.rooms} rooms, {args.size[0]:g} x {args.size[1]:g} m, seed {args.seed}: "
        f"{m.width_px} x {m.height_px} px at {m.resolution_m:g} m/px"
    )
    _say(f"wrote   {yaml_path}, {image_path.name}")
    ws = record(map=yaml_path, clean_map=yaml_path)
    _say(f"recorded map and clean_map in {ws.path}")
    return 0


def _add_generate(sub: argparse._SubParsersAction[_Parser]) -> None:
    p = sub.add_parser(
        "generate",
        help="generate a random apartment map (the paper's section 4)",
        description="Generate a random apartment layout with a set number of rooms of slightly varying "
        "sizes, walls and doorways, written as a map_server map (trinary PGM + YAML). The same seed "
        "gives the same map.",
        epilog="examples:\n"
        "  mapkit generate -o apartment.yaml\n"
        "  mapkit generate --rooms 7 --seed 3 --size 12x16 -o maps/apartment_7rooms.yaml\n"
        "  mapkit generate --rooms 3 --resolution 0.025 -o fine.yaml",
        formatter_class=_fmt(),
    )
    p.add_argument("--rooms", type=int, default=5, help="number of rooms (default %(default)s)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default %(default)s)")
    p.add_argument(
        "--size",
        type=_parse_size,
        default=(12.0, 16.0),
        metavar="WxH",
        help="apartment size in metres (default 12x16)",
    )
    p.add_argument(
        "--resolution", type=float, default=0.05, metavar="M", help="m per pixel (default %(default)s)"
    )
    p.add_argument(
        "--wall-thickness",
        type=float,
        default=0.1,
        metavar="M",
        help="wall thickness (default %(default)s m)",
    )
    p.add_argument(
        "--door-width", type=float, default=0.9, metavar="M", help="doorway width (default %(default)s m)"
    )
    p.add_argument(
        "-o", "--output", type=Path, default=Path("apartment.yaml"), help="output YAML (default %(default)s)"
    )
    p.add_argument("--force", action="store_true", help="overwrite existing files")
    p.set_defaults(func=_cmd_generate)


# ---------------------------------------------------------------- synth


def _parse_polygon(text: str) -> list[tuple[float, float]]:
    try:
        pts = [tuple(float(v) for v in pair.split(",")) for pair in text.replace(" ", "").split(";") if pair]
    except ValueError:
        pts = []
    if len(pts) < 3 or any(len(p) != 2 for p in pts):
        raise UsageError(f"--region expects at least 3 points x,y;x,y;x,y in metres, got {text!r}")
    return [(p[0], p[1]) for p in pts]


def _scanner_from_args(args: argparse.Namespace) -> ScannerModelT:
    from mapkit.scanner import ScannerModel, scanner_preset

    if args.scanner_from is not None:
        from mapkit.bags import scanner_from_bag

        base = scanner_from_bag(args.scanner_from, args.scan_topic)
    else:
        base = scanner_preset(args.scanner)
    if args.beams is None and args.fov_deg is None and args.range_min is None and args.range_max is None:
        return base
    beams = args.beams if args.beams is not None else base.beam_count
    fov = math.radians(args.fov_deg) if args.fov_deg is not None else base.fov_rad
    if beams < 1:
        raise UsageError(f"--beams must be at least 1, got {beams}")
    if not 0 < fov <= 2 * math.pi + 1e-9:
        raise UsageError(f"--fov-deg must lie in (0, 360], got {math.degrees(fov):g}")
    # fov = beams * increment (each beam covers one increment); a full circle keeps the preset's
    # first beam, a partial one is centred on the heading
    increment = fov / beams
    full = abs(fov - 2 * math.pi) < 1e-9
    start = (
        float(base.angles_rad[0])
        if full and base.is_full_circle
        else (-math.pi if full else -fov / 2 + increment / 2)
    )
    return ScannerModel.from_increment(
        f"{base.name} (custom)",
        start,
        increment,
        beams,
        args.range_min if args.range_min is not None else base.range_min_m,
        args.range_max if args.range_max is not None else base.range_max_m,
        no_return=base.no_return,
        T_base_laser=base.T_base_laser,
    )


def _cmd_synth(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from mapkit.generate import bundled_map_path
    from mapkit.occmap import load_map
    from mapkit.sampling import region_mask_from_image, region_mask_from_polygon
    from mapkit.synth import SynthOptions, synthesize
    from mapkit.workspace import load_workspace, record

    map_path = args.map
    if map_path is None:
        ws = load_workspace()
        map_path = ws.clean_map or bundled_map_path("apartment")
    scanner = _scanner_from_args(args)
    effects = _effects_from_args(args)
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
        region = region_mask_from_polygon(m, _parse_polygon(args.region))
    if args.region_mask is not None:
        mask = region_mask_from_image(m, args.region_mask)
        region = mask if region is None else region & mask
    _say(f"map     {map_path}")
    _say(
        f"scanner {scanner.name}: {scanner.beam_count} beams over {math.degrees(scanner.fov_rad):.1f} deg, "
        f"{scanner.range_min_m:g}-{scanner.range_max_m:g} m"
    )
    _say(
        f"heading {options.resolved_heading(scanner)}, {options.n} scans, seed {options.seed} -> {args.output}"
    )
    with tqdm(total=options.n, unit="scan", unit_scale=True, desc="synth", disable=args.quiet) as bar:

        def progress(done: int) -> None:
            bar.update(done - bar.n)

        res = synthesize(
            m,
            scanner,
            args.output,
            options,
            region=region,
            force=args.force,
            threads=args.threads,
            progress=progress,
        )
    _say(
        f"wrote   {res.path}/ ({res.n} x {res.beams} ranges) in {res.seconds:.1f} s, "
        f"raycasting {res.rays_per_s / 1e6:.1f} M rays/s"
    )
    ws = record(dataset=res.path)
    _say(f"recorded dataset in {ws.path}")
    return 0


def _add_synth(sub: argparse._SubParsersAction[_Parser]) -> None:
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
        formatter_class=_fmt(),
    )
    p.add_argument(
        "--map",
        type=Path,
        help="map YAML (default: the cleaned map in mapkit.yaml, else the bundled apartment)",
    )
    p.add_argument("--n", type=int, default=50_000, help="number of scans (default %(default)s)")
    p.add_argument(
        "-o", "--output", type=Path, default=Path("dataset"), help="output directory (default %(default)s)"
    )
    p.add_argument("--force", action="store_true", help="replace an existing output directory")
    p.add_argument("--seed", type=int, default=0, help="random seed (default %(default)s)")
    p.add_argument("--threads", type=int, help="raycasting threads (default: the idle cores)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    g = p.add_argument_group("scanner")
    src = g.add_mutually_exclusive_group()
    src.add_argument(
        "--scanner",
        default="paper",
        metavar="PRESET",
        help="a preset: paper, rplidar-a1, rplidar-a2, hokuyo-utm-30lx, sick-lms200, sick-lms291 "
        "(default %(default)s)",
    )
    src.add_argument(
        "--scanner-from",
        type=Path,
        metavar="BAG",
        help="the model of the first sensor_msgs/LaserScan in a recorded bag (.bag, .mcap, ROS 2 dir)",
    )
    g.add_argument("--scan-topic", help="LaserScan topic for --scanner-from (default: the only one)")
    g.add_argument("--beams", type=int, help="override the beam count")
    g.add_argument(
        "--fov-deg", type=float, help="override the field of view (degrees, centred on the heading)"
    )
    g.add_argument("--range-min", type=float, metavar="M", help="override the minimum range")
    g.add_argument("--range-max", type=float, metavar="M", help="override the maximum range")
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
        type=float,
        default=0.2,
        metavar="M",
        help="minimum distance to walls (default %(default)s m)",
    )
    g.add_argument(
        "--unknown", choices=["occupied", "free"], default="occupied", help="how rays treat unknown cells"
    )
    g.add_argument(
        "--region", metavar="X,Y;X,Y;...", help="sample only inside this polygon (map frame, metres)"
    )
    g.add_argument(
        "--region-mask", type=Path, metavar="PNG", help="sample only where this map-sized image is non-zero"
    )
    g.add_argument(
        "--grid-step", type=float, metavar="M", help="poses on a regular grid of this step instead of random"
    )
    g.add_argument(
        "--val-fraction",
        type=float,
        default=0.2,
        help="validation share of both splits (default %(default)s)",
    )
    g.add_argument(
        "--split-block",
        type=float,
        default=2.0,
        metavar="M",
        help="block size of the spatially disjoint split (default %(default)s m)",
    )
    g = p.add_argument_group("sensor effects (all off by default)")
    _add_effect_options(g, "fraction of scans with unmapped people and boxes near the robot")
    p.set_defaults(func=_cmd_synth)


def _add_effect_options(g: argparse._ArgumentGroup, obstacles_help: str) -> None:
    """The sensor-effect options that ``mapkit synth`` and ``mapkit simulate`` share."""
    g.add_argument("--noise-sigma", type=float, default=0.0, metavar="M", help="Gaussian range noise sigma")
    g.add_argument(
        "--noise-rel", type=float, default=0.0, metavar="F", help="range noise sigma proportional to range"
    )
    g.add_argument(
        "--dropout", type=float, default=0.0, metavar="P", help="probability that a beam returns nothing"
    )
    g.add_argument(
        "--spurious", type=float, default=0.0, metavar="P", help="probability of a spurious short return"
    )
    g.add_argument(
        "--quantization", type=float, default=0.0, metavar="M", help="round ranges to multiples of this"
    )
    g.add_argument("--obstacles", type=float, default=0.0, metavar="F", help=obstacles_help)


def _effects_from_args(args: argparse.Namespace) -> SensorEffects:
    """The :class:`~mapkit.effects.SensorEffects` of :func:`_add_effect_options`' options."""
    from mapkit.effects import SensorEffects

    return SensorEffects(
        noise_sigma_m=args.noise_sigma,
        noise_sigma_rel=args.noise_rel,
        dropout_prob=args.dropout,
        spurious_prob=args.spurious,
        quantization_m=args.quantization,
        obstacle_fraction=args.obstacles,
    )


# ------------------------------------------------------------- simulate


def _parse_xy(text: str) -> tuple[float, float]:
    try:
        x, y = (float(v) for v in text.replace(" ", "").split(","))
    except ValueError:
        raise UsageError(f"--start expects X,Y in metres (map frame), e.g. 2.5,3.0, got {text!r}") from None
    return x, y


def _cmd_simulate(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from mapkit.fileio import check_writable
    from mapkit.generate import bundled_map_path
    from mapkit.occmap import load_map
    from mapkit.simulate import SimulateOptions, simulate
    from mapkit.workspace import load_workspace

    out: Path = args.output
    if out.suffix != ".mcap":
        raise UsageError(f"{out}: the recording is a bare MCAP file; name it *.mcap")
    check_writable(out, force=args.force)
    map_path = args.map
    if map_path is None:
        ws = load_workspace()
        map_path = ws.clean_map or bundled_map_path("apartment")
    scanner = _scanner_from_args(args)
    effects = _effects_from_args(args)
    options = SimulateOptions(
        duration_s=args.duration,
        n_scans=args.scans,
        rate_hz=args.rate,
        speed_m_s=args.speed,
        clearance_m=args.clearance,
        unknown=args.unknown,
        start_xy=_parse_xy(args.start) if args.start is not None else None,
        people=args.people,
        boxes=args.boxes,
        effects=effects,
        seed=args.seed,
    )
    m = load_map(map_path)
    _say(f"map     {map_path}")
    _say(
        f"scanner {scanner.name}: {scanner.beam_count} beams over {math.degrees(scanner.fov_rad):.1f} deg, "
        f"{scanner.range_min_m:g}-{scanner.range_max_m:g} m"
    )
    _say(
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
    _say(
        f"drove   {res.length_m:.1f} m in {res.duration_s:.1f} s"
        + (
            f", {res.obstacles_placed} unmapped obstacles standing"
            + (f" ({res.obstacles_unplaced} found no room)" if res.obstacles_unplaced else "")
            if options.people or options.boxes
            else ""
        )
    )
    _say(
        f"wrote   {res.path} (/scan {res.n} x {res.beams}, /ground_truth, /tf, /tf_static) in {res.seconds:.1f} s"
    )
    return 0


def _add_simulate(sub: argparse._SubParsersAction[_Parser]) -> None:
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
        formatter_class=_fmt(),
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
    p.add_argument("--seed", type=int, default=0, help="random seed (default %(default)s)")
    p.add_argument("--threads", type=int, help="raycasting threads (default: the idle cores)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    g = p.add_argument_group("scanner")
    src = g.add_mutually_exclusive_group()
    src.add_argument(
        "--scanner",
        default="paper",
        metavar="PRESET",
        help="a preset: paper, lds-01, rplidar-a1, rplidar-a2, hokuyo-utm-30lx, sick-lms200, sick-lms291 "
        "(default %(default)s)",
    )
    src.add_argument(
        "--scanner-from",
        type=Path,
        metavar="BAG",
        help="the model (and mount) of the first sensor_msgs/LaserScan in a recorded bag (.bag, .mcap, ROS 2 dir)",
    )
    g.add_argument("--scan-topic", help="LaserScan topic for --scanner-from (default: the only one)")
    g.add_argument("--beams", type=int, help="override the beam count")
    g.add_argument(
        "--fov-deg", type=float, help="override the field of view (degrees, centred on the heading)"
    )
    g.add_argument("--range-min", type=float, metavar="M", help="override the minimum range")
    g.add_argument("--range-max", type=float, metavar="M", help="override the maximum range")
    g = p.add_argument_group("the drive")
    when = g.add_mutually_exclusive_group()
    when.add_argument(
        "--duration",
        type=float,
        default=60.0,
        metavar="S",
        help="length of the recording (default %(default)s s)",
    )
    when.add_argument("--scans", type=int, metavar="N", help="number of scans (instead of --duration)")
    g.add_argument(
        "--rate", type=float, default=10.0, metavar="HZ", help="scan rate (default %(default)s Hz)"
    )
    g.add_argument(
        "--speed", type=float, default=0.5, metavar="M_S", help="driving speed (default %(default)s m/s)"
    )
    g.add_argument(
        "--clearance",
        type=float,
        default=0.3,
        metavar="M",
        help="the robot never comes closer to a wall or unknown cell (default %(default)s m)",
    )
    g.add_argument(
        "--start",
        metavar="X,Y",
        help="start here (map frame, metres; default: a random spot of the largest free region)",
    )
    g.add_argument(
        "--unknown", choices=["occupied", "free"], default="occupied", help="how rays treat unknown cells"
    )
    g = p.add_argument_group("sensor effects and unmapped obstacles (all off by default)")
    _add_effect_options(
        g, "fraction of scans with random unmapped people and boxes near the robot (as in synth)"
    )
    g.add_argument(
        "--people", type=int, default=0, metavar="N", help="people standing near the route for the whole run"
    )
    g.add_argument(
        "--boxes", type=int, default=0, metavar="N", help="boxes standing near the route for the whole run"
    )
    p.set_defaults(func=_cmd_simulate)


# ---------------------------------------------------------------- train


def _int_tuple(option: str, text: str | None) -> tuple[int, ...] | None:
    """``"16,32,64"`` -> ``(16, 32, 64)``; a clear error for anything else."""
    if text is None:
        return None
    try:
        values = tuple(int(v) for v in text.split(","))
    except ValueError:
        raise UsageError(f"{option} must be whole numbers separated by commas, got {text!r}") from None
    if not values or min(values) < 1:
        raise UsageError(f"{option} must be positive whole numbers, got {text!r}")
    return values


def _train_effects(args: argparse.Namespace) -> SensorEffects | None:
    """The on-the-fly sensor effects of ``mapkit train`` (None: the preset's, i.e. none)."""
    from mapkit.effects import SensorEffects

    given = {
        "noise_sigma_m": args.aug_noise_sigma,
        "dropout_prob": args.aug_dropout,
        "spurious_prob": args.aug_spurious,
        "obstacle_fraction": args.aug_obstacles,
    }
    given = {k: v for k, v in given.items() if v is not None}
    return SensorEffects(**given) if given else None


def _cmd_train(args: argparse.Namespace) -> int:
    from mapkit.threads import choose_threads
    from mapkit.train.loop import UNLIMITED_EPOCHS, TrainConfig, last_path, train
    from mapkit.workspace import record

    dataset = _given_or_recorded(args.dataset, ("dataset",), "dataset", "mapkit train DATASET -o model.pt")
    out: Path = args.output
    if args.resume and args.force:
        raise UsageError("--resume and --force do not go together (--force starts over)")
    if args.resume:
        if not last_path(out).exists():
            raise UsageError(f"--resume: {last_path(out)} does not exist (nothing to resume)")
    elif (out.exists() or last_path(out).exists()) and not args.force:
        raise UsageError(f"{out}: already exists (use --force to overwrite or --resume to continue)")
    if args.threads is not None and args.threads < 1:
        raise UsageError(f"--threads must be >= 1, got {args.threads}")
    config = TrainConfig.preset_config(
        args.preset,
        epochs=args.epochs,
        time_budget_min=args.time_budget_min,
        split=args.split,
        seed=args.seed,
        device=args.device,
        threads=choose_threads(args.threads),
        batch_size=args.batch_size,
        lr=args.lr,
        precision=args.precision,
        arch=args.arch,
        filters=_int_tuple("--filters", args.filters),
        blocks_per_stage=args.blocks_per_stage,
        fresh_poses=True if args.fresh_poses else None,
        augment=_train_effects(args),
    )
    if args.resume:  # the saved config wins; epochs, budget, device and threads may change
        from mapkit.train.checkpoint import load_checkpoint
        from mapkit.train.loop import resolve_config

        config = resolve_config(config, load_checkpoint(last_path(out)))
    rank0 = int(os.environ.get("RANK", "0")) == 0  # under torchrun only rank 0 talks
    say = _say if rank0 else (lambda _msg: None)
    say(f"dataset {dataset}")
    say(
        f"preset  {config.preset}: "
        + ("epochs until the budget" if config.epochs == UNLIMITED_EPOCHS else f"{config.epochs} epochs")
        + (f", budget {config.time_budget_min:g} min" if config.time_budget_min else "")
        + f", batch {config.batch_size}, {config.optimizer} lr {config.lr:g}, split {config.split}, "
        f"seed {config.seed}, {config.threads} threads"
        + (f", resuming from {last_path(out)}" if args.resume else "")
    )
    if config.fresh_poses or not config.augment.is_noop():
        default = type(config.augment)().as_dict()
        fx = {k: v for k, v in config.augment.as_dict().items() if v != default[k]}
        say(
            f"data    {'fresh poses every epoch' if config.fresh_poses else 'stored scans'}; effects {fx or 'none'}"
        )
    res = train(dataset, out, config, resume=args.resume, progress=not args.quiet and rank0)
    f = res.final
    say(
        f"trained {res.epochs} epochs ({res.stopped}) in {res.seconds:.1f} s, {res.samples_per_s:.0f} samples/s; "
        f"best val mean {res.best_val_m * 100:.2f} cm; last: mean {f.get('val_mean_m', math.nan) * 100:.2f} cm, "
        f"median {f.get('val_median_m', math.nan) * 100:.2f}, p90 {f.get('val_p90_m', math.nan) * 100:.2f}, "
        f"p99 {f.get('val_p99_m', math.nan) * 100:.2f} cm"
    )
    say(f"wrote   {res.best_path} (best), {res.last_path} (last), {res.history_path}")
    if rank0:
        ws = record(model=res.best_path)
        say(f"recorded model in {ws.path}")
    return 0


def _add_train(sub: argparse._SubParsersAction[_Parser]) -> None:
    p = sub.add_parser(
        "train",
        help="train the pose network on a synth dataset",
        description="Train the pose network (the paper's residual 1D CNN) on a `mapkit synth` dataset. "
        "Writes the best checkpoint to -o, the latest to its .last.pt sibling (what --resume continues) "
        "and the per-epoch history to its .history.json sibling, every epoch and atomically. Validation "
        "reports mean, median, p90 and p99 position error in metres. Heading known (the paper's setting).",
        epilog="examples:\n"
        "  mapkit train -o model.pt                          # the dataset in mapkit.yaml, fast preset\n"
        "  mapkit train data/apartment -o model.pt --time-budget-min 15\n"
        "  mapkit train data/apartment -o paper.pt --preset paper --device cuda\n"
        "  mapkit train data/apartment -o model.pt --resume  # continue a killed run\n"
        "  mapkit train data/office -o robust.pt --fresh-poses --aug-noise-sigma 0.02 --aug-obstacles 0.3\n"
        "  torchrun --nproc_per_node 2 -m mapkit.train data/apartment -o model.pt  # DDP, 2 processes",
        formatter_class=_fmt(),
    )
    p.add_argument(
        "dataset", nargs="?", type=Path, help="dataset directory (default: the one in mapkit.yaml)"
    )
    p.add_argument(
        "-o", "--output", type=Path, default=Path("model.pt"), help="checkpoint (default %(default)s)"
    )
    p.add_argument(
        "--preset",
        choices=["fast", "paper"],
        default="fast",
        help="fast: AdamW, batch 128, one-cycle, a smaller network (default); paper: the paper's recipe "
        "(Adam lr 1e-3, batch 50, MSE, 500 epochs)",
    )
    p.add_argument("--epochs", type=int, help="number of epochs (default: the preset's)")
    p.add_argument("--time-budget-min", type=float, metavar="M", help="stop after M minutes of training")
    p.add_argument("--split", choices=["random", "spatial"], default="random", help="validation split")
    p.add_argument("--seed", type=int, default=0, help="random seed (default %(default)s)")
    p.add_argument("--device", choices=["auto", "cpu", "cuda"], default="auto", help="default %(default)s")
    p.add_argument("--threads", type=int, help="torch CPU threads (default: the idle cores)")
    p.add_argument("--batch-size", type=int, metavar="N", help="global batch size (default: the preset's)")
    p.add_argument("--lr", type=float, metavar="LR", help="(peak) learning rate (default: the preset's)")
    p.add_argument(
        "--precision",
        choices=["auto", "fp32", "bf16"],
        help="bf16 autocast; auto: on CUDA and on CPUs with native bf16 (default: the preset's)",
    )
    aug = p.add_argument_group("data beyond the stored scans (all off by default; docs/training.md)")
    aug.add_argument(
        "--fresh-poses",
        action="store_true",
        help="new training poses every epoch, raycast in the dataset's map",
    )
    aug.add_argument("--aug-noise-sigma", type=float, metavar="M", help="Gaussian range noise on every batch")
    aug.add_argument("--aug-dropout", type=float, metavar="P", help="probability that a beam returns nothing")
    aug.add_argument("--aug-spurious", type=float, metavar="P", help="probability of a spurious short return")
    aug.add_argument(
        "--aug-obstacles", type=float, metavar="F", help="fraction of scans with unmapped people and boxes"
    )
    net = p.add_argument_group("network (default: the preset's)")
    net.add_argument("--arch", choices=["resnet", "shallow"], help="the paper's resnet or its shallow model")
    net.add_argument("--filters", metavar="W,W,W", help="stage widths, e.g. 16,32,64 (shallow: one width)")
    net.add_argument("--blocks-per-stage", type=int, metavar="N", help="resnet blocks per stage (paper: 3)")
    p.add_argument("--resume", action="store_true", help="continue from the .last.pt checkpoint")
    p.add_argument("--force", action="store_true", help="overwrite an existing checkpoint")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_cmd_train)


# --------------------------------------------------------------- export


def _cmd_export(args: argparse.Namespace) -> int:
    from mapkit.train.export import export_onnx

    model = _given_or_recorded(args.model, ("model",), "model", "mapkit export MODEL.pt -o model.onnx")
    _say(f"model   {model}")
    out = export_onnx(model, args.output, force=args.force)
    _say(f"wrote   {out}")
    return 0


def _add_export(sub: argparse._SubParsersAction[_Parser]) -> None:
    p = sub.add_parser(
        "export",
        help="export a trained model to ONNX (preprocessing included)",
        description="Export a `mapkit train` checkpoint as one self-contained ONNX model for deployment. "
        "All preprocessing is inside the graph: input `ranges` is N x B float32 raw metres in the "
        "checkpoint's beam order (+inf or NaN for no return), plus `yaw_rad` (N, radians, map frame) "
        "for a known-heading model; output `pose` is N x 2 (x_m, y_m) in the map frame. The batch size "
        "N is free. The file's metadata records the mapkit version, beams, range_max_m and heading mode.",
        epilog="examples:\n"
        "  mapkit export -o model.onnx                  # the model in mapkit.yaml\n"
        "  mapkit export model.pt -o model.onnx\n"
        "  mapkit export model.pt -o model.onnx --force # overwrite an existing file",
        formatter_class=_fmt(),
    )
    p.add_argument("model", nargs="?", type=Path, help="checkpoint .pt (default: the one in mapkit.yaml)")
    p.add_argument(
        "-o", "--output", type=Path, default=Path("model.onnx"), help="ONNX file (default %(default)s)"
    )
    p.add_argument("--force", action="store_true", help="overwrite an existing output")
    p.set_defaults(func=_cmd_export)


# ------------------------------------------------------------------ main


def build_parser() -> _Parser:
    parser = _Parser(
        prog="mapkit",
        description="mapkit: stateless robot localization from one 2D LiDAR scan in a known map. "
        "Pipeline: map_server map -> mapkit clean -> mapkit synth -> mapkit train -> evaluate.",
        epilog="examples:\n  mapkit generate -o apartment.yaml\n  mapkit clean map.yaml\n"
        "  mapkit info map_clean.yaml\n  mapkit synth --n 50000\n\n"
        "Run 'mapkit COMMAND --help' for a command's options.",
        formatter_class=_fmt(),
    )
    parser.add_argument("--version", action="version", version=f"mapkit {__version__}")
    sub = parser.add_subparsers(title="commands", metavar="COMMAND", parser_class=_Parser)
    _add_info(sub)
    _add_clean(sub)
    _add_generate(sub)
    _add_synth(sub)
    _add_simulate(sub)
    _add_train(sub)
    _add_export(sub)
    return parser


def run(argv: Sequence[str] | None, parser: argparse.ArgumentParser, prog: str) -> int:
    """Parse and run; map known errors to one line and exit code 2."""
    args = parser.parse_args(argv)
    func: Handler | None = getattr(args, "func", None)
    if func is None:
        parser.print_help(sys.stderr)
        return 2
    try:
        return func(args)
    except MapkitError as err:
        print(f"{prog}: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"{prog}: interrupted", file=sys.stderr)
        return 130


def main(argv: Sequence[str] | None = None) -> int:
    return run(argv, build_parser(), "mapkit")


if __name__ == "__main__":
    sys.exit(main())
