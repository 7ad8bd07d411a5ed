"""The ``mapkit`` command line: a thin layer over the library functions, one module per command.

Every command turns a :class:`~mapkit.errors.MapkitError` into one line on stderr and exit
code 2; usage errors also exit 2 with one line. Commands print the files they read and
wrote, and record their outputs in ``mapkit.yaml`` (see :mod:`mapkit.workspace`).
"""

from __future__ import annotations

import sys
from collections.abc import Sequence

from mapkit import __version__
from mapkit.cli import (
    clean,
    export,
    fit_sensor,
    generate,
    import_mesh,
    index,
    info,
    label,
    localizability,
    localize,
    map_from_bag,
    simulate,
    synth,
    train,
)
from mapkit.cli.common import Parser, help_formatter, run

__all__ = ["build_parser", "main"]

# ------------------------------------------------------------------ main


def build_parser() -> Parser:
    parser = Parser(
        prog="mapkit",
        description="mapkit: stateless robot localization from one 2D LiDAR scan in a known map. "
        "Pipeline: map_server map -> mapkit clean -> mapkit synth -> mapkit train -> evaluate.",
        epilog="examples:\n  mapkit generate -o apartment.yaml\n  mapkit clean map.yaml\n"
        "  mapkit info map_clean.yaml\n  mapkit synth --n 50000\n"
        "  mapkit localize run.mcap --map map_clean.yaml -o out/\n\n"
        "Run 'mapkit COMMAND --help' for a command's options.",
        formatter_class=help_formatter(),
    )
    parser.add_argument("--version", action="version", version=f"mapkit {__version__}")
    sub = parser.add_subparsers(title="commands", metavar="COMMAND", parser_class=Parser)
    info.add_parser(sub)
    clean.add_parser(sub)
    generate.add_parser(sub)
    import_mesh.add_parser(sub)
    synth.add_parser(sub)
    simulate.add_parser(sub)
    map_from_bag.add_parser(sub)
    train.add_parser(sub)
    export.add_parser(sub)
    localize.add_parser(sub)
    index.add_parser(sub)
    fit_sensor.add_parser(sub)
    label.add_parser(sub)
    localizability.add_parser(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    from mapkit.threads import start_sampling

    start_sampling()  # before the parser's imports: the first thread choice measures over them
    return run(argv, build_parser(), "mapkit")


if __name__ == "__main__":
    sys.exit(main())
