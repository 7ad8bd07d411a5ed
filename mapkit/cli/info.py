"""``mapkit info``: size, areas, free regions and wall angle of a map."""

from __future__ import annotations

import argparse
from pathlib import Path

from mapkit.cli.common import (
    Parser,
    given_or_recorded,
    help_formatter,
    say,
)

__all__ = ["add_parser"]


def _cmd_info(args: argparse.Namespace) -> int:
    from mapkit.occupancy.info import map_info
    from mapkit.occupancy.occmap import load_map

    path = given_or_recorded(args.map, ("clean_map", "map"), "map", "mapkit info MAP.yaml")
    for line in map_info(load_map(path)).lines():
        say(line)
    return 0


def add_parser(sub: argparse._SubParsersAction[Parser]) -> None:
    p = sub.add_parser(
        "info",
        help="describe a map_server map",
        description="Print a map's size, resolution, origin, free/occupied/unknown areas, "
        "connected free regions and dominant wall direction.",
        epilog="examples:\n  mapkit info maps/apartment.yaml\n"
        "  mapkit info          # the map recorded in mapkit.yaml",
        formatter_class=help_formatter(),
    )
    p.add_argument("map", nargs="?", type=Path, help="map YAML (default: the cleaned map in mapkit.yaml)")
    p.set_defaults(func=_cmd_info)
