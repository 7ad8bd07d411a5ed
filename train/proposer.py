"""The full-pose proposal network: a scan in the robot's own frame -> K pose hypotheses.

The paper's network regresses one position and needs the heading from elsewhere; where two
places look alike, regression lands between them. This model instead **classifies** the scan
into places and headings and regresses an offset inside the chosen class, so it returns
several hypotheses, each a pose, that the shared stages refine, score and decide
(:class:`mapkit.localize.pipeline.MapLocalizer`, proposal stage :class:`NetProposer`):

* the classes (:class:`PlaceGrid`): square cells of ``cell_m`` over the map's free space
  (only cells holding free space are classes) times ``headings`` bins of the base's yaw,
  bin ``h`` centred on ``h * 2 pi / headings``; ``C * H`` classes in all;
* the network (:class:`ProposalNet`): the paper's 1D ResNet body (cyclic padding over the
  heading-aligned ring, :mod:`mapkit.train.preprocess` without a yaw) -> a hidden layer of
  ``hidden`` units -> logits over the classes, and a per-class linear offset head (a table
  of ``(C * H, 3, hidden)`` weights: only the rows of the classes asked for are computed)
  that gives ``(dx, dy)`` in cells and ``dyaw`` in bins, each in about ``[-0.5, 0.5]``;
* training (:func:`train_proposer`): cross-entropy on the class of the true pose plus a
  smooth-L1 loss on its offsets, on the dataset's scans or fresh poses every epoch, with the
  same sensor effects, schedule, precision and time budget as :mod:`mapkit.train.loop`.

Why classification with offsets (docs/training.md has the measurements): it gives several
distinct answers where places look alike, works for any field of view (a 180 degree scan has
no cyclic-shift symmetry to search over), and its cost is one forward pass whatever the map's
size; the shared refinement corrects the remaining centimetres.

Checkpoints are mapkit checkpoints (:mod:`mapkit.train.checkpoint`) with ``kind ==
"proposer"`` and ``heading == "estimated"``, the place grid stored beside the weights.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from numpy.typing import ArrayLike, NDArray
from torch import nn

from mapkit.errors import DatasetError, UsageError
from mapkit.geometry import wrap_angle
from mapkit.occupancy.occmap import OccupancyMap
from mapkit.train.checkpoint import FORMAT, FORMAT_VERSION, CheckpointError, load_checkpoint
from mapkit.train.model import ModelConfig, PoseNet
from mapkit.train.preprocess import InputSpec, preprocess_ranges

__all__ = [
    "KIND",
    "PlaceGrid",
    "ProposalNet",
    "ProposerConfig",
    "load_proposer",
    "proposal_recall",
    "save_proposer",
    "train_proposer",
]

#: ``checkpoint["kind"]`` of a proposal network.
KIND = "proposer"
TWO_PI = 2.0 * math.pi


# ----------------------------------------------------------------------------- the classes


@dataclass(frozen=True)
class PlaceGrid:
    """The proposal classes: coarse cells over a map's free space x heading bins.

    Attributes:
        x0_m, y0_m: map-frame corner of coarse cell ``(0, 0)``.
        cell_m: side of a coarse cell.
        nx, ny: coarse grid size.
        cells: flat indices ``iy * nx + ix`` of the cells that are classes (they hold free
            space), ascending; class ``c * headings + h`` is cell ``cells[c]``, bin ``h``.
        headings: heading bins; bin ``h`` is centred on yaw ``h * 2 pi / headings``.
    """

    x0_m: float
    y0_m: float
    cell_m: float
    nx: int
    ny: int
    cells: tuple[int, ...]
    headings: int

    @classmethod
    def for_map(cls, m: OccupancyMap, cell_m: float, headings: int) -> PlaceGrid:
        """Cells of ``cell_m`` over the bounding box of ``m``'s free space (world frame)."""
        if not cell_m > 0 or headings < 1:
            raise UsageError(f"place grid: cell_m must be > 0 and headings >= 1, got {cell_m}, {headings}")
        rows, cols = np.nonzero(m.free_mask)
        if rows.size == 0:
            raise UsageError("place grid: the map has no free space")
        xy = m.cell_centers_world(rows, cols)
        lo = xy.min(axis=0) - 0.5 * m.resolution_m
        hi = xy.max(axis=0) + 0.5 * m.resolution_m
        nx = max(1, math.ceil((hi[0] - lo[0]) / cell_m))
        ny = max(1, math.ceil((hi[1] - lo[1]) / cell_m))
        ix = np.clip(((xy[:, 0] - lo[0]) // cell_m).astype(np.int64), 0, nx - 1)
        iy = np.clip(((xy[:, 1] - lo[1]) // cell_m).astype(np.int64), 0, ny - 1)
        cells = np.unique(iy * nx + ix)
        return cls(
            float(lo[0]),
            float(lo[1]),
            float(cell_m),
            int(nx),
            int(ny),
            tuple(int(c) for c in cells),
            headings,
        )

    @property
    def n_cells(self) -> int:
        return len(self.cells)

    @property
    def n_classes(self) -> int:
        return self.n_cells * self.headings

    @property
    def bin_rad(self) -> float:
        return TWO_PI / self.headings

    def _lut(self) -> NDArray[np.int64]:
        lut = np.full(self.nx * self.ny, -1, dtype=np.int64)
        lut[np.asarray(self.cells, dtype=np.int64)] = np.arange(self.n_cells)
        return lut

    def cell_centres_m(self) -> NDArray[np.float64]:
        """``(C, 2)`` map-frame centres of the class cells."""
        flat = np.asarray(self.cells, dtype=np.int64)
        iy, ix = np.divmod(flat, self.nx)
        return np.stack([self.x0_m + (ix + 0.5) * self.cell_m, self.y0_m + (iy + 0.5) * self.cell_m], axis=1)

    def encode(self, poses: ArrayLike) -> tuple[NDArray[np.int64], NDArray[np.float32]]:
        """Base poses ``(N, 3)`` -> ``(class (N,) int64, offsets (N, 3) float32)``.

        The class is ``-1`` for a pose outside every class cell. Offsets: ``(x, y)`` from the
        cell centre in cells, yaw from the bin centre in bins (each in ``[-0.5, 0.5]``).
        """
        p = np.asarray(poses, dtype=np.float64).reshape(-1, 3)
        fx = (p[:, 0] - self.x0_m) / self.cell_m
        fy = (p[:, 1] - self.y0_m) / self.cell_m
        ix, iy = np.floor(fx).astype(np.int64), np.floor(fy).astype(np.int64)
        inside = (ix >= 0) & (ix < self.nx) & (iy >= 0) & (iy < self.ny)
        c = np.full(p.shape[0], -1, dtype=np.int64)
        c[inside] = self._lut()[iy[inside] * self.nx + ix[inside]]
        fb = np.mod(p[:, 2], TWO_PI) / self.bin_rad
        h = np.mod(np.floor(fb + 0.5).astype(np.int64), self.headings)
        dyaw = wrap_angle(p[:, 2] - h * self.bin_rad) / self.bin_rad
        cls = np.where(c >= 0, c * self.headings + h, -1)
        off = np.stack([fx - ix - 0.5, fy - iy - 0.5, dyaw], axis=1).astype(np.float32)
        return cls, off

    def decode(self, classes: ArrayLike, offsets: ArrayLike) -> NDArray[np.float64]:
        """``classes (...)`` and ``offsets (..., 3)`` -> base poses ``(..., 3)``."""
        k = np.asarray(classes, dtype=np.int64)
        off = np.asarray(offsets, dtype=np.float64)
        c, h = np.divmod(k, self.headings)
        centre = self.cell_centres_m()[c]
        x = centre[..., 0] + off[..., 0] * self.cell_m
        y = centre[..., 1] + off[..., 1] * self.cell_m
        yaw = wrap_angle((h + off[..., 2]) * self.bin_rad)
        return np.stack([x, y, yaw], axis=-1)

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["cells"] = list(self.cells)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> PlaceGrid:
        return cls(
            float(d["x0_m"]), float(d["y0_m"]), float(d["cell_m"]), int(d["nx"]), int(d["ny"]),
            tuple(int(c) for c in d["cells"]), int(d["headings"]),
        )  # fmt: skip


# ----------------------------------------------------------------------------- the network


class ProposalNet(nn.Module):
    """``(N, C, R)`` ring -> place logits ``(N, n_cells)`` and features ``(N, hidden)``.

    The probability of a class (place ``c``, heading bin ``h``) factorizes as
    ``p(c) * p(h | c)``: a linear layer gives the place logits from the features (every scan
    at a place teaches its place, whatever its heading), and a per-place table of linear
    heading classifiers (:meth:`heading_logits`) gives ``p(h | c)`` for the places asked for.
    A per-class linear offset head (:meth:`offsets`) gives ``(dx, dy)`` in cells and ``dyaw``
    in bins. Both tables are sparse embeddings: a step touches only the rows of its samples'
    classes. :meth:`propose` decodes the ``k`` best classes to poses in the graph (the ONNX
    export calls it).
    """

    def __init__(self, config: ModelConfig, grid: PlaceGrid, hidden: int = 256) -> None:
        super().__init__()
        self.config = config
        self.grid = grid
        self.hidden = hidden
        self.body = PoseNet(dataclasses.replace(config, outputs=hidden, dense=()))
        h = grid.headings
        self.place = nn.Linear(hidden, grid.n_cells)
        self.heading_table = nn.Embedding(grid.n_cells, h * (hidden + 1), sparse=True)
        self.offset_table = nn.Embedding(grid.n_classes, 3 * (hidden + 1), sparse=True)
        nn.init.zeros_(self.heading_table.weight)
        nn.init.zeros_(self.offset_table.weight)
        centres = torch.as_tensor(grid.cell_centres_m(), dtype=torch.float64)
        self.register_buffer("centres_m", centres, persistent=False)

    def sparse_parameters(self) -> list[torch.Tensor]:
        return [self.heading_table.weight, self.offset_table.weight]

    def dense_parameters(self) -> list[torch.Tensor]:
        sparse = {id(p) for p in self.sparse_parameters()}
        return [p for p in self.parameters() if id(p) not in sparse]

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        feat = F.relu(self.body(x))  # (N, hidden), fp32 (PoseNet's head runs in fp32)
        with torch.autocast(device_type=feat.device.type, enabled=False):
            logits = self.place(feat.float())
        return logits, feat.float()

    def _linear_rows(
        self, table: nn.Embedding, rows: torch.Tensor, out: int, feat: torch.Tensor
    ) -> torch.Tensor:
        """Per-row linear maps: ``rows (N, K)`` of ``table`` as ``(out, hidden + 1)`` -> ``(N, K, out)``."""
        w = table(rows).view(*rows.shape, out, self.hidden + 1)
        out_rows: torch.Tensor = torch.einsum("nh,nkoh->nko", feat, w[..., :-1]) + w[..., -1]
        return out_rows

    def heading_logits(self, feat: torch.Tensor, cells: torch.Tensor) -> torch.Tensor:
        """``feat (N, hidden)``, place indices ``cells (N, K)`` -> heading logits ``(N, K, H)``."""
        return self._linear_rows(self.heading_table, cells, self.grid.headings, feat)

    def offsets(self, feat: torch.Tensor, classes: torch.Tensor) -> torch.Tensor:
        """``feat (N, hidden)``, ``classes (N, K)`` -> offsets ``(N, K, 3)`` (cells, cells, bins)."""
        return self._linear_rows(self.offset_table, classes, 3, feat)

    def propose(self, x: torch.Tensor, k: int) -> tuple[torch.Tensor, torch.Tensor]:
        """``x (N, C, R)`` -> ``(probabilities (N, K), base poses (N, K, 3) float64)``, best first.

        The ``k`` most probable places, each with every heading bin, then the ``k`` most
        probable (place, heading) classes among those.
        """
        g = self.grid
        logits, feat = self.forward(x)
        log_pc = torch.log_softmax(logits, dim=1)
        kp = min(k, g.n_cells)
        lp, cells = torch.topk(log_pc, kp, dim=1)  # (N, kp)
        log_ph = torch.log_softmax(self.heading_logits(feat, cells), dim=2)  # (N, kp, H)
        joint = (lp.unsqueeze(2) + log_ph).reshape(x.shape[0], kp * g.headings)
        kk = min(k, kp * g.headings)
        lj, flat = torch.topk(joint, kk, dim=1)
        cell = torch.gather(cells, 1, torch.div(flat, g.headings, rounding_mode="floor"))
        h = flat - torch.div(flat, g.headings, rounding_mode="floor") * g.headings
        cls = cell * g.headings + h
        off = self.offsets(feat, cls).to(torch.float64).clamp(-1.0, 1.0)
        centres: torch.Tensor = self.centres_m  # type: ignore[assignment]
        centre = centres[cell]  # (N, K, 2)
        xy = centre + off[..., :2] * g.cell_m
        yaw = (h.to(torch.float64) + off[..., 2]) * g.bin_rad
        yaw = yaw - TWO_PI * torch.floor((yaw + math.pi) / TWO_PI)  # to [-pi, pi)
        return torch.exp(lj), torch.cat([xy, yaw.unsqueeze(-1)], dim=-1)


# ----------------------------------------------------------------------------- config, files


@dataclass(frozen=True)
class ProposerConfig:
    """The proposal model's own choices (the rest comes from :class:`~mapkit.train.loop.TrainConfig`)."""

    cell_m: float = 1.5  # coarse place cells (1.5 m learned faster than 1.0 m on Intel: docs/training.md)
    headings: int = 12  # heading bins (30 degrees)
    hidden: int = 256  # units between the body and the heads
    offset_weight: float = 1.0  # weight of the offset loss beside the cross-entropy
    label_smoothing: float = 0.05
    recall_k: tuple[int, ...] = (1, 4, 16)  # validation: true pose among the top K proposals

    def validate(self) -> None:
        if not self.cell_m > 0:
            raise UsageError(f"place cell must be > 0 m, got {self.cell_m}")
        if not 1 <= self.headings <= 360:
            raise UsageError(f"heading bins must be 1..360, got {self.headings}")
        if self.hidden < 1:
            raise UsageError(f"hidden units must be >= 1, got {self.hidden}")


def save_proposer(
    path: str | Path,
    *,
    net: ProposalNet,
    optimizer: torch.optim.Optimizer | None,
    input_spec: InputSpec,
    train_config: dict[str, Any],
    dataset_meta: dict[str, Any],
    epoch: int,
    best_val: float,
    history: list[dict[str, Any]],
    extra: dict[str, Any] | None = None,
    real_scans: list[dict[str, Any]] | None = None,
) -> Path:
    """Write a proposer checkpoint atomically (a mapkit checkpoint with ``kind: proposer``).

    ``real_scans`` (``checkpoint["real_scans"]``, empty for a model trained on synthetic scans
    only): the labelled real scans it trained on, one record per dataset
    (:meth:`mapkit.train.real.RealScans.record`)."""
    from mapkit.train.checkpoint import _plain, write_checkpoint_doc

    doc: dict[str, Any] = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "kind": KIND,
        "model_state": {k: v.detach().cpu() for k, v in net.state_dict().items()},
        "optimizer_state": optimizer.state_dict() if optimizer is not None else None,
        "model_config": _plain(dataclasses.asdict(net.config)),
        "hidden": net.hidden,
        "place_grid": net.grid.to_dict(),
        "train_config": _plain(train_config),
        "input_spec": _plain(dataclasses.asdict(input_spec)),
        "heading": "estimated",
        "dataset_meta": _plain(dataset_meta),
        "epoch": int(epoch),
        "best_val_m": float(best_val),
        "history": _plain(history),
        "extra": _plain(extra or {}),
        "real_scans": _plain(real_scans or []),
    }
    return write_checkpoint_doc(path, doc)


def proposer_from_checkpoint(doc: dict[str, Any], source: str) -> tuple[ProposalNet, InputSpec]:
    """The network (eval mode) and input spec of a proposer checkpoint already read."""
    from mapkit.train.checkpoint import model_config_from_dict

    if doc.get("kind") != KIND:
        raise CheckpointError(f"{source}: not a full-pose proposal model (trained with the heading known)")
    try:
        grid = PlaceGrid.from_dict(doc["place_grid"])
        net = ProposalNet(model_config_from_dict(doc["model_config"]), grid, int(doc["hidden"]))
        net.load_state_dict(doc["model_state"])
        spec = InputSpec(**doc["input_spec"])
    except (KeyError, TypeError, ValueError, RuntimeError) as err:
        raise CheckpointError(f"{source}: a broken proposer checkpoint ({err})") from None
    net.eval()
    return net, spec


def load_proposer(
    path: str | Path, map_location: str = "cpu"
) -> tuple[ProposalNet, InputSpec, dict[str, Any]]:
    """``(net in eval mode, InputSpec, checkpoint)`` of a proposer checkpoint file."""
    doc = load_checkpoint(path, map_location=map_location)
    net, spec = proposer_from_checkpoint(doc, str(path))
    return net, spec, doc


# ----------------------------------------------------------------------------- evaluation


def proposal_recall(
    poses: NDArray[np.float64],
    truth: NDArray[np.float64],
    ks: tuple[int, ...],
    *,
    xy_m: float,
    yaw_rad: float,
) -> dict[int, float]:
    """Share of scans whose true pose is within ``xy_m`` and ``yaw_rad`` of one of the first ``k``
    proposals: ``poses (N, K, 3)``, ``truth (N, 3)`` -> ``{k: share}``."""
    d_xy = np.hypot(poses[..., 0] - truth[:, None, 0], poses[..., 1] - truth[:, None, 1])
    d_yaw = np.abs(wrap_angle(poses[..., 2] - truth[:, None, 2]))
    hit = (d_xy <= xy_m) & (d_yaw <= yaw_rad)
    return {k: float(hit[:, :k].any(axis=1).mean()) for k in ks if k <= poses.shape[1]}


@torch.inference_mode()
def _validate(
    net: ProposalNet, spec: InputSpec, ranges: NDArray[np.float32], truth: NDArray[np.float64],
    device: torch.device, ks: tuple[int, ...],
) -> dict[str, float]:  # fmt: skip
    net.eval()
    k = min(max(ks), net.grid.n_classes)
    props = []
    for s in range(0, ranges.shape[0], 512):
        x = torch.from_numpy(preprocess_ranges(ranges[s : s + 512], spec)).to(device)
        props.append(net.propose(x, k)[1].cpu().numpy())
    poses = np.concatenate(props)
    rec = proposal_recall(poses, truth, ks, xy_m=REACH_XY_M, yaw_rad=REACH_YAW_RAD)
    err = np.hypot(poses[:, 0, 0] - truth[:, 0], poses[:, 0, 1] - truth[:, 1])
    dyaw = np.degrees(np.abs(wrap_angle(poses[:, 0, 2] - truth[:, 2])))
    out = {f"val_recall_at_{kk}": v for kk, v in rec.items()}
    out.update(val_top1_median_m=float(np.median(err)), val_top1_yaw_median_deg=float(np.median(dyaw)))
    return out


#: "Within the refinement's reach": the LM refinement converges from 0.3 m / 10 deg on 99.3 %
#: of the Intel scans (docs/localization.md); proposals are counted as hits within these.
REACH_XY_M = 0.3
REACH_YAW_RAD = math.radians(10.0)


# ----------------------------------------------------------------------------- training


def train_proposer(
    dataset_dir: str | Path,
    out_path: str | Path,
    config: Any = None,
    proposer: ProposerConfig | None = None,
    *,
    force: bool = False,
    progress: bool = True,
) -> Any:
    """Train a :class:`ProposalNet` on a ``mapkit synth --heading uniform`` dataset.

    ``config`` is a :class:`~mapkit.train.loop.TrainConfig` (schedule, batch, precision,
    threads, time budget, sensor effects, fresh poses; its ``arch``/``filters``/``blocks``
    shape the body). Writes ``out_path`` (the best epoch by top-1 recall), ``<out>.last.pt``
    and ``<out>.history.json``; returns a :class:`~mapkit.train.loop.TrainResult` whose
    ``best_val_m`` is the best validation top-1 median position error.

    **Real scans** (``config.real``: labelled datasets of ``mapkit label``, checked against
    this dataset's map and scanner before any training, :mod:`mapkit.train.real`): a share
    ``config.real_ratio`` of every batch is drawn from their training split, with dropped
    beams as their only augmentation; an epoch still passes once over the synthetic training
    scans, so it holds ``1 / (1 - real_ratio)`` times as many steps. Each epoch's record adds
    the recall on their validation split (``real_val_recall_at_K``, ``real_val_top1_median_m``,
    ``real_val_scans``). The **best epoch stays chosen on the synthetic validation** (K = 1):
    the real validation scans are the confident ones only (the places the correlative search
    already finds), drawn at random from the same drive as the training ones (neighbours in
    time look alike), and few; the synthetic ones cover the whole map. The checkpoint records
    the real training scans used (``checkpoint["real_scans"]``).
    """
    from tqdm import tqdm

    from mapkit.scans.dataset import open_dataset
    from mapkit.threads import choose_threads
    from mapkit.train.augment import Augmenter, load_dataset_map
    from mapkit.train.loop import (
        UNLIMITED_EPOCHS,
        TrainConfig,
        TrainResult,
        _device,
        autocast,
        check_outputs,
        history_path,
        last_path,
        lr_at,
        use_bf16,
        write_epoch_files,
    )

    cfg: TrainConfig = config if config is not None else TrainConfig()
    cfg.validate()
    pc = proposer or ProposerConfig()
    pc.validate()
    out_path = Path(out_path)
    check_outputs(out_path, resume=False, force=force)
    torch.set_num_threads(choose_threads(cfg.threads))
    device = _device(cfg.device)
    bf16 = use_bf16(cfg.precision, device)
    ds = open_dataset(dataset_dir)
    heading = str(ds.meta.get("options", {}).get("heading_resolved", "uniform"))
    if heading != "uniform":
        raise DatasetError(
            f"{ds.path}: a full-pose model needs scans at every heading (mapkit synth --heading uniform); "
            f"this dataset's heading is {heading}"
        )
    spec = InputSpec.from_scanner_meta(ds.meta["scanner"], channels=cfg.in_channels)
    m = load_dataset_map(ds)
    grid = PlaceGrid.for_map(m, pc.cell_m, pc.headings)
    torch.manual_seed(cfg.seed)
    net = ProposalNet(cfg.model_config(spec.ring_beams), grid, pc.hidden).to(device)
    opt = torch.optim.AdamW(net.dense_parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    opt_sparse = torch.optim.SparseAdam(net.sparse_parameters(), lr=cfg.lr)

    split = np.asarray(ds.split_array(cfg.split))
    train_rows = np.flatnonzero(split == 0)
    val_rows = np.flatnonzero(split == 1)
    if train_rows.size < 2 or val_rows.size == 0:
        raise DatasetError(f"{ds.path}: the {cfg.split} split needs training and validation samples")
    val_rows = val_rows[:4000]
    if cfg.augment.is_noop():  # a network that never saw a dropped beam fails on real scans
        from mapkit.scans.effects import training_effects

        cfg = dataclasses.replace(cfg, augment=training_effects())
    real = None
    if cfg.real:  # refused before any training: not labelled, another map, another scanner
        from mapkit.train.real import RealScans

        real = RealScans.open(cfg.real, ds, dropout_prob=cfg.augment.dropout_prob)
    aug = Augmenter.for_dataset(ds, cfg.augment, fresh=cfg.fresh_poses, split=cfg.split)

    def stored(
        rows: NDArray[np.int64], rng: np.random.Generator
    ) -> tuple[NDArray[np.float32], NDArray[np.float64]]:
        """Stored scans (no return as +inf) with the sensor effects, and their base poses."""
        rows = np.sort(rows)
        r = np.asarray(ds.ranges_m[rows])
        p = np.asarray(ds.poses[rows], dtype=np.float64)
        return aug.apply(r, p, rng), p

    val_ranges, val_poses = stored(val_rows, np.random.default_rng([cfg.seed, 99]))

    n_real = real.per_batch(cfg.batch_size, cfg.real_ratio) if real is not None else 0
    n_syn = cfg.batch_size - n_real  # synthetic scans per batch
    real_cls, real_off = grid.encode(real.poses if real is not None else np.zeros((0, 3)))
    real_idx = np.zeros(0, dtype=np.int64)  # this epoch's stream of real training scans
    real_ranges = np.zeros((0, ds.beams), dtype=np.float32)  # and those scans, augmented
    steps_per_epoch = max(1, train_rows.size // n_syn)
    total_steps = steps_per_epoch * cfg.epochs
    budget_s = cfg.time_budget_min * 60.0 if cfg.time_budget_min is not None else None
    cfg_dict = {**dataclasses.asdict(cfg), "proposer": dataclasses.asdict(pc)}
    history: list[dict[str, Any]] = []
    best = -1.0
    best_median = math.inf
    t0 = time.perf_counter()
    samples, stopped, epoch = 0, "epochs", 0
    show = progress
    while epoch < cfg.epochs:
        rng = np.random.default_rng([cfg.seed, epoch])
        if cfg.fresh_poses:
            ranges, poses = aug.fresh_epoch(train_rows.size, np.random.default_rng([cfg.seed, epoch, 1]))
        else:
            ranges, poses = stored(train_rows, np.random.default_rng([cfg.seed, epoch, 2]))
        order = rng.permutation(ranges.shape[0])
        cls_all, off_all = grid.encode(poses)
        if real is not None and n_real:  # this epoch's real scans: shuffled passes, fresh dropouts
            real_idx = real.stream(steps_per_epoch * n_real, np.random.default_rng([cfg.seed, epoch, 3]))
            real_ranges = real.augmented(real_idx, np.random.default_rng([cfg.seed, epoch, 4]))
        net.train()
        loss_sum = ce_sum = 0.0
        nb = 0
        step = epoch * steps_per_epoch
        t_epoch = time.perf_counter()
        bar = tqdm(
            range(steps_per_epoch),
            desc=f"epoch {epoch + 1}" + ("" if cfg.epochs == UNLIMITED_EPOCHS else f"/{cfg.epochs}"),
            unit="batch", disable=not show, leave=False,
        )  # fmt: skip
        for b in bar:
            idx = order[b * n_syn : (b + 1) * n_syn]
            idx = idx[cls_all[idx] >= 0]
            batch_r, batch_c, batch_o = ranges[idx], cls_all[idx], off_all[idx]
            j = np.arange(b * n_real, (b + 1) * n_real)
            if real is not None and n_real:
                j = j[real_cls[real_idx[j]] >= 0]
                batch_r = np.concatenate([batch_r, real_ranges[j]])
                batch_c = np.concatenate([batch_c, real_cls[real_idx[j]]])
                batch_o = np.concatenate([batch_o, real_off[real_idx[j]]])
            if batch_c.size < 2:
                continue
            if real is not None and n_real:
                real.mark_used(real_idx[j])
            prog = step / max(total_steps, 1)
            now = time.perf_counter() - t0
            if budget_s is not None:
                prog = max(prog, now / budget_s)
            for o in (opt, opt_sparse):
                for group in o.param_groups:
                    group["lr"] = lr_at(min(prog, 1.0), cfg)
            x = torch.from_numpy(preprocess_ranges(batch_r, spec)).to(device)
            y = torch.from_numpy(batch_c).to(device)
            cell_y = torch.div(y, grid.headings, rounding_mode="floor")
            t_off = torch.from_numpy(batch_o).to(device)
            with autocast(device, bf16):
                logits, feat = net(x)
            ce = F.cross_entropy(logits, cell_y, label_smoothing=pc.label_smoothing)
            ce = ce + F.cross_entropy(
                net.heading_logits(feat, cell_y[:, None])[:, 0], y - cell_y * grid.headings
            )
            off = net.offsets(feat, y[:, None])[:, 0]
            loss = ce + pc.offset_weight * F.smooth_l1_loss(off, t_off, beta=0.1)
            opt.zero_grad(set_to_none=True)
            opt_sparse.zero_grad(set_to_none=True)
            loss.backward()  # type: ignore[no-untyped-call]
            opt.step()
            opt_sparse.step()  # type: ignore[no-untyped-call]
            loss_sum += float(loss.detach())
            ce_sum += float(ce.detach())
            nb += 1
            step += 1
            samples += int(batch_c.size)
            if nb % 20 == 0:
                bar.set_postfix(loss=f"{loss_sum / nb:.3f}")
            if budget_s is not None and now >= budget_s:
                stopped = "time budget"
                break
        bar.close()
        epoch += 1
        record: dict[str, Any] = {
            "epoch": epoch,
            "train_loss": loss_sum / max(nb, 1),
            "train_ce": ce_sum / max(nb, 1),
            "lr": opt.param_groups[0]["lr"],
            **_validate(net, spec, val_ranges, val_poses, device, pc.recall_k),
        }
        if real is not None:
            record["real_train_scans_used"] = int(real.used.sum())
            record["real_val_scans"] = real.n_val
            if real.n_val:
                rv = _validate(net, spec, real.val_ranges_m, real.val_poses, device, pc.recall_k)
                record.update({f"real_{k}": v for k, v in rv.items()})
        record["epoch_s"] = time.perf_counter() - t_epoch
        record["elapsed_s"] = time.perf_counter() - t0
        history.append(record)
        score = record.get(f"val_recall_at_{pc.recall_k[0]}", 0.0)
        is_best = score > best
        if is_best:
            best, best_median = score, record["val_top1_median_m"]
        common: dict[str, Any] = dict(
            net=net, optimizer=opt, input_spec=spec, train_config=cfg_dict, dataset_meta=ds.meta,
            epoch=epoch, best_val=best_median, history=history,
            extra={"train_seconds": time.perf_counter() - t0, "dataset_path": str(ds.path.resolve()),
                   "real_datasets": [str(d.path.resolve()) for d in (real.datasets if real else [])]},
            real_scans=real.record() if real is not None else [],
        )  # fmt: skip
        write_epoch_files(out_path, save_proposer, common, is_best=is_best, train_config=cfg_dict,
                          history=history)  # fmt: skip
        if show:
            rec = "  ".join(f"@{k} {100 * record[f'val_recall_at_{k}']:.1f}%" for k in pc.recall_k
                            if f"val_recall_at_{k}" in record)  # fmt: skip
            real_rec = "  ".join(f"@{k} {100 * record[f'real_val_recall_at_{k}']:.1f}%" for k in pc.recall_k
                                 if f"real_val_recall_at_{k}" in record)  # fmt: skip
            tqdm.write(
                f"epoch {epoch}  loss {record['train_loss']:.3f}  proposals within reach {rec}  "
                f"top-1 median {100 * record['val_top1_median_m']:.1f} cm"
                + (f"  real {real_rec}" if real_rec else "")
                + ("  (best)" if is_best else "")
            )
        if stopped != "epochs":
            break
    seconds = time.perf_counter() - t0
    return TrainResult(
        best_path=out_path,
        last_path=last_path(out_path),
        history_path=history_path(out_path),
        epochs=epoch,
        best_val_m=best_median,
        final=dict(history[-1]) if history else {},
        seconds=seconds,
        samples_per_s=samples / seconds if seconds > 0 else 0.0,
        stopped=stopped,
        history=history,
    )
