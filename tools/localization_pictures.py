"""Regenerate docs/img/localization/*.png: the pictures of docs/localization.md.

Run from the repository root with ../shared/data present:
    .venv/bin/python tools/localization_pictures.py

1. likelihood_field.png: the cleaned Intel map and the correlative search's likelihood field.
2. search_response.png: for one real Intel scan, the best score over all headings at every
   0.1 m search cell (exhaustive search), with the ground truth and the hypotheses found.
3. ambiguous.png: a scan in one of two identical rooms: the best and the runner-up explain it
   alike, so the localizer flags it ambiguous and not confident.
"""

from __future__ import annotations

import gzip
import math
import sys
from pathlib import Path

import numpy as np

from mapkit.fileio import atomic_write_bytes
from mapkit.geometry import se2_compose
from mapkit.localize.correlative import match_bnb, match_exhaustive
from mapkit.localize.pipeline import LocalizerOptions, MapLocalizer
from mapkit.occupancy.clean import clean_map
from mapkit.occupancy.occmap import FREE, OCCUPIED, UNKNOWN, OccupancyMap, load_map
from mapkit.scans.scanner import ScannerModel
from mapkit.scans.synth import ScanMaker
from mapkit.train.plots import map_figure, png_bytes

ROOT = Path(__file__).resolve().parents[1]
INTEL = ROOT.parent / "shared" / "data" / "intel"
OUT = ROOT / "docs" / "img" / "localization"
SCAN_INDEX = 300


def _intel_scan(i: int) -> tuple[np.ndarray, np.ndarray]:
    with gzip.open(INTEL / "intel-corrected.log.gz", "rt") as f:
        lines = [line.split() for line in f if line.startswith("FLASER")]
    p = lines[i]
    n = int(p[1])
    r = np.array(p[2 : 2 + n], float)
    r[r >= 80.0] = np.inf
    return r, np.array(p[2 + n : 5 + n], float)


def _extent(m: OccupancyMap) -> list[float]:
    x0, y0 = m.origin.x_m, m.origin.y_m
    return [x0, x0 + m.width_m, y0, y0 + m.height_m]


def likelihood_and_search(m: OccupancyMap, T_clean_source: np.ndarray) -> tuple[bytes, bytes]:
    scanner = ScannerModel(
        name="intel", angles_rad=tuple(np.radians(np.arange(-90.0, 90.0))), range_min_m=0.0, range_max_m=80.0
    )
    loc = MapLocalizer(m, scanner)
    smap = loc.proposer.search_map  # type: ignore[attr-defined]
    fig, ax = map_figure(m, np.zeros((0, 2)), width_in=7.0)
    field = smap.field_u8.astype(float) / 255.0
    ax.imshow(field, origin="lower", extent=_extent(m), cmap="magma", alpha=0.85, interpolation="nearest")
    ax.set_title("likelihood field of the occupied cells (0.1 m search grid, sigma 0.1 m)")
    field_png = png_bytes(fig)

    ranges, T_src_laser = _intel_scan(SCAN_INDEX)
    T_map_laser = se2_compose(T_clean_source, T_src_laser)
    pts = loc.endpoints(ranges)
    hs, ws = smap.shape
    p = smap.params.with_(bucket_xy_m=smap.resolution_m, bucket_yaw_rad=2 * math.pi, n_buckets_kept=hs * ws,
                          top_k=hs * ws, nms_xy_m=0.0, min_relative_score=0.0)  # fmt: skip
    full = match_exhaustive(smap, pts, p)
    best = np.full(hs * ws, np.nan)
    n_pts = full.n_points
    cells = full.bucket_keys % (hs * ws)
    best[cells] = full.bucket_scores_int / (255.0 * n_pts)
    hyp = match_bnb(smap, pts)
    cand = se2_compose(m.origin.as_array(), hyp.poses_xyyaw)
    fig, ax = map_figure(m, np.zeros((0, 2)), width_in=7.0)
    im = ax.imshow(best.reshape(hs, ws), origin="lower", extent=_extent(m), cmap="viridis",
                   interpolation="nearest", alpha=0.9)  # fmt: skip
    fig.colorbar(im, ax=ax, shrink=0.7, label="best score over all headings")
    ax.plot(cand[:, 0], cand[:, 1], "o", mfc="none", mec="red", ms=9, label="hypotheses (branch and bound)")
    ax.plot(*T_map_laser[:2], "x", color="white", ms=10, mew=2, label="ground truth")
    ax.legend(loc="lower right", fontsize=8)
    ax.set_title(f"Intel scan {SCAN_INDEX}: search response, heading unknown")
    return field_png, png_bytes(fig)


def ambiguous() -> bytes:
    grid = np.full((70, 150), UNKNOWN, dtype=np.int8)
    for x0 in (5, 80):
        room = np.full((60, 65), OCCUPIED, dtype=np.int8)
        room[2:-2, 2:-2] = FREE
        room[10:14, 10:30] = OCCUPIED
        room[35:50, 45:49] = OCCUPIED
        grid[5:65, x0 : x0 + 65] = room
    m = OccupancyMap(grid=grid, resolution_m=0.05)
    scanner = ScannerModel(
        name="t360", angles_rad=tuple(np.linspace(-math.pi, math.pi, 180, endpoint=False)),
        range_min_m=0.05, range_max_m=12.0,
    )  # fmt: skip
    T_map_base = np.array([[1.4, 1.7, 0.6]])
    maker = ScanMaker(m, scanner, threads=1)
    scan = maker.scans_at(scanner.laser_poses(T_map_base), np.random.default_rng(0), encode=False)
    loc = MapLocalizer(m, scanner, options=LocalizerOptions(surface="boundary"))
    hyp = loc.localize(scan)
    fig, ax = map_figure(m, np.zeros((0, 2)), width_in=8.0)
    ok = np.isfinite(scan[0])
    a = scanner.angles_array()[ok]
    r = scan[0, ok]
    for k, (color, name) in enumerate((("tab:blue", "best"), ("tab:orange", "runner-up"))):
        x, y, yaw = hyp.poses[0, k]
        ax.plot(x + r * np.cos(a + yaw), y + r * np.sin(a + yaw), ".", color=color, ms=3)
        ax.plot(x, y, "o", color=color, ms=8, label=f"{name}: score {hyp.scores[0, k]:.3f}")
    ax.plot(*T_map_base[0, :2], "x", color="black", ms=10, mew=2, label="true pose")
    assert hyp.ambiguous is not None and hyp.confident is not None
    flags = f"ambiguous={bool(hyp.ambiguous[0])}, confident={bool(hyp.confident[0])}"
    ax.set_title(f"two identical rooms: {flags}")
    ax.legend(loc="upper center", fontsize=8, ncol=3)
    return png_bytes(fig)


def main() -> int:
    if not (INTEL / "intel_map.yaml").is_file():
        print(f"no Intel data under {INTEL}", file=sys.stderr)
        return 2
    OUT.mkdir(parents=True, exist_ok=True)
    res = clean_map(load_map(INTEL / "intel_map.yaml"))
    field_png, search_png = likelihood_and_search(res.cleaned, res.T_clean_source.as_array())
    for name, data in (("likelihood_field.png", field_png), ("search_response.png", search_png),
                       ("ambiguous.png", ambiguous())):  # fmt: skip
        atomic_write_bytes(OUT / name, data)
        print(OUT / name)
    return 0


if __name__ == "__main__":
    sys.exit(main())
