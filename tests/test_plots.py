"""Training pictures: learning curves, the worst-predictions map, and the loop writing both.

The worst-arrows picture and :func:`worst_indices` are also the evaluation report's
(``worst_estimates.png``): their NaN rule and the rotated-origin drawing are tested here.
"""

from __future__ import annotations

import dataclasses
import struct
import zlib
from pathlib import Path

import numpy as np
import pytest
import torch

from mapkit.geometry import Pose2D
from mapkit.occupancy.generate import generate_apartment
from mapkit.occupancy.occmap import FREE, OCCUPIED, OccupancyMap
from mapkit.train.loop import TrainConfig, train
from mapkit.train.plots import (
    curves_path,
    curves_png,
    worst_arrows_figure,
    worst_indices,
    worst_path,
    worst_predictions_png,
)

torch.set_num_threads(1)

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _png_size(data: bytes) -> tuple[int, int]:
    """(width, height) of PNG bytes, checking the signature and the IHDR chunk's CRC."""
    assert data[:8] == PNG_MAGIC
    length, kind = struct.unpack(">I4s", data[8:16])
    assert kind == b"IHDR" and length == 13
    body = data[16:29]
    (crc,) = struct.unpack(">I", data[29:33])
    assert zlib.crc32(b"IHDR" + body) == crc
    assert data.endswith(b"IEND\xaeB`\x82")
    w, h = struct.unpack(">II", body[:8])
    return int(w), int(h)


def _history(n: int) -> list[dict[str, float]]:
    return [
        {
            "epoch": e,
            "train_loss": 0.1 * np.exp(-e / 3),
            "val_loss": 0.12 * np.exp(-e / 3),
            "val_mean_m": 0.4 * np.exp(-e / 4) + 0.02,
            "val_p90_m": 0.9 * np.exp(-e / 4) + 0.05,
        }
        for e in range(1, n + 1)
    ]


def _map() -> OccupancyMap:
    return generate_apartment(2, size_m=(8.0, 6.0), seed=0)


def _samples(m: OccupancyMap, n: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(0)
    free = np.argwhere(m.free_mask)
    cells = free[rng.choice(len(free), n)]
    gt = m.cell_centers_world(cells[:, 0], cells[:, 1])
    return gt, gt + rng.normal(0.0, 0.05, gt.shape)


@pytest.mark.parametrize("epochs", [1, 12])
def test_curves_png_is_a_png(epochs: int) -> None:
    data = curves_png(_history(epochs))
    w, h = _png_size(data)
    assert 600 <= w <= 3000 and 300 <= h <= 2000 and len(data) > 10_000


def test_curves_png_tolerates_gaps_and_rejects_empty() -> None:
    hist = _history(3)
    hist[1]["val_loss"] = float("nan")
    del hist[2]["val_p90_m"]
    _png_size(curves_png(hist))
    with pytest.raises(ValueError, match="empty"):
        curves_png([])


@pytest.mark.parametrize("yaw", [0.0, 0.4])
def test_worst_predictions_png_is_a_png(yaw: float) -> None:
    m = dataclasses.replace(_map(), origin=Pose2D(1.0, -2.0, yaw))
    gt, pred = _samples(m, 200)
    data = worst_predictions_png(m, gt, pred)
    w, h = _png_size(data)
    assert 500 <= w <= 3000 and 300 <= h <= 3000 and len(data) > 10_000


def test_worst_predictions_png_edge_cases() -> None:
    m = _map()
    gt, _ = _samples(m, 3)
    _png_size(worst_predictions_png(m, gt, gt))  # all errors zero
    _png_size(worst_predictions_png(m, np.zeros((0, 2)), np.zeros((0, 2))))
    with pytest.raises(ValueError, match="shape"):
        worst_predictions_png(m, gt, gt[:2])


def test_worst_indices_picks_exactly_the_top_fraction() -> None:
    rng = np.random.default_rng(1)
    err = rng.permutation(100).astype(np.float64)  # distinct values 0..99
    idx = worst_indices(err, 0.1)
    assert idx.size == 10
    assert sorted(err[idx].tolist()) == list(range(90, 100))
    assert np.all(np.diff(err[idx]) < 0)  # largest first
    # floating-point products do not add a sample: 0.1 * 30 is 3.0000000000000004
    assert worst_indices(np.arange(30.0), 0.1).tolist() == [29, 28, 27]
    assert worst_indices(np.arange(95.0), 0.1).size == 10  # ceil(9.5)
    assert worst_indices([0.5, 0.1], 0.1).tolist() == [0]  # at least one
    assert worst_indices([1.0, 2.0, 3.0], 1.0).tolist() == [2, 1, 0]
    assert worst_indices([], 0.1).size == 0
    assert worst_indices([1.0, 1.0, 1.0, 1.0], 0.5).tolist() == [0, 1]  # ties: lower index
    for bad in (0.0, -0.1, 1.5):
        with pytest.raises(ValueError, match="fraction"):
            worst_indices(err, bad)


def test_worst_indices_never_ranks_a_missing_error() -> None:
    """NaN = not localized (or no prediction): no error to rank, never among the worst, not counted."""
    nan = float("nan")
    assert worst_indices([1.0, nan, 2.0], 0.3).tolist() == [2]
    e = np.array([0.1, nan, 5.0, 0.3, 2.0, 0.2, 0.0, 0.4, 0.5, 0.6, 0.7, 0.8])
    assert worst_indices(e, 0.1).tolist() == [2, 4]  # 11 finite -> ceil(1.1) = 2, not ceil(1.2) of 12
    assert worst_indices([nan, 3.0, float("inf"), nan], 1.0).tolist() == [1]
    assert worst_indices([nan, nan]).size == 0


def _marked_map(yaw_rad: float) -> tuple[OccupancyMap, np.ndarray, np.ndarray, np.ndarray]:
    """A free 4 x 3 m map (0.1 m cells) with two 3 x 3-cell blocks; the blocks' centres; a free point."""
    grid = np.full((30, 40), FREE, np.int8)
    grid[5:8, 31:34] = OCCUPIED  # top right and bottom left: there a yaw moves the cells most
    grid[20:23, 6:9] = OCCUPIED
    m = OccupancyMap(grid=grid, resolution_m=0.1, origin=Pose2D(1.0, -2.0, yaw_rad))
    return m, m.cell_centers_world(6, 32), m.cell_centers_world(21, 7), m.cell_centers_world(14, 18)


@pytest.mark.parametrize("yaw", [0.0, 0.3])
def test_worst_arrows_land_on_their_cells_on_a_rotated_map(yaw: float) -> None:
    """An arrow from block A to block B: its ends, drawn in the map frame, lie on the blocks' pixels."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.collections import PathCollection
    from matplotlib.quiver import Quiver

    m, a, b, free = _marked_map(yaw)
    fig = worst_arrows_figure(m, [free, a, [np.nan, np.nan]], [free + 0.01, b, free], fraction=0.5)
    ax = fig.axes[0]
    (q,) = (c for c in ax.collections if isinstance(c, Quiver))
    np.testing.assert_allclose(q.XY, [a])  # the worst one only, from its ground truth ...
    np.testing.assert_allclose(np.column_stack([q.U, q.V]), [b - a])  # ... to its estimate
    (dots,) = (c for c in ax.collections if isinstance(c, PathCollection))
    np.testing.assert_allclose(dots.get_offsets(), [a])
    assert "1 without an error (not drawn)" in ax.get_title()

    for artist in (*ax.collections, *ax.lines):
        artist.set_visible(False)  # look at the map under the overlay
    canvas = FigureCanvasAgg(fig)
    canvas.draw()
    rgba = np.asarray(canvas.buffer_rgba())

    def shade(p: np.ndarray) -> float:
        x, y = ax.transData.transform(p)
        return float(rgba[int(rgba.shape[0] - y), int(x), :3].mean())

    assert shade(a) < 60 and shade(b) < 60, "the arrow's ends are not on the blocks of the map"
    assert shade(free) > 200


def test_train_writes_both_pictures(tmp_path: Path) -> None:
    from mapkit.occupancy.occmap import load_map, save_map
    from mapkit.scans.scanner import scanner_preset
    from mapkit.scans.synth import SynthOptions, synthesize

    m = load_map(save_map(generate_apartment(2, size_m=(8.0, 6.0), seed=0), tmp_path / "apt.yaml")[0])
    ds = synthesize(m, scanner_preset("paper"), tmp_path / "ds", SynthOptions(n=300, seed=0), threads=1)
    cfg = TrainConfig(epochs=1, batch_size=64, blocks_per_stage=1, threads=1, device="cpu")
    out = tmp_path / "model.pt"
    train(ds.path, out, cfg, progress=False)
    assert curves_path(out) == tmp_path / "model.curves.png"
    assert worst_path(out) == tmp_path / "model.worst.png"
    for p in (curves_path(out), worst_path(out)):
        _png_size(p.read_bytes())
    assert not list(tmp_path.glob(".*.tmp"))  # atomic writes leave no temporary files
