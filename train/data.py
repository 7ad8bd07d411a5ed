"""Training data: batches of preprocessed scans and normalized targets from a memmapped dataset.

Preprocessing happens per batch (one :func:`~mapkit.train.preprocess.preprocess_ranges` call
on a whole index batch), never per sample, and reads only the rows of the batch from the
memory-mapped ``ranges.npy``. Heading mode ``"known"`` (the paper's): the ring is placed by
map angle using the ground-truth yaw of ``poses.npy``; the targets are the base's (x, y).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from numpy.typing import NDArray

from mapkit.errors import DatasetError
from mapkit.scans.dataset import Dataset
from mapkit.train.preprocess import InputSpec, TargetNorm, preprocess_ranges

__all__ = [
    "HEADINGS",
    "PoseBatches",
    "RangeTransform",
    "array_batches",
    "make_batch",
    "map_extent_xy",
    "shuffled_batches",
]

#: ``(ranges (n, B), base poses (n, 3)) -> ranges (n, B)``: a change applied to stored scans.
RangeTransform = Callable[[NDArray[np.float32], NDArray[np.float64]], NDArray[np.float32]]

HEADINGS: tuple[str, ...] = ("known",)


def map_extent_xy(meta_map: dict[str, Any]) -> tuple[float, float, float, float]:
    """World bounding box ``(x_min, y_min, x_max, y_max)`` of the map image from ``meta["map"]``."""
    try:
        w_px, h_px = (int(v) for v in meta_map["size_px"])
        res = float(meta_map["resolution_m"])
        ox, oy, oyaw = (float(v) for v in meta_map["origin"])
    except (KeyError, TypeError, ValueError) as err:
        raise DatasetError(f"dataset meta.json's map lacks size_px/resolution_m/origin ({err})") from None
    c, s = math.cos(oyaw), math.sin(oyaw)
    corners = [(0.0, 0.0), (w_px * res, 0.0), (0.0, h_px * res), (w_px * res, h_px * res)]
    xs = [ox + c * u - s * v for u, v in corners]
    ys = [oy + s * u + c * v for u, v in corners]
    return min(xs), min(ys), max(xs), max(ys)


@dataclass(frozen=True)
class PoseBatches:
    """One split's samples of a dataset, served as preprocessed tensor batches.

    ``indices`` are the rows of the split (sorted); ``spec`` and ``norm`` define inputs and
    targets: ``x (N, 2, ring_beams)`` float32 and ``y (N, 2)`` float32 normalized (x, y).
    """

    dataset: Dataset
    indices: NDArray[np.int64]
    spec: InputSpec
    norm: TargetNorm
    heading: str = "known"

    @classmethod
    def from_dataset(
        cls,
        ds: Dataset,
        part: str,
        *,
        split: str = "random",
        spec: InputSpec,
        norm: TargetNorm,
        heading: str = "known",
    ) -> PoseBatches:
        """``part`` "train" (split value 0) or "val" (1) of the ``random`` or ``spatial`` split."""
        if heading not in HEADINGS:
            raise DatasetError(f"heading mode must be one of {', '.join(HEADINGS)}, got {heading!r}")
        code = {"train": 0, "val": 1}[part]
        idx = np.flatnonzero(np.asarray(ds.split_array(split)) == code).astype(np.int64)
        if idx.size == 0:
            raise DatasetError(f"{ds.path}: the {split} split has no {part} samples")
        return cls(ds, idx, spec, norm, heading)

    def __len__(self) -> int:
        return int(self.indices.size)

    def load(
        self, rows: NDArray[np.int64], transform: RangeTransform | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Dataset rows -> ``(x (n, 2, R) float32, y (n, 2) float32)``, one preprocessing call.

        ``transform(ranges (n, B), poses (n, 3)) -> ranges`` changes the stored scans first
        (training's on-the-fly sensor effects).
        """
        order = np.argsort(rows, kind="stable")  # memmap reads in increasing row order
        sorted_rows = rows[order]
        ranges = np.asarray(self.dataset.ranges_m[sorted_rows])  # (n, B) float32
        poses = np.asarray(self.dataset.poses[sorted_rows])  # (n, 3) x, y, yaw
        inv = np.empty_like(order)
        inv[order] = np.arange(order.size)
        ranges, poses = ranges[inv], poses[inv]
        if transform is not None:
            ranges = transform(ranges, poses)
        return make_batch(ranges, poses, self.spec, self.norm)

    def batches(
        self, batch_size: int, *, rng: np.random.Generator | None = None, drop_last: bool = False
    ) -> Iterator[tuple[torch.Tensor, torch.Tensor]]:
        """Batches over the split; shuffled by ``rng`` when given, else in dataset order."""
        yield from shuffled_batches(self, batch_size, rng=rng, drop_last=drop_last)

    def batches_of(
        self,
        rows: NDArray[np.int64],
        batch_size: int,
        *,
        drop_last: bool = False,
        transform: RangeTransform | None = None,
    ) -> Iterator[tuple[torch.Tensor, torch.Tensor]]:
        """Batches over the given dataset ``rows`` in their order (a process's share of an epoch)."""
        for chunk in _chunks(len(rows), batch_size, drop_last):
            yield self.load(rows[chunk], transform)

    def num_batches(self, batch_size: int, *, drop_last: bool = False) -> int:
        n = len(self)
        return n // batch_size if drop_last else -(-n // batch_size)

    def positions_m(self) -> NDArray[np.float64]:
        """``(N, 2)`` ground-truth (x, y) of the split, metres."""
        return np.asarray(self.dataset.poses[self.indices, :2], dtype=np.float64)


def _chunks(n: int, batch_size: int, drop_last: bool) -> Iterator[slice]:
    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    stop = n - (n % batch_size if drop_last else 0)
    for start in range(0, stop, batch_size):
        if start < n:
            yield slice(start, min(start + batch_size, n))


def make_batch(
    ranges_m: NDArray[np.floating[Any]], poses: NDArray[np.float64], spec: InputSpec, norm: TargetNorm
) -> tuple[torch.Tensor, torch.Tensor]:
    """``ranges (n, B)`` + base poses ``(n, 3)`` -> ``(x (n, 2, R), y (n, 2))`` float32 tensors."""
    x = preprocess_ranges(ranges_m, spec, yaw_rad=poses[:, 2])  # (n, 2, R)
    y = norm.normalize(poses[:, :2]).astype(np.float32)  # (n, 2)
    return torch.from_numpy(x), torch.from_numpy(y)


def array_batches(
    ranges_m: NDArray[np.floating[Any]],
    poses: NDArray[np.float64],
    spec: InputSpec,
    norm: TargetNorm,
    batch_size: int,
    *,
    drop_last: bool = False,
) -> Iterator[tuple[torch.Tensor, torch.Tensor]]:
    """Batches over in-memory samples in their order (training's fresh poses)."""
    for chunk in _chunks(len(poses), batch_size, drop_last):
        yield make_batch(ranges_m[chunk], poses[chunk], spec, norm)


def shuffled_batches(
    data: PoseBatches, batch_size: int, *, rng: np.random.Generator | None = None, drop_last: bool = False
) -> Iterator[tuple[torch.Tensor, torch.Tensor]]:
    """Yield ``(x, y)`` tensor batches of ``data``; the permutation comes from ``rng`` (seeded)."""
    rows = data.indices if rng is None else data.indices[rng.permutation(len(data))]
    yield from data.batches_of(rows, batch_size, drop_last=drop_last)
