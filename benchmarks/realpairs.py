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
