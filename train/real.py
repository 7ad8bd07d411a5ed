"""Labelled real scans in the full-pose model's training (``mapkit train --real DATASET``).

``mapkit label`` turns a recording's confident fixes into a dataset of real scans
(:mod:`mapkit.localize.label`); :class:`RealScans` mixes one or more of them into
:func:`mapkit.train.proposer.train_proposer`:

* **Checked first** (one line each, before any training): every ``--real`` dataset must be a
  labelled one (``scan_ids.npy`` and a ``"real"`` record in meta.json), labelled in the map
  the synthetic dataset was made in (``grid_sha256``) and recorded with its scanner (beam
  directions in the base frame, range limits, mount: :func:`mapkit.localize.calibrate.scanner_sha256`).
  A scan of another map names places that are not the network's classes; a scan of another
  scanner does not fit its input ring.
* **Training** (``split.npy == 0`` of each real dataset): a share ``real_ratio`` of every
  batch (:meth:`RealScans.per_batch`), drawn as a stream of shuffled passes over the real
  training scans (:meth:`RealScans.stream`): each real scan is used about equally often and,
  being far fewer than the synthetic ones, many times per epoch (with replacement over
  epochs). The synthetic part of the batch is what it was (fresh poses, every effect).
* **Light augmentation only**: the real scans get the synthetic part's dropped beams
  (``dropout_prob`` of the training effects, 2 % by default), drawn anew each time a scan is
  used, and nothing else. They already carry what the other effects imitate (range noise,
  people, open doors and moved furniture, glass), so simulated obstacles or vanished
  structure would stack a second, made-up layer on real ones; fresh dropouts are cheap and
  keep the network from memorizing a few hundred scans it sees many times.
* **Validation** (``split.npy == 1``): the stored scans as they are, scored like the synthetic
  validation (``real_val_recall_at_K``, ``real_val_top1_median_m``).
* **What it trained on** (:meth:`RealScans.record`): the identities of the training scans
  actually used, per dataset, for ``checkpoint["real_scans"]`` (``mapkit localize`` and
  ``evaluate`` refuse to score the model on them).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from mapkit.errors import DatasetError
from mapkit.scans.dataset import Dataset, open_dataset
from mapkit.scans.effects import SensorEffects
from mapkit.scans.scanner import ScannerModel
from mapkit.train.augment import Augmenter, decode_no_return

__all__ = ["RealScans"]

#: At most this many real validation scans are scored each epoch (as the synthetic ones).
MAX_VAL_SCANS = 4000


def _describe(s: ScannerModel) -> str:
    fov_deg = math.degrees(s.fov_rad)
    return f"{s.beam_count} beams over {fov_deg:.1f} deg, {s.range_min_m:g}-{s.range_max_m:g} m"


def _check(real: Dataset, synth: Dataset, path: Path) -> None:
    """Refuse (one line) a dataset that is not labelled, of another map or of another scanner."""
    from mapkit.localize.calibrate import scanner_sha256

    if not real.is_real or real.scan_ids is None or real.stamps_ns is None:
        raise DatasetError(
            f"--real {path}: not a labelled real dataset (no scan_ids.npy or no 'real' record in meta.json); "
            "make one with mapkit label BAG --map MAP -o DIR"
        )
    got, want = real.meta.get("map", {}), synth.meta.get("map", {})
    if got.get("grid_sha256") != want.get("grid_sha256"):
        raise DatasetError(
            f"--real {path}: labelled in another map ({got.get('path')}) than {synth.path} was made in "
            f"({want.get('path')}); label the recording in that map (mapkit label BAG --map ...)"
        )
    a = ScannerModel.from_dict(real.meta["scanner"])
    b = ScannerModel.from_dict(synth.meta["scanner"])
    if a.beam_count != b.beam_count or scanner_sha256(a) != scanner_sha256(b):
        raise DatasetError(
            f"--real {path}: recorded with another scanner ({_describe(a)}) than {synth.path} "
            f"({_describe(b)}, beams, range limits and mount must match); make the synthetic dataset "
            "with mapkit synth --scanner-from BAG"
        )


@dataclass(eq=False)
class RealScans:
    """The real training and validation scans of one or more labelled datasets.

    Attributes:
        datasets: the labelled datasets, in the order given.
        source: ``(M,)`` which dataset each real training scan comes from.
        rows: ``(M,)`` its row in that dataset.
        ranges_m: ``(M, B)`` float32 training scans, no return as ``+inf``.
        poses: ``(M, 3)`` their fixes, ``T_map_base``.
        val_ranges_m: ``(V, B)`` float32 validation scans (``split.npy == 1``), ``+inf`` no return.
        val_poses: ``(V, 3)`` their fixes.
        used: ``(M,)`` whether a training step has used the scan yet.
        augmenter: the real scans' light augmentation (dropped beams only).
    """

    datasets: list[Dataset]
    source: NDArray[np.int64]
    rows: NDArray[np.int64]
    ranges_m: NDArray[np.float32]
    poses: NDArray[np.float64]
    val_ranges_m: NDArray[np.float32]
    val_poses: NDArray[np.float64]
    used: NDArray[np.bool_]
    augmenter: Augmenter

    @classmethod
    def open(cls, paths: Sequence[str | Path], synth: Dataset, *, dropout_prob: float) -> RealScans:
        """Open and check the labelled datasets ``paths`` against the synthetic dataset ``synth``.

        Raises:
            DatasetError: a dataset that cannot be used (one line, see the module docstring).
        """
        if not paths:
            raise DatasetError("no --real dataset given")
        datasets: list[Dataset] = []
        for p in paths:
            path = Path(p)
            try:
                ds = open_dataset(path)
            except DatasetError as err:
                raise DatasetError(f"--real {path}: {err}") from None
            _check(ds, synth, path)
            if any(ds.path.resolve() == d.path.resolve() for d in datasets):
                raise DatasetError(f"--real {path}: given twice")
            datasets.append(ds)
        scanner = ScannerModel.from_dict(datasets[0].meta["scanner"])
        src, rows, ranges, poses, v_ranges, v_poses = [], [], [], [], [], []
        for k, ds in enumerate(datasets):
            split = np.asarray(ds.split)
            tr, va = np.flatnonzero(split == 0), np.flatnonzero(split == 1)
            src.append(np.full(tr.size, k, dtype=np.int64))
            rows.append(tr.astype(np.int64))
            ranges.append(decode_no_return(np.asarray(ds.ranges_m[tr]), scanner))
            poses.append(np.asarray(ds.poses[tr], dtype=np.float64))
            v_ranges.append(decode_no_return(np.asarray(ds.ranges_m[va]), scanner))
            v_poses.append(np.asarray(ds.poses[va], dtype=np.float64))
        effects = SensorEffects(dropout_prob=float(dropout_prob))
        aug = Augmenter.for_dataset(datasets[0], effects, fresh=False, split="random")
        train_ranges = np.concatenate(ranges)
        return cls(
            datasets=datasets,
            source=np.concatenate(src),
            rows=np.concatenate(rows),
            ranges_m=train_ranges,
            poses=np.concatenate(poses),
            val_ranges_m=np.concatenate(v_ranges)[:MAX_VAL_SCANS],
            val_poses=np.concatenate(v_poses)[:MAX_VAL_SCANS],
            used=np.zeros(train_ranges.shape[0], dtype=bool),
            augmenter=aug,
        )

    @property
    def n_train(self) -> int:
        return int(self.ranges_m.shape[0])

    @property
    def n_val(self) -> int:
        return int(self.val_ranges_m.shape[0])

    def per_batch(self, batch_size: int, real_ratio: float) -> int:
        """Real scans in a batch of ``batch_size``: ``round(batch_size * real_ratio)``, at least 1
        when the ratio is above 0 and there are real training scans, and at most
        ``batch_size - 1`` (the synthetic part never vanishes)."""
        if real_ratio <= 0 or self.n_train == 0:
            return 0
        return int(min(max(1, round(batch_size * real_ratio)), batch_size - 1))

    def stream(self, count: int, rng: np.random.Generator) -> NDArray[np.int64]:
        """``(count,)`` indices into the training scans: shuffled passes over all of them, one
        after the other (each scan used about equally often)."""
        if count <= 0 or self.n_train == 0:
            return np.zeros(0, dtype=np.int64)
        passes = -(-count // self.n_train)
        return np.concatenate([rng.permutation(self.n_train) for _ in range(passes)])[:count].astype(np.int64)

    def augmented(self, idx: NDArray[np.int64], rng: np.random.Generator) -> NDArray[np.float32]:
        """``(len(idx), B)`` float32 training scans ``idx`` with their light augmentation."""
        return self.augmenter.apply(self.ranges_m[idx], self.poses[idx], rng)

    def mark_used(self, idx: NDArray[np.int64]) -> None:
        self.used[idx] = True

    def record(self) -> list[dict[str, Any]]:
        """``checkpoint["real_scans"]``: per dataset whose training scans a step used, the
        dataset, its bag and topic, how many scans and their ids (whole numbers), and the
        first and last stamp (ns) among them."""
        out: list[dict[str, Any]] = []
        for k, ds in enumerate(self.datasets):
            rows = np.sort(self.rows[(self.source == k) & self.used])
            if rows.size == 0:
                continue
            assert ds.scan_ids is not None and ds.stamps_ns is not None  # checked in open
            stamps = np.asarray(ds.stamps_ns[rows], dtype=np.int64)
            real = ds.meta.get("real", {})
            out.append(
                {
                    "dataset": str(ds.path.resolve()),
                    "bag": real.get("bag"),
                    "topic": real.get("topic"),
                    "n": int(rows.size),
                    "scan_ids": [int(v) for v in np.asarray(ds.scan_ids[rows], dtype=np.uint64)],
                    "first_stamp_ns": int(stamps.min()),
                    "last_stamp_ns": int(stamps.max()),
                }
            )
        return out
