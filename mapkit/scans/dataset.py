"""The dataset directory `mapkit synth` writes and training reads.

Layout (all arrays are ``.npy`` files, loadable with ``np.load(path, mmap_mode="r")``)::

    DIR/
      ranges.npy         (N, B) float32   metres; no return as the scanner writes it (+inf by default)
      poses.npy          (N, 3) float64   x_m, y_m, yaw_rad of the robot base in the map frame (T_map_base)
      split.npy          (N,)   uint8     the random split (the paper's): 0 train, 1 validation
      split_spatial.npy  (N,)   uint8     a spatially disjoint split (held-out blocks of the map)
      meta.json                           scanner model (angles_rad, range_max_m, T_base_laser, ...), map
                                          file and checksum, every option, seed, tool version
      preview.png                         the map with the sampled poses and a few scans as rays
      region.npy         (H, W) bool      only when sampling was restricted to a region: the allowed
                                          cells (training's fresh poses sample the same region)

A **labelled real dataset** (``mapkit label``, :mod:`mapkit.localize.label`) has the same
layout and meta keys: ``ranges.npy`` holds recorded scans (no return always ``+inf``, the
range limits applied as synth applies them), ``poses.npy`` the confident fixes of
``mapkit localize``'s correlative method, ``options.heading_resolved`` is ``"uniform"``, and
``meta.json`` adds a ``"real"`` record (the bag, topic, window, counts, calibration). It
also holds three optional arrays, which :func:`open_dataset` loads when present (``None``
otherwise; a synthetic dataset has none of them)::

      stamps_ns.npy      (N,)   int64     when each scan was taken (integer nanoseconds)
      scores.npy         (N,)   float32   the fix's score (the share of beams the map explains)
      scan_ids.npy       (N,)   uint64    each scan's identity (:func:`mapkit.scans.scanids.scan_ids`)

The scan of sample ``i`` was taken from ``T_map_laser = T_map_base[i] * T_base_laser``.
The directory is built under a temporary name and renamed when complete (see
:func:`mapkit.fileio.atomic_directory`), so a directory with ``meta.json`` is complete.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from mapkit.errors import DatasetError

__all__ = ["FORMAT", "FORMAT_VERSION", "OPTIONAL_ARRAYS", "Dataset", "open_dataset"]

FORMAT = "mapkit-dataset"
FORMAT_VERSION = 1
ARRAYS = ("ranges.npy", "poses.npy", "split.npy", "split_spatial.npy")
#: Optional arrays (a labelled real dataset has them) and the dtype each must have.
OPTIONAL_ARRAYS: dict[str, type[np.generic]] = {
    "stamps_ns.npy": np.int64,
    "scores.npy": np.float32,
    "scan_ids.npy": np.uint64,
}


@dataclass(frozen=True)
class Dataset:
    """A synthesized dataset, its arrays memory-mapped read-only."""

    path: Path
    ranges_m: NDArray[np.float32]  # (N, B)
    poses: NDArray[np.float64]  # (N, 3) T_map_base
    split: NDArray[np.uint8]  # (N,) random split, 0 train / 1 val
    split_spatial: NDArray[np.uint8]  # (N,) spatially disjoint split
    meta: dict[str, Any]
    stamps_ns: NDArray[np.int64] | None = None  # (N,) a labelled real dataset's scan stamps
    scores: NDArray[np.float32] | None = None  # (N,) its fixes' scores
    scan_ids: NDArray[np.uint64] | None = None  # (N,) its scans' identities (mapkit.scans.scanids)

    @property
    def is_real(self) -> bool:
        """Recorded scans labelled by ``mapkit label`` (``meta.json`` has a ``"real"`` record)."""
        return isinstance(self.meta.get("real"), dict)

    @property
    def n(self) -> int:
        return int(self.ranges_m.shape[0])

    @property
    def beams(self) -> int:
        return int(self.ranges_m.shape[1])

    @property
    def angles_rad(self) -> NDArray[np.float64]:
        """``(B,)`` beam angles relative to the laser heading."""
        return np.asarray(self.meta["scanner"]["angles_rad"], dtype=np.float64)

    @property
    def range_max_m(self) -> float:
        return float(self.meta["scanner"]["range_max_m"])

    def split_array(self, kind: str = "random") -> NDArray[np.uint8]:
        """The ``random`` or ``spatial`` split."""
        if kind == "random":
            return self.split
        if kind == "spatial":
            return self.split_spatial
        raise DatasetError(f"split must be 'random' or 'spatial', got {kind!r}")


def open_dataset(path: str | Path) -> Dataset:
    """Open a `mapkit synth` directory; raises :class:`DatasetError` with one line on bad input."""
    d = Path(path)
    if not d.exists():
        raise DatasetError(f"{d}: no such dataset directory")
    if not d.is_dir():
        raise DatasetError(f"{d}: not a directory (a dataset is a directory written by mapkit synth)")
    meta_path = d / "meta.json"
    if not meta_path.exists():
        raise DatasetError(f"{d}: no meta.json: not a mapkit dataset (or an unfinished one)")
    try:
        meta = json.loads(meta_path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise DatasetError(f"{meta_path}: cannot read: {err}") from err
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise DatasetError(f"{meta_path}: not a mapkit dataset (format is not {FORMAT!r})")
    if meta.get("format_version") != FORMAT_VERSION:
        raise DatasetError(
            f"{meta_path}: dataset format version {meta.get('format_version')} is not {FORMAT_VERSION}"
        )
    arrays: dict[str, np.ndarray] = {}
    for name in ARRAYS:
        p = d / name
        if not p.exists():
            raise DatasetError(f"{d}: missing {name}")
        try:
            arrays[name] = np.load(p, mmap_mode="r", allow_pickle=False)
        except (OSError, ValueError) as err:
            raise DatasetError(f"{p}: cannot load: {err}") from err
    ranges, poses = arrays["ranges.npy"], arrays["poses.npy"]
    n = ranges.shape[0]
    if ranges.ndim != 2 or ranges.dtype != np.float32:
        raise DatasetError(f"{d}: ranges.npy must be (N, B) float32, got {ranges.shape} {ranges.dtype}")
    if poses.shape != (n, 3):
        raise DatasetError(f"{d}: poses.npy must be ({n}, 3), got {poses.shape}")
    for name in ("split.npy", "split_spatial.npy"):
        if arrays[name].shape != (n,):
            raise DatasetError(f"{d}: {name} must have shape ({n},), got {arrays[name].shape}")
    if len(meta.get("scanner", {}).get("angles_rad", [])) != ranges.shape[1]:
        raise DatasetError(f"{d}: meta.json's scanner has not {ranges.shape[1]} beam angles")
    optional: dict[str, Any] = {}
    for name, dtype in OPTIONAL_ARRAYS.items():
        p = d / name
        if not p.exists():
            optional[name] = None
            continue
        try:
            a = np.load(p, mmap_mode="r", allow_pickle=False)
        except (OSError, ValueError) as err:
            raise DatasetError(f"{p}: cannot load: {err}") from err
        if a.shape != (n,) or a.dtype != dtype:
            raise DatasetError(f"{d}: {name} must be ({n},) {np.dtype(dtype).name}, got {a.shape} {a.dtype}")
        optional[name] = a
    return Dataset(
        path=d,
        ranges_m=ranges,
        poses=poses,
        split=arrays["split.npy"],
        split_spatial=arrays["split_spatial.npy"],
        meta=meta,
        stamps_ns=optional["stamps_ns.npy"],
        scores=optional["scores.npy"],
        scan_ids=optional["scan_ids.npy"],
    )
