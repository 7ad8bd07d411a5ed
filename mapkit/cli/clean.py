"""``mapkit clean``: a map_server map in, the cleaned map, its report and before/after picture out."""

from __future__ import annotations

import argparse
from pathlib import Path

from mapkit.cli.common import (
    Parser,
    finite_float,
    given_or_recorded,
    help_formatter,
    non_negative_float,
    say,
)
from mapkit.errors import UsageError

__all__ = ["add_parser"]


def _cmd_clean(args: argparse.Namespace) -> int:
    from mapkit.occupancy.clean import CleanOptions, clean_map_file, load_segments, parse_segment
    from mapkit.workspace import record

    src = given_or_recorded(args.map, ("map",), "map", "mapkit clean MAP.yaml")
    segments = [parse_segment(s) for s in args.close]
    if args.doors_file is not None:
        segments.extend(load_segments(args.doors_file))
    options = CleanOptions(
        thresholds=_parse_thresholds(args.thresholds),
        denoise=not args.no_denoise,
        speck_area_m2=args.speck_area,
        keep_free_specks=not args.remove_free_specks,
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
    say(f"input   {src}")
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
        say(f"  {step.name:<15} {step.pixels_changed:>9} px changed")
    say(
        f"deskew  {res.deskew_deg:+.2f} deg"
        + (
            f" (a second wall direction at {res.secondary_wall_deg:+.2f} deg was not aligned)"
            if res.secondary_wall_deg is not None
            else ""
        )
    )
    for d in res.doors[:5]:
        say(
            f"door    ({d.x1_m:.2f}, {d.y1_m:.2f}) - ({d.x2_m:.2f}, {d.y2_m:.2f}) m, "
            f"{d.width_m:.2f} m wide [{d.kind}]"
        )
    if len(res.doors) > 5:
        say(f"        ... and {len(res.doors) - 5} more doors (listed in the report)")
    t = res.T_clean_source
    say(f"T_clean_source  [{t.x_m:.4f}, {t.y_m:.4f}, {t.yaw_rad:.6f}]  ({res.seconds:.2f} s)")
    say(f"wrote   {out.yaml_path}, {out.image_path.name}")
    say(f"wrote   {out.report_path}")
    say(f"wrote   {out.picture_path}")
    ws = record(map=src, clean_map=out.yaml_path)
    say(f"recorded map and clean_map in {ws.path}")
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


def add_parser(sub: argparse._SubParsersAction[Parser]) -> None:
    from mapkit.occupancy.clean import CleanOptions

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
        formatter_class=help_formatter(),
    )
    p.add_argument("map", nargs="?", type=Path, help="input map YAML (default: the map in mapkit.yaml)")
    p.add_argument(
        "-o",
        "--output",
        type=Path,
        help="output map YAML, made with its missing parent directories (default: <input>_clean.yaml)",
    )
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
        type=non_negative_float,
        default=d.speck_area_m2,
        metavar="M2",
        help="occupied specks smaller than this in unknown space are removed (m², default %(default)s)",
    )
    g.add_argument(
        "--remove-free-specks",
        action="store_true",
        help="also remove specks and single occupied cells surrounded by free space (by default "
        "they are kept: a mapper leaves them where the scanner kept hitting something, a chair "
        "leg or a pole, which localization needs)",
    )
    g.add_argument(
        "--hole-area",
        type=non_negative_float,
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
        type=non_negative_float,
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
        type=finite_float,
        metavar="DEG",
        help="remove this wall angle instead of estimating it (degrees, map frame)",
    )
    g = p.add_argument_group("ray leaks")
    g.add_argument("--no-leaks", action="store_true", help="keep free space outside the building")
    g.add_argument(
        "--leak-width",
        type=non_negative_float,
        default=d.leak_width_m,
        metavar="M",
        help="free passages narrower than this that lead outside are leaks (m, default %(default)s)",
    )
    g.add_argument(
        "--min-region-area",
        type=non_negative_float,
        default=d.min_region_area_m2,
        metavar="M2",
        help="smaller free regions (other than the largest) are dropped (m², default %(default)s)",
    )
    g = p.add_argument_group("walls and extent")
    g.add_argument(
        "--thicken",
        type=non_negative_float,
        default=d.thicken_m,
        metavar="M",
        help="grow walls by this much (m, default %(default)s = off)",
    )
    g.add_argument("--no-crop", action="store_true", help="keep the full image extent")
    g.add_argument(
        "--crop-margin",
        type=non_negative_float,
        default=d.crop_margin_m,
        metavar="M",
        help="margin around the content when cropping (m, default %(default)s)",
    )
    p.set_defaults(func=_cmd_clean)
