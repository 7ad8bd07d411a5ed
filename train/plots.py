"""Training pictures: learning curves (the paper's Figures 3 and 6) and the worst predictions
on the map (the paper's Figure 4).

matplotlib is imported lazily inside the functions, with the Agg canvas (no display, no
global backend switch), so ``import mapkit.train.loop`` stays light.

Files written beside a checkpoint ``model.pt`` by :func:`write_training_plots`:

* ``model.curves.png``: MSE loss (train and validation) and the validation mean and p90
  error in centimetres per epoch;
* ``model.worst.png``: the worst 10 % validation samples as arrows from ground truth to
  prediction on the map, coloured by error.
"""

from __future__ import annotations

import io
import math
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from numpy.typing import ArrayLike, NDArray

from mapkit.fileio import atomic_write_bytes
from mapkit.occupancy.occmap import OccupancyMap

if TYPE_CHECKING:
    from matplotlib.figure import Figure

    from mapkit.train.data import PoseBatches

__all__ = [
    "PAPER_MEAN_CM",
    "curves_path",
    "curves_png",
    "predict_m",
    "worst_indices",
    "worst_path",
    "worst_predictions_png",
    "write_training_plots",
]

PAPER_MEAN_CM = 2.8  # the paper's mean validation error (apartment, 500 epochs)


def curves_path(out_path: str | Path) -> Path:
    return Path(out_path).with_suffix(".curves.png")


def worst_path(out_path: str | Path) -> Path:
    return Path(out_path).with_suffix(".worst.png")


def _png(fig: Figure, dpi: int = 110) -> bytes:
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    FigureCanvasAgg(fig)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)
    return buf.getvalue()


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
    return _png(fig)


def worst_indices(err: ArrayLike, fraction: float = 0.1) -> NDArray[np.int64]:
    """Indices of the ``ceil(fraction * N)`` largest errors, largest first (ties: lower index).

    ``fraction`` is in ``(0, 1]``; an empty ``err`` gives an empty result.
    """
    if not 0 < fraction <= 1:
        raise ValueError(f"fraction must be in (0, 1], got {fraction}")
    e = np.asarray(err, dtype=np.float64).reshape(-1)
    if e.size == 0:
        return np.zeros(0, dtype=np.int64)
    # round first: 0.1 * 30 is 3.0000000000000004 in floating point, which is 3 samples
    k = min(e.size, max(1, math.ceil(round(fraction * e.size, 9))))
    key = np.where(np.isnan(e), np.inf, e)  # a NaN error is as bad as it gets
    return np.argsort(-key, kind="stable")[:k].astype(np.int64)


def worst_predictions_png(
    m: OccupancyMap,
    gt_xy: ArrayLike,
    pred_xy: ArrayLike,
    *,
    fraction: float = 0.1,
    title: str | None = None,
) -> bytes:
    """PNG bytes: the worst ``fraction`` of predictions as arrows from ground truth to prediction.

    The map is drawn in metres (map frame) when its origin yaw is 0; otherwise in image
    pixels, with the points converted by :meth:`OccupancyMap.world_to_grid`.
    """
    from matplotlib.figure import Figure

    from mapkit.occupancy.render import map_image

    gt = np.asarray(gt_xy, dtype=np.float64).reshape(-1, 2)
    pred = np.asarray(pred_xy, dtype=np.float64).reshape(-1, 2)
    if gt.shape != pred.shape:
        raise ValueError(f"gt_xy {gt.shape} and pred_xy {pred.shape} differ in shape")
    err_cm = np.linalg.norm(pred - gt, axis=1) * 100.0
    worst = worst_indices(err_cm, fraction)[::-1]  # smallest first: the worst are drawn on top

    rgb = map_image(m)[..., ::-1]
    h, w = m.height_px, m.width_px
    aspect = h / max(w, 1)
    fig = Figure(figsize=(9.0, min(max(7.6 * aspect, 3.5), 14.0) + 0.9), layout="constrained")
    ax = fig.subplots()
    if m.origin.yaw_rad == 0.0:
        (x0, y_top), (x1, y_bot) = m.grid_to_world([[0.0, 0.0], [float(w), float(h)]])
        ax.imshow(rgb, extent=(x0, x1, y_bot, y_top), interpolation="nearest")
        a, b = gt[worst], pred[worst]
        ax.set_xlabel("x (m, map frame)")
        ax.set_ylabel("y (m, map frame)")
    else:
        ax.imshow(rgb, extent=(0.0, float(w), float(h), 0.0), interpolation="nearest")
        a, b = m.world_to_grid(gt[worst]), m.world_to_grid(pred[worst])
        ax.set_xlabel(f"u (image pixels; map origin yaw {math.degrees(m.origin.yaw_rad):.1f}\u00b0)")
        ax.set_ylabel("v (image pixels)")

    if worst.size:
        e = err_cm[worst]
        d = b - a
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
            width=0.003,
            headwidth=4,
            headlength=5,
            clim=(float(e.min()), float(e.max()) if e.max() > e.min() else float(e.min()) + 1e-6),
        )
        ax.scatter(a[:, 0], a[:, 1], s=4, c="tab:green", linewidths=0, label="ground truth")
        ax.legend(loc="upper right", fontsize=8, markerscale=3)
        fig.colorbar(q, ax=ax, label="error (cm)", shrink=0.9)

    if err_cm.size:
        p90, p99 = np.percentile(err_cm, [90, 99])
        stats = f"all {err_cm.size}: mean {err_cm.mean():.1f} cm, p90 {p90:.1f} cm, p99 {p99:.1f} cm"
    else:
        stats = "no samples"
    head = (
        title or f"Worst {fraction * 100:g} % of validation predictions ({worst.size} arrows, gt \u2192 pred)"
    )
    ax.set_title(f"{head}\n{stats}", fontsize=10)
    return _png(fig)


@torch.no_grad()
def predict_m(
    net: torch.nn.Module, data: PoseBatches, device: torch.device, batch_size: int = 1024
) -> NDArray[np.float64]:
    """``(N, 2)`` predicted (x, y) in metres for the split's samples, in ``data.indices`` order."""
    net.eval()
    out = []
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
