"""What every ``mapkit`` command shares: the one-line-error parser, printing, the workspace
fallback for paths, the argparse types of numeric options, and the scanner and sensor-effect
options of ``synth`` and ``simulate``."""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any, NoReturn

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


def map_or_default(given: Path | None) -> Path:
    """The map of ``synth`` and ``simulate``: ``given``, else the cleaned map in mapkit.yaml,
    else the bundled apartment."""
    if given is not None:
        return given
    from mapkit.occupancy.generate import bundled_map_path
    from mapkit.workspace import load_workspace

    return load_workspace().clean_map or bundled_map_path("apartment")


# ------------------------------------------------------------------ numeric option types
# Every numeric option of every command is parsed by one of these: a bad value is one
# argparse line ("argument --threads: must be a whole number >= 1, got '0'") and exit 2,
# before any work. The library still checks what it is given (its callers are not all CLIs).


def _whole(text: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None


def _real(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"expected a finite number, got {text!r}")
    return v


def positive_int(text: str) -> int:
    """A whole number >= 1 (counts: scans, beams, epochs, threads, batch sizes...)."""
    v = _whole(text)
    if v < 1:
        raise argparse.ArgumentTypeError(f"must be a whole number >= 1, got {text!r}")
    return v


def non_negative_int(text: str) -> int:
    """A whole number >= 0 (seeds, counts that may be zero)."""
    v = _whole(text)
    if v < 0:
        raise argparse.ArgumentTypeError(f"must be a whole number >= 0, got {text!r}")
    return v


def finite_float(text: str) -> float:
    """Any finite number (angles that may be negative)."""
    return _real(text)


def positive_float(text: str) -> float:
    """A finite number > 0 (durations, rates, speeds, steps, resolutions, widths...)."""
    v = _real(text)
    if not v > 0:
        raise argparse.ArgumentTypeError(f"must be a number > 0, got {text!r}")
    return v


def non_negative_float(text: str) -> float:
    """A finite number >= 0 (clearances, noise sigmas, areas, margins; 0 = off)."""
    v = _real(text)
    if v < 0:
        raise argparse.ArgumentTypeError(f"must be a number >= 0, got {text!r}")
    return v


def fraction(text: str) -> float:
    """A probability or share in [0, 1]."""
    v = _real(text)
    if not 0.0 <= v <= 1.0:
        raise argparse.ArgumentTypeError(f"must be a number in [0, 1], got {text!r}")
    return v


def open_fraction(text: str) -> float:
    """A share strictly between 0 and 1 (both parts of a split non-empty)."""
    v = _real(text)
    if not 0.0 < v < 1.0:
        raise argparse.ArgumentTypeError(f"must be a number in (0, 1), got {text!r}")
    return v


def fov_deg(text: str) -> float:
    """A field of view in degrees, in (0, 360]."""
    v = _real(text)
    if not 0.0 < v <= 360.0:
        raise argparse.ArgumentTypeError(f"must be a number of degrees in (0, 360], got {text!r}")
    return v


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
        from mapkit.recordings.laserscans import scanner_from_bag

        base = scanner_from_bag(args.scanner_from, args.scan_topic)
    else:
        base = scanner_preset(args.scanner)
    if args.beams is None and args.fov_deg is None and args.range_min is None and args.range_max is None:
        return base
    beams = args.beams if args.beams is not None else base.beam_count  # both >= 1
    fov = math.radians(args.fov_deg) if args.fov_deg is not None else base.fov_rad  # (0, 2 pi]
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


def add_scanner_options(p: argparse.ArgumentParser) -> None:
    """The scanner options that ``mapkit synth`` and ``mapkit simulate`` share (one group);
    :func:`scanner_from_args` reads them."""
    from mapkit.scans.scanner import preset_names

    g = p.add_argument_group("scanner")
    src = g.add_mutually_exclusive_group()
    src.add_argument(
        "--scanner",
        default="paper",
        metavar="PRESET",
        help=f"a preset: {', '.join(preset_names())} (default %(default)s)",
    )
    src.add_argument(
        "--scanner-from",
        type=Path,
        metavar="BAG",
        help="the model (and mount) of the first sensor_msgs/LaserScan in a recorded bag "
        "(.bag, .mcap, ROS 2 dir)",
    )
    g.add_argument("--scan-topic", help="LaserScan topic for --scanner-from (default: the only one)")
    g.add_argument("--beams", type=positive_int, metavar="N", help="override the beam count")
    g.add_argument(
        "--fov-deg", type=fov_deg, metavar="DEG", help="override the field of view (centred on the heading)"
    )
    g.add_argument("--range-min", type=non_negative_float, metavar="M", help="override the minimum range")
    g.add_argument("--range-max", type=positive_float, metavar="M", help="override the maximum range")


def add_effect_options(g: argparse._ArgumentGroup, obstacles_help: str) -> None:
    """The sensor-effect options that ``mapkit synth`` and ``mapkit simulate`` share."""
    g.add_argument(
        "--noise-sigma", type=non_negative_float, default=0.0, metavar="M", help="Gaussian range noise sigma"
    )
    g.add_argument(
        "--noise-rel",
        type=non_negative_float,
        default=0.0,
        metavar="F",
        help="range noise sigma proportional to range",
    )
    g.add_argument(
        "--dropout", type=fraction, default=0.0, metavar="P", help="probability that a beam returns nothing"
    )
    g.add_argument(
        "--spurious", type=fraction, default=0.0, metavar="P", help="probability of a spurious short return"
    )
    g.add_argument(
        "--quantization",
        type=non_negative_float,
        default=0.0,
        metavar="M",
        help="round ranges to multiples of this",
    )
    g.add_argument("--obstacles", type=fraction, default=0.0, metavar="F", help=obstacles_help)
    g.add_argument(
        "--vanished",
        type=fraction,
        default=0.0,
        metavar="F",
        help="fraction of scans in which mapped things are gone (beams see through 1-2 sectors)",
    )
    add_sensor_profile_option(g)


def add_sensor_profile_option(g: argparse._ArgumentGroup | argparse.ArgumentParser, extra: str = "") -> None:
    """``--sensor-profile sensor.yaml``: the effects fitted by ``mapkit fit-sensor``."""
    g.add_argument(
        "--sensor-profile",
        type=Path,
        metavar="YAML",
        help="the sensor effects fitted from a real recording by mapkit fit-sensor (instead of the "
        "effect options and the hand-chosen defaults)" + extra,
    )


#: The effect options of :func:`add_effect_options` and their defaults.
_EFFECT_OPTIONS = {
    "noise_sigma": "--noise-sigma",
    "noise_rel": "--noise-rel",
    "dropout": "--dropout",
    "spurious": "--spurious",
    "quantization": "--quantization",
    "obstacles": "--obstacles",
    "vanished": "--vanished",
}


def sensor_profile_from_args(args: argparse.Namespace, scanner: ScannerModelT | None, what: str) -> Any:
    """The :class:`~mapkit.scans.profile.SensorProfile` of ``--sensor-profile`` (``None`` when not
    given), checked against ``scanner`` (the scans' scanner, ``what`` names them); refused in one
    line beside explicit effect options."""
    path = getattr(args, "sensor_profile", None)
    if path is None:
        return None
    given = [flag for dest, flag in _EFFECT_OPTIONS.items() if getattr(args, dest, 0.0) not in (0, 0.0, None)]
    if given:
        raise UsageError(
            f"--sensor-profile gives every sensor effect; drop {', '.join(given)} (or drop the profile)"
        )
    from mapkit.scans.profile import load_profile

    prof = load_profile(path)
    if scanner is not None:
        prof.check_scanner(scanner, what=what)
    return prof


def add_run_options(p: argparse.ArgumentParser, threads_help: str) -> None:
    """``--seed``, ``--threads`` and ``--quiet``, as every command that computes has them."""
    p.add_argument("--seed", type=non_negative_int, default=0, help="random seed (default %(default)s)")
    p.add_argument(
        "--threads", type=positive_int, metavar="N", help=f"{threads_help} (default: the idle cores)"
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def effects_from_args(args: argparse.Namespace, scanner: ScannerModelT | None = None) -> SensorEffects:
    """The :class:`~mapkit.scans.effects.SensorEffects` of :func:`add_effect_options`' options, or
    of ``--sensor-profile`` (checked against ``scanner`` when given)."""
    from mapkit.scans.effects import SensorEffects

    prof = sensor_profile_from_args(args, scanner, "the chosen scanner")
    if prof is not None:
        effects: SensorEffects = prof.effects
        return effects

    return SensorEffects(
        noise_sigma_m=args.noise_sigma,
        noise_sigma_rel=args.noise_rel,
        dropout_prob=args.dropout,
        spurious_prob=args.spurious,
        quantization_m=args.quantization,
        obstacle_fraction=args.obstacles,
        vanished_fraction=args.vanished,
    )


def run(argv: Sequence[str] | None, parser: argparse.ArgumentParser, prog: str) -> int:
    """Parse and run; map known errors to one line and exit code 2."""
    from mapkit.threads import start_sampling

    start_sampling()  # the first thread choice then measures over the start-up, not a 0.1 s sleep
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


def add_recordings_arguments(p: argparse.ArgumentParser, verb: str, summary: str) -> None:
    """The ``BAG ...`` positional (one recording, several, or a folder of them) and ``--cluster``,
    as ``mapkit localize`` and ``evaluate`` share them (:mod:`mapkit.localize.fleet`)."""
    from pathlib import Path

    p.add_argument(
        "bag", type=Path, nargs="+",
        help="the recording (.bag, .mcap, ROS 2 bag directory); several, or a folder of them, give "
        f"OUT/<recording>/ each and OUT/summary.json {summary}",
    )  # fmt: skip
    p.add_argument(
        "--cluster", metavar="ADDRESS",
        help=f"{verb} the recordings as tasks on a Dask cluster: a scheduler's address (tcp://host:8786) "
        "or local:N (N worker processes here); default: one after another on this machine",
    )  # fmt: skip
