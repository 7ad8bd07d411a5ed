"""Pictures of maps drawn with OpenCV (the core does not use matplotlib).

Colours follow the map_server convention people know from rviz: free white, occupied
black, unknown grey.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import cv2
import numpy as np
from numpy.typing import NDArray

from mapkit.occupancy.occmap import OccupancyMap

if TYPE_CHECKING:
    from mapkit.occupancy.clean import CleanResult

__all__ = ["before_after_png", "map_image"]

_FREE_BGR = (255, 255, 255)
_OCC_BGR = (0, 0, 0)
_UNKNOWN_BGR = (205, 205, 205)
_DOOR_BGR = (40, 40, 230)
_TEXT_BGR = (30, 30, 30)


def map_image(m: OccupancyMap) -> NDArray[np.uint8]:
    """``(H, W, 3)`` BGR picture of the map in image order (row 0 at the top)."""
    img = np.empty((*m.grid.shape, 3), dtype=np.uint8)
    img[:] = _UNKNOWN_BGR
    img[m.free_mask] = _FREE_BGR
    img[m.occupied_mask] = _OCC_BGR
    return img


def _fit(img: NDArray[np.uint8], box_px: int) -> tuple[NDArray[np.uint8], float]:
    scale = box_px / max(img.shape[:2])
    interp = cv2.INTER_NEAREST if scale >= 1 else cv2.INTER_AREA
    out = cv2.resize(img, None, fx=scale, fy=scale, interpolation=interp)
    return np.asarray(out, dtype=np.uint8), scale


def _panel(img: NDArray[np.uint8], title: str, lines: list[str], box_px: int) -> NDArray[np.uint8]:
    fitted, _ = _fit(img, box_px)
    header = 28 + 22 * len(lines)
    panel = np.full((box_px + header + 10, box_px + 20, 3), 255, dtype=np.uint8)
    h, w = fitted.shape[:2]
    y0 = header + (box_px - h) // 2
    x0 = 10 + (box_px - w) // 2
    panel[y0 : y0 + h, x0 : x0 + w] = fitted
    cv2.rectangle(panel, (x0 - 1, y0 - 1), (x0 + w, y0 + h), (150, 150, 150), 1)
    cv2.putText(panel, title, (10, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.7, _TEXT_BGR, 2, cv2.LINE_AA)
    for i, line in enumerate(lines):
        cv2.putText(panel, line, (10, 46 + 22 * i), cv2.FONT_HERSHEY_SIMPLEX, 0.5, _TEXT_BGR, 1, cv2.LINE_AA)
    return panel


def _hstack_padded(panels: list[NDArray[np.uint8]]) -> NDArray[np.uint8]:
    h = max(p.shape[0] for p in panels)
    padded = [np.vstack([p, np.full((h - p.shape[0], p.shape[1], 3), 255, np.uint8)]) for p in panels]
    return np.hstack(padded)


def before_after_png(source: OccupancyMap, result: CleanResult, box_px: int = 800) -> bytes:
    """PNG bytes: the source map and the cleaned map side by side, closed doors in red."""
    before = map_image(result.source_as_read if result.source_as_read is not None else source)
    after = map_image(result.cleaned)
    # Draw doors thick enough to see after downscaling.
    scale = box_px / max(after.shape[:2])
    thickness = max(1, round(2 / scale))
    for d in result.doors:
        uv = result.cleaned.world_to_grid([[d.x1_m, d.y1_m], [d.x2_m, d.y2_m]])
        p1 = (round(uv[0, 0]), round(uv[0, 1]))
        p2 = (round(uv[1, 0]), round(uv[1, 1]))
        cv2.line(after, p1, p2, _DOOR_BGR, thickness)
    name = source.source_path.name if source.source_path else "map"
    changed = ", ".join(f"{s.name} {s.pixels_changed}" for s in result.steps)
    sec = result.secondary_wall_deg
    left = _panel(
        before,
        f"before: {name}",
        [
            f"{source.width_px} x {source.height_px} px, {source.resolution_m:g} m/px, "
            f"origin yaw {np.degrees(source.origin.yaw_rad):.2f} deg",
        ],
        box_px,
    )
    right = _panel(
        after,
        "after: mapkit clean",
        [
            f"{result.cleaned.width_px} x {result.cleaned.height_px} px; deskew {result.deskew_deg:.2f} deg"
            + (f"; 2nd wall direction {sec:.1f} deg" if sec is not None else "")
            + f"; doors closed {len(result.doors)} (red)",
        ],
        box_px,
    )
    canvas = _hstack_padded([left, right])
    footer = np.full((30, canvas.shape[1], 3), 255, dtype=np.uint8)
    cv2.putText(
        footer,
        f"pixels changed: {changed}",
        (10, 20),
        cv2.FONT_HERSHEY_SIMPLEX,
        0.45,
        _TEXT_BGR,
        1,
        cv2.LINE_AA,
    )
    canvas = np.vstack([canvas, footer])
    ok, buf = cv2.imencode(".png", canvas)
    if not ok:
        raise RuntimeError("OpenCV could not encode the before/after picture")
    return bytes(buf.tobytes())
