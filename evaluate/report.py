"""The evaluation report: numbers, per-scan tables, trajectories and pictures in one directory.

:func:`write_report` writes, **atomically as a directory** (built under a hidden
``.NAME.*.partial`` name beside ``out_dir`` and renamed when complete; an existing
``out_dir`` is refused unless ``force``, and then replaced only once the new one is
complete)::

    out_dir/
      summary.json          metrics (mapkit.evaluate.metrics) + inputs with sha256, tool, options
      errors.csv            one row per scan read, skipped scans with their reason
      trajectory_est.tum    TUM "timestamp tx ty tz qx qy qz qw" of the localized scans
      trajectory_gt.tum     the same for the ground truth of every scan that has one
      map_trajectory.png    the map with the ground-truth path and the estimates
      worst_estimates.png   the worst 10 % as arrows from ground truth to estimate (paper Fig. 4)
      error_cdf.png         cumulative distribution of the errors, success thresholds marked
      error_over_time.png   error per scan over the recording
      error_heatmap.png     mean error per cell over the map
      index.html            one self-contained page with the table and the pictures

``evo_ape tum trajectory_gt.tum trajectory_est.tum`` reads the TUM files. Their timestamps
are seconds written from the integer nanoseconds (no float rounding), ``z = 0`` and the yaw
as a quaternion about ``z``. When the heading came from ground truth (heading mode
``"gt"``) the estimated trajectory carries the ground-truth yaw.

matplotlib is imported only inside the picture functions, with the Agg canvas (no display,
no global backend switch). :func:`format_summary` gives the few lines a command prints.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import html
import io
import itertools
import json
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from mapkit.errors import UsageError
from mapkit.evaluate.metrics import (
    EvaluationSummary,
    ScanResults,
    SuccessRate,
    summarize,
    worst_indices,
)
from mapkit.fileio import atomic_directory, sha256_file
from mapkit.occupancy.occmap import OccupancyMap

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

__all__ = [
    "CSV_COLUMNS",
    "PICTURES",
    "Report",
    "ReportSources",
    "binned_mean",
    "error_cdf_png",
    "error_heatmap_png",
    "error_over_time_png",
    "errors_csv_text",
    "format_summary",
    "heatmap_cell_m",
    "index_html",
    "map_trajectory_png",
    "sha256_path",
    "stamp_ns_to_tum",
    "summary_dict",
    "tum_text",
    "worst_estimates_png",
    "write_report",
]

SUMMARY_JSON = "summary.json"
ERRORS_CSV = "errors.csv"
TRAJ_EST = "trajectory_est.tum"
TRAJ_GT = "trajectory_gt.tum"
INDEX_HTML = "index.html"

#: Columns of errors.csv, in order.
CSV_COLUMNS: tuple[str, ...] = (
    "stamp_ns",
    "gt_x_m",
    "gt_y_m",
    "gt_yaw_rad",
    "est_x_m",
    "est_y_m",
    "est_yaw_rad",
    "error_m",
    "heading_error_deg",
    "skip_reason",
)

WORST_FRACTION = 0.1
_DPI = 120
_GT_COLOR = "#1f77b4"
_SKIP_COLORS = ("#d62728", "#9467bd", "#8c564b", "#e377c2", "#7f7f7f", "#bcbd22", "#17becf")


# =========================================================================== inputs and result


@dataclass(frozen=True)
class ReportSources:
    """The files an evaluation used; each is recorded in summary.json with its sha256.

    ``bag_path`` may be a ROS 2 bag directory (its checksum covers the files inside, see
    :func:`sha256_path`). ``map_path`` is the map YAML; its image is recorded too.
    """

    model_path: Path | None = None
    map_path: Path | None = None
    bag_path: Path | None = None


@dataclass(frozen=True)
class Report:
    """What :func:`write_report` wrote: the final directory, the file names inside it, the summary."""

    out_dir: Path
    files: tuple[str, ...]
    summary: EvaluationSummary

    @property
    def index_html(self) -> Path:
        return self.out_dir / INDEX_HTML


# =========================================================================== small text outputs


def sha256_path(path: Path) -> str:
    """Hex SHA-256 of a file, or of a directory: over its files' relative paths and checksums, sorted."""
    path = Path(path)
    if not path.is_dir():
        return sha256_file(path)
    h = hashlib.sha256()
    for f in sorted(p for p in path.rglob("*") if p.is_file()):
        h.update(f"{f.relative_to(path).as_posix()}\0{sha256_file(f)}\n".encode())
    return h.hexdigest()


def stamp_ns_to_tum(stamp_ns: int) -> str:
    """Integer nanoseconds -> seconds with all nine decimals: ``1234567890123`` -> ``"1234.567890123"``."""
    sign = "-" if stamp_ns < 0 else ""
    s, ns = divmod(abs(int(stamp_ns)), 1_000_000_000)
    return f"{sign}{s}.{ns:09d}"


def tum_text(stamps_ns: ArrayLike, poses: ArrayLike) -> str:
    """TUM trajectory text: ``(K,)`` int64 stamps and ``(K, 3)`` ``[x_m, y_m, yaw_rad]`` poses.

    One line ``timestamp tx ty tz qx qy qz qw`` per pose (z = 0, quaternion about z), after
    one ``#`` header line, which evo skips. Rows are written in the order given.
    """
    t = np.asarray(stamps_ns, dtype=np.int64).reshape(-1)
    p = np.asarray(poses, dtype=np.float64).reshape(-1, 3)
    if p.shape[0] != t.shape[0]:
        raise ValueError(f"{t.shape[0]} stamps for {p.shape[0]} poses")
    if not np.isfinite(p).all():
        raise ValueError("TUM poses must be finite")
    half = 0.5 * p[:, 2]
    qz, qw = np.sin(half), np.cos(half)
    lines = ["# timestamp tx ty tz qx qy qz qw"]
    lines += [
        f"{stamp_ns_to_tum(int(s))} {x:.9f} {y:.9f} 0 0 0 {z:.12f} {w:.12f}"
        for s, x, y, z, w in zip(
            t.tolist(), p[:, 0].tolist(), p[:, 1].tolist(), qz.tolist(), qw.tolist(), strict=True
        )
    ]
    return "\n".join(lines) + "\n"


def _tum_trajectories(results: ScanResults) -> tuple[str, str]:
    """(estimated, ground truth) TUM texts, in stamp order."""
    order = np.argsort(results.stamps_ns, kind="stable")
    loc = results.localized[order]
    est_idx = order[loc]
    est = results.est_poses[est_idx].copy()
    yaw_missing = ~np.isfinite(est[:, 2])
    est[yaw_missing, 2] = results.gt_poses[est_idx[yaw_missing], 2]  # heading mode "gt"
    est[~np.isfinite(est[:, 2]), 2] = 0.0
    gt_ok = np.isfinite(results.gt_poses[order, :2]).all(axis=1)
    gt_idx = order[gt_ok]
    gt = results.gt_poses[gt_idx].copy()
    gt[~np.isfinite(gt[:, 2]), 2] = 0.0
    return tum_text(results.stamps_ns[est_idx], est), tum_text(results.stamps_ns[gt_idx], gt)


def _csv_field(text: str) -> str:
    if any(ch in text for ch in ',"\n\r'):
        return '"' + text.replace('"', '""') + '"'
    return text


def _fmt_col(values: NDArray[np.float64], spec: str) -> list[str]:
    return [format(v, spec) if math.isfinite(v) else "" for v in values.tolist()]


def errors_csv_text(results: ScanResults) -> str:
    """errors.csv: a header (:data:`CSV_COLUMNS`) and one row per scan read, in input order.

    Empty fields where a value does not exist (no ground truth, no estimate, heading not
    estimated); the error columns are empty for skipped scans, which carry their reason.
    """
    err_m = results.error_m
    err_deg = results.heading_error_deg
    gt, est = results.gt_poses, results.est_poses
    cols = [
        [str(s) for s in results.stamps_ns.tolist()],
        _fmt_col(gt[:, 0], ".6f"),
        _fmt_col(gt[:, 1], ".6f"),
        _fmt_col(gt[:, 2], ".6f"),
        _fmt_col(est[:, 0], ".6f"),
        _fmt_col(est[:, 1], ".6f"),
        _fmt_col(est[:, 2], ".6f"),
        _fmt_col(err_m, ".6f"),
        _fmt_col(err_deg, ".4f"),
        [_csv_field(r) for r in results.skip_reasons],
    ]
    rows = [",".join(CSV_COLUMNS)] + [",".join(r) for r in zip(*cols, strict=True)]
    return "\n".join(rows) + "\n"


def _json_safe(value: Any) -> Any:
    """Non-finite floats -> None (JSON has no NaN), Paths -> str, tuples -> lists, recursively."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, Mapping):
        return {str(k): _json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_json_safe(v) for v in value]
    if isinstance(value, Path):
        return str(value)
    if isinstance(value, np.generic):
        return _json_safe(value.item())
    return value


def _source_info(path: Path | None) -> dict[str, Any] | None:
    if path is None:
        return None
    p = Path(path).expanduser().resolve()
    if not p.exists():
        raise UsageError(f"{path}: does not exist (cannot record its checksum in the report)")
    return {"path": str(p), "sha256": sha256_path(p), "kind": "directory" if p.is_dir() else "file"}


def _sources_dict(sources: ReportSources) -> dict[str, Any]:
    out = {
        "model": _source_info(sources.model_path),
        "map": _source_info(sources.map_path),
        "bag": _source_info(sources.bag_path),
    }
    if out["map"] is not None and sources.map_path is not None:
        from mapkit.errors import MapkitError
        from mapkit.occupancy.occmap import image_path_of

        try:
            image = image_path_of(sources.map_path)
        except MapkitError:
            image = None
        if image is not None and image.is_file():
            out["map"]["image_path"] = str(image)
            out["map"]["image_sha256"] = sha256_file(image)
    return out


def summary_dict(
    summary: EvaluationSummary,
    *,
    inputs: Mapping[str, Any] | None = None,
    options: Mapping[str, Any] | None = None,
    files: Sequence[str] = (),
) -> dict[str, Any]:
    """The content of summary.json: tool, inputs, options, then the metrics (``summary.to_dict()``)."""
    from mapkit import __version__

    doc: dict[str, Any] = _json_safe(
        {
            "tool": {"name": "mapkit evaluate", "version": __version__},
            "created_utc": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
            "inputs": dict(inputs or {}),
            "options": dict(options or {}),
            **summary.to_dict(),
            "files": list(files),
        }
    )
    return doc


# =========================================================================== terminal summary


def _rates(rates: Sequence[SuccessRate]) -> str:
    return ", ".join(f"{100 * r.rate:.1f} % within {r.label[2:]}" for r in rates)


def format_summary(summary: EvaluationSummary, *, report_dir: Path | None = None) -> str:
    """A few plain lines for the terminal: counts, error statistics, success rates, latency."""
    c = summary.counts
    lines = [f"scans: {c.read} read, {c.localized} localized, {c.skipped} skipped"]
    if c.skipped_reasons:
        lines[0] += " (" + "; ".join(f"{r}: {n}" for r, n in c.skipped_reasons) + ")"
    p = summary.position_error_m
    lines.append(
        f"position error: mean {p.mean:.3f} m, median {p.median:.3f} m, p90 {p.p90:.3f} m, "
        f"p99 {p.p99:.3f} m, max {p.max:.3f} m"
    )
    lines.append(f"success: {_rates(summary.position_success)}")
    h = summary.heading_error_deg
    if h is None:
        mode = summary.heading_mode
        lines.append(f"heading: taken from ground truth (heading mode {mode!r}), not measured")
    else:
        lines.append(
            f"heading error: mean {h.mean:.2f}°, median {h.median:.2f}°, p90 {h.p90:.2f}°, "
            f"p99 {h.p99:.2f}°; {_rates(summary.heading_success)}"
        )
    lat = summary.latency
    if lat is not None:
        if lat.median_ms is not None and lat.p99_ms is not None:
            per = f"median {lat.median_ms:.2f} ms, p99 {lat.p99_ms:.2f} ms per scan"
        else:
            per = f"mean {lat.mean_ms:.2f} ms per scan"
        lines.append(f"inference: {per}, {lat.scans_per_s:.0f} scans/s")
    if report_dir is not None:
        lines.append(f"report: {Path(report_dir) / INDEX_HTML}")
    return "\n".join(lines)


# =========================================================================== pictures


def _png(fig: Figure) -> bytes:
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    FigureCanvasAgg(fig)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=_DPI, bbox_inches="tight", pad_inches=0.15)
    return buf.getvalue()


def _map_rgb(m: OccupancyMap, *, muted: bool, px_per_screen_px: float = 1.0) -> NDArray[np.uint8]:
    """``(H, W, 3)`` RGB map picture; ``muted`` fades it so overlays stand out.

    When the map is drawn smaller than one cell per screen pixel (``px_per_screen_px > 1``),
    walls are thickened so that thin ones stay visible after downsampling.
    """
    import cv2

    from mapkit.occupancy.render import map_image

    if px_per_screen_px > 1.25:
        k = min(math.ceil(px_per_screen_px), 9)
        thick = cv2.dilate(m.occupied_mask.astype(np.uint8), np.ones((k, k), np.uint8)).astype(bool)
        m = m.with_grid(np.where(thick, np.int8(100), m.grid), mode="trinary")
    rgb = map_image(m)[..., ::-1].astype(np.float64)
    if muted:
        rgb = 255.0 - (255.0 - rgb) * 0.4
    return np.ascontiguousarray(rgb.round().astype(np.uint8))


def _view_box(m: OccupancyMap, focus_xy: NDArray[np.float64]) -> tuple[float, float, float, float]:
    """``(x0, x1, y0, y1)`` in metres: the known part of the map and the focus points, with a margin."""
    known = ~m.unknown_mask
    if known.any():
        rows = np.flatnonzero(known.any(axis=1))
        cols = np.flatnonzero(known.any(axis=0))
        u0, u1, v0, v1 = float(cols[0]), float(cols[-1] + 1), float(rows[0]), float(rows[-1] + 1)
    else:
        u0, u1, v0, v1 = 0.0, float(m.width_px), 0.0, float(m.height_px)
    corners = m.grid_to_world([[u0, v0], [u1, v0], [u0, v1], [u1, v1]])
    pts = focus_xy.reshape(-1, 2)
    pts = np.concatenate([corners, pts[np.isfinite(pts).all(axis=1)]])
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    margin = max(0.5, 0.03 * float((hi - lo).max()))
    return float(lo[0] - margin), float(hi[0] + margin), float(lo[1] - margin), float(hi[1] + margin)


def _map_figure(
    m: OccupancyMap, focus_xy: NDArray[np.float64], *, muted: bool = False, width_in: float = 9.5
) -> tuple[Figure, Axes]:
    """A figure with the map drawn in metres (map frame, origin from the YAML), equal aspect."""
    from matplotlib.figure import Figure
    from matplotlib.transforms import Affine2D

    x0, x1, y0, y1 = _view_box(m, focus_xy)
    aspect = (y1 - y0) / max(x1 - x0, 1e-9)
    plot_w = width_in - 1.6  # room for the colour bar
    plot_h = min(max(plot_w * aspect, 4.0), 12.0)
    fig = Figure(figsize=(width_in, plot_h + 1.3), layout="constrained")
    ax = fig.subplots()
    cells_per_screen_px = max((x1 - x0) / plot_w, (y1 - y0) / plot_h) / m.resolution_m / _DPI
    rgb = _map_rgb(m, muted=muted, px_per_screen_px=cells_per_screen_px)
    w_m, h_m = m.width_px * m.resolution_m, m.height_px * m.resolution_m
    o = m.origin
    # The image spans [0, W*res] x [0, H*res] in the grid frame, row 0 at the top; the YAML
    # origin T_map_grid carries it into the map frame (a rotation when the origin has a yaw).
    # Enlarged cells stay sharp squares; shrunk ones are filtered.
    interp = "nearest" if cells_per_screen_px <= 1.0 else "antialiased"
    im = ax.imshow(rgb, extent=(0.0, w_m, 0.0, h_m), origin="upper", interpolation=interp, zorder=0)
    im.set_transform(Affine2D().rotate(o.yaw_rad).translate(o.x_m, o.y_m) + ax.transData)
    ax.set_xlim(x0, x1)
    ax.set_ylim(y0, y1)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m, map frame)")
    ax.set_ylabel("y (m, map frame)")
    ax.set_facecolor("#ebebeb" if muted else "#cdcdcd")  # the (faded) unknown grey of the map
    return fig, ax


def _map_legend(fig: Figure, ax: Axes) -> None:
    """The legend below the map, where it hides nothing."""
    handles, labels = ax.get_legend_handles_labels()
    fig.legend(
        handles,
        labels,
        loc="outside lower center",
        ncols=min(4, len(labels)),
        fontsize=8.5,
        frameon=False,
        markerscale=1.4,
    )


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
    fig, ax = _map_figure(m, np.concatenate([gt, est[loc]]))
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
        s0 = order[start[0]]
        ax.plot(
            gt[s0, 0],
            gt[s0, 1],
            marker="o",
            ms=9,
            mfc="none",
            mec="#000000",
            mew=1.8,
            ls="",
            zorder=5,
            label="start of the path",
        )
    cum = [0.0, *(r.rate for r in summary.position_success), 1.0]
    shares = [b - a for a, b in itertools.pairwise(cum)]
    labels = [f"{nm}\n{100 * f:.1f} % of scans" for nm, f in zip(names, shares, strict=True)]
    _band_colorbar(fig, ax, sc, centres, labels, "position error of the estimate")
    _map_legend(fig, ax)
    ax.set_title(f"Ground-truth path and estimates{_title_suffix(name)}\n{_stats_line(summary)}", fontsize=10)
    return _png(fig)


def worst_estimates_png(
    results: ScanResults,
    m: OccupancyMap,
    summary: EvaluationSummary,
    *,
    fraction: float = WORST_FRACTION,
    name: str | None = None,
) -> bytes:
    """PNG: the worst ``fraction`` of estimates as arrows from ground truth to estimate (paper Fig. 4)."""
    gt = results.gt_poses[:, :2]
    est = results.est_poses[:, :2]
    err = results.error_m
    worst = worst_indices(err, fraction)[::-1]  # smallest first: the worst are drawn on top
    fig, ax = _map_figure(m, np.concatenate([gt, est[worst]]))
    order = np.argsort(results.stamps_ns, kind="stable")
    ax.plot(
        gt[order, 0], gt[order, 1], color="#7f7f7f", lw=0.7, alpha=0.6, label="ground truth path", zorder=2
    )
    a, b = gt[worst], est[worst]
    e = err[worst]
    d = b - a
    hi = float(e.max())
    lo = float(e.min())
    q = ax.quiver(
        a[:, 0],
        a[:, 1],
        d[:, 0],
        d[:, 1],
        e,
        cmap="plasma",
        angles="xy",
        scale_units="xy",
        scale=1.0,
        width=0.0032,
        headwidth=4,
        headlength=5,
        headaxislength=4.5,
        zorder=4,
        clim=(lo, hi if hi > lo else lo + 1e-6),
    )
    ax.scatter(a[:, 0], a[:, 1], s=9, c="#2ca02c", lw=0, zorder=5, label="ground truth of a worst scan")
    fig.colorbar(q, ax=ax, label="position error (m)", shrink=0.8, aspect=30)
    _map_legend(fig, ax)
    ax.set_title(
        f"Worst {fraction * 100:g} % of estimates ({worst.size} arrows, ground truth → estimate)"
        f"{_title_suffix(name)}\n{_stats_line(summary)}; shown: {lo:.3f} m to {hi:.3f} m",
        fontsize=10,
    )
    return _png(fig)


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
    _cdf_panel(
        axes[0],
        results.error_m[loc],
        summary.position_success,
        unit_label="m",
        n_read=summary.counts.read,
        what="position error",
    )
    axes[0].set_title("Position error", fontsize=10, pad=14)
    if heading:
        _cdf_panel(
            axes[1],
            results.heading_error_deg[loc],
            summary.heading_success,
            unit_label="°",
            n_read=summary.counts.read,
            what="absolute heading error",
        )
        axes[1].set_title("Heading error", fontsize=10, pad=14)
    fig.suptitle(f"Error distribution{_title_suffix(name)}", fontsize=11)
    return _png(fig)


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
    handles, labels = axes[0].get_legend_handles_labels()
    fig.legend(
        handles,
        labels,
        loc="outside lower center",
        ncols=min(4, len(labels)),
        fontsize=8.5,
        frameon=False,
        markerscale=1.5,
    )
    axes[-1].set_xlabel("time since the first scan (s)")
    axes[-1].set_xlim(float(t_s.min()), max(float(t_s.max()), 1e-9))
    fig.suptitle(f"Error over time{_title_suffix(name)}\n{_stats_line(summary)}", fontsize=10)
    return _png(fig)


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
    fig, ax = _map_figure(m, xy, muted=True)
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
    return _png(fig)


# =========================================================================== HTML


#: The pictures, in page order: (file name, title, caption).
PICTURES: tuple[tuple[str, str, str], ...] = (
    (
        "map_trajectory.png",
        "Path and estimates",
        "The map (free white, walls black, unknown grey) in metres, the ground-truth path (blue line) and "
        "every estimate as a dot coloured by its position error band, from green (within 0.1 m) to dark red "
        "(more than 1 m); crosses mark skipped scans at their ground truth.",
    ),
    (
        "worst_estimates.png",
        "Worst 10 % of estimates",
        "Each arrow runs from a scan's ground-truth position (green dot) to the estimate, for the 10 % of "
        "localized scans with the largest error (as in Figure 4 of Lindt et al.).",
    ),
    (
        "error_cdf.png",
        "Error distribution",
        "Share of localized scans whose error is at most x; the dotted lines are the success thresholds, "
        "with the success rates. The dashed curve, when shown, counts skipped scans as failures.",
    ),
    (
        "error_over_time.png",
        "Error over time",
        "Error of each scan against time since the first scan, with a running median; ticks along the "
        "bottom mark skipped scans.",
    ),
    (
        "error_heatmap.png",
        "Where the errors are",
        "Mean position error of the scans whose ground truth lies in each cell, over the faded map, in the "
        "same colour bands as the first picture. A cell with few scans can be dominated by one bad one.",
    ),
)

_CSS = """
body{font-family:system-ui,-apple-system,"Segoe UI",Roboto,sans-serif;margin:0 auto;max-width:1100px;
padding:1.5em;color:#222;line-height:1.4}
h1{font-size:1.5em;margin-bottom:.2em}h2{font-size:1.15em;margin-top:1.6em;border-bottom:1px solid #ddd}
.sub{color:#666;margin-top:0}
table{border-collapse:collapse;margin:.5em 0}td,th{padding:.25em .8em;border-bottom:1px solid #eee;
text-align:left;vertical-align:top}th{background:#f5f5f5}td.num{text-align:right;font-variant-numeric:tabular-nums}
.grid{display:flex;flex-wrap:wrap;gap:2em}
figure{margin:1em 0}figure img{max-width:100%;border:1px solid #ddd}figcaption{color:#555;font-size:.92em}
code{background:#f3f3f3;padding:.1em .3em;border-radius:3px;word-break:break-all}
"""


def _row(label: str, *values: str, num: bool = True) -> str:
    cls = ' class="num"' if num else ""
    cells = "".join(f"<td{cls}>{html.escape(v)}</td>" for v in values)
    return f"<tr><th>{html.escape(label)}</th>{cells}</tr>"


def index_html(
    summary: EvaluationSummary,
    *,
    pictures: Sequence[str],
    inputs: Mapping[str, Any] | None = None,
    options: Mapping[str, Any] | None = None,
    title: str = "Evaluation report",
) -> str:
    """The one-page report: summary table, the pictures in ``pictures`` (file names relative to
    the page, in :data:`PICTURES` order) with captions, inputs and files."""
    from mapkit import __version__

    c = summary.counts
    p = summary.position_error_m
    rows = [
        _row("scans read", str(c.read)),
        _row("localized", f"{c.localized} ({100 * c.localized / c.read:.1f} %)"),
        _row("skipped", str(c.skipped)),
    ]
    rows += [_row(f"· {r}", str(n)) for r, n in c.skipped_reasons]
    stats = "".join(
        _row(label, f"{getattr(p, key):.3f} m")
        for label, key in (
            ("mean", "mean"),
            ("median", "median"),
            ("RMSE", "rmse"),
            ("p90", "p90"),
            ("p99", "p99"),
            ("max", "max"),
        )
    )
    succ = "".join(
        _row(f"within {r.label[2:]}", f"{100 * r.rate:.1f} %", f"{r.count} / {r.total}")
        for r in (*summary.position_success, *summary.heading_success)
    )
    h = summary.heading_error_deg
    if h is None:
        mode = summary.heading_mode
        heading = _row("heading", f"taken from ground truth (mode {mode!r}), not measured", num=False)
    else:
        heading = "".join(
            _row(f"|heading error| {label}", f"{getattr(h, key):.2f}°")
            for label, key in (
                ("mean", "mean"),
                ("median", "median"),
                ("p90", "p90"),
                ("p99", "p99"),
                ("max", "max"),
            )
        )
    lat = summary.latency
    if lat is None:
        latency = _row("inference", "not measured", num=False)
    else:
        latency = "".join(
            [
                _row("latency median", f"{lat.median_ms:.2f} ms") if lat.median_ms is not None else "",
                _row("latency p99", f"{lat.p99_ms:.2f} ms") if lat.p99_ms is not None else "",
                _row("latency mean", f"{lat.mean_ms:.2f} ms"),
                _row("throughput", f"{lat.scans_per_s:.0f} scans/s"),
            ]
        )
    in_rows = []
    for key, info in (inputs or {}).items():
        if isinstance(info, Mapping):
            in_rows.append(
                _row(key, str(info.get("path", "")), f"sha256 {str(info.get('sha256', ''))[:16]}…", num=False)
            )
    opt_rows = [
        _row(str(k), v if isinstance(v, str) else json.dumps(_json_safe(v)), num=False)
        for k, v in (options or {}).items()
    ]
    figs = []
    by_name = {f: (t, cap) for f, t, cap in PICTURES}
    for f in pictures:
        t, cap = by_name.get(f, (f, ""))
        figs.append(
            f'<h2>{html.escape(t)}</h2><figure><img src="{html.escape(f)}" alt="{html.escape(t)}">'
            f"<figcaption>{html.escape(cap)}</figcaption></figure>"
        )
    files = "".join(
        f'<li><a href="{f}">{f}</a> {html.escape(d)}</li>'
        for f, d in (
            (SUMMARY_JSON, "all numbers, inputs with checksums, options"),
            (ERRORS_CSV, "one row per scan: stamp, ground truth, estimate, errors, skip reason"),
            (TRAJ_EST, "estimated trajectory (TUM)"),
            (TRAJ_GT, "ground-truth trajectory (TUM)"),
        )
    )
    inputs_html = "".join(in_rows) or _row("inputs", "not recorded", num=False)
    options_html = "".join(opt_rows) or _row("options", "none recorded", num=False)
    evo = f"evo_ape tum {TRAJ_GT} {TRAJ_EST} --plot --plot_mode xy"
    evo_note = (
        " (the heading came from ground truth, so the estimated trajectory carries the ground-truth yaw)"
        if h is None
        else ""
    )
    return f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8">
<meta name="viewport" content="width=device-width, initial-scale=1">
<title>{html.escape(title)}</title><style>{_CSS}</style></head>
<body>
<h1>{html.escape(title)}</h1>
<p class="sub">mapkit {html.escape(__version__)} · heading mode {html.escape(summary.heading_mode)}</p>
<h2>Summary</h2>
<div class="grid">
<table><tr><th colspan="2">Scans</th></tr>{"".join(rows)}</table>
<table><tr><th colspan="2">Position error</th></tr>{stats}</table>
<table><tr><th colspan="3">Success rate</th></tr>{succ}</table>
<table><tr><th colspan="2">Heading and inference</th></tr>{heading}{latency}</table>
</div>
{"".join(figs)}
<h2>Inputs and files</h2>
<table><tr><th colspan="3">Inputs</th></tr>{inputs_html}</table>
<table><tr><th colspan="2">Options</th></tr>{options_html}</table>
<ul>{files}</ul>
<p>Compare with evo: <code>{html.escape(evo)}</code>{evo_note}</p>
</body></html>
"""


# =========================================================================== the report


def _check_not_an_input(out_dir: Path, sources: ReportSources) -> None:
    out = out_dir.expanduser().resolve()
    for label, p in (("model", sources.model_path), ("map", sources.map_path), ("bag", sources.bag_path)):
        if p is None:
            continue
        src = Path(p).expanduser().resolve()
        if src == out or out in src.parents:
            raise UsageError(
                f"{out_dir}: the report directory would replace the {label} {p}; choose another directory"
            )


def write_report(
    out_dir: str | Path,
    results: ScanResults,
    occ_map: OccupancyMap,
    *,
    sources: ReportSources | None = None,
    options: Mapping[str, Any] | None = None,
    force: bool = False,
    title: str | None = None,
    progress: Callable[[str], None] | None = None,
) -> Report:
    """Write the evaluation report directory ``out_dir`` atomically and return what it holds.

    Args:
        out_dir: the report directory to create. Refused (:class:`OutputExistsError`) when it
            exists and ``force`` is not set; with ``force`` it is replaced only after the new
            one is complete. Its parent must exist.
        results: the per-scan outcome (:class:`mapkit.evaluate.metrics.ScanResults`: stamps,
            ground truth and estimated poses in the map frame, skip reasons, heading mode,
            latency).
        occ_map: the map the scans were localized in (:func:`mapkit.occupancy.occmap.load_map`); drawn
            in metres with its YAML origin.
        sources: model, map YAML and bag paths, recorded with their sha256 in summary.json;
            none may lie inside ``out_dir`` (:class:`UsageError`).
        options: the options the evaluation ran with (JSON-serializable values; paths are
            written as strings), recorded in summary.json and on the page.
        force: replace an existing ``out_dir``.
        title: page title (default: "Evaluation report: <bag name>").
        progress: called with the name of each file before it is written (for a progress line).

    Raises:
        NoLocalizedScansError: nothing was localized; nothing is written.
        OutputExistsError, UsageError: see above; nothing is written.
    """
    out_dir = Path(out_dir)
    sources = sources or ReportSources()
    summary = summarize(results)  # raises before anything is written
    _check_not_an_input(out_dir, sources)
    inputs = _sources_dict(sources)
    name = Path(sources.bag_path).name if sources.bag_path is not None else None
    page_title = title or (f"Evaluation report: {name}" if name else "Evaluation report")
    pictures: list[tuple[str, Callable[[], bytes]]] = [
        ("map_trajectory.png", lambda: map_trajectory_png(results, occ_map, summary, name=name)),
        ("worst_estimates.png", lambda: worst_estimates_png(results, occ_map, summary, name=name)),
        ("error_cdf.png", lambda: error_cdf_png(results, summary, name=name)),
        ("error_over_time.png", lambda: error_over_time_png(results, summary, name=name)),
        ("error_heatmap.png", lambda: error_heatmap_png(results, occ_map, summary, name=name)),
    ]
    files = [SUMMARY_JSON, ERRORS_CSV, TRAJ_EST, TRAJ_GT, *(f for f, _ in pictures), INDEX_HTML]

    # JSON first: an option that cannot be written fails before anything is drawn
    doc = summary_dict(summary, inputs=inputs, options=options, files=files)
    summary_text = json.dumps(doc, indent=2, allow_nan=False) + "\n"

    def note(f: str) -> None:
        if progress is not None:
            progress(f)

    with atomic_directory(out_dir, force=force) as tmp:
        note(ERRORS_CSV)
        (tmp / ERRORS_CSV).write_text(errors_csv_text(results), encoding="utf-8")
        est_tum, gt_tum = _tum_trajectories(results)
        note(TRAJ_EST)
        (tmp / TRAJ_EST).write_text(est_tum, encoding="utf-8")
        note(TRAJ_GT)
        (tmp / TRAJ_GT).write_text(gt_tum, encoding="utf-8")
        for f, draw in pictures:
            note(f)
            (tmp / f).write_bytes(draw())
        note(INDEX_HTML)
        html_text = index_html(
            summary, pictures=[f for f, _ in pictures], inputs=inputs, options=options, title=page_title
        )
        (tmp / INDEX_HTML).write_text(html_text, encoding="utf-8")
        note(SUMMARY_JSON)
        (tmp / SUMMARY_JSON).write_text(summary_text, encoding="utf-8")
    return Report(out_dir=out_dir, files=tuple(files), summary=summary)
