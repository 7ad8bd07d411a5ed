"""The real map + recording pairs of ``../shared/data`` the benchmarks run on, cleaned alike."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent
SHARED = HERE.parent.parent / "shared" / "data"
PAIRS = {
    "intel": (SHARED / "intel" / "intel.mcap", SHARED / "intel" / "intel_map.yaml"),
    "csail": (SHARED / "bags" / "csail_ros1.bag", SHARED / "bags" / "csail_map.yaml"),
}


@dataclass(frozen=True)
class Pair:
    """One pair, its map cleaned with ``mapkit clean`` defaults into a working directory."""

    bag: Path
    clean: Path  # the cleaned map's YAML
    map: Any  # OccupancyMap of ``clean``
    scans: Any  # Scans of the bag (its scanner, ranges, stamps)

    @property
    def label(self) -> str:
        return str(self.bag.relative_to(SHARED))

    def ground_truth_base(self) -> Any:
        """``(N, 3)`` the recording's ground truth at each scan as ``T_clean_base``: the laser's
        pose in the source map carried into the cleaned map's frame and back to the base
        (NaN rows where there is none within 50 ms)."""
        from mapkit.geometry import se2_compose, se2_inverse
        from mapkit.recordings.trajectories import read_ground_truth

        T_map_laser = read_ground_truth(self.bag).at(self.scans.stamp_ns, 50_000_000)
        T_clean_source = self.map.mapkit_meta.get("T_clean_source", [0.0, 0.0, 0.0])
        T_laser_base = se2_inverse(self.scans.scanner.T_base_laser.as_array())
        return se2_compose(T_clean_source, se2_compose(T_map_laser, T_laser_base))  # NaN stays NaN


def cleaned(name: str, tmp: Path) -> Pair | None:
    """The pair ``name`` with its map cleaned into ``tmp``; ``None`` when the recording is missing."""
    from mapkit.occupancy.clean import clean_map_file
    from mapkit.occupancy.occmap import load_map
    from mapkit.recordings.laserscans import read_scans

    bag, src = PAIRS[name]
    if not bag.exists():
        return None
    clean = tmp / f"{name}_clean.yaml"
    clean_map_file(src, clean, force=True)
    return Pair(bag, clean, load_map(clean), read_scans(bag))
