"""``mapkit generate``: the paper's random apartments as map_server maps."""

from __future__ import annotations

import argparse
from pathlib import Path

from mapkit.cli.common import (
    Parser,
    help_formatter,
    non_negative_int,
    positive_float,
    positive_int,
    say,
)

__all__ = ["add_parser"]


def _parse_size(text: str) -> tuple[float, float]:
    parts = text.lower().replace(" ", "").split("x")
    try:
        w, h = (positive_float(v) for v in parts)
    except (ValueError, argparse.ArgumentTypeError):
        raise argparse.ArgumentTypeError(
            f"expected WIDTHxHEIGHT in metres (both > 0), e.g. 12x16, got {text!r}"
        ) from None
    return w, h


def _cmd_generate(args: argparse.Namespace) -> int:
    from mapkit.fileio import check_writable
    from mapkit.occupancy.generate import generate_apartment
    from mapkit.occupancy.occmap import save_map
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
    say(
        f"apartment {args.rooms} rooms, {args.size[0]:g} x {args.size[1]:g} m, seed {args.seed}: "
        f"{m.width_px} x {m.height_px} px at {m.resolution_m:g} m/px"
    )
    say(f"wrote   {yaml_path}, {image_path.name}")
    ws = record(map=yaml_path, clean_map=yaml_path)
    say(f"recorded map and clean_map in {ws.path}")
    return 0


def add_parser(sub: argparse._SubParsersAction[Parser]) -> None:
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
        formatter_class=help_formatter(),
    )
    p.add_argument("--rooms", type=positive_int, default=5, help="number of rooms (default %(default)s)")
    p.add_argument("--seed", type=non_negative_int, default=0, help="random seed (default %(default)s)")
    p.add_argument(
        "--size",
        type=_parse_size,
        default=(12.0, 16.0),
        metavar="WxH",
        help="apartment size in metres (default 12x16)",
    )
    p.add_argument(
        "--resolution",
        type=positive_float,
        default=0.05,
        metavar="M",
        help="m per pixel (default %(default)s)",
    )
    p.add_argument(
        "--wall-thickness",
        type=positive_float,
        default=0.1,
        metavar="M",
        help="wall thickness (default %(default)s m)",
    )
    p.add_argument(
        "--door-width",
        type=positive_float,
        default=0.9,
        metavar="M",
        help="doorway width (default %(default)s m)",
    )
    p.add_argument(
        "-o", "--output", type=Path, default=Path("apartment.yaml"), help="output YAML (default %(default)s)"
    )
    p.add_argument("--force", action="store_true", help="overwrite existing files")
    p.set_defaults(func=_cmd_generate)
