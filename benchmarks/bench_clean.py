"""`mapkit clean` on every real map in ../shared/data: time, deskew angle, residual tilt.

The residual tilt is measured with `measure_tilt` (Hough segments), which is independent of
the gradient-histogram estimate that deskew uses. Writes benchmarks/results/clean.json.
"""

from __future__ import annotations

import json
import platform
import time
from pathlib import Path

from mapkit import __version__
from mapkit.fileio import atomic_write_text
from mapkit.occupancy.clean import clean_map
from mapkit.occupancy.deskew import measure_tilt, tilt_after_deskew
from mapkit.occupancy.occmap import load_map
from mapkit.occupancy.steps import to_trinary

HERE = Path(__file__).resolve().parent
SHARED = HERE.parent.parent / "shared" / "data"


def main() -> None:
    maps = sorted(SHARED.glob("maps/*/*.yaml")) + sorted(SHARED.glob("intel/*.yaml"))
    if not maps:
        print(f"skipped: no real maps under {SHARED}")
        return
    rows = []
    for path in maps:
        t0 = time.perf_counter()
        src = load_map(path)
        t_load = time.perf_counter() - t0
        t0 = time.perf_counter()
        res = clean_map(src)
        t_clean = time.perf_counter() - t0
        before = measure_tilt(to_trinary(src))
        after = measure_tilt(res.cleaned)
        family = tilt_after_deskew(res.source_as_read or to_trinary(src), res.deskew_deg)
        row = {
            "map": str(path.relative_to(SHARED)),
            "size_px": [src.width_px, src.height_px],
            "resolution_m": src.resolution_m,
            "origin_yaw_rad": src.origin.yaw_rad,
            "deskew_deg": res.deskew_deg,
            "secondary_wall_deg": res.secondary_wall_deg,
            "T_clean_source": [res.T_clean_source.x_m, res.T_clean_source.y_m, res.T_clean_source.yaw_rad],
            "tilt_before_deg": before.residual_deg,
            "tilt_after_deg": after.residual_deg,
            "worst_long_wall_after_deg": after.max_long_wall_deg,
            "family_offset_after_deg": family.offset_deg,
            "family_spread_deg": family.spread_deg,
            "family_segments": family.n_segments,
            "doors_closed": len(res.doors),
            "pixels_changed": {s.name: s.pixels_changed for s in res.steps},
            "load_s": t_load,
            "clean_s": t_clean,
        }
        rows.append(row)
        print(
            f"{row['map']:<50} deskew {res.deskew_deg:+7.2f} deg  tilt {before.residual_deg:5.2f} -> "
            f"{after.residual_deg:4.2f} deg  family {family.offset_deg:+5.2f} deg  "
            f"doors {len(res.doors):2d}  clean {t_clean:6.2f} s",
            flush=True,
        )
    out = HERE / "results" / "clean.json"
    out.parent.mkdir(exist_ok=True)
    doc = {
        "tool": f"mapkit {__version__}",
        "machine": platform.processor() or platform.machine(),
        "maps": rows,
    }
    atomic_write_text(out, json.dumps(doc, indent=2) + "\n")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
