"""The evaluation report's pictures: PNG bytes drawn from one evaluation's results.

* :func:`map_trajectory_png`: the map with the ground-truth path and every estimate,
  coloured by its success band;
* :func:`worst_estimates_png`: the worst 10 % as arrows from ground truth to estimate
  (paper Fig. 4), drawn by :func:`mapkit.train.plots.worst_arrows_figure` (the same picture
  training writes as ``model.worst.png``);
* :func:`error_cdf_png`: cumulative distribution of the errors, success thresholds marked;
* :func:`error_over_time_png`: error per scan over the recording;
* :func:`error_heatmap_png`: mean error per cell over the map.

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
from mapkit.occupancy.occmap import OccupancyMap
from mapkit.train.plots import (
    WORST_FRACTION,
    legend_below,
    map_figure,
    png_bytes,
    worst_arrows_figure,
)

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

__all__ = [
    "WORST_FRACTION",
    "binned_mean",
    "error_cdf_png",
    "error_heatmap_png",
    "error_over_time_png",
    "heatmap_cell_m",
    "map_trajectory_png",
    "worst_estimates_png",
]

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
    skipped = ~loc & np.isfinite(gt).all(axis=1)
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
    reasons = [r for r, _ in summary.counts.skipped_reasons]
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
            sel = np.array([s == reason for s in results.skip_reasons])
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
                label=f"skipped: {reason} ({n_sel})",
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
