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
    """``K`` pose hypotheses for each of ``N`` scans, best first, and the decision about them.

    Attributes:
        poses: ``(N, K, 3)`` ``[x_m, y_m, yaw_rad]`` of the base in the map frame. The yaw
            is the one given to :meth:`Localizer.localize` when the localizer does not
            estimate heading (``heading_estimated`` False). A scan with fewer than ``K``
            hypotheses has NaN rows at the end; a scan that was not localized has only NaN.
        scores: ``(N, K)`` in ``[0, 1]``, non-increasing along ``K`` (NaN where the pose is
            NaN); how well each hypothesis explains the scan. A localizer with a single
            hypothesis and no notion of confidence reports 1.0 (it says nothing about
            ambiguity).
        heading_estimated: whether the yaw comes from the scan (True) or was given (False).
        covariance: ``(N, 3, 3)`` covariance of the best pose (x, y in m², yaw in rad²),
            NaN where not localized; ``None`` when the localizer has no notion of it.
        confident: ``(N,)`` the best hypothesis can be trusted (the localizer's calibrated
            rule); ``None`` when the localizer makes no such decision.
        ambiguous: ``(N,)`` another place (the runner-up, ``poses[:, 1]``) explains the scan
            nearly as well as the best; ``None`` when not decided.
        reasons: ``(N,)`` why a scan was not localized (``""`` where it was); ``None`` when
            every scan gets a pose.
        lead_z: ``(N,)`` how far the best leads the runner-up beam by beam, in standard
            errors (:func:`mapkit.localize.decide.lead_z`; ``inf`` without a runner-up, NaN
            where not localized); ``None`` when not computed.
    """

    poses: NDArray[np.float64]
    scores: NDArray[np.float64]
    heading_estimated: bool
    covariance: NDArray[np.float64] | None = None
    confident: NDArray[np.bool_] | None = None
    ambiguous: NDArray[np.bool_] | None = None
    reasons: tuple[str, ...] | None = None
    lead_z: NDArray[np.float64] | None = None

    def __post_init__(self) -> None:
        p, s = np.asarray(self.poses), np.asarray(self.scores)
        if p.ndim != 3 or p.shape[2] != 3 or s.shape != p.shape[:2]:
            raise ValueError(f"poses must be (N, K, 3) and scores (N, K), got {p.shape} and {s.shape}")
        n = p.shape[0]
        if self.covariance is not None and np.shape(self.covariance) != (n, 3, 3):
            raise ValueError(f"covariance must be ({n}, 3, 3), got {np.shape(self.covariance)}")
        for name in ("confident", "ambiguous", "lead_z"):
            v = getattr(self, name)
            if v is not None and np.shape(v) != (n,):
                raise ValueError(f"{name} must be ({n},), got {np.shape(v)}")
        if self.reasons is not None and len(self.reasons) != n:
            raise ValueError(f"reasons must have {n} entries, got {len(self.reasons)}")

    @property
    def n(self) -> int:
        return int(self.poses.shape[0])

    def best(self) -> NDArray[np.float64]:
        """``(N, 3)`` the first (best) hypothesis of every scan (NaN where not localized)."""
        return np.asarray(self.poses[:, 0, :], dtype=np.float64)

    def runner_up(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """``(N, 3)`` poses and ``(N,)`` scores of the second hypothesis (NaN where there is none)."""
        if self.poses.shape[1] < 2:
            return np.full((self.n, 3), np.nan), np.full(self.n, np.nan)
        poses = np.asarray(self.poses[:, 1, :], dtype=np.float64)
        return poses, np.asarray(self.scores[:, 1], dtype=np.float64)

    def localized(self) -> NDArray[np.bool_]:
        """``(N,)`` whether the scan got a pose at all."""
        return np.asarray(np.all(np.isfinite(self.poses[:, 0, :]), axis=1))

    def in_frame(self, T_new_map: ArrayLike) -> Hypotheses:
        """The same hypotheses in another frame: ``T_new_base = T_new_map * T_map_base`` for every
        pose, covariances rotated with it (``A cov A^T``, ``A = diag(R(yaw), 1)``); scores and
        decisions unchanged. ``T_new_map`` ``[x_m, y_m, yaw_rad]``."""
        from dataclasses import replace

        from mapkit.geometry import se2_compose, se2_rotate_covariance

        T = np.asarray(T_new_map, dtype=np.float64).reshape(3)
        flat = self.poses.reshape(-1, 3)
        ok = np.all(np.isfinite(flat), axis=1)
        moved = np.full_like(flat, np.nan)
        if ok.any():
            moved[ok] = se2_compose(T, flat[ok])
        cov = self.covariance
        if cov is not None:
            cov = se2_rotate_covariance(cov, float(T[2]))
        return replace(self, poses=moved.reshape(self.poses.shape), covariance=cov)

    def reason(self, i: int) -> str:
        """Why scan ``i`` was not localized (``""`` when it was)."""
        if self.reasons is not None:
            return self.reasons[i]
        return "" if bool(self.localized()[i]) else "not localized"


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
