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
from numpy.typing import ArrayLike, NDArray

from mapkit.errors import UsageError
from mapkit.geometry import wrap_angle
from mapkit.occupancy.occmap import OccupancyMap
from mapkit.scans.effects import SensorEffects, deployment_effects

__all__ = [
    "FIGURES",
    "Localizability",
    "LocalizabilityOptions",
    "Region",
    "against_recording_png",
    "compare_with_errors",
    "localizability",
    "localizability_at",
    "predicted_for_scans",
    "region_shares",
    "scan_auc",
    "worst_regions",
    "wrong_scans",
]

#: The per-position figures, in panel order.
FIGURES: tuple[str, ...] = ("error_m", "wrong", "ambiguous", "confident_wrong")
#: Position error counted for a scan not localized (metres).
MISS_ERROR_M = 10.0
SUCCESS_XY_M = 0.25
SUCCESS_YAW_RAD = math.radians(5.0)
#: A place counts as bad when at least this share of its scans is wrong (or, for
#: :func:`worst_regions`, wrong or ambiguous).
BAD_SHARE = 0.3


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
        at_poses: ``True`` for :func:`localizability_at` (``H`` scans at each given pose,
            its heading; ``step_m`` is then the size of the regions it is summarized in).
    """

    positions_xy_m: NDArray[np.float64]
    step_m: float
    poses: NDArray[np.float64]
    estimates: NDArray[np.float64]
    confident: NDArray[np.bool_]
    ambiguous: NDArray[np.bool_]
    figures: dict[str, NDArray[np.float64]]
    method: str
    at_poses: bool = False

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
            ("repeats" if self.at_poses else "headings"): int(self.poses.shape[1]),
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

    opts = options or LocalizabilityOptions()
    rng = np.random.default_rng(opts.seed)
    # every lattice point: ask for more than the lattice can hold, so none is dropped
    xy = sample_poses(
        loc.map, 10_000_000, rng, clearance_m=opts.clearance_m, method="grid", grid_step_m=opts.step_m
    )[:, :2]
    p, h = xy.shape[0], opts.headings
    yaws = wrap_angle(rng.uniform(0.0, 2.0 * math.pi) + np.arange(h) * (2.0 * math.pi / h))
    poses = np.concatenate([np.repeat(xy, h, axis=0), np.tile(yaws, p)[:, None]], axis=1)
    return _localize_synthetic(loc, poses.reshape(p, h, 3), opts.effects, rng, opts.step_m,
                               workers=workers, progress=progress)  # fmt: skip


def localizability_at(
    loc: Any,
    poses: ArrayLike,
    *,
    repeats: int = 4,
    effects: SensorEffects | None = None,
    seed: int = 0,
    region_m: float = 1.0,
    workers: int = 1,
    progress: Callable[[int], None] | None = None,
) -> Localizability:
    """The same figures at given base poses (a route to drive, a recording's ground truth):
    ``repeats`` scans at each ``(P, 3)`` ``[x_m, y_m, yaw_rad]`` pose of the map frame, each
    with its own draw of the sensor effects (default :func:`deployment_effects`), localized
    with ``loc``. The result's positions are the poses' positions, in the order given;
    ``region_m`` is the size of the lattice cells :func:`worst_regions` groups them in."""
    if isinstance(repeats, bool) or not isinstance(repeats, int) or repeats < 1:
        raise UsageError(f"--repeats must be an integer >= 1, got {repeats!r}")
    if not (math.isfinite(region_m) and region_m > 0):
        raise UsageError(f"the region size must be > 0 m, got {region_m}")
    p = np.asarray(poses, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or p.shape[0] == 0 or not np.isfinite(p).all():
        raise UsageError(f"poses must be a non-empty finite (P, 3) array [x_m, y_m, yaw_rad], got {p.shape}")
    eff = deployment_effects() if effects is None else effects
    rng = np.random.default_rng(seed)
    return _localize_synthetic(loc, np.repeat(p[:, None, :], repeats, axis=1), eff, rng, region_m,
                               workers=workers, progress=progress, at_poses=True)  # fmt: skip


def _localize_synthetic(
    loc: Any,
    poses3: NDArray[np.float64],
    effects: SensorEffects,
    rng: np.random.Generator,
    step_m: float,
    *,
    workers: int,
    progress: Callable[[int], None] | None,
    at_poses: bool = False,
) -> Localizability:
    """Scans at ``(P, H, 3)`` base poses with ``effects``, localized; the per-position figures."""
    from mapkit.scans.synth import ScanMaker

    p, h = poses3.shape[:2]
    flat = poses3.reshape(p * h, 3)
    maker = ScanMaker(loc.map, loc.scanner, effects, threads=1)
    scans = maker.scans_at(loc.scanner.laser_poses(flat), rng, encode=False)
    hyp = loc.localize_parallel(scans, workers=workers, progress=progress)
    est = hyp.best().reshape(p, h, 3)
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
    return Localizability(poses3[:, 0, :2].copy(), float(step_m), poses3, est, confident, ambiguous,
                          figures, loc.method, at_poses)  # fmt: skip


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


def worst_regions(res: Localizability, *, threshold: float = BAD_SHARE, count: int = 5) -> list[Region]:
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


def predicted_for_scans(res: Localizability, gt_xy_m: NDArray[np.float64]) -> NDArray[np.int64]:
    """For each of ``(N, 2)`` real positions the index of the prediction that holds it, ``-1``
    where none does: the nearest lattice position within one ``step_m`` for a lattice result;
    the same position for :func:`localizability_at` (the poses must be the scans' own)."""
    n = gt_xy_m.shape[0]
    ok = np.isfinite(gt_xy_m).all(axis=1)
    if res.at_poses:
        xy = res.positions_xy_m
        if xy.shape[0] != n or not np.allclose(xy, gt_xy_m, atol=1e-6, equal_nan=True):
            raise UsageError("a prediction at poses compares only with the scans taken at those poses")
        return np.where(ok, np.arange(n), -1)
    out = np.full(n, -1, np.int64)
    lat = res.positions_xy_m
    if lat.shape[0] == 0 or not ok.any():
        return out
    step = res.step_m
    # the lattice is regular: the nearest position lies in the scan's cell or one of its 8 neighbours
    keys = np.floor(lat / step).astype(np.int64)
    lo = keys.min(axis=0)
    index = np.full(tuple((keys.max(axis=0) - lo + 1)[::-1]), -1, np.int64)  # (rows y, cols x)
    index[keys[:, 1] - lo[1], keys[:, 0] - lo[0]] = np.arange(lat.shape[0])
    q = gt_xy_m[ok]
    cell = np.floor(q / step).astype(np.int64) - lo
    best, best_d = np.full(q.shape[0], -1, np.int64), np.full(q.shape[0], np.inf)
    for dx in (-1, 0, 1):
        for dy in (-1, 0, 1):
            cx, cy = cell[:, 0] + dx, cell[:, 1] + dy
            inside = (cx >= 0) & (cy >= 0) & (cx < index.shape[1]) & (cy < index.shape[0])
            cand = np.full(q.shape[0], -1, np.int64)
            cand[inside] = index[cy[inside], cx[inside]]
            d = np.where(cand >= 0, np.hypot(*(lat[np.maximum(cand, 0)] - q).T), np.inf)
            closer = d < best_d
            best[closer], best_d[closer] = cand[closer], d[closer]
    out[ok] = np.where(best_d <= step, best, -1)
    return out


def wrong_scans(
    error_m: NDArray[np.float64], heading_error_deg: NDArray[np.float64] | None = None
) -> NDArray[np.bool_]:
    """``(N,)`` real scans not within 0.25 m and 5° (only 0.25 m without heading errors);
    NaN (not localized) is wrong."""
    e = np.asarray(error_m, dtype=np.float64)
    right = np.nan_to_num(e, nan=np.inf) <= SUCCESS_XY_M
    if heading_error_deg is not None:
        h = np.abs(np.asarray(heading_error_deg, dtype=np.float64))
        right &= np.nan_to_num(h, nan=np.inf) <= math.degrees(SUCCESS_YAW_RAD)
    return np.asarray(~right)


def _pearson(a: NDArray[np.float64], b: NDArray[np.float64]) -> float | None:
    if a.size < 2 or np.std(a) == 0 or np.std(b) == 0:
        return None
    return float(np.corrcoef(a, b)[0, 1])


def _ranks(a: NDArray[np.float64]) -> NDArray[np.float64]:
    """Ranks ``0..n-1`` with ties given their mean rank."""
    _, inv, counts = np.unique(a, return_inverse=True, return_counts=True)
    first = np.concatenate([[0], np.cumsum(counts)[:-1]])
    return np.asarray((first + 0.5 * (counts - 1))[inv.ravel()], dtype=np.float64)


def scan_auc(predicted: NDArray[np.float64], wrong: NDArray[np.bool_]) -> float | None:
    """The chance that a real miss has a higher predicted share wrong than a real success (ties
    count half): 0.5 = the prediction does not tell them apart, 1 = it always does."""
    pos, neg = int(wrong.sum()), int((~wrong).sum())
    if pos == 0 or neg == 0:
        return None
    r = _ranks(predicted) + 1.0
    return float((r[wrong].sum() - pos * (pos + 1) / 2) / (pos * neg))


def compare_with_errors(
    res: Localizability,
    gt_xy_m: NDArray[np.float64],
    error_m: NDArray[np.float64],
    *,
    heading_error_deg: NDArray[np.float64] | None = None,
    region_m: float | None = None,
    min_scans: int = 3,
) -> dict[str, Any]:
    """Compare the prediction with a real recording's errors, per region and per scan.

    Args:
        res: the localizability result: a lattice (each real scan takes the prediction of the
            nearest lattice position, within one step) or :func:`localizability_at` the scans'
            own poses.
        gt_xy_m: ``(N, 2)`` ground-truth positions of the real scans (map frame).
        error_m: ``(N,)`` their position errors (NaN: not localized, counted as
            :data:`MISS_ERROR_M`).
        heading_error_deg: ``(N,)`` their heading errors; a scan is wrong when it is not within
            0.25 m and 5° (only 0.25 m without them).
        region_m: the regions' size (default the lattice step): real scans are grouped by the
            square cell of this size their ground truth lies in.
        min_scans: regions with fewer real scans are left out of the per-region figures.

    Returns:
        Per region (``cells``, ``scans``): Pearson correlation of (predicted, real) median
        errors on a log scale (errors below 1 cm are 1 cm), their rank correlation, the
        correlation of the share wrong and what it would be if the prediction were exact (each
        region's real count drawn from the predicted share with its number of scans, median of
        200 draws), the real share wrong where the prediction says bad (>= :data:`BAD_SHARE`)
        and elsewhere. Per scan: ``scan_auc`` (:func:`scan_auc`), and the share of the real
        misses at places predicted bad against the share of all scans there.
    """
    idx = predicted_for_scans(res, gt_xy_m)
    has = idx >= 0
    err = np.where(np.isfinite(error_m), error_m, MISS_ERROR_M)[has]
    wrong = wrong_scans(error_m, heading_error_deg)[has]
    i = idx[has]
    pred_wrong_scan = res.figures["wrong"][i]
    pred_err_scan = res.figures["error_m"][i]
    size = float(region_m) if region_m is not None else res.step_m
    base: dict[str, Any] = {
        "region_m": size,
        "scans_compared": int(has.sum()),
        "real_misses": int(wrong.sum()),
        "scan_auc": scan_auc(pred_wrong_scan, wrong),
    }
    bad_scan = pred_wrong_scan >= BAD_SHARE
    base["scans_where_predicted_bad"] = float(bad_scan.mean()) if bad_scan.size else None
    base["real_misses_where_predicted_bad"] = float(bad_scan[wrong].mean()) if wrong.any() else None
    if not has.any():
        return {"cells": 0, **base, "note": "no real scan lies where the prediction is"}
    _, inv, counts_all = _regions(gt_xy_m[has], size)
    keep = np.flatnonzero(counts_all >= min_scans)
    if keep.size < 3:
        return {"cells": int(keep.size), **base, "note": "too few regions hold real scans to correlate"}
    members = [np.flatnonzero(inv == k) for k in keep.tolist()]
    counts = counts_all[keep]
    real_med = np.array([np.median(err[j]) for j in members])
    real_wrong = np.array([wrong[j].mean() for j in members])
    pred_med = np.array([np.median(pred_err_scan[j]) for j in members])
    pred_wrong = np.array([pred_wrong_scan[j].mean() for j in members])

    def log(a: NDArray[np.float64]) -> NDArray[np.float64]:
        return np.asarray(np.log10(np.maximum(a, 0.01)))

    # sampling noise alone caps the share-wrong correlation when regions hold few scans and
    # errors are rare: what an exact prediction would reach with these regions' scan counts
    draws = np.random.default_rng(0).binomial(
        counts[None, :], np.clip(pred_wrong, 0, 1)[None, :], (200, keep.size)
    )
    ceiling = [c for d in draws if (c := _pearson(pred_wrong, d / counts)) is not None]
    bad = pred_wrong >= BAD_SHARE
    return {
        "cells": int(keep.size),
        "scans": int(counts.sum()),
        **base,
        "wrong_pearson_if_prediction_exact": float(np.median(ceiling)) if ceiling else None,
        "real_wrong": float(np.concatenate([wrong[j] for j in members]).mean()),
        "predicted_wrong": float(np.average(pred_wrong, weights=counts)),
        "error_pearson_log": _pearson(log(pred_med), log(real_med)),
        "error_spearman": _pearson(_ranks(pred_med), _ranks(real_med)),
        "wrong_pearson": _pearson(pred_wrong, real_wrong),
        "cells_predicted_bad": int(bad.sum()),
        "real_wrong_in_predicted_bad": float(real_wrong[bad].mean()) if bad.any() else None,
        "real_wrong_elsewhere": float(real_wrong[~bad].mean()) if (~bad).any() else None,
    }


# ----------------------------------------------------------------------------- the picture


def _background(m: OccupancyMap) -> tuple[NDArray[np.float64], tuple[float, float, float, float]]:
    """The map in grey (free white, occupied dark) and its extent in the map frame."""
    g = m.grid
    base = np.full(g.shape, 0.75)
    base[m.free_mask] = 1.0
    base[m.occupied_mask] = 0.15
    h_m, w_m = g.shape[0] * m.resolution_m, g.shape[1] * m.resolution_m
    ox, oy = m.origin.x_m, m.origin.y_m  # row 0 is the top of the image; an origin yaw is not drawn
    return base, (ox, ox + w_m, oy, oy + h_m)


def localizability_png(res: Localizability, m: OccupancyMap, *, title: str = "") -> bytes:
    """A panel per figure over the map (matplotlib, imported here): PNG bytes."""
    import io

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    base, extent = _background(m)
    h_m, w_m = extent[3] - extent[2], extent[1] - extent[0]
    labels = {
        "error_m": ("median position error (m, log)", "magma_r"),
        "wrong": ("share wrong (not within 0.25 m and 5°)", "Reds"),
        "ambiguous": ("share ambiguous", "Purples"),
        "confident_wrong": ("share confident and wrong", "Reds"),
    }
    fig, axes = plt.subplots(2, 2, figsize=(12.0, 12.0 * h_m / max(w_m, 1e-6) * 0.95 + 1.0), dpi=90)
    xy = res.positions_xy_m
    marker, size = ("o", 6) if res.at_poses else ("s", 18)  # a route's poses lie close together
    for ax, name in zip(axes.ravel(), FIGURES, strict=True):
        ax.imshow(base, cmap="gray", vmin=0, vmax=1, origin="upper", extent=extent, interpolation="nearest")
        v = res.figures[name]
        text, cmap = labels[name]
        if name == "error_m":
            from matplotlib.colors import LogNorm

            sc = ax.scatter(xy[:, 0], xy[:, 1], c=np.maximum(v, 0.005), cmap=cmap, s=size, marker=marker,
                            norm=LogNorm(vmin=0.005, vmax=MISS_ERROR_M))  # fmt: skip
        else:
            sc = ax.scatter(xy[:, 0], xy[:, 1], c=v, cmap=cmap, s=size, marker=marker, vmin=0.0, vmax=1.0)
        fig.colorbar(sc, ax=ax, fraction=0.04, pad=0.02)
        ax.set_title(text, fontsize=10)
        ax.set_aspect("equal")
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
    s = res.summary()
    fig.suptitle(
        (title + "\n" if title else "")
        + f"{res.method}: {s['positions']} "
        + (f"poses x {s['repeats']} scans, " if res.at_poses else f"positions x {s['headings']} headings, ")
        + f"{100 * s['wrong']:.1f} % wrong, {100 * s['ambiguous']:.1f} % ambiguous, "
        f"{100 * s['confident_wrong']:.2f} % confident and wrong",
        fontsize=11,
    )
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    plt.close(fig)
    return buf.getvalue()


def _regions(
    xy_m: NDArray[np.float64], region_m: float
) -> tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.int64]]:
    """The square regions of ``region_m`` that ``(N, 2)`` finite positions lie in: ``(R, 2)``
    integer region keys, ``(N,)`` each position's region, ``(R,)`` positions per region."""
    keys = np.floor(xy_m / region_m).astype(np.int64).reshape(-1, 2)
    uniq, inv, counts = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
    return uniq.astype(np.int64), inv.ravel().astype(np.int64), counts.astype(np.int64)


def region_shares(
    xy_m: NDArray[np.float64], values: NDArray[np.float64], region_m: float
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.int64]]:
    """Mean of ``(N,)`` values per square region of ``region_m``: ``(R, 2)`` region centres,
    ``(R,)`` means, ``(R,)`` counts (positions that are not finite are left out)."""
    ok = np.isfinite(xy_m).all(axis=1)
    if not ok.any():
        return np.zeros((0, 2)), np.zeros(0), np.zeros(0, np.int64)
    uniq, inv, counts = _regions(xy_m[ok], region_m)
    means = np.bincount(inv, np.asarray(values, np.float64)[ok]) / counts
    return ((uniq + 0.5) * region_m).astype(np.float64), means.astype(np.float64), counts


def against_recording_png(
    lattice: Localizability,
    at_recording: Localizability | None,
    gt_xy_m: NDArray[np.float64],
    real_wrong: NDArray[np.bool_],
    m: OccupancyMap,
    *,
    region_m: float,
    title: str = "",
) -> bytes:
    """The prediction beside reality, share wrong per region on one colour scale: the lattice's
    prediction, the prediction at the recording's own poses (when given), and the recording's
    real share wrong per ``region_m`` region (``(N, 2)`` ground truth, ``(N,)`` wrong flags)."""
    import io

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    base, extent = _background(m)
    h_m, w_m = extent[3] - extent[2], extent[1] - extent[0]
    panels: list[tuple[str, NDArray[np.float64], NDArray[np.float64]]] = [
        (f"predicted share wrong, lattice ({lattice.step_m:g} m, {lattice.poses.shape[1]} headings)",
         lattice.positions_xy_m, lattice.figures["wrong"]),
    ]  # fmt: skip
    if at_recording is not None:
        c, v, _ = region_shares(at_recording.positions_xy_m, at_recording.figures["wrong"], region_m)
        each = at_recording.poses.shape[1]
        panels.append((f"predicted at the recording's poses ({each} scans each)", c, v))
    c, v, _ = region_shares(gt_xy_m, real_wrong.astype(np.float64), region_m)
    panels.append((f"real share wrong ({int(real_wrong.sum())} of {real_wrong.size} scans)", c, v))
    n = len(panels)
    fig, axes = plt.subplots(1, n, figsize=(6.0 * n, 6.0 * h_m / max(w_m, 1e-6) + 1.2), dpi=90, squeeze=False)
    for ax, (text, xy, v) in zip(axes[0], panels, strict=True):
        ax.imshow(base, cmap="gray", vmin=0, vmax=1, origin="upper", extent=extent, interpolation="nearest")
        # squares about a region wide: the axes' width in points over the map's width in metres
        points_per_m = ax.get_position().width * fig.get_figwidth() * 72.0 / max(w_m, 1e-6)
        side = 0.75 * min(region_m, lattice.step_m) * points_per_m
        sc = ax.scatter(xy[:, 0], xy[:, 1], c=v, cmap="Reds", s=side**2, marker="s", vmin=0.0, vmax=1.0,
                        edgecolors="0.5", linewidths=0.3)  # fmt: skip
        fig.colorbar(sc, ax=ax, fraction=0.04, pad=0.02)
        ax.set_title(text, fontsize=9)
        ax.set_aspect("equal")
        ax.set_xlabel("x (m)")
    axes[0][0].set_ylabel("y (m)")
    if title:
        fig.suptitle(title, fontsize=11)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    plt.close(fig)
    return buf.getvalue()
