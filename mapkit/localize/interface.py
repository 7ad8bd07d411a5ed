"""The localizer interface: scans in, pose hypotheses with scores out.

Every way mapkit localizes a scan (the pose network today; geometric refinement against
the map, several hypotheses with a confidence, and a classical correlative matcher later)
implements :class:`Localizer`, so evaluation, benchmarks and robots call them alike::

    hyp = localizer.localize(ranges_m, yaw_rad=yaw)   # ranges (N, B) metres, +inf/NaN = no return
    best = hyp.best()                                  # (N, 3) [x_m, y_m, yaw_rad], T_map_base

Frames: hypotheses are poses of the robot **base** in the map frame (``T_map_base``), the
frame datasets are labelled in (``poses.npy``); the scan was taken from
``T_map_base * scanner.T_base_laser``. This module imports numpy only.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray

from mapkit.scans.scanner import ScannerModel

__all__ = ["Hypotheses", "Localizer"]


@dataclass(frozen=True, eq=False)
class Hypotheses:
    """``K`` pose hypotheses for each of ``N`` scans, best first.

    Attributes:
        poses: ``(N, K, 3)`` ``[x_m, y_m, yaw_rad]`` of the base in the map frame. The yaw
            is the one given to :meth:`Localizer.localize` when the localizer does not
            estimate heading (``heading_estimated`` False).
        scores: ``(N, K)`` in ``[0, 1]``, non-increasing along ``K``; how much the localizer
            believes each hypothesis. A localizer with a single hypothesis and no notion of
            confidence reports 1.0 (it says nothing about ambiguity).
        heading_estimated: whether the yaw comes from the scan (True) or was given (False).
    """

    poses: NDArray[np.float64]
    scores: NDArray[np.float64]
    heading_estimated: bool

    def __post_init__(self) -> None:
        p, s = np.asarray(self.poses), np.asarray(self.scores)
        if p.ndim != 3 or p.shape[2] != 3 or s.shape != p.shape[:2]:
            raise ValueError(f"poses must be (N, K, 3) and scores (N, K), got {p.shape} and {s.shape}")

    @property
    def n(self) -> int:
        return int(self.poses.shape[0])

    def best(self) -> NDArray[np.float64]:
        """``(N, 3)`` the first (best) hypothesis of every scan."""
        return np.asarray(self.poses[:, 0, :], dtype=np.float64)


class Localizer(Protocol):
    """Anything that turns scans of one scanner into pose hypotheses in one map."""

    @property
    def scanner(self) -> ScannerModel:
        """The beam geometry ``localize`` expects: ranges in this scanner's beam order."""
        ...

    @property
    def needs_yaw(self) -> bool:
        """True when ``localize`` needs the base's yaw (the paper's known-heading mode)."""
        ...

    def localize(self, ranges_m: ArrayLike, *, yaw_rad: ArrayLike | None = None) -> Hypotheses:
        """Scans ``(N, B)`` metres (``+inf``/NaN = no return) -> :class:`Hypotheses` for each."""
        ...
