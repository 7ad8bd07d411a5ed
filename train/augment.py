"""Training data beyond the stored dataset: sensor effects on the fly and fresh poses every epoch.

The simulator is fast (tens of millions of rays per second), so training need not see the
same 40,000 scans every epoch:

* **Sensor effects on the fly** (``TrainConfig.augment``): every training batch gets
  :func:`mapkit.scans.effects.apply_effects` with the given :class:`~mapkit.scans.effects.SensorEffects`
  (range noise, dropouts, spurious returns, quantization, unmapped people and boxes) on
  top of the stored scans, drawn anew each epoch. Validation stays on the stored scans.
* **Fresh poses** (``TrainConfig.fresh_poses``): each epoch samples as many new training
  poses as the split holds, with the dataset's own options (clearance, heading, unknown
  cells, region), raycasts them in the dataset's map with its scanner, and applies the
  effects. With the spatial split, poses in held-out blocks are rejected, so validation
  stays unseen.

Both need the dataset's map (``meta.json`` records its path and checksum); it is loaded
and checked once. Randomness: epoch ``e`` uses generators seeded by ``(seed, e)``, so a
run (and a resumed run) is deterministic for a seed.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from mapkit.errors import DatasetError
from mapkit.geometry import se2_compose
from mapkit.occupancy.occmap import OccupancyMap, load_map
from mapkit.scans.dataset import Dataset
from mapkit.scans.effects import SensorEffects, apply_effects
from mapkit.scans.sampling import sample_poses, spatial_block_ids
from mapkit.scans.scanner import ScannerModel
from mapkit.scans.synth import ScanMaker

__all__ = ["Augmenter", "decode_no_return", "load_dataset_map"]

#: Fresh poses are drawn in rounds of this many times the missing count (spatial rejection).
_OVERDRAW = 1.3


def decode_no_return(ranges_m: NDArray[np.floating[Any]], scanner: ScannerModel) -> NDArray[np.float32]:
    """``(N, B)`` stored ranges -> float32 with every no-return beam as ``+inf``."""
    r = np.array(ranges_m, dtype=np.float32)
    miss = ~np.isfinite(r)
    if scanner.no_return == "range_max":
        miss |= r >= np.float32(scanner.range_max_m)
    r[miss] = np.inf
    return r


def load_dataset_map(ds: Dataset) -> OccupancyMap:
    """The map a dataset was made from, checked against the grid checksum in its meta.json."""
    from mapkit.scans.synth import grid_sha256

    info = ds.meta.get("map", {})
    path = info.get("path")
    if not path or not Path(path).exists():
        raise DatasetError(
            f"{ds.path}: augmentation and fresh poses need the dataset's map, but {path!r} is not there"
        )
    m = load_map(path)
    if grid_sha256(m) != info.get("grid_sha256"):
        raise DatasetError(f"{ds.path}: the map {path} changed since the dataset was made (checksum differs)")
    return m


@dataclass
class Augmenter:
    """Applies sensor effects to batches and makes fresh training epochs for one dataset."""

    dataset: Dataset
    scanner: ScannerModel
    effects: SensorEffects
    map: OccupancyMap | None = None
    region: NDArray[np.bool_] | None = None  # the dataset's sampling region, when it had one
    val_blocks: NDArray[np.int64] | None = None  # spatial split: held-out block ids
    block_m: float = 2.0
    _maker: ScanMaker | None = None

    @classmethod
    def for_dataset(cls, ds: Dataset, effects: SensorEffects, *, fresh: bool, split: str) -> Augmenter:
        scanner = ScannerModel.from_dict(ds.meta["scanner"])
        need_map = fresh or effects.obstacle_fraction > 0 or effects.vanished_fraction > 0
        m = load_dataset_map(ds) if need_map else None
        aug = cls(ds, scanner, effects, m)
        if fresh and m is not None:
            region_file = ds.path / "region.npy"
            if region_file.exists():
                aug.region = np.load(region_file).astype(bool)
            if split == "spatial":
                sp = ds.meta["splits"]["split_spatial.npy"]
                aug.block_m = float(sp["block_m"])
                val = np.asarray(ds.split_spatial) == 1
                aug.val_blocks = np.unique(spatial_block_ids(ds.poses[val, :2], m, aug.block_m))
        return aug

    def apply(
        self, ranges_m: NDArray[np.floating[Any]], poses: NDArray[np.float64], rng: np.random.Generator
    ) -> NDArray[np.float32]:
        """Effects on ``(n, B)`` stored ranges taken at base poses ``(n, 3)``; ``+inf`` = no return."""
        r = decode_no_return(ranges_m, self.scanner)
        if self.effects.is_noop():
            return r
        # apply_effects needs a map only for unmapped obstacles and vanished structure
        vanish = self.map is not None and self.effects.vanished_fraction > 0
        return apply_effects(
            r,
            se2_compose(poses, self.scanner.T_base_laser.as_array()),
            self.scanner.angles_array(),
            self.map if self.map is not None else _NO_MAP,
            self.effects,
            rng,
            range_min_m=self.scanner.range_min_m,
            range_max_m=self.scanner.range_max_m,
            caster=self._scan_maker().caster if vanish else None,
        )

    def _scan_maker(self) -> ScanMaker:
        """The map's scan maker (and raycaster), built once."""
        if self.map is None:
            raise DatasetError("fresh poses need the dataset's map")
        if self._maker is None:
            opts = self.dataset.meta.get("options", {})
            unknown: Literal["occupied", "free"] = "free" if opts.get("unknown") == "free" else "occupied"
            self._maker = ScanMaker(self.map, self.scanner, self.effects, unknown=unknown, threads=1)
        return self._maker

    def fresh_epoch(
        self, n: int, rng: np.random.Generator
    ) -> tuple[NDArray[np.float32], NDArray[np.float64]]:
        """``n`` new samples: ``(ranges (n, B) float32 with +inf no returns, base poses (n, 3))``."""
        if self.map is None:
            raise DatasetError("fresh poses need the dataset's map")
        opts = self.dataset.meta.get("options", {})
        heading = str(opts.get("heading_resolved", "uniform"))
        kept: list[NDArray[np.float64]] = []
        missing = n
        for _ in range(50):
            want = max(16, int(missing * (_OVERDRAW if self.val_blocks is not None else 1.0)))
            p = sample_poses(
                self.map,
                want,
                rng,
                clearance_m=float(opts.get("clearance_m", 0.2)),
                heading="fixed" if heading == "fixed" else "uniform",
                fixed_yaw_rad=float(opts.get("fixed_yaw_rad", 0.0)),
                region=self.region,
            )
            if self.val_blocks is not None:
                p = p[~np.isin(spatial_block_ids(p[:, :2], self.map, self.block_m), self.val_blocks)]
            kept.append(p[:missing])
            missing -= len(kept[-1])
            if missing <= 0:
                break
        else:
            raise DatasetError("fresh poses: the training blocks of the spatial split hold too little space")
        poses = np.concatenate(kept)
        laser = se2_compose(poses, self.scanner.T_base_laser.as_array())
        # +inf no returns; with no effects on, only the range limits
        return self._scan_maker().scans_at(laser, rng, encode=False), poses


class _NoMap:
    """Stands in for the map when no effect needs one (apply_effects only reads it for obstacles)."""


_NO_MAP: Any = _NoMap()
