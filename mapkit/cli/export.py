"""``mapkit export``: a checkpoint as one ONNX graph with preprocessing inside."""

from __future__ import annotations

import argparse
from pathlib import Path

from mapkit.cli.common import (
    Parser,
    given_or_recorded,
    help_formatter,
    positive_int,
    say,
)

__all__ = ["add_parser"]


def _cmd_export(args: argparse.Namespace) -> int:
    from mapkit.train.export import export_onnx

    model = given_or_recorded(args.model, ("model",), "model", "mapkit export MODEL.pt -o model.onnx")
    say(f"model   {model}")
    out = export_onnx(model, args.output, force=args.force, proposals=args.proposals)
    say(f"wrote   {out}")
    return 0


def add_parser(sub: argparse._SubParsersAction[Parser]) -> None:
    p = sub.add_parser(
        "export",
        help="export a trained model to ONNX (preprocessing included)",
        description="Export a `mapkit train` checkpoint as one self-contained ONNX model for deployment. "
        "All preprocessing is inside the graph: input `ranges` is N x B float32 raw metres in the "
        "checkpoint's beam order (+inf or NaN for no return), plus `yaw_rad` (N, radians, map frame) "
        "for a known-heading model; output `pose` is N x 2 (x_m, y_m) in the map frame. The batch size "
        "N is free. A full-pose model (trained on a --heading uniform dataset) takes `ranges` only and "
        "outputs `poses` N x K x 3 (x_m, y_m, yaw_rad of the robot base in the map frame, best first) and "
        "`scores` N x K (their probabilities), for the localizer's refinement and scoring. The file's "
        "metadata records the mapkit version, beams, range_max_m and heading mode.",
        epilog="examples:\n"
        "  mapkit export -o model.onnx                  # the model in mapkit.yaml\n"
        "  mapkit export model.pt -o model.onnx\n"
        "  mapkit export model.pt -o model.onnx --force # overwrite an existing file\n"
        "  mapkit export intel_full.pt -o intel_full.onnx --proposals 16",
        formatter_class=help_formatter(),
    )
    p.add_argument("model", nargs="?", type=Path, help="checkpoint .pt (default: the one in mapkit.yaml)")
    p.add_argument(
        "-o", "--output", type=Path, default=Path("model.onnx"), help="ONNX file (default %(default)s)"
    )
    p.add_argument("--force", action="store_true", help="overwrite an existing output")
    p.add_argument(
        "--proposals",
        type=positive_int,
        default=8,
        metavar="K",
        help="full-pose models: proposals per scan in the graph's output (default %(default)s)",
    )
    p.set_defaults(func=_cmd_export)
