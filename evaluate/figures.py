"""The evaluation report's pictures: PNG bytes drawn from one evaluation's results.

* :func:`map_trajectory_png`: the map with the ground-truth path and every estimate,
  coloured by its success band;
* :func:`worst_estimates_png`: the worst 10 % as arrows from ground truth to estimate
  (paper Fig. 4), drawn by :func:`mapkit.train.plots.worst_arrows_figure` (the same picture
  training writes as ``model.worst.png``);
* :func:`error_cdf_png`: cumulative distribution of the errors, success thresholds marked;
* :func:`error_over_time_png`: error per scan over the recording;
* :func:`error_heatmap_png`: mean error per cell over the map;
* :func:`precision_coverage_png` (a localizer that decides): precision against coverage as
  a score threshold moves, the calibrated rule marked;
* :func:`worst_hypotheses_png` (a localizer that decides): small multiples of the worst
  scans, each cropped around its ground truth, with the best pose, the runner-up and the
  scan's endpoints at the best pose over the map.

The map is drawn in metres in the map frame by :func:`mapkit.train.plots.map_figure`, the
one map background of the training and evaluation pictures. matplotlib is imported only
inside the functions that draw, with the Agg canvas (no display, no global backend
switch), so importing this module (and :mod:`mapkit.evaluate.report`) loads neither
matplotlib nor torch. :mod:`mapkit.evaluate.report` writes these files and the page.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from mapkit.evaluate.metrics import EvaluationSummary, ScanResults, SuccessRate
from mapkit.localize.decide import reason_kind
from mapkit.occupancy.occmap import OccupancyMap
from mapkit.scans.scanner import ScannerModel
from mapkit.train.plots import (
    WORST_FRACTION,
    legend_below,
    map_figure,
    map_rgb,
    png_bytes,
    worst_arrows_figure,
)

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

__all__ = [
    "WORST_FRACTION",
    "binned_mean",
    "covariance_png",
    "error_cdf_png",
    "error_heatmap_png",
    "error_over_time_png",
    "heatmap_cell_m",
    "map_trajectory_png",
    "precision_coverage_png",
    "worst_estimates_png",
    "worst_hypotheses_png",
    "worst_scans",
]

#: Scans drawn by :func:`worst_hypotheses_png`.
WORST_HYPOTHESES = 6

_GT_COLOR = "#1f77b4"
_SKIP_COLORS = ("#d62728", "#9467bd", "#8c564b", "#e377c2", "#7f7f7f", "#bcbd22", "#17becf")


def _title_suffix(name: str | None) -> str:
    return f" — {name}" if name else ""


def _stats_line(summary: EvaluationSummary) -> str:
    p = summary.position_error_m
    return (
        f"{summary.counts.localized} localized of {summary.counts.read}: mean {p.mean:.3f} m, "
        f"median {p.median:.3f} m, p90 {p.p90:.3f} m, p99 {p.p99:.3f} m"
    )


#: Colours of the success bands (≤ 0.1 m, ≤ 0.25 m, ≤ 0.5 m, ≤ 1 m, more), good to bad.
_BAND_COLORS = ("#1a9641", "#a6d96a", "#fdae61", "#e8590c", "#a50f15")


def _bands(summary: EvaluationSummary, largest: float) -> tuple[Any, Any, list[float], list[str]]:
    """Discrete colours for the success bands: (colormap, norm, band centres, band names)."""
    from matplotlib.colors import BoundaryNorm, ListedColormap

    bounds = [0.0, *(r.threshold for r in summary.position_success)]
    top = max(largest, bounds[-1] * 1.5)
    cmap = ListedColormap(list(_BAND_COLORS[: len(bounds)]))
    norm = BoundaryNorm([*bounds, top], cmap.N)
    edges = [*bounds, top]
    centres = [(a + b) / 2 for a, b in itertools.pairwise(edges)]
    names = [f"≤ {bounds[1]:g} m"] + [f"{a:g}–{b:g} m" for a, b in itertools.pairwise(bounds[1:])]
    names.append(f"> {bounds[-1]:g} m")
    return cmap, norm, centres, names


def _band_colorbar(
    fig: Figure, ax: Axes, mappable: Any, centres: list[float], labels: list[str], title: str
) -> None:
    cb = fig.colorbar(mappable, ax=ax, shrink=0.8, aspect=30, spacing="uniform")
    cb.set_ticks(centres)
    cb.set_ticklabels(labels, fontsize=8)
    cb.set_label(title)


def map_trajectory_png(
    results: ScanResults, m: OccupancyMap, summary: EvaluationSummary, *, name: str | None = None
) -> bytes:
    """PNG: the map, the ground-truth path (line) and every estimate (dot coloured by its
    success band: within 0.1, 0.25, 0.5, 1 m or more)."""
    gt = results.gt_poses[:, :2]
    est = results.est_poses[:, :2]
    loc = results.localized
    err = results.error_m
    fig, ax = map_figure(m, np.concatenate([gt, est[loc]]))
    order = np.argsort(results.stamps_ns, kind="stable")
    ax.plot(
        gt[order, 0], gt[order, 1], color=_GT_COLOR, lw=1.1, alpha=0.75, label="ground-truth path", zorder=2
    )
    has_gt = np.isfinite(gt).all(axis=1)
    missed = results.not_localized & has_gt
    if missed.any():
        ax.scatter(
            gt[missed, 0],
            gt[missed, 1],
            marker="x",
            s=22,
            c="#d62728",
            lw=1.2,
            zorder=3,
            label=f"not localized ({int(missed.sum())}, at its ground truth)",
        )
    skipped = ~results.evaluated & has_gt
    if skipped.any():
        ax.scatter(
            gt[skipped, 0],
            gt[skipped, 1],
            marker="x",
            s=22,
            c="#6a3d9a",
            lw=1.2,
            zorder=3,
            label=f"skipped scan ({int(skipped.sum())} with ground truth)",
        )
    idx = np.flatnonzero(loc)
    idx = idx[np.argsort(err[idx], kind="stable")]  # largest errors drawn last, on top
    cmap, norm, centres, names = _bands(summary, float(err[idx].max()))
    sc = ax.scatter(
        est[idx, 0],
        est[idx, 1],
        c=err[idx],
        cmap=cmap,
        norm=norm,
        s=9,
        lw=0.25,
        edgecolors="#333333",
        zorder=4,
        label="estimate (colour = error)",
    )
    start = np.flatnonzero(np.isfinite(gt[order]).all(axis=1))
    if start.size:
        x_m, y_m = gt[order[start[0]]]
        ax.plot(x_m, y_m, "o", ms=9, mfc="none", mec="#000000", mew=1.8, zorder=5, label="start of the path")
    cum = [0.0, *(r.rate for r in summary.position_success), 1.0]
    shares = [b - a for a, b in itertools.pairwise(cum)]
    labels = [f"{nm}\n{100 * f:.1f} % of scans" for nm, f in zip(names, shares, strict=True)]
    _band_colorbar(fig, ax, sc, centres, labels, "position error of the estimate")
    legend_below(fig, ax)
    ax.set_title(f"Ground-truth path and estimates{_title_suffix(name)}\n{_stats_line(summary)}", fontsize=10)
    return png_bytes(fig)


def worst_estimates_png(
    results: ScanResults, m: OccupancyMap, summary: EvaluationSummary, *, name: str | None = None
) -> bytes:
    """PNG: the worst 10 % (:data:`WORST_FRACTION`, as the page's caption says) of the localized
    scans' estimates as arrows from ground truth to estimate (paper Fig. 4); skipped scans have
    no error and are never among them."""
    gt = results.gt_poses[:, :2]
    est = np.where(results.localized[:, None], results.est_poses[:, :2], np.nan)
    order = np.argsort(results.stamps_ns, kind="stable")
    fig = worst_arrows_figure(
        m, gt, est, fraction=WORST_FRACTION, path_xy=gt[order], name=name, stats=_stats_line(summary)
    )
    return png_bytes(fig)


def _log_limits(values: NDArray[np.float64], marks: Sequence[float]) -> tuple[float, float]:
    """Limits of a log axis showing ``values`` (all but the smallest 0.5 %) and the ``marks``."""
    pos = values[np.isfinite(values) & (values > 0)]
    lo_v = float(np.percentile(pos, 0.5)) if pos.size else min(marks)
    hi_v = float(pos.max()) if pos.size else max(marks)
    return min(lo_v, min(marks)) / 1.6, max(hi_v, max(marks)) * 1.6


def _plain_log_ticks(axis: Any) -> None:
    """Tick labels 0.01, 0.1, 1, 10 instead of powers of ten."""
    from matplotlib.ticker import FuncFormatter

    def minor(v: float, _pos: int | None) -> str:
        lo, hi = sorted(axis.get_view_interval())
        if v <= 0 or lo <= 0 or hi / lo > 100.0:  # two decades or more: the majors say enough
            return ""
        mantissa = round(v / 10.0 ** math.floor(math.log10(v)), 6)
        return f"{v:g}" if mantissa in (2.0, 5.0) else ""

    axis.set_major_formatter(FuncFormatter(lambda v, _pos: f"{v:g}"))
    axis.set_minor_formatter(FuncFormatter(minor))


def _cdf_panel(
    ax: Axes,
    errors: NDArray[np.float64],
    rates: Sequence[SuccessRate],
    *,
    unit_label: str,
    n_read: int,
    what: str,
) -> None:
    from matplotlib.transforms import blended_transform_factory

    e = np.sort(np.abs(errors))
    n = e.size
    lo, hi = _log_limits(e, [r.threshold for r in rates])
    x = np.concatenate([[lo], np.maximum(e, lo), [hi]])
    y = np.concatenate([[0.0], np.arange(1, n + 1) / n, [1.0]]) * 100.0
    ax.step(x, y, where="post", color=_GT_COLOR, lw=1.8, label=f"of the {n} localized scans")
    if n_read > n:
        ax.step(
            x,
            y * n / n_read,
            where="post",
            color="#ff7f0e",
            lw=1.2,
            ls="--",
            label=f"of all {n_read} scans read (skipped = failure)",
        )
    top = blended_transform_factory(ax.transData, ax.transAxes)
    for r in rates:
        ax.axvline(r.threshold, color="#555555", lw=0.8, ls=":")
        ax.plot([r.threshold], [100 * r.rate], marker="o", ms=5, color="#d62728", zorder=5)
        ax.text(
            r.threshold,
            1.01,
            r.label.replace("≤ ", ""),
            transform=top,
            ha="center",
            va="bottom",
            fontsize=8,
            color="#444444",
        )
    table = "\n".join(f"{r.label:>9}: {100 * r.rate:5.1f} %" for r in rates)
    ax.text(
        0.97,
        0.05,
        f"success rate\n{table}",
        transform=ax.transAxes,
        ha="right",
        va="bottom",
        fontsize=9,
        family="monospace",
        color="#b01010",
        bbox={"boxstyle": "round,pad=0.4", "fc": "white", "ec": "#cccccc", "alpha": 0.95},
    )
    ax.set_xscale("log")
    _plain_log_ticks(ax.xaxis)
    ax.set_xlim(lo, hi)
    ax.set_ylim(0, 102)
    ax.set_xlabel(f"{what} ({unit_label}, log scale)")
    ax.set_ylabel("scans with error ≤ x (%)")
    ax.grid(True, which="both", alpha=0.25)
    ax.legend(loc="upper left", fontsize=8)


def error_cdf_png(results: ScanResults, summary: EvaluationSummary, *, name: str | None = None) -> bytes:
    """PNG: cumulative distribution of the position (and heading) error, success thresholds marked."""
    from matplotlib.figure import Figure

    heading = summary.heading_error_deg is not None
    fig = Figure(figsize=(12.0 if heading else 7.5, 4.8), layout="constrained")
    axes = fig.subplots(1, 2 if heading else 1, squeeze=False)[0]
    loc = results.localized
    # (errors, success rates, unit, axis label, panel title), one panel each
    panels = [(results.error_m, summary.position_success, "m", "position error", "Position error")]
    if heading:
        errors_deg = results.heading_error_deg
        panels.append((errors_deg, summary.heading_success, "°", "absolute heading error", "Heading error"))
    for ax, (errors, rates, unit_label, what, panel_title) in zip(axes, panels, strict=True):
        _cdf_panel(ax, errors[loc], rates, unit_label=unit_label, n_read=summary.counts.read, what=what)
        ax.set_title(panel_title, fontsize=10, pad=14)
    fig.suptitle(f"Error distribution{_title_suffix(name)}", fontsize=11)
    return png_bytes(fig)


def _rolling_median(values: NDArray[np.float64], window: int) -> NDArray[np.float64]:
    """Centred running median of ``(K,)`` values over ``window`` samples (shorter at the ends)."""
    k = values.size
    if k == 0:
        return values.copy()
    w = max(1, min(window, k))
    half = w // 2
    padded = np.pad(values.astype(np.float64), (half, w - 1 - half), constant_values=np.nan)
    return np.asarray(np.nanmedian(np.lib.stride_tricks.sliding_window_view(padded, w), axis=1))


def error_over_time_png(
    results: ScanResults, summary: EvaluationSummary, *, name: str | None = None
) -> bytes:
    """PNG: position (and heading) error of each scan over time since the first scan; skipped scans
    as ticks along the bottom, coloured by reason."""
    from matplotlib.figure import Figure
    from matplotlib.transforms import blended_transform_factory

    heading = summary.heading_error_deg is not None
    fig = Figure(figsize=(11.0, 6.6 if heading else 4.4), layout="constrained")
    axes = fig.subplots(2 if heading else 1, 1, squeeze=False, sharex=True)[:, 0]
    order = np.argsort(results.stamps_ns, kind="stable")
    t0 = int(results.stamps_ns[order[0]])
    t_s = (results.stamps_ns - t0).astype(np.float64) * 1e-9
    loc_sorted = order[results.localized[order]]
    window = max(5, min(51, loc_sorted.size // 20 * 2 + 1))
    panels: list[tuple[Axes, NDArray[np.float64], Sequence[SuccessRate], str]] = [
        (axes[0], results.error_m, summary.position_success, "position error (m)")
    ]
    if heading:
        abs_deg = np.abs(results.heading_error_deg)
        panels.append((axes[1], abs_deg, summary.heading_success, "|heading error| (°)"))
    missed = results.not_localized_reasons
    why = [
        r or (f"not localized: {reason_kind(m)}" if m else "")
        for r, m in zip(results.skip_reasons, missed, strict=True)
    ]
    reasons = [r for r, _ in summary.counts.skipped_reasons]
    reasons += [f"not localized: {r}" for r, _ in summary.counts.not_localized_reasons]
    for ax, values, rates, label in panels:
        v = values[loc_sorted]
        tt = t_s[loc_sorted]
        lo, hi = _log_limits(v, [r.threshold for r in rates])
        ax.plot(
            tt, np.maximum(v, lo), ls="", marker="o", ms=2.2, color=_GT_COLOR, alpha=0.7, label="per scan"
        )
        ax.plot(
            tt,
            np.maximum(_rolling_median(v, window), lo),
            color="#ff7f0e",
            lw=1.6,
            label=f"running median ({window} scans)",
        )
        for r in rates:
            ax.axhline(r.threshold, color="#555555", lw=0.8, ls=":")
            ax.text(
                1.002,
                r.threshold,
                r.label,
                transform=blended_transform_factory(ax.transAxes, ax.transData),
                fontsize=8,
                va="center",
                ha="left",
                color="#444444",
            )
        trans = blended_transform_factory(ax.transData, ax.transAxes)
        for i, reason in enumerate(reasons):
            sel = np.array([s == reason for s in why])
            n_sel = int(sel.sum())
            ax.plot(
                t_s[sel],
                np.full(n_sel, 0.02),
                transform=trans,
                ls="",
                marker="|",
                ms=9,
                mew=1.2,
                color=_SKIP_COLORS[i % len(_SKIP_COLORS)],
                label=f"{reason} ({n_sel})"
                if reason.startswith("not localized")
                else f"skipped: {reason} ({n_sel})",
            )
        ax.set_yscale("log")
        _plain_log_ticks(ax.yaxis)
        ax.set_ylim(lo, hi)
        ax.set_ylabel(f"{label}, log scale")
        ax.grid(True, which="both", alpha=0.25)
    legend_below(fig, axes[0], markerscale=1.5)
    axes[-1].set_xlabel("time since the first scan (s)")
    axes[-1].set_xlim(float(t_s.min()), max(float(t_s.max()), 1e-9))
    fig.suptitle(f"Error over time{_title_suffix(name)}\n{_stats_line(summary)}", fontsize=10)
    return png_bytes(fig)


_NICE_CELLS_M = (0.1, 0.2, 0.25, 0.5, 1.0, 2.0, 2.5, 5.0, 10.0, 20.0, 50.0)


def heatmap_cell_m(xy: NDArray[np.float64], target_cells: int = 40) -> float:
    """A round cell size (m) giving about ``target_cells`` cells along the longer side of the
    ``(K, 2)`` points' bounding box."""
    span = float((xy.max(axis=0) - xy.min(axis=0)).max()) if xy.size else 1.0
    raw = max(span, 1e-6) / target_cells
    return next((c for c in _NICE_CELLS_M if c >= raw), _NICE_CELLS_M[-1])


def binned_mean(
    xy: NDArray[np.float64], values: NDArray[np.float64], cell_m: float
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64], NDArray[np.int64]]:
    """Mean of ``(K,)`` values per square cell of ``cell_m`` over ``(K, 2)`` points (map frame).

    Returns ``(x_edges (X+1,), y_edges (Y+1,), mean (Y, X) NaN where empty, count (Y, X))``;
    cells are aligned to multiples of ``cell_m``.
    """
    lo = np.floor(xy.min(axis=0) / cell_m) * cell_m
    ij = np.floor((xy - lo) / cell_m).astype(np.int64)
    nx, ny = int(ij[:, 0].max()) + 1, int(ij[:, 1].max()) + 1
    flat = ij[:, 1] * nx + ij[:, 0]
    count = np.bincount(flat, minlength=nx * ny).reshape(ny, nx)
    total = np.bincount(flat, weights=values, minlength=nx * ny).reshape(ny, nx)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = np.where(count > 0, total / np.maximum(count, 1), np.nan)
    x_edges = lo[0] + cell_m * np.arange(nx + 1)
    y_edges = lo[1] + cell_m * np.arange(ny + 1)
    return x_edges, y_edges, mean, count.astype(np.int64)


def error_heatmap_png(
    results: ScanResults, m: OccupancyMap, summary: EvaluationSummary, *, name: str | None = None
) -> bytes:
    """PNG: mean position error per square cell (binned by the ground-truth position) over the map."""
    loc = results.localized
    xy = results.gt_poses[loc, :2]
    err = results.error_m[loc]
    cell_m = heatmap_cell_m(xy)
    xe, ye, mean, count = binned_mean(xy, err, cell_m)
    fig, ax = map_figure(m, xy, muted=True)
    cmap, norm, centres, names = _bands(summary, float(np.nanmax(mean)))
    mesh = ax.pcolormesh(
        xe,
        ye,
        np.ma.masked_invalid(mean),
        cmap=cmap,
        norm=norm,
        alpha=0.85,
        edgecolors="face",
        lw=0,
        zorder=3,
    )
    band = np.digitize(mean[count > 0], norm.boundaries[1:-1], right=True)
    per_band = np.bincount(band, minlength=len(names))
    labels = [f"{nm}\n{int(k)} cells" for nm, k in zip(names, per_band, strict=True)]
    _band_colorbar(fig, ax, mesh, centres, labels, "mean position error of the scans in the cell")
    ax.set_title(
        f"Mean position error per {cell_m:g} m × {cell_m:g} m cell, by ground-truth position"
        f"{_title_suffix(name)}\n{int((count > 0).sum())} cells, median {int(np.median(count[count > 0]))} "
        f"scans per cell; overall mean {summary.position_error_m.mean:.3f} m",
        fontsize=10,
    )
    return png_bytes(fig)


# --------------------------------------------------------------------------- confidence


def precision_coverage_png(
    results: ScanResults, summary: EvaluationSummary, *, name: str | None = None
) -> bytes:
    """PNG: precision against coverage as the score threshold moves and as the lead threshold
    moves (left), and both against the score threshold (right); the calibrated confident rule
    on this recording and on its synthetic scans marked. Needs ``summary.confidence`` (a
    localizer that decides)."""
    from matplotlib.figure import Figure

    conf = summary.confidence
    if conf is None:
        raise ValueError("precision_coverage_png needs the confidence figures of a localizer that decides")
    curve = conf.curve
    fig = Figure(figsize=(12.0, 4.8), layout="constrained")
    ax, ax2 = fig.subplots(1, 2)
    what = f"≤ {conf.success_m:g} m" + (f" and {conf.success_deg:g}°" if conf.success_deg is not None else "")
    cal = conf.calibration
    target = cal.target_precision if cal is not None else 0.995
    lows = [target]
    if curve.threshold.size:
        cov, prec = np.r_[0.0, curve.coverage], np.r_[curve.precision[0], curve.precision]
        ax.step(100 * cov, 100 * prec, where="post", color=_GT_COLOR, lw=1.8, label="score ≥ threshold")
        lows.append(float(curve.precision.min()))
        ax2.step(
            curve.threshold, 100 * curve.coverage, where="post", color="#2ca02c", lw=1.6, label="coverage"
        )
        ax2.step(
            curve.threshold, 100 * curve.precision, where="post", color=_GT_COLOR, lw=1.6, label="precision"
        )
    else:
        ax.text(0.5, 0.5, "no scores", transform=ax.transAxes, ha="center", va="center")
    lead = conf.lead_curve
    if lead is not None and lead.threshold.size:
        s_min = f" (score ≥ {cal.confident_score:.3f})" if cal is not None else ""
        ax.step(
            100 * np.r_[0.0, lead.coverage], 100 * np.r_[lead.precision[0], lead.precision], where="post",
            color="#ff7f0e", lw=1.8, label=f"lead over the runner-up ≥ threshold{s_min}",
        )  # fmt: skip
        lows.append(float(lead.precision.min()))
    if math.isfinite(conf.precision):
        lows.append(conf.precision)
        ax.plot(
            [100 * conf.coverage],
            [100 * conf.precision],
            marker="*",
            ms=15,
            color="#d62728",
            ls="",
            zorder=5,
            label=f"calibrated rule, this recording: {100 * conf.coverage:.1f} % at "
            f"{100 * conf.precision:.1f} %",
        )
    if cal is not None:
        lows.append(cal.precision)
        ax.plot(
            [100 * cal.coverage],
            [100 * cal.precision],
            marker="D",
            ms=8,
            mfc="none",
            mec="#9467bd",
            mew=1.8,
            ls="",
            zorder=5,
            label=f"calibration, {cal.n_scans} synthetic scans: {100 * cal.coverage:.1f} % at "
            f"{100 * cal.precision:.1f} %",
        )
        ax2.axvline(
            cal.confident_score,
            color="#d62728",
            lw=1.0,
            ls="--",
            label=f"calibrated score ≥ {cal.confident_score:.3f}",
        )
    ax.axhline(100 * target, color="#555555", lw=0.8, ls=":", label=f"target precision {100 * target:.1f} %")
    lo = max(0.0, min(lows) * 100 - 2.0)
    ax.set_xlim(0, 101)
    ax.set_ylim(lo, 100.5)
    ax.set_xlabel("coverage: share of the evaluated scans flagged (%)")
    ax.set_ylabel(f"precision: flagged scans {what} (%)")
    ax.grid(True, alpha=0.25)
    ax.legend(loc="lower left", fontsize=8)
    ax.set_title("Precision against coverage", fontsize=10)
    if curve.threshold.size:
        left = float(curve.threshold.min())
        if cal is not None:
            left = min(left, cal.confident_score)
        ax2.set_xlim(max(0.0, left - 0.03), 1.0)
    ax2.set_xlabel("score threshold (share of beams the best pose explains)")
    ax2.set_ylabel("%")
    ax2.set_ylim(0, 102)
    ax2.grid(True, alpha=0.25)
    ax2.legend(loc="lower left", fontsize=8)
    ax2.set_title("Coverage and precision against the threshold", fontsize=10)
    fig.suptitle(
        f"Confidence{_title_suffix(name)}: {conf.confident} of {conf.evaluated} scans confident, "
        f"{conf.ambiguous} ambiguous",
        fontsize=11,
    )
    return png_bytes(fig)


def covariance_png(results: ScanResults, summary: EvaluationSummary, *, name: str | None = None) -> bytes:
    """PNG: whether the covariances hold. For the right fixes, the share whose normalized
    estimation error squared (NEES) is at most ``x`` against ``x``, beside the chi-square CDF a
    consistent covariance follows, for x, y (left) and x, y, yaw (right); the 50 % and 95 %
    ellipses marked. Needs ``summary.covariance``."""
    from matplotlib.figure import Figure

    from mapkit.evaluate.metrics import _CHI2, chi2_cdf, nees_by_dof, right_fix_errors

    cs = summary.covariance
    got = right_fix_errors(results)
    if cs is None or got is None:
        raise ValueError("covariance_png needs the covariances of a localizer that decides")
    nees = nees_by_dof(*got)
    fig = Figure(figsize=(12.0, 4.6), layout="constrained")
    for ax, dof, what in zip(fig.subplots(1, 2), (2, 3), ("x, y", "x, y, yaw"), strict=True):
        v = np.sort(nees[dof])
        share = np.arange(1, v.size + 1) / v.size
        lo, hi = max(1e-3, float(v.min()) * 0.8), max(float(v.max()) * 1.2, 30.0)
        xs = np.geomspace(lo, hi, 400)
        ax.step(v, 100 * share, where="post", color=_GT_COLOR, lw=1.8, label=f"{v.size} right fixes")
        ax.plot(xs, 100 * chi2_cdf(xs, dof), color="#555555", lw=1.2, ls="--", label=f"chi-square, {dof} dof")
        for q, pct, inside in (
            (_CHI2[dof][0], 50, cs.inside_50[dof]),
            (_CHI2[dof][1], 95, cs.inside_95[dof]),
        ):
            ax.axvline(q, color="#d62728", lw=0.8, ls=":")
            ax.plot([q], [100 * inside], marker="o", color="#d62728", ls="")
            ax.annotate(f"{100 * inside:.1f} % inside the {pct} % ellipse", (q, 100 * inside),
                        textcoords="offset points", xytext=(6, -12), fontsize=8)  # fmt: skip
        ax.set_xscale("log")
        ax.set_xlim(lo, hi)
        ax.set_ylim(0, 101)
        ax.set_xlabel(f"NEES ({what}): error^T covariance^-1 error")
        ax.set_ylabel("right fixes with NEES at most x (%)")
        ax.grid(True, alpha=0.25)
        ax.legend(loc="upper left", fontsize=8)
        band = cs.band(dof, cs.right)
        ax.set_title(f"{what}: mean NEES {cs.mean_nees[dof]:.2f} (consistent: {band[0]:.2f}-{band[1]:.2f})",
                     fontsize=10)  # fmt: skip
    fig.suptitle(
        f"Covariance{_title_suffix(name)}: right of the curve is too sure, left too wide "
        f"({cs.wrong} wrong fixes counted apart)",
        fontsize=11,
    )
    return png_bytes(fig)


def worst_scans(results: ScanResults, count: int = WORST_HYPOTHESES) -> NDArray[np.int64]:
    """Indices of up to ``count`` localized scans with the largest position error, largest first."""
    err = results.error_m
    idx = np.flatnonzero(results.localized & np.isfinite(err))
    order = np.argsort(-err[idx], kind="stable")[:count]
    return idx[order].astype(np.int64)


def _draw_map(ax: Axes, m: OccupancyMap) -> None:
    """The map image in metres in the map frame on ``ax`` (as :func:`mapkit.train.plots.map_figure`)."""
    from matplotlib.transforms import Affine2D

    rgb = map_rgb(m)
    o = m.origin
    w_m, h_m = m.width_px * m.resolution_m, m.height_px * m.resolution_m
    im = ax.imshow(rgb, extent=(0.0, w_m, 0.0, h_m), origin="upper", interpolation="nearest", zorder=0)
    im.set_transform(Affine2D().rotate(o.yaw_rad).translate(o.x_m, o.y_m) + ax.transData)
    ax.set_facecolor("#cdcdcd")


def _endpoints_at(
    pose: NDArray[np.float64], ranges_m: NDArray[np.float64], scanner: ScannerModel
) -> NDArray[np.float64]:
    """``(M, 2)`` map-frame endpoints of the beams with a return of one scan ``(B,)`` taken from
    the base pose ``[x_m, y_m, yaw_rad]``."""
    from mapkit.geometry import se2_compose
    from mapkit.localize.score import no_return_mask

    laser = se2_compose(pose[None, :], scanner.T_base_laser.as_array()[None, :])[0]
    ok = ~no_return_mask(ranges_m, scanner)
    a = scanner.angles_array()[ok] + laser[2]
    r = ranges_m[ok]
    return np.stack([laser[0] + r * np.cos(a), laser[1] + r * np.sin(a)], axis=1)


def _pose_arrow(
    ax: Axes,
    pose: NDArray[np.float64],
    length_m: float,
    color: str,
    label: str,
    *,
    ls: str = "-",
    ring: bool = False,
    lw: float = 1.8,
    zorder: int = 6,
) -> None:
    """A pose as a dot (``ring``: a wide hollow circle, visible under another pose) and an arrow
    along its yaw."""
    x, y, yaw = (float(v) for v in pose)
    if not math.isfinite(yaw):
        yaw = 0.0
        length_m = 0.0
    if ring:
        ax.plot([x], [y], "o", ms=11, mfc="none", mec=color, mew=2.2, zorder=zorder, label=label)
    else:
        ax.plot([x], [y], "o", ms=5, color=color, zorder=zorder, label=label)
    if length_m > 0:
        ax.annotate(
            "",
            xy=(x + length_m * math.cos(yaw), y + length_m * math.sin(yaw)),
            xytext=(x, y),
            arrowprops={"arrowstyle": "-|>", "color": color, "lw": lw, "ls": ls, "mutation_scale": 12},
            zorder=zorder,
        )


def worst_hypotheses_png(
    results: ScanResults,
    m: OccupancyMap,
    summary: EvaluationSummary,
    *,
    ranges_m: Any = None,
    scanner: ScannerModel | None = None,
    name: str | None = None,
    count: int = WORST_HYPOTHESES,
    half_width_m: float = 3.0,
) -> bytes:
    """PNG: small multiples of the ``count`` localized scans with the largest position error,
    each cropped around its ground truth (``half_width_m`` on each side, widened to hold the
    best pose and a runner-up within 8 m): ground truth, best and runner-up as arrows, the
    scan's endpoints at the best pose (when ``ranges_m (N, B)`` and ``scanner`` are given)."""
    from matplotlib.figure import Figure

    dec = results.decisions
    worst = worst_scans(results, count)
    k = max(1, worst.size)
    ncols = min(3, k)
    nrows = -(-k // ncols)
    fig = Figure(figsize=(4.2 * ncols, 5.0 * nrows + 0.8), layout="constrained")
    axes = fig.subplots(nrows, ncols, squeeze=False).reshape(-1)
    ranges = None if ranges_m is None or scanner is None else np.asarray(ranges_m, dtype=np.float64)
    t0 = int(results.stamps_ns.min())
    err_deg = results.heading_error_deg
    for ax in axes[worst.size :]:
        ax.set_axis_off()
    if worst.size == 0:
        axes[0].text(0.5, 0.5, "no localized scan", transform=axes[0].transAxes, ha="center")
    for rank, (ax, i) in enumerate(zip(axes, worst.tolist(), strict=False), start=1):
        gt = results.gt_poses[i]
        best = results.est_poses[i].copy()
        if not math.isfinite(best[2]):  # heading from ground truth: drawn along it
            best[2] = gt[2]
        runner = dec.runner_up_poses[i] if dec is not None else np.full(3, np.nan)
        pts = [gt[:2] - half_width_m, gt[:2] + half_width_m]
        notes = []
        for what, pose in (("best", best), ("runner-up", runner)):
            if not np.isfinite(pose[:2]).all():
                continue
            d = float(np.hypot(*(pose[:2] - gt[:2])))
            if d <= 8.0 or what == "best":
                pts += [pose[:2] - 0.6, pose[:2] + 0.6]
            else:
                notes.append(f"{what} {d:.1f} m away, off view")
        lo, hi = np.min(pts, axis=0), np.max(pts, axis=0)
        centre, half = (lo + hi) / 2, float((hi - lo).max()) / 2
        _draw_map(ax, m)
        if ranges is not None and scanner is not None:
            e = _endpoints_at(best, ranges[i], scanner)
            ax.scatter(
                e[:, 0], e[:, 1], s=3, c="#d62728", lw=0, alpha=0.8, zorder=4, label="scan at the best pose"
            )
        arrow = 0.12 * half
        _pose_arrow(ax, gt, 1.4 * arrow, "#2ca02c", "ground truth", ring=True, lw=3.2, zorder=5)
        _pose_arrow(ax, best, arrow, "#d62728", "best")
        if np.isfinite(runner).all():
            _pose_arrow(ax, runner, arrow, "#1f77b4", "runner-up", ls="--")
        ax.set_xlim(centre[0] - half, centre[0] + half)
        ax.set_ylim(centre[1] - half, centre[1] + half)
        ax.set_box_aspect(1.0)  # square limits in a square box: equal scale
        ax.tick_params(labelsize=7)
        head = f", {abs(float(err_deg[i])):.1f}°" if math.isfinite(float(err_deg[i])) else ""
        line2 = ""
        if dec is not None:
            flags = [f for f, on in (("confident", dec.confident[i]), ("ambiguous", dec.ambiguous[i])) if on]
            ru = dec.runner_up_score[i]
            line2 = f"\nscore {dec.score[i]:.2f}" + (f", runner-up {ru:.2f}" if math.isfinite(ru) else "")
            line2 += f" · {', '.join(flags) or 'not confident'}"
        if notes:
            line2 += "\n" + "; ".join(notes)
        t_s = (int(results.stamps_ns[i]) - t0) * 1e-9
        ax.set_title(
            f"#{rank}: t = {t_s:.1f} s, error {results.error_m[i]:.2f} m{head}{line2}",
            fontsize=8.5,
        )
    if worst.size:
        handles, labels = axes[0].get_legend_handles_labels()
        fig.legend(
            handles,
            labels,
            loc="outside lower center",
            ncols=len(labels),
            fontsize=8.5,
            frameon=False,
            markerscale=1.5,
        )
    fig.suptitle(
        f"Worst {worst.size} scans by position error{_title_suffix(name)}\n{_stats_line(summary)}",
        fontsize=10,
    )
    return png_bytes(fig)
