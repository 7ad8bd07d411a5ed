"""Training pictures, and the map figure that the training and evaluation pictures share.

Training pictures: learning curves (the paper's Figures 3 and 6) and the worst predictions
on the map (the paper's Figure 4). Files written beside a checkpoint ``model.pt`` by
:func:`write_training_plots`:

* ``model.curves.png``: MSE loss (train and validation) and the validation mean and p90
  error in centimetres per epoch;
* ``model.worst.png``: the worst 10 % validation samples as arrows from ground truth to
  prediction on the map, coloured by error.

The map figure (:func:`map_rgb`, :func:`map_figure`) and the worst-arrows picture
(:func:`worst_arrows_figure`, with :func:`worst_indices`) are the one copy that the
evaluation report's pictures (:mod:`mapkit.evaluate.figures`) draw with too: evaluation
builds on training, and the core never imports matplotlib. The map is always drawn in
metres in the map frame, its image carried there by the YAML origin (a rotation when the
origin has a yaw), so points in the map frame land on the cells they lie in.

matplotlib is imported lazily inside the functions, with the Agg canvas (no display, no
global backend switch), and torch only inside :func:`predict_m`, so ``import
mapkit.train.plots`` (and ``mapkit.evaluate.report``, which draws with it) stays light.
"""

from __future__ import annotations

import io
import math
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from mapkit.fileio import atomic_write_bytes
from mapkit.occupancy.occmap import OccupancyMap

if TYPE_CHECKING:
    import torch
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

    from mapkit.train.data import PoseBatches

__all__ = [
    "MAP_DPI",
    "PAPER_MEAN_CM",
    "WORST_FRACTION",
    "curves_path",
    "curves_png",
    "legend_below",
    "map_figure",
    "map_rgb",
    "png_bytes",
    "predict_m",
    "worst_arrows_figure",
    "worst_indices",
    "worst_path",
    "worst_predictions_png",
    "write_training_plots",
]

PAPER_MEAN_CM = 2.8  # the paper's mean validation error (apartment, 500 epochs)
#: Share of the samples (scans) the worst-arrows pictures draw.
WORST_FRACTION = 0.1
#: Resolution of the map pictures (the map is drawn for this many dots per inch).
MAP_DPI = 120
_CURVES_DPI = 110
#: Error unit of a worst-arrows picture -> (metres to the unit, decimals in the title).
_UNITS: dict[str, tuple[float, int]] = {"m": (1.0, 3), "cm": (100.0, 1)}


def curves_path(out_path: str | Path) -> Path:
    return Path(out_path).with_suffix(".curves.png")


def worst_path(out_path: str | Path) -> Path:
    return Path(out_path).with_suffix(".worst.png")


def png_bytes(fig: Figure, *, dpi: int = MAP_DPI, tight: bool = True) -> bytes:
    """PNG bytes of ``fig`` drawn on the Agg canvas; ``tight`` crops it to what is drawn."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    FigureCanvasAgg(fig)
    buf = io.BytesIO()
    if tight:
        fig.savefig(buf, format="png", dpi=dpi, bbox_inches="tight", pad_inches=0.15)
    else:
        fig.savefig(buf, format="png", dpi=dpi)
    return buf.getvalue()


# =========================================================================== learning curves


def _column(history: list[dict[str, Any]], key: str, scale: float = 1.0) -> NDArray[np.float64]:
    """One value per record (NaN where missing or not positive, so log axes leave a gap)."""
    out = np.array([float(r.get(key, math.nan)) * scale for r in history], dtype=np.float64)
    out[~(out > 0)] = np.nan
    return out


def curves_png(history: list[dict[str, Any]]) -> bytes:
    """PNG bytes: MSE loss per epoch (log axis) and validation mean/p90 error in cm."""
    if not history:
        raise ValueError("no epochs to plot: the training history is empty")
    from matplotlib.figure import Figure

    epochs = np.array([int(r.get("epoch", i + 1)) for i, r in enumerate(history)])
    marker = "o" if len(history) <= 30 else None
    fig = Figure(figsize=(11, 4.2), layout="constrained")
    ax_loss, ax_err = fig.subplots(1, 2)

    ax_loss.plot(epochs, _column(history, "train_loss"), marker=marker, ms=3, label="train")
    ax_loss.plot(epochs, _column(history, "val_loss"), marker=marker, ms=3, label="validation")
    ax_loss.set_yscale("log")
    ax_loss.set_xlabel("epoch")
    ax_loss.set_ylabel("MSE loss (normalized targets)")
    ax_loss.set_title("Loss")
    ax_loss.grid(True, which="both", alpha=0.3)
    ax_loss.legend()

    mean_cm = _column(history, "val_mean_m", 100.0)
    ax_err.plot(epochs, mean_cm, marker=marker, ms=3, color="C1", label="validation mean")
    ax_err.plot(
        epochs, _column(history, "val_p90_m", 100.0), marker=marker, ms=3, color="C3", label="validation p90"
    )
    ax_err.axhline(PAPER_MEAN_CM, color="k", ls="--", lw=1, label=f"paper mean ({PAPER_MEAN_CM} cm)")
    ax_err.set_yscale("log")
    ax_err.set_xlabel("epoch")
    ax_err.set_ylabel("Euclidean position error (cm)")
    ax_err.set_title("Validation error")
    ax_err.grid(True, which="both", alpha=0.3)
    ax_err.legend()

    best = int(np.nanargmin(mean_cm)) if np.isfinite(mean_cm).any() else None
    best_txt = f", best mean {mean_cm[best]:.1f} cm at epoch {epochs[best]}" if best is not None else ""
    fig.suptitle(f"Training curves: {len(history)} epochs{best_txt}")
    return png_bytes(fig, dpi=_CURVES_DPI, tight=False)


# =========================================================================== the map in metres


def map_rgb(m: OccupancyMap, *, muted: bool = False, px_per_screen_px: float = 1.0) -> NDArray[np.uint8]:
    """``(H, W, 3)`` RGB map picture in image order (row 0 at the top); ``muted`` fades it so
    overlays stand out.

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


def map_figure(
    m: OccupancyMap, focus_xy: ArrayLike, *, muted: bool = False, width_in: float = 9.5
) -> tuple[Figure, Axes]:
    """A figure with the map drawn in metres (map frame, origin from the YAML), equal aspect.

    The view holds the known part of the map and the ``(K, 2)`` ``focus_xy`` points (map
    frame, m; rows with a NaN are left out). Draw on the axes in map-frame metres.
    """
    from matplotlib.figure import Figure
    from matplotlib.transforms import Affine2D

    x0, x1, y0, y1 = _view_box(m, np.asarray(focus_xy, dtype=np.float64))
    aspect = (y1 - y0) / max(x1 - x0, 1e-9)
    plot_w = width_in - 1.6  # room for the colour bar
    plot_h = min(max(plot_w * aspect, 4.0), 12.0)
    fig = Figure(figsize=(width_in, plot_h + 1.3), layout="constrained")
    ax = fig.subplots()
    cells_per_screen_px = max((x1 - x0) / plot_w, (y1 - y0) / plot_h) / m.resolution_m / MAP_DPI
    rgb = map_rgb(m, muted=muted, px_per_screen_px=cells_per_screen_px)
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


def legend_below(fig: Figure, ax: Axes, *, markerscale: float = 1.4) -> None:
    """The legend of ``ax`` below the figure, where it hides nothing (none when nothing is labelled)."""
    handles, labels = ax.get_legend_handles_labels()
    if not labels:
        return
    fig.legend(
        handles,
        labels,
        loc="outside lower center",
        ncols=min(4, len(labels)),
        fontsize=8.5,
        frameon=False,
        markerscale=markerscale,
    )


# =========================================================================== the worst estimates


def worst_indices(errors: ArrayLike, fraction: float = WORST_FRACTION) -> NDArray[np.int64]:
    """Indices of the ``ceil(fraction * K)`` largest finite errors, largest first.

    ``errors`` is ``(N,)``. A non-finite entry (NaN: a scan that was not localized, or a
    prediction that is not a number) has no error to rank: it is never among the worst, and
    ``K`` counts only the finite entries. At least one index comes back when ``K >= 1``,
    none when ``K == 0``. Ties keep the lower index first. ``fraction`` is in ``(0, 1]``.
    """
    if not 0 < fraction <= 1:
        raise ValueError(f"fraction must be in (0, 1], got {fraction}")
    e = np.asarray(errors, dtype=np.float64).reshape(-1)
    idx = np.flatnonzero(np.isfinite(e))
    if idx.size == 0:
        return np.zeros(0, dtype=np.int64)
    # round first: 0.1 * 30 is 3.0000000000000004 in floating point, which is 3 samples
    k = min(idx.size, max(1, math.ceil(round(fraction * idx.size, 9))))
    order = np.argsort(-e[idx], kind="stable")[:k]
    return idx[order].astype(np.int64)


def _default_stats(err: NDArray[np.float64], unit: str, decimals: int) -> str:
    """``all K: mean, p90, p99`` of the finite errors, and how many rows had none."""
    ok = err[np.isfinite(err)]
    if ok.size == 0:
        text = "no errors to show"
    else:
        p90, p99 = np.percentile(ok, [90, 99])
        d = decimals
        text = f"all {ok.size}: mean {ok.mean():.{d}f} {unit}, p90 {p90:.{d}f} {unit}, p99 {p99:.{d}f} {unit}"
    if ok.size < err.size:
        text += f"; {err.size - ok.size} without an error (not drawn)"
    return text


def worst_arrows_figure(
    m: OccupancyMap,
    gt_xy: ArrayLike,
    est_xy: ArrayLike,
    *,
    fraction: float = WORST_FRACTION,
    path_xy: ArrayLike | None = None,
    unit: str = "m",
    what: str = "estimates",
    name: str | None = None,
    stats: str | None = None,
) -> Figure:
    """The worst ``fraction`` of estimates as arrows from ground truth to estimate on the map
    (the paper's Figure 4): the training and the evaluation pictures both draw this one.

    Args:
        m: the map, drawn in metres in the map frame (:func:`map_figure`; a yaw of the
            origin rotates the image, so the points land on their cells).
        gt_xy, est_xy: ``(N, 2)`` ground-truth and estimated ``[x_m, y_m]`` in the map
            frame. A row with a NaN has no error: it is not ranked nor drawn
            (:func:`worst_indices`).
        fraction: share of the rows that have an error to draw, in ``(0, 1]``.
        path_xy: optional ``(K, 2)`` points drawn as a grey line under the arrows (the
            ground-truth path in time order).
        unit: ``"m"`` or ``"cm"``: the unit of the colour bar and of the title's numbers.
        what: what the rows are, for the title (``"estimates"``, ``"validation predictions"``).
        name: shown after the first title line (e.g. the recording's name).
        stats: the second title line; by default the mean, p90 and p99 of the errors and
            how many rows had none.

    Raises:
        ValueError: ``gt_xy`` and ``est_xy`` differ in shape, an unknown ``unit``, or a
            ``fraction`` outside ``(0, 1]``.
    """
    if unit not in _UNITS:
        raise ValueError(f"unit must be one of {sorted(_UNITS)}, got {unit!r}")
    scale, decimals = _UNITS[unit]
    gt = np.asarray(gt_xy, dtype=np.float64).reshape(-1, 2)
    est = np.asarray(est_xy, dtype=np.float64).reshape(-1, 2)
    if gt.shape != est.shape:
        raise ValueError(f"gt_xy {gt.shape} and est_xy {est.shape} differ in shape")
    err = np.hypot(est[:, 0] - gt[:, 0], est[:, 1] - gt[:, 1]) * scale
    worst = worst_indices(err, fraction)[::-1]  # smallest first: the worst are drawn on top
    path = None if path_xy is None else np.asarray(path_xy, dtype=np.float64).reshape(-1, 2)
    fig, ax = map_figure(m, np.concatenate([gt, est[worst], *([] if path is None else [path])]))
    if path is not None:
        ax.plot(
            path[:, 0], path[:, 1], color="#7f7f7f", lw=0.7, alpha=0.6, label="ground truth path", zorder=2
        )
    shown = ""
    if worst.size:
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
        fig.colorbar(q, ax=ax, label=f"position error ({unit})", shrink=0.8, aspect=30)
        shown = f"; shown: {lo:.{decimals}f} {unit} to {hi:.{decimals}f} {unit}"
    legend_below(fig, ax)
    suffix = f" — {name}" if name else ""
    second = stats if stats is not None else _default_stats(err, unit, decimals)
    ax.set_title(
        f"Worst {fraction * 100:g} % of {what} ({worst.size} arrows, ground truth → estimate)"
        f"{suffix}\n{second}{shown}",
        fontsize=10,
    )
    return fig


def worst_predictions_png(
    m: OccupancyMap,
    gt_xy: ArrayLike,
    pred_xy: ArrayLike,
    *,
    fraction: float = WORST_FRACTION,
) -> bytes:
    """PNG bytes: the worst ``fraction`` of ``(N, 2)`` predictions as arrows from the ``(N, 2)``
    ground truth, errors in cm (:func:`worst_arrows_figure`)."""
    fig = worst_arrows_figure(m, gt_xy, pred_xy, fraction=fraction, unit="cm", what="validation predictions")
    return png_bytes(fig)


# =========================================================================== after training


def predict_m(
    net: torch.nn.Module, data: PoseBatches, device: torch.device, batch_size: int = 1024
) -> NDArray[np.float64]:
    """``(N, 2)`` predicted (x, y) in metres for the split's samples, in ``data.indices`` order."""
    import torch

    net.eval()
    out = []
    with torch.no_grad():
        for x, _ in data.batches(batch_size):
            z = net(x.to(device)).float().cpu().numpy()
            out.append(data.norm.denormalize(z))
    return np.concatenate(out) if out else np.zeros((0, 2))


def write_training_plots(
    out_path: str | Path,
    history: list[dict[str, Any]],
    val_data: PoseBatches,
    device: torch.device,
) -> list[Path]:
    """Write ``<out>.curves.png`` and, when the map can be read, ``<out>.worst.png`` (the
    best checkpoint ``out_path`` on the validation split). Returns the files written."""
    from mapkit.errors import MapkitError
    from mapkit.occupancy.occmap import load_map
    from mapkit.train.checkpoint import load_model

    out_path = Path(out_path)
    written: list[Path] = []
    if history:
        atomic_write_bytes(curves_path(out_path), curves_png(history))
        written.append(curves_path(out_path))
    map_yaml = val_data.dataset.meta.get("map", {}).get("path")
    if not out_path.exists() or not map_yaml:
        return written
    try:
        m = load_map(map_yaml)
    except (MapkitError, OSError):
        return written  # the dataset's map moved away: no map to draw on
    net, _, _, _ = load_model(out_path, map_location=device)
    pred = predict_m(net.to(device), val_data, device)
    png = worst_predictions_png(m, val_data.positions_m(), pred)
    atomic_write_bytes(worst_path(out_path), png)
    written.append(worst_path(out_path))
    return written
