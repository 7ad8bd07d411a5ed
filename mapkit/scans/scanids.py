"""Which scan is which: a stable 64-bit identity for every recorded scan, and the trained-on check.

A labelled real dataset (``mapkit label``) records the identity of every scan it holds
(``scan_ids.npy``), a model trained on it records the ones it trained on
(``checkpoint["real_scans"]``), and ``mapkit localize`` and ``evaluate`` refuse to score a
model on scans it was trained on (:func:`trained_scan_overlap`).

:func:`scan_ids` is a digest of the scan itself, not of where it was read from: the same
scan read from the bag again, or from a copy of the bag under another name, gets the same
id, and a scan with another stamp or another reading gets another one (a collision between
two different scans has probability about ``n**2 / 2**65``).
"""

from __future__ import annotations

import hashlib
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from mapkit.errors import MapkitError, UsageError

__all__ = ["SCAN_ID_DEFINITION", "TrainedOverlap", "check_trained_scans", "scan_ids", "trained_scan_overlap"]

#: What :func:`scan_ids` digests, in words (datasets and checkpoints record it).
SCAN_ID_DEFINITION = (
    "blake2b (8-byte digest) of the stamp as little-endian int64 nanoseconds followed by the ranges "
    "as little-endian float32 metres with every non-finite reading written as +inf; read as a "
    "little-endian uint64"
)


def scan_ids(stamps_ns: ArrayLike, ranges_m: ArrayLike) -> NDArray[np.uint64]:
    """``(N,)`` uint64 identities of ``N`` scans: ``stamps_ns (N,)`` int64, ``ranges_m (N, B)``.

    Each id is :data:`SCAN_ID_DEFINITION`: the ranges are taken as float32 (what a LaserScan
    holds) and NaN, ``-inf`` and ``+inf`` all become ``+inf``, so the way a reader writes a
    no return does not change the id. Ranges the reader turned into no returns (below
    ``range_min``, above ``range_max``) must be turned the same way every time, which
    :func:`mapkit.recordings.laserscans.read_scans` does.

    Raises:
        UsageError: shapes that do not fit (one line).
    """
    t = np.asarray(stamps_ns)
    r = np.asarray(ranges_m)
    if t.ndim != 1 or r.ndim != 2 or r.shape[0] != t.shape[0]:
        raise UsageError(f"scan ids need stamps (N,) and ranges (N, B), got {t.shape} and {r.shape}")
    if t.size and not np.issubdtype(t.dtype, np.integer):
        raise UsageError(f"scan stamps must be integer nanoseconds, got {t.dtype}")
    stamps = np.ascontiguousarray(t, dtype="<i8")
    ranges = np.array(r, dtype="<f4", order="C", copy=True)
    ranges[~np.isfinite(ranges)] = np.inf
    out = bytearray()
    for i in range(stamps.shape[0]):
        h = hashlib.blake2b(stamps[i].tobytes(), digest_size=8)
        h.update(ranges[i].tobytes())
        out += h.digest()
    return np.frombuffer(bytes(out), dtype="<u8").astype(np.uint64)


@dataclass(frozen=True)
class TrainedOverlap:
    """Which of the scans about to be scored a model was trained on.

    Attributes:
        trained: ``(N,)`` bool, one per scan about to be scored.
        bags: the recordings the overlapping scans were labelled from (as the model recorded
            them), in the model's order, each once.
    """

    trained: NDArray[np.bool_]
    bags: tuple[str, ...]

    @property
    def count(self) -> int:
        return int(self.trained.sum())

    def message(self, model: str) -> str:
        """The one-line refusal (``--allow-trained-scans`` scores them anyway)."""
        return (
            f"--model {model} was trained on {self.count} of these scans (labelled from "
            f"{', '.join(self.bags)}); score it on other scans (--from/--until) or pass --allow-trained-scans"
        )

    def as_dict(self) -> dict[str, Any]:
        return {"trained_on": self.count, "scans": int(self.trained.size), "bags": list(self.bags)}


def trained_scan_overlap(real_scans: Sequence[Mapping[str, Any]] | None, ids: ArrayLike) -> TrainedOverlap:
    """Which scans of ``ids (N,)`` uint64 are among a checkpoint's ``real_scans`` records.

    ``real_scans`` is ``checkpoint["real_scans"]`` (``None`` or empty: a model trained on
    synthetic scans only; then nothing overlaps): one record per labelled dataset with its
    ``bag`` and ``scan_ids`` (whole numbers).
    """
    want = np.asarray(ids, dtype=np.uint64).reshape(-1)
    trained = np.zeros(want.shape[0], dtype=bool)
    bags: list[str] = []
    for rec in real_scans or ():
        got = np.asarray([int(v) for v in rec.get("scan_ids", ())], dtype=np.uint64)
        hit = np.isin(want, got)
        if hit.any():
            trained |= hit
            bag = str(rec.get("bag", rec.get("dataset", "?")))
            if bag not in bags:
                bags.append(bag)
    return TrainedOverlap(trained, tuple(bags))


def check_trained_scans(
    real_scans: Sequence[Mapping[str, Any]] | None,
    model: str,
    stamps_ns: ArrayLike,
    ranges_m: ArrayLike,
    *,
    allow: bool = False,
    warn: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """Refuse to score a model on scans it was trained on (``mapkit localize``, ``evaluate``).

    ``real_scans`` is the model's ``checkpoint["real_scans"]``; the scans about to be scored
    are ``stamps_ns (N,)`` and ``ranges_m (N, B)`` as read from the recording. When any of
    them was trained on: without ``allow`` a one-line :class:`~mapkit.errors.MapkitError`
    (:meth:`TrainedOverlap.message`), with it one loud warning line to ``warn``. Returns
    summary.json's ``trained_scans`` record: ``trained_on``, ``scans``, ``bags``, ``allowed``
    (whether ``--allow-trained-scans`` was given). A model trained on synthetic scans only
    costs nothing (no id is computed).
    """
    t = np.asarray(stamps_ns).reshape(-1)
    if real_scans:
        ov = trained_scan_overlap(real_scans, scan_ids(t, ranges_m))
    else:
        ov = TrainedOverlap(np.zeros(t.shape[0], dtype=bool), ())
    if ov.count and not allow:
        raise MapkitError(ov.message(model))
    if ov.count and warn is not None:
        warn(
            f"WARNING: --model {model} was trained on {ov.count} of these scans (labelled from "
            f"{', '.join(ov.bags)}); scoring them anyway (--allow-trained-scans): the figures are not "
            "those of unseen scans"
        )
    return {**ov.as_dict(), "allowed": bool(allow)}
