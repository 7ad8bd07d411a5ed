"""`mapkit info`: what a map holds, in pixels and metres."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from mapkit.occupancy.deskew import estimate_wall_angles
from mapkit.occupancy.occmap import OccupancyMap
from mapkit.occupancy.steps import to_trinary

__all__ = ["MapInfo", "map_info"]


@dataclass(frozen=True)
class MapInfo:
    """Summary of a map; areas in m², angles in degrees in the map frame."""

    source_path: Path | None
    width_px: int
    height_px: int
    width_m: float
    height_m: float
    resolution_m: float
    origin: tuple[float, float, float]  # x_m, y_m, yaw_rad of the lower-left image corner
    mode: str
    free_area_m2: float
    occupied_area_m2: float
    unknown_area_m2: float
    free_regions: int  # 8-connected free components
    free_regions_over_1m2: int
    largest_free_region_m2: float
    dominant_wall_deg: float  # modulo 90, in [-45, 45)
    secondary_wall_deg: float | None

    def lines(self) -> list[str]:
        """Human-readable lines for the terminal."""
        x, y, yaw = self.origin
        out = [
            f"map         {self.source_path if self.source_path else '(in memory)'}",
            f"size        {self.width_px} x {self.height_px} px = {self.width_m:.2f} x {self.height_m:.2f} m",
            f"resolution  {self.resolution_m:g} m/px",
            f"origin      x {x:.3f} m, y {y:.3f} m, yaw {np.degrees(yaw):.2f} deg",
            f"mode        {self.mode}",
            f"free        {self.free_area_m2:.1f} m²",
            f"occupied    {self.occupied_area_m2:.1f} m²",
            f"unknown     {self.unknown_area_m2:.1f} m²",
            f"free regions {self.free_regions} ({self.free_regions_over_1m2} of at least 1 m²; "
            f"largest {self.largest_free_region_m2:.1f} m²)",
            f"walls       dominant direction {self.dominant_wall_deg:+.2f} deg off the axes",
        ]
        if self.secondary_wall_deg is not None:
            out.append(f"            second direction {self.secondary_wall_deg:+.2f} deg")
        return out


def map_info(m: OccupancyMap) -> MapInfo:
    """Compute :class:`MapInfo` for a map."""
    cell = m.cell_area_m2
    free = m.free_mask
    n, _labels, stats, _ = cv2.connectedComponentsWithStats(free.astype(np.uint8), connectivity=8)
    areas = stats[1:, cv2.CC_STAT_AREA].astype(np.float64) * cell
    angles = estimate_wall_angles(to_trinary(m))
    return MapInfo(
        source_path=m.source_path,
        width_px=m.width_px,
        height_px=m.height_px,
        width_m=m.width_m,
        height_m=m.height_m,
        resolution_m=m.resolution_m,
        origin=(m.origin.x_m, m.origin.y_m, m.origin.yaw_rad),
        mode=m.mode,
        free_area_m2=float(free.sum() * cell),
        occupied_area_m2=float(m.occupied_mask.sum() * cell),
        unknown_area_m2=float(m.unknown_mask.sum() * cell),
        free_regions=int(n - 1),
        free_regions_over_1m2=int((areas >= 1.0).sum()),
        largest_free_region_m2=float(areas.max()) if areas.size else 0.0,
        dominant_wall_deg=angles.dominant_deg,
        secondary_wall_deg=angles.secondary_deg,
    )
