"""Where a map lets a robot localize from one scan: a map of the localizer's expected errors.

Scans are synthesized on a square lattice of positions over the map's free space (``step_m``
apart, at least ``clearance_m`` from walls), at ``headings`` evenly spaced headings each (the
same offset for every position), with the chosen scanner and sensor effects, and localized by
any localizer of the shared stages (:class:`mapkit.localize.pipeline.MapLocalizer`:
``correlative``, ``net`` or ``hybrid``, calibrated as the commands calibrate it). Per
position, over its headings:

* ``error_m``: the median position error (a scan not localized counts as ``MISS_ERROR_M``);
* ``wrong``: the share of scans not within 0.25 m and 5° (not localized included);
* ``ambiguous``: the share flagged ambiguous;
* ``confident_wrong``: the share flagged confident that are wrong (the dangerous answers).

:func:`worst_regions` groups the lattice cells where the localizer is wrong or ambiguous
most often into connected regions and describes them ("x 3.0..7.5 m, y 1.0..2.0 m: 40 % wrong,
35 % ambiguous"); :func:`compare_with_errors` correlates the predicted error with the errors
of a real recording per lattice cell (``evaluate``'s errors.csv).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from mapkit.errors import UsageError
from mapkit.geometry import wrap_angle
from mapkit.occupancy.occmap import OccupancyMap
from mapkit.scans.effects import SensorEffects, deployment_effects

__all__ = [
    "FIGURES",
    "Localizability",
    "LocalizabilityOptions",
    "Region",
    "compare_with_errors",
    "localizability",
    "worst_regions",
]

#: The per-position figures, in panel order.
FIGURES: tuple[str, ...] = ("error_m", "wrong", "ambiguous", "confident_wrong")
#: Position error counted for a scan not localized (metres).
MISS_ERROR_M = 10.0
SUCCESS_XY_M = 0.25
SUCCESS_YAW_RAD = math.radians(5.0)


@dataclass(frozen=True)
class LocalizabilityOptions:
    """What to synthesize: lattice step and clearance (m), headings per position, effects, seed."""

    step_m: float = 1.0
    headings: int = 8
    clearance_m: float = 0.3
    effects: SensorEffects = field(default_factory=deployment_effects)
    seed: int = 0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.step_m) and self.step_m > 0):
            raise UsageError(f"--step must be > 0 m, got {self.step_m}")
        if (
            isinstance(self.headings, bool)
            or not isinstance(self.headings, int)
            or not 1 <= self.headings <= 360
        ):
            raise UsageError(f"--headings must be an integer in 1..360, got {self.headings!r}")
        if not (math.isfinite(self.clearance_m) and self.clearance_m >= 0):
            raise UsageError(f"--clearance must be >= 0 m, got {self.clearance_m}")


@dataclass(frozen=True)
class Localizability:
    """The result: lattice positions and per-position figures (module docstring).

    Attributes:
        positions_xy_m: ``(P, 2)`` lattice positions, map frame.
        step_m: the lattice step.
        poses: ``(P, H, 3)`` true base poses of the scans.
        estimates: ``(P, H, 3)`` best estimates (NaN where not localized).
        confident, ambiguous: ``(P, H)`` the localizer's flags.
        figures: name -> ``(P,)`` per-position figure (:data:`FIGURES`).
        method: the localizer's method.
    """

    positions_xy_m: NDArray[np.float64]
    step_m: float
    poses: NDArray[np.float64]
    estimates: NDArray[np.float64]
    confident: NDArray[np.bool_]
    ambiguous: NDArray[np.bool_]
    figures: dict[str, NDArray[np.float64]]
    method: str

    @property
    def n_scans(self) -> int:
        return int(self.poses.shape[0] * self.poses.shape[1])

    def summary(self) -> dict[str, Any]:
        """Whole-map figures (shares over every scan)."""
        err = np.hypot(*(self.estimates[..., :2] - self.poses[..., :2]).transpose(2, 0, 1))
        wrong = ~_right(self.poses, self.estimates)
        return {
            "method": self.method,
            "positions": int(self.positions_xy_m.shape[0]),
            "headings": int(self.poses.shape[1]),
            "scans": self.n_scans,
            "step_m": self.step_m,
            "wrong": float(wrong.mean()),
            "ambiguous": float(self.ambiguous.mean()),
            "confident": float(self.confident.mean()),
            "confident_wrong": float((self.confident & wrong).mean()),
            "median_error_m": float(np.nanmedian(np.where(np.isfinite(err), err, MISS_ERROR_M))),
        }


def _right(poses: NDArray[np.float64], est: NDArray[np.float64]) -> NDArray[np.bool_]:
    d_xy = np.hypot(est[..., 0] - poses[..., 0], est[..., 1] - poses[..., 1])
    d_yaw = np.abs(wrap_angle(est[..., 2] - poses[..., 2]))
    with np.errstate(invalid="ignore"):
        return np.asarray((d_xy <= SUCCESS_XY_M) & (d_yaw <= SUCCESS_YAW_RAD))


def localizability(
    loc: Any,
    options: LocalizabilityOptions | None = None,
    *,
    workers: int = 1,
    progress: Callable[[int], None] | None = None,
) -> Localizability:
    """Synthesize the lattice's scans and localize them with ``loc`` (a calibrated
    :class:`~mapkit.localize.pipeline.MapLocalizer`); see the module docstring."""
    from mapkit.scans.sampling import sample_poses
    from mapkit.scans.synth import ScanMaker

    opts = options or LocalizabilityOptions()
    m: OccupancyMap = loc.map
    scanner = loc.scanner
    rng = np.random.default_rng(opts.seed)
    # every lattice point: ask for more than the lattice can hold, so none is dropped
    xy = sample_poses(
        m, 10_000_000, rng, clearance_m=opts.clearance_m, method="grid", grid_step_m=opts.step_m
    )[:, :2]
    p, h = xy.shape[0], opts.headings
    yaws = wrap_angle(rng.uniform(0.0, 2.0 * math.pi) + np.arange(h) * (2.0 * math.pi / h))
    poses = np.concatenate(
        [np.repeat(xy, h, axis=0), np.tile(yaws, p)[:, None]], axis=1
    )  # (P * H, 3), position-major
    maker = ScanMaker(m, scanner, opts.effects, threads=1)
    scans = maker.scans_at(scanner.laser_poses(poses), rng, encode=False)
    hyp = loc.localize_parallel(scans, workers=workers, progress=progress)
    est = hyp.best().reshape(p, h, 3)
    poses3 = poses.reshape(p, h, 3)
    confident = np.asarray(hyp.confident, dtype=bool).reshape(p, h)
    ambiguous = np.asarray(hyp.ambiguous, dtype=bool).reshape(p, h)
    right = _right(poses3, est)
    err = np.hypot(est[..., 0] - poses3[..., 0], est[..., 1] - poses3[..., 1])
    err = np.where(np.isfinite(err), err, MISS_ERROR_M)
    figures = {
        "error_m": np.median(err, axis=1),
        "wrong": (~right).mean(axis=1),
        "ambiguous": ambiguous.mean(axis=1),
        "confident_wrong": (confident & ~right).mean(axis=1),
    }
    return Localizability(xy, float(opts.step_m), poses3, est, confident, ambiguous, figures, loc.method)


# ----------------------------------------------------------------------------- regions


@dataclass(frozen=True)
class Region:
    """Connected lattice cells where the localizer is often wrong or ambiguous."""

    x_min_m: float
    x_max_m: float
    y_min_m: float
    y_max_m: float
    positions: int
    wrong: float
    ambiguous: float
    confident_wrong: float

    def describe(self) -> str:
        return (
            f"x {self.x_min_m:.1f}..{self.x_max_m:.1f} m, y {self.y_min_m:.1f}..{self.y_max_m:.1f} m "
            f"({self.positions} positions): {100 * self.wrong:.0f} % wrong, {100 * self.ambiguous:.0f} % "
            f"ambiguous, {100 * self.confident_wrong:.0f} % confident and wrong"
        )

    def as_dict(self) -> dict[str, Any]:
        return {**self.__dict__, "text": self.describe()}


def _lattice_index(xy: NDArray[np.float64], step: float) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    ix = np.floor(xy[:, 0] / step).astype(np.int64)
    iy = np.floor(xy[:, 1] / step).astype(np.int64)
    return ix - ix.min(), iy - iy.min()


def worst_regions(res: Localizability, *, threshold: float = 0.3, count: int = 5) -> list[Region]:
    """Up to ``count`` connected groups (8-neighbours on the lattice) of positions whose share of
    wrong or ambiguous answers is at least ``threshold``, the worst first (by wrong answers)."""
    import cv2

    xy = res.positions_xy_m
    if xy.shape[0] == 0:
        return []
    bad = np.maximum(res.figures["wrong"], res.figures["ambiguous"]) >= threshold
    ix, iy = _lattice_index(xy, res.step_m)
    grid = np.zeros((int(iy.max()) + 1, int(ix.max()) + 1), np.uint8)
    grid[iy[bad], ix[bad]] = 1
    n, labels = cv2.connectedComponents(grid, connectivity=8)
    lab = labels[iy, ix]
    out: list[Region] = []
    for k in range(1, int(n)):
        sel = bad & (lab == k)
        if not sel.any():
            continue
        pts = xy[sel]
        half = 0.5 * res.step_m
        out.append(
            Region(
                float(pts[:, 0].min() - half),
                float(pts[:, 0].max() + half),
                float(pts[:, 1].min() - half),
                float(pts[:, 1].max() + half),
                int(sel.sum()),
                float(res.figures["wrong"][sel].mean()),
                float(res.figures["ambiguous"][sel].mean()),
                float(res.figures["confident_wrong"][sel].mean()),
            )
        )
    out.sort(key=lambda r: (-r.wrong * r.positions, -r.ambiguous))
    return out[:count]


# ----------------------------------------------------------------------------- against reality


def compare_with_errors(
    res: Localizability, gt_xy_m: NDArray[np.float64], error_m: NDArray[np.float64], *, min_scans: int = 3
) -> dict[str, Any]:
    """Correlate the predicted error with a real recording's, per lattice cell.

    Args:
        res: the localizability result.
        gt_xy_m: ``(N, 2)`` ground-truth positions of the real scans (map frame).
        error_m: ``(N,)`` their position errors (NaN: not localized, counted as
            :data:`MISS_ERROR_M`).
        min_scans: lattice cells with fewer real scans are left out.

    Returns:
        ``cells`` compared, Pearson correlation of (predicted, real) median errors on a log
        scale (errors below 1 cm are 1 cm), Spearman rank correlation, and the same for the
        share of wrong answers (real: scans over 0.25 m).
    """
    step = res.step_m
    key_pred = np.floor(res.positions_xy_m / step).astype(np.int64)
    ok = np.isfinite(gt_xy_m).all(axis=1)
    key_real = np.floor(gt_xy_m[ok] / step).astype(np.int64)
    err = np.where(np.isfinite(error_m[ok]), error_m[ok], MISS_ERROR_M)
    pred_at = {tuple(k): i for i, k in enumerate(key_pred.tolist())}
    cells: dict[int, list[float]] = {}
    for k, e in zip(map(tuple, key_real.tolist()), err.tolist(), strict=True):
        i = pred_at.get(k)
        if i is not None:
            cells.setdefault(i, []).append(e)
    idx = np.array([i for i, v in cells.items() if len(v) >= min_scans], dtype=np.int64)
    if idx.size < 3:
        return {"cells": int(idx.size), "note": "too few lattice cells hold real scans to correlate"}
    real_med = np.array([np.median(cells[i]) for i in idx.tolist()])
    real_wrong = np.array([np.mean(np.asarray(cells[i]) > SUCCESS_XY_M) for i in idx.tolist()])
    pred_med = res.figures["error_m"][idx]
    pred_wrong = res.figures["wrong"][idx]

    def pearson(a: NDArray[np.float64], b: NDArray[np.float64]) -> float | None:
        if np.std(a) == 0 or np.std(b) == 0:
            return None
        return float(np.corrcoef(a, b)[0, 1])

    def ranks(a: NDArray[np.float64]) -> NDArray[np.float64]:
        order = np.argsort(a, kind="stable")
        r = np.empty(a.size)
        r[order] = np.arange(a.size)
        return r

    def log(a: NDArray[np.float64]) -> NDArray[np.float64]:
        return np.asarray(np.log10(np.maximum(a, 0.01)))

    # what the share-wrong correlation would be if the prediction were exact: each cell's real
    # count drawn from the predicted rate with the cell's number of real scans (sampling noise
    # alone caps the correlation when cells hold few scans and errors are rare)
    counts = np.array([len(cells[i]) for i in idx.tolist()])
    draws = np.random.default_rng(0).binomial(
        counts[None, :], np.clip(pred_wrong, 0, 1)[None, :], (200, idx.size)
    )
    ceiling = [pearson(pred_wrong, d / counts) for d in draws]
    ceiling_ok = [c for c in ceiling if c is not None]
    return {
        "cells": int(idx.size),
        "scans": int(counts.sum()),
        "wrong_pearson_if_prediction_exact": float(np.median(ceiling_ok)) if ceiling_ok else None,
        "real_wrong": float(
            np.concatenate([np.asarray(cells[i]) > SUCCESS_XY_M for i in idx.tolist()]).mean()
        ),
        "predicted_wrong": float(np.average(pred_wrong, weights=counts)),
        "error_pearson_log": pearson(log(pred_med), log(real_med)),
        "error_spearman": pearson(ranks(pred_med), ranks(real_med)),
        "wrong_pearson": pearson(pred_wrong, real_wrong),
        "cells_predicted_bad": int((pred_wrong >= 0.3).sum()),
        "real_wrong_in_predicted_bad": float(real_wrong[pred_wrong >= 0.3].mean())
        if (pred_wrong >= 0.3).any()
        else None,
        "real_wrong_elsewhere": float(real_wrong[pred_wrong < 0.3].mean())
        if (pred_wrong < 0.3).any()
        else None,
    }


# ----------------------------------------------------------------------------- the picture


def localizability_png(res: Localizability, m: OccupancyMap, *, title: str = "") -> bytes:
    """A panel per figure over the map (matplotlib, imported here): PNG bytes."""
    import io

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    g = m.grid
    base = np.full(g.shape, 0.75)
    base[m.free_mask] = 1.0
    base[m.occupied_mask] = 0.15
    h_m, w_m = g.shape[0] * m.resolution_m, g.shape[1] * m.resolution_m
    ox, oy = m.origin.x_m, m.origin.y_m  # row 0 is the top of the image; an origin yaw is not drawn
    extent = (ox, ox + w_m, oy, oy + h_m)
    labels = {
        "error_m": ("median position error (m, log)", "magma_r"),
        "wrong": ("share wrong (not within 0.25 m and 5°)", "Reds"),
        "ambiguous": ("share ambiguous", "Purples"),
        "confident_wrong": ("share confident and wrong", "Reds"),
    }
    fig, axes = plt.subplots(2, 2, figsize=(12.0, 12.0 * h_m / max(w_m, 1e-6) * 0.95 + 1.0), dpi=90)
    xy = res.positions_xy_m
    for ax, name in zip(axes.ravel(), FIGURES, strict=True):
        ax.imshow(base, cmap="gray", vmin=0, vmax=1, origin="upper", extent=extent, interpolation="nearest")
        v = res.figures[name]
        text, cmap = labels[name]
        if name == "error_m":
            from matplotlib.colors import LogNorm

            sc = ax.scatter(xy[:, 0], xy[:, 1], c=np.maximum(v, 0.005), cmap=cmap, s=18, marker="s",
                            norm=LogNorm(vmin=0.005, vmax=MISS_ERROR_M))  # fmt: skip
        else:
            sc = ax.scatter(xy[:, 0], xy[:, 1], c=v, cmap=cmap, s=18, marker="s", vmin=0.0, vmax=1.0)
        fig.colorbar(sc, ax=ax, fraction=0.04, pad=0.02)
        ax.set_title(text, fontsize=10)
        ax.set_aspect("equal")
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
    s = res.summary()
    fig.suptitle(
        (title + "\n" if title else "")
        + f"{res.method}: {s['positions']} positions x {s['headings']} headings, "
        f"{100 * s['wrong']:.1f} % wrong, {100 * s['ambiguous']:.1f} % ambiguous, "
        f"{100 * s['confident_wrong']:.2f} % confident and wrong",
        fontsize=11,
    )
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    plt.close(fig)
    return buf.getvalue()
