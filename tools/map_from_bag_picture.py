"""Draws intel_from_bag.png: the Intel map made by ``mapkit map-from-bag`` beside the given one.

Run from the repository root after making the map::

    mapkit map-from-bag ../shared/data/intel/intel.mcap -o /tmp/intel_from_bag.yaml
    .venv/bin/python tools/map_from_bag_picture.py /tmp/intel_from_bag.yaml

Panels: the map made from the bag, the given map (``intel_map.yaml``), and both walls over
each other in the given map's grid (red: only the bag's, blue: only the given map's, black:
both, each within one cell of the other's).
"""

from __future__ import annotations

import sys
from pathlib import Path

import cv2
import numpy as np

from mapkit.occupancy.logodds import occupied_within
from mapkit.occupancy.occmap import OccupancyMap, load_map
from mapkit.occupancy.render import map_image

GIVEN = Path("../shared/data/intel/intel_map.yaml")
OUT = Path(__file__).with_name("intel_from_bag.png")


def _crop_to(img: np.ndarray, m: OccupancyMap, ref: OccupancyMap) -> np.ndarray:
    """``m``'s picture resampled onto ``ref``'s grid (nearest cell), unknown outside ``m``."""
    rows, cols = np.mgrid[0 : ref.height_px, 0 : ref.width_px]
    r, c = m.world_to_cell(ref.cell_centers_world(rows, cols))
    inside = m.in_bounds(r, c)
    out = np.full((*ref.grid.shape, 3), 205, np.uint8)
    out[inside] = img[r[inside], c[inside]]
    return out


def _title(img: np.ndarray, lines: list[str], n_lines: int = 4) -> np.ndarray:
    head = np.full((24 + 20 * n_lines, img.shape[1], 3), 255, np.uint8)
    for i, line in enumerate(lines):
        scale, thick = (0.6, 2) if i == 0 else (0.45, 1)
        cv2.putText(
            head, line, (8, 20 + 20 * i), cv2.FONT_HERSHEY_SIMPLEX, scale, (30, 30, 30), thick, cv2.LINE_AA
        )
    return np.vstack([head, img])


def main(made_yaml: str) -> None:
    made, given = load_map(made_yaml), load_map(GIVEN)
    a_in_b = occupied_within(made, given)
    b_in_a = occupied_within(given, made)
    made_img = _crop_to(map_image(made), made, given)
    given_img = map_image(given)
    # the overlay, in the given map's grid
    occ_made = (made_img == 0).all(axis=2)
    occ_given = given.occupied_mask
    k = np.ones((3, 3), np.uint8)
    near_made = cv2.dilate(occ_made.astype(np.uint8), k) > 0
    near_given = cv2.dilate(occ_given.astype(np.uint8), k) > 0
    over = np.full((*given.grid.shape, 3), 255, np.uint8)
    over[[0, -1], :] = over[:, [0, -1]] = 150  # the frame of the grid
    over[occ_made & ~near_given] = (40, 40, 230)  # BGR red: only the bag's
    over[occ_given & ~near_made] = (230, 120, 30)  # BGR blue: only the given map's
    over[(occ_made & near_given) | (occ_given & near_made)] = (0, 0, 0)
    panels = [
        _title(made_img, ["made from the bag", f"mapkit map-from-bag, {made.resolution_m:g} m"]),
        _title(given_img, ["given: intel_map.yaml", f"{given.resolution_m:g} m"]),
        _title(
            over,
            [
                "walls over each other",
                f"bag's within 1 cell of given: {100 * a_in_b:.1f} %",
                f"given's within 1 cell of bag's: {100 * b_in_a:.1f} %",
                "red: bag only, blue: given only",
            ],
        ),
    ]
    h = max(p.shape[0] for p in panels)
    pad = [np.vstack([p, np.full((h - p.shape[0], p.shape[1], 3), 255, np.uint8)]) for p in panels]
    gap = np.full((h, 12, 3), 255, np.uint8)
    canvas = np.hstack([pad[0], gap, pad[1], gap, pad[2]])
    ok, buf = cv2.imencode(".png", canvas)
    assert ok
    OUT.write_bytes(buf.tobytes())
    print(
        f"wrote {OUT} ({canvas.shape[1]} x {canvas.shape[0]} px); {100 * a_in_b:.1f} % / {100 * b_in_a:.1f} %"
    )


if __name__ == "__main__":
    main(sys.argv[1])
