"""Preview picture of a dataset: the map, the sampled poses and a few scans drawn as rays (OpenCV)."""

from __future__ import annotations

import cv2
import numpy as np
from numpy.typing import NDArray

from mapkit.geometry import se2_compose
from mapkit.occupancy.occmap import OccupancyMap
from mapkit.occupancy.render import map_image
from mapkit.scans.scanner import ScannerModel

__all__ = ["dataset_preview_png"]

_POSE_BGR = (200, 120, 30)
_RAY_BGR = (60, 180, 60)
_HIT_BGR = (30, 30, 220)


def dataset_preview_png(
    m: OccupancyMap,
    poses: NDArray[np.float64],
    ranges_m: NDArray[np.float32],
    scanner: ScannerModel,
    n_scans: int = 6,
    *,
    max_poses: int = 3000,
    min_side_px: int = 900,
) -> bytes:
    """PNG bytes: ``poses`` ``(N, 3)`` (T_map_base) as dots, the first ``n_scans`` of ``ranges_m`` as rays."""
    scale = max(1, int(np.ceil(min_side_px / max(m.width_px, m.height_px))))
    img = cv2.resize(map_image(m), None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST)

    def to_px(xy: NDArray[np.float64]) -> NDArray[np.int32]:
        return np.round(m.world_to_grid(xy) * scale).astype(np.int32)

    step = max(1, poses.shape[0] // max_poses)
    for u, v in to_px(poses[::step, :2]):
        cv2.circle(img, (int(u), int(v)), max(1, scale // 2), _POSE_BGR, -1)
    angles = scanner.angles_array()
    for i in range(min(n_scans, ranges_m.shape[0])):
        laser = se2_compose(poses[i], scanner.T_base_laser.as_array())
        r = ranges_m[i].astype(np.float64)
        ok = np.isfinite(r) & (r >= scanner.range_min_m) & (r < scanner.range_max_m)
        a = laser[2] + angles[ok]
        hits = laser[:2] + r[ok, None] * np.stack([np.cos(a), np.sin(a)], axis=-1)
        o = to_px(laser[None, :2])[0]
        for u, v in to_px(hits):
            cv2.line(img, (int(o[0]), int(o[1])), (int(u), int(v)), _RAY_BGR, 1, cv2.LINE_AA)
        for u, v in to_px(hits):
            cv2.circle(img, (int(u), int(v)), max(1, scale // 2), _HIT_BGR, -1)
        cv2.circle(img, (int(o[0]), int(o[1])), 2 * scale, (0, 0, 0), -1)
    label = (
        f"{poses.shape[0]} poses (blue, every {step}th), {scanner.name}: {scanner.beam_count} beams; "
        f"first {min(n_scans, ranges_m.shape[0])} scans drawn as rays"
    )
    header = np.full((32, img.shape[1], 3), 255, dtype=np.uint8)
    cv2.putText(header, label, (8, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (20, 20, 20), 1, cv2.LINE_AA)
    img = np.vstack([header, img])
    ok, buf = cv2.imencode(".png", img)
    if not ok:
        raise RuntimeError("OpenCV could not encode the preview picture")
    return bytes(buf.tobytes())
