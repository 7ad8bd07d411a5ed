"""Regenerate docs/img/clean/*.png: `mapkit clean` before/after pictures of every real map.

Run from the repository root with ../shared/data present: .venv/bin/python tools/clean_pictures.py
"""

from __future__ import annotations

import sys
from pathlib import Path

from mapkit.fileio import atomic_write_bytes
from mapkit.occupancy.clean import clean_map
from mapkit.occupancy.occmap import load_map
from mapkit.occupancy.render import before_after_png

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared" / "data"


def main() -> int:
    maps = sorted(SHARED.glob("maps/*/*.yaml")) + sorted(SHARED.glob("intel/*.yaml"))
    if not maps:
        print(f"no real maps under {SHARED}", file=sys.stderr)
        return 2
    out = ROOT / "docs" / "img" / "clean"
    out.mkdir(parents=True, exist_ok=True)
    for path in maps:
        name = f"{path.parent.name}__{path.name.split('.')[0]}.png"
        src = load_map(path)
        atomic_write_bytes(out / name, before_after_png(src, clean_map(src), box_px=560))
        print(out / name)
    return 0


if __name__ == "__main__":
    sys.exit(main())
