"""`evaluate` command line (placeholder until the evaluation issue lands)."""

from __future__ import annotations

import argparse
import sys


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="evaluate",
        description="Localize the scans of a recorded bag with a trained model and report the errors "
        "against ground truth. Not available yet in this version of mapkit.",
    )
    parser.add_argument("bag", nargs="?", help="recording (.bag, .mcap or ROS 2 bag directory)")
    parser.parse_args(argv)
    print(
        "evaluate: not available yet in this version of mapkit (evaluation is not implemented)",
        file=sys.stderr,
    )
    return 2


if __name__ == "__main__":
    sys.exit(main())
