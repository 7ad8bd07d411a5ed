"""`make bench`: run every benchmark in this folder; each writes JSON to benchmarks/results/."""

from __future__ import annotations

import runpy
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent


def main() -> int:
    names = sys.argv[1:] or sorted(p.stem for p in HERE.glob("bench_*.py"))
    for name in names:
        path = HERE / f"{name}.py"
        print(f"== {name}", flush=True)
        sys.argv = [str(path)]  # each benchmark's own arguments: none, all its parts
        runpy.run_path(str(path), run_name="__main__")
    return 0


if __name__ == "__main__":
    sys.exit(main())
