"""What every ``mapkit`` command shares: the one-line-error parser, printing, the workspace
fallback for paths, and the scanner and sensor-effect options of ``synth`` and ``simulate``."""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, NoReturn

from mapkit.errors import MapkitError, UsageError

if TYPE_CHECKING:
    from mapkit.scans.effects import SensorEffects
    from mapkit.scans.scanner import ScannerModel as ScannerModelT


Handler = Callable[[argparse.Namespace], int]


class Parser(argparse.ArgumentParser):
    """argparse with one-line errors and exit code 2."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message} (see '{self.prog} --help')\n")


def help_formatter() -> type[argparse.RawDescriptionHelpFormatter]:
    return argparse.RawDescriptionHelpFormatter


def say(msg: str) -> None:
    print(msg, flush=True)


def given_or_recorded(given: Path | None, entries: tuple[str, ...], what: str, usage: str) -> Path:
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




def parse_polygon(text: str) -> list[tuple[float, float]]:
    try:
        pts = [tuple(float(v) for v in pair.split(",")) for pair in text.replace(" ", "").split(";") if pair]
    except ValueError:
        pts = []
    if len(pts) < 3 or any(len(p) != 2 for p in pts):
        raise UsageError(f"--region expects at least 3 points x,y;x,y;x,y in metres, got {text!r}")
    return [(p[0], p[1]) for p in pts]


def scanner_from_args(args: argparse.Namespace) -> ScannerModelT:
    from mapkit.scans.scanner import ScannerModel, scanner_preset

    if args.scanner_from is not None:
        from mapkit.recordings.bags import scanner_from_bag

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


def add_effect_options(g: argparse._ArgumentGroup, obstacles_help: str) -> None:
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


def effects_from_args(args: argparse.Namespace) -> SensorEffects:
    """The :class:`~mapkit.scans.effects.SensorEffects` of :func:`add_effect_options`' options."""
    from mapkit.scans.effects import SensorEffects

    return SensorEffects(
        noise_sigma_m=args.noise_sigma,
        noise_sigma_rel=args.noise_rel,
        dropout_prob=args.dropout,
        spurious_prob=args.spurious,
        quantization_m=args.quantization,
        obstacle_fraction=args.obstacles,
    )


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
        sys.stderr.write(f"{prog}: error: {err}\n")  # one write: parallel workers do not interleave
        sys.stderr.flush()
        return 2
    except KeyboardInterrupt:
        print(f"{prog}: interrupted", file=sys.stderr)
        return 130
