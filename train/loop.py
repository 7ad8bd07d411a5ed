"""The training loop: MSE on normalized targets, per-epoch validation in metres, checkpoints.

Files written beside ``out_path`` (all atomically, every epoch):

* ``out_path`` (e.g. ``model.pt``): the checkpoint with the best mean validation error;
* ``out_path.with_suffix(".last.pt")`` (``model.last.pt``): the latest epoch, what
  ``resume=True`` continues from (a killed run loses at most the epoch in progress);
* ``out_path.with_suffix(".history.json")`` (``model.history.json``): one record per epoch.

When training ends, :func:`mapkit.train.plots.write_training_plots` adds ``model.curves.png``
(loss and validation error per epoch) and ``model.worst.png`` (the best checkpoint's worst
10 % validation predictions as arrows on the map).

The learning rate is a pure function of training progress (:func:`lr_at`): a one-cycle
schedule (cosine warm-up then cosine decay) for the ``fast`` preset, constant for
``paper``. Progress is ``step / total_steps``, or with a time budget the larger of that and
``elapsed / budget``. Deterministic for a seed on CPU without a time budget: the weights
come from ``torch.manual_seed(seed)`` and epoch ``e`` is shuffled by
``np.random.default_rng([seed, e])``, so a resumed run sees the same batches.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, cast

import numpy as np
import torch
from numpy.typing import NDArray

from mapkit.errors import OutputExistsError, UsageError
from mapkit.fileio import atomic_write_text
from mapkit.scans.dataset import open_dataset
from mapkit.scans.effects import SensorEffects
from mapkit.train.augment import Augmenter
from mapkit.train.checkpoint import load_checkpoint, model_config_from_dict, save_checkpoint
from mapkit.train.data import PoseBatches, RangeTransform, array_batches, map_extent_xy
from mapkit.train.model import ModelConfig, PoseNet
from mapkit.train.preprocess import InputSpec, TargetNorm

__all__ = [
    "PRESETS",
    "UNLIMITED_EPOCHS",
    "TrainConfig",
    "TrainResult",
    "check_outputs",
    "history_path",
    "last_path",
    "lr_at",
    "resolve_config",
    "train",
]

PRESETS: tuple[str, ...] = ("fast", "paper")
#: ``epochs`` of a preset given a time budget and no epoch count: the budget ends training.
UNLIMITED_EPOCHS = 1_000_000


@dataclass(frozen=True)
class TrainConfig:
    """How to train. ``TrainConfig.preset("paper")`` is the paper's recipe exactly."""

    preset: Literal["fast", "paper"] = "fast"
    epochs: int = 30  # upper bound; a time budget may stop earlier
    time_budget_min: float | None = None  # stop (and finish the schedule) after this many minutes
    batch_size: int = 128  # fast: 128; paper: 50
    optimizer: Literal["adamw", "adam"] = "adamw"  # fast: AdamW; paper: Adam
    lr: float = 3e-3  # peak learning rate (fast) / constant (paper: 1e-3)
    weight_decay: float = 1e-4  # AdamW only
    schedule: Literal["onecycle", "constant"] = "onecycle"
    warmup_frac: float = 0.1  # one-cycle: share of training spent warming up
    arch: Literal["resnet", "shallow"] = "resnet"  # the paper's resnet or its shallow 4-conv model
    in_channels: int = 2  # 2: normalized range + validity; 1: ranges only (the paper's input)
    blocks_per_stage: int = 1  # resnet blocks per stage (paper: 3); fast: 1 (docs/training.md)
    filters: tuple[int, ...] = (8, 16, 32)  # resnet stage widths (paper: 16, 32, 64); fast: half
    precision: Literal["auto", "fp32", "bf16"] = "auto"  # auto: bf16 autocast on CUDA and on CPUs
    # with native bf16 (AVX512-BF16 / AMX), else fp32; paper: fp32
    heading: Literal["auto", "known", "estimate"] = "auto"  # known: the paper's model, the ring placed
    # by map angle from the true yaw; estimate: the full-pose proposal model (mapkit.train.proposer);
    # auto: estimate on a --heading uniform dataset, known on a --heading fixed one
    split: Literal["random", "spatial"] = "random"
    seed: int = 0
    device: Literal["auto", "cpu", "cuda"] = "auto"
    threads: int | None = None  # torch CPU threads (None: mapkit.threads.choose_threads)
    augment: SensorEffects = field(default_factory=SensorEffects)  # sensor effects applied to every
    # training batch on the fly (noise, dropouts, unmapped people...; see mapkit.train.augment)
    fresh_poses: bool = False  # new training poses every epoch, raycast in the dataset's map
    real: tuple[str, ...] = ()  # labelled real datasets (mapkit label) mixed into the full-pose
    # model's batches (mapkit.train.real); empty: synthetic scans only
    real_ratio: float = 0.05  # the share of each batch drawn from the real scans, in [0, 1)

    @classmethod
    def preset_config(cls, name: str, **overrides: Any) -> TrainConfig:
        """The named preset with ``overrides`` applied (``None`` values are ignored)."""
        over = {k: v for k, v in overrides.items() if v is not None}
        if over.get("time_budget_min") is not None and "epochs" not in over:
            over["epochs"] = UNLIMITED_EPOCHS  # the budget decides when training ends
        if name == "fast":
            return cls(**{"preset": "fast", **over})
        if name == "paper":
            base: dict[str, Any] = dict(
                preset="paper",
                epochs=500,
                batch_size=50,
                optimizer="adam",
                lr=1e-3,
                weight_decay=0.0,
                schedule="constant",
                blocks_per_stage=3,
                filters=(16, 32, 64),
                precision="fp32",
                in_channels=1,
            )
            return cls(**{**base, **over})
        raise UsageError(f"unknown preset {name!r}; choose one of: {', '.join(PRESETS)}")

    def validate(self) -> None:
        if self.epochs < 1:
            raise UsageError(f"epochs must be >= 1, got {self.epochs}")
        if self.time_budget_min is not None and not self.time_budget_min > 0:
            raise UsageError(f"the time budget must be > 0 minutes, got {self.time_budget_min}")
        if self.batch_size < 2:
            raise UsageError(f"batch size must be >= 2 (batch norm), got {self.batch_size}")
        if self.split not in ("random", "spatial"):
            raise UsageError(f"split must be random or spatial, got {self.split!r}")
        if self.in_channels not in (1, 2):
            raise UsageError(
                f"in_channels must be 1 (ranges) or 2 (ranges + validity), got {self.in_channels}"
            )
        if self.precision not in ("auto", "fp32", "bf16"):
            raise UsageError(f"precision must be auto, fp32 or bf16, got {self.precision!r}")
        if self.device not in ("auto", "cpu", "cuda"):
            raise UsageError(f"device must be auto, cpu or cuda, got {self.device!r}")
        if self.heading not in ("auto", "known", "estimate"):
            raise UsageError(f"heading must be auto, known or estimate, got {self.heading!r}")
        if not (isinstance(self.real_ratio, (int, float)) and 0.0 <= self.real_ratio < 1.0):
            raise UsageError(f"--real-ratio must be a share in [0, 1), got {self.real_ratio!r}")
        real: object = self.real  # a library caller may pass one path as a plain string
        if not isinstance(real, tuple) or not all(isinstance(p, str) and p for p in real):
            raise UsageError(f"real must be a tuple of dataset paths, got {self.real!r}")

    def model_config(self, ring_beams: int) -> ModelConfig:
        """The network: ``arch`` with ``in_channels``, ``filters`` and ``blocks_per_stage``."""
        return ModelConfig(
            arch=self.arch,
            beams=ring_beams,
            in_channels=self.in_channels,
            blocks_per_stage=self.blocks_per_stage,
            filters=tuple(self.filters),
        )


@dataclass
class TrainResult:
    best_path: Path
    last_path: Path
    history_path: Path
    epochs: int  # epochs finished in total (resumed ones included)
    best_val_m: float  # best mean validation error, metres
    final: dict[str, float]  # the last epoch's record
    seconds: float  # training time of this call
    samples_per_s: float  # training samples per second in this call
    stopped: str  # "epochs" or "time budget"
    history: list[dict[str, Any]] = field(default_factory=list)


def last_path(out_path: Path) -> Path:
    return Path(out_path).with_suffix(".last.pt")


def history_path(out_path: Path) -> Path:
    return Path(out_path).with_suffix(".history.json")


def write_epoch_files(
    out_path: Path,
    save: Callable[..., object],
    state: dict[str, Any],
    *,
    is_best: bool,
    train_config: dict[str, Any],
    history: list[dict[str, Any]],
) -> None:
    """After an epoch: ``save(path, **state)`` to the best checkpoint (when ``is_best``) and to
    the last one, and the history JSON beside them (each written atomically by its writer)."""
    if is_best:
        save(out_path, **state)
    save(last_path(out_path), **state)
    atomic_write_text(
        history_path(out_path), json.dumps({"train_config": train_config, "epochs": history}, indent=1) + "\n"
    )


def lr_at(progress: float, config: TrainConfig) -> float:
    """Learning rate at training progress in ``[0, 1]`` (a pure function)."""
    if config.schedule == "constant":
        return config.lr
    p = min(max(progress, 0.0), 1.0)
    lo, hi, end = config.lr / 25.0, config.lr, config.lr / 1e4
    w = config.warmup_frac
    if p < w:
        return lo + (hi - lo) * (1 - math.cos(math.pi * p / w)) / 2
    q = (p - w) / max(1e-12, 1 - w)
    return end + (hi - end) * (1 + math.cos(math.pi * q)) / 2


def _device(name: str) -> torch.device:
    if name == "cuda" and not torch.cuda.is_available():
        raise UsageError("--device cuda: no CUDA device is available")
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


def native_bf16_cpu() -> bool:
    """Whether this CPU runs bf16 convolutions natively (oneDNN: AVX512-BF16 or AMX)."""
    try:
        return bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())
    except (AttributeError, RuntimeError):
        return False


def use_bf16(precision: str, device: torch.device) -> bool:
    """Resolve ``TrainConfig.precision`` for ``device``: autocast to bf16 or stay fp32."""
    if precision == "bf16":
        return True
    if precision == "fp32":
        return False
    return device.type == "cuda" or native_bf16_cpu()


def autocast(device: torch.device, bf16: bool) -> torch.autocast:
    """bf16 autocast on ``device`` when ``bf16`` (weights, loss and optimizer stay fp32)."""
    return torch.autocast(device_type=device.type, dtype=torch.bfloat16, enabled=bf16)


def error_stats_m(err_m: NDArray[np.float64]) -> dict[str, float]:
    """Mean, median, p90, p99 of Euclidean errors in metres."""
    return {
        "val_mean_m": float(err_m.mean()),
        "val_median_m": float(np.median(err_m)),
        "val_p90_m": float(np.percentile(err_m, 90)),
        "val_p99_m": float(np.percentile(err_m, 99)),
    }


@torch.no_grad()
def evaluate(
    net: PoseNet, data: PoseBatches, device: torch.device, batch_size: int = 1024
) -> dict[str, float]:
    """Validation MSE (normalized) and Euclidean error statistics in metres, in fp32."""
    net.eval()
    errs: list[NDArray[np.float64]] = []
    sq, n = 0.0, 0
    for x, y in data.batches(batch_size):
        z = net(x.to(device))
        z = z.float().cpu()
        sq += float(((z - y) ** 2).sum())
        n += y.numel()
        xy = data.norm.denormalize(z.numpy())
        gt = data.norm.denormalize(y.numpy())
        errs.append(np.linalg.norm(xy - gt, axis=1))
    return {"val_loss": sq / max(n, 1), **error_stats_m(np.concatenate(errs))}


@dataclass(frozen=True)
class _Dist:
    """This process's place in a ``torchrun`` job (``world == 1``: a plain single process)."""

    rank: int = 0
    world: int = 1
    local_rank: int = 0
    local_world: int = 1
    owns_group: bool = False  # this call initialized the process group (and tears it down)

    @property
    def main(self) -> bool:
        return self.rank == 0


def _dist_from_env(device_name: str) -> _Dist:
    """Join the process group torchrun set up (``WORLD_SIZE`` > 1), gloo on CPU, NCCL on CUDA."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return _Dist()
    import torch.distributed as dist

    rank, local_rank = int(os.environ.get("RANK", "0")), int(os.environ.get("LOCAL_RANK", "0"))
    local_world = int(os.environ.get("LOCAL_WORLD_SIZE", str(world)))
    owns = False
    if not dist.is_initialized():
        cuda = device_name == "cuda" or (device_name == "auto" and torch.cuda.is_available())
        dist.init_process_group(backend="nccl" if cuda else "gloo")
        owns = True
    return _Dist(rank, world, local_rank, local_world, owns)


def check_outputs(out_path: str | Path, *, resume: bool, force: bool) -> None:
    """Refuse a run before any work: a new run whose checkpoint (``out_path`` or its
    ``.last.pt``) exists, unless ``force`` (:class:`OutputExistsError`); a resumed run with no
    ``.last.pt`` to continue (:class:`UsageError`). A resumed run writes over its own files."""
    out = Path(out_path)
    last = last_path(out)
    if resume:
        if not last.exists():
            raise UsageError(f"--resume: {last} does not exist (nothing to resume)")
    elif (out.exists() or last.exists()) and not force:
        raise OutputExistsError(f"{out}: already exists (use --force to overwrite or --resume to continue)")


def train(
    dataset_dir: str | Path,
    out_path: str | Path,
    config: TrainConfig | None = None,
    *,
    resume: bool = False,
    checkpoint: dict[str, Any] | None = None,
    force: bool = False,
    progress: bool = True,
    proposer: Any = None,
) -> TrainResult:
    """Train a PoseNet on a `mapkit synth` dataset; see the module docstring for the files.

    Which model: ``config.heading`` (:func:`resolve_heading`): on a ``--heading uniform``
    dataset the full-pose proposal model by default (:func:`mapkit.train.proposer.train_proposer`,
    shaped by ``proposer``, a :class:`~mapkit.train.proposer.ProposerConfig`), on a
    ``--heading fixed`` one the paper's known-heading model.

    A new run refuses an existing ``out_path`` (or its ``.last.pt``) unless ``force``
    (:func:`check_outputs`, before any work). With ``resume=True`` the run continues from
    ``out_path.with_suffix(".last.pt")`` with the checkpoint's training config (``epochs``,
    ``time_budget_min``, ``device`` and ``threads`` of ``config`` replace the saved ones when
    ``config`` is given); a caller that has read that checkpoint already (to show its config)
    passes it as ``checkpoint`` so that it is read once.

    Under ``torchrun`` (``WORLD_SIZE`` > 1) every process trains a DistributedDataParallel
    replica on its share of each batch (``batch_size`` stays the global batch; each of the
    ``W`` processes takes ``batch_size / W`` samples), and rank 0 alone validates, writes
    checkpoints, history and plots. Batch norm statistics are per process (as in plain DDP).
    """
    from mapkit.threads import choose_threads

    out_path = Path(out_path)
    if checkpoint is not None and not resume:
        raise UsageError("train(checkpoint=...) is the run to resume: pass resume=True with it")
    check_outputs(out_path, resume=resume, force=force)
    ckpt: dict[str, Any] | None = None
    if resume:
        ckpt = checkpoint if checkpoint is not None else load_checkpoint(last_path(out_path))
    cfg = resolve_config(config, ckpt)
    cfg.validate()
    heading = resolve_heading(cfg.heading, dataset_dir)
    if heading == "estimate":
        from mapkit.train.proposer import train_proposer

        if resume:
            raise UsageError("--resume is for known-heading models; a full-pose run starts over (--force)")
        return cast(
            TrainResult,
            train_proposer(
                dataset_dir,
                out_path,
                dataclasses.replace(cfg, heading="estimate"),
                proposer,
                force=force,
                progress=progress,
            ),
        )
    if cfg.real:
        raise UsageError(
            "--real is for the full-pose model (a mapkit synth --heading uniform dataset); the "
            "known-heading model trains on synthetic scans only"
        )
    cfg = dataclasses.replace(cfg, heading="known")
    dist_info = _dist_from_env(cfg.device)
    try:
        return _train(dataset_dir, out_path, cfg, ckpt, dist_info, progress, choose_threads)
    finally:
        if dist_info.owns_group:
            import torch.distributed as dist

            dist.destroy_process_group()


def resolve_heading(heading: str, dataset_dir: str | Path) -> str:
    """``known`` or ``estimate`` for ``TrainConfig.heading`` on this dataset (``auto``: ``estimate``
    when the dataset's poses have uniform headings, else ``known``)."""
    if heading != "auto":
        return heading
    meta_file = Path(dataset_dir) / "meta.json"
    try:
        meta = json.loads(meta_file.read_text())
    except (OSError, ValueError):
        return "known"  # open_dataset says what is wrong with it
    return "estimate" if meta.get("options", {}).get("heading_resolved") == "uniform" else "known"


def resolve_config(config: TrainConfig | None, ckpt: dict[str, Any] | None) -> TrainConfig:
    """The config a run uses: ``config`` (default: the fast preset) for a new run; for a resumed
    one the checkpoint's, with ``epochs``, ``time_budget_min``, ``device`` and ``threads`` taken
    from ``config`` when given."""
    if ckpt is None:
        return config or TrainConfig()
    saved = TrainConfig(**_config_fields(ckpt["train_config"]))
    if config is None:
        return saved
    return dataclasses.replace(
        saved,
        epochs=config.epochs,
        time_budget_min=config.time_budget_min,
        device=config.device,
        threads=config.threads,
    )


def _config_fields(d: dict[str, Any]) -> dict[str, Any]:
    """A saved train_config dict as TrainConfig keyword arguments (lists back to tuples)."""
    known = {f.name for f in dataclasses.fields(TrainConfig)}
    out = {k: v for k, v in d.items() if k in known}
    if "filters" in out:
        out["filters"] = tuple(out["filters"])
    if "real" in out:
        out["real"] = tuple(str(p) for p in out["real"])
    if isinstance(out.get("augment"), dict):
        out["augment"] = SensorEffects.from_dict(out["augment"])
    return out


def _epoch_batches(
    data: PoseBatches,
    aug: Augmenter | None,
    cfg: TrainConfig,
    epoch: int,
    rows: NDArray[np.int64],
    share: int,
    drop_last: bool,
    rank: int,
    world: int,
) -> Iterator[tuple[torch.Tensor, torch.Tensor]]:
    """This process's training batches of one epoch: stored scans (with effects) or fresh ones."""
    if aug is not None and cfg.fresh_poses:
        # every process makes the same epoch (same seed) and takes its share
        ranges, poses = aug.fresh_epoch(len(rows) * world, np.random.default_rng([cfg.seed, epoch, 1]))
        return array_batches(
            ranges[rank::world], poses[rank::world], data.spec, data.norm, share, drop_last=drop_last
        )
    transform: RangeTransform | None = None
    if aug is not None:
        fx_rng = np.random.default_rng([cfg.seed, epoch, 2, rank])
        a = aug

        def transform(r: NDArray[np.float32], p: NDArray[np.float64]) -> NDArray[np.float32]:
            return a.apply(r, p, fx_rng)

    return data.batches_of(rows, share, drop_last=drop_last, transform=transform)


def _train(
    dataset_dir: str | Path,
    out_path: Path,
    cfg: TrainConfig,
    ckpt: dict[str, Any] | None,
    dist_info: _Dist,
    progress: bool,
    choose_threads: Any,
) -> TrainResult:
    from tqdm import tqdm

    world, rank = dist_info.world, dist_info.rank
    if cfg.batch_size % world or cfg.batch_size // world < 2:
        raise UsageError(
            f"batch size {cfg.batch_size} must split into {world} process shares of >= 2 samples"
        )
    torch.set_num_threads(max(1, choose_threads(cfg.threads) // dist_info.local_world))
    device = _device(cfg.device)
    if device.type == "cuda" and world > 1:
        device = torch.device("cuda", dist_info.local_rank)
        torch.cuda.set_device(device)
    bf16 = use_bf16(cfg.precision, device)
    show = progress and dist_info.main

    ds = open_dataset(dataset_dir)
    spec = InputSpec.from_scanner_meta(ds.meta["scanner"], channels=cfg.in_channels)
    norm = TargetNorm.from_extent(map_extent_xy(ds.meta["map"]))
    train_data = PoseBatches.from_dataset(ds, "train", split=cfg.split, spec=spec, norm=norm)
    val_data = PoseBatches.from_dataset(ds, "val", split=cfg.split, spec=spec, norm=norm)

    torch.manual_seed(cfg.seed)
    model_config = cfg.model_config(spec.ring_beams)
    if ckpt is not None:
        model_config = model_config_from_dict(ckpt["model_config"])
    try:
        model_config.validate()
    except ValueError as err:
        raise UsageError(f"network: {err}") from None
    net = PoseNet(model_config).to(device)
    opt: torch.optim.Optimizer
    if cfg.optimizer == "adam":
        opt = torch.optim.Adam(net.parameters(), lr=cfg.lr)
    else:
        opt = torch.optim.AdamW(net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    history: list[dict[str, Any]] = []
    start_epoch, best, elapsed_before = 0, math.inf, 0.0
    if ckpt is not None:
        net.load_state_dict(ckpt["model_state"])
        opt.load_state_dict(ckpt["optimizer_state"])
        history = list(ckpt["history"])
        start_epoch, best = int(ckpt["epoch"]), float(ckpt["best_val_m"])
        elapsed_before = float(ckpt.get("extra", {}).get("train_seconds", 0.0))
    step_net: torch.nn.Module = net
    if world > 1:
        from torch.nn.parallel import DistributedDataParallel

        step_net = DistributedDataParallel(net, device_ids=[device.index] if device.type == "cuda" else None)

    aug: Augmenter | None = None
    if cfg.fresh_poses or not cfg.augment.is_noop():
        aug = Augmenter.for_dataset(ds, cfg.augment, fresh=cfg.fresh_poses, split=cfg.split)
    share = cfg.batch_size // world  # samples per process and step
    per_rank = len(train_data) // world
    drop_last = per_rank > share  # no batch of 1 for batch norm
    steps_per_epoch = per_rank // share if drop_last else -(-per_rank // share)
    total_steps = steps_per_epoch * cfg.epochs
    budget_s = cfg.time_budget_min * 60.0 if cfg.time_budget_min is not None else None
    cfg_dict = dataclasses.asdict(cfg)
    t_start = time.perf_counter()
    samples, stopped = 0, "epochs"
    last_file, hist_file = last_path(out_path), history_path(out_path)

    def elapsed() -> float:
        return elapsed_before + time.perf_counter() - t_start

    def shared_elapsed() -> float:
        """Rank 0's clock, so every process follows the same schedule and stops together."""
        t = elapsed()
        if world > 1:
            import torch.distributed as dist

            buf = torch.tensor([t], dtype=torch.float64, device=device if device.type == "cuda" else "cpu")
            dist.broadcast(buf, src=0)
            t = float(buf.item())
        return t

    epoch = start_epoch
    while epoch < cfg.epochs:
        rng = np.random.default_rng([cfg.seed, epoch])
        perm = train_data.indices[rng.permutation(len(train_data))][: per_rank * world]
        rows = perm[rank::world]  # this process's share of the epoch
        batches = _epoch_batches(train_data, aug, cfg, epoch, rows, share, drop_last, rank, world)
        net.train()
        loss_sum, nb = 0.0, 0
        t_epoch = time.perf_counter()
        step = epoch * steps_per_epoch
        bar = tqdm(
            batches,
            total=steps_per_epoch,
            desc=f"epoch {epoch + 1}" + ("" if cfg.epochs == UNLIMITED_EPOCHS else f"/{cfg.epochs}"),
            unit="batch",
            disable=not show,
            leave=False,
        )
        for x, y in bar:
            prog = step / max(total_steps, 1)
            now = shared_elapsed() if budget_s is not None else 0.0
            if budget_s is not None:
                prog = max(prog, now / budget_s)
            for group in opt.param_groups:
                group["lr"] = lr_at(prog, cfg)
            x, y = x.to(device, non_blocking=True), y.to(device, non_blocking=True)
            with autocast(device, bf16):
                z = step_net(x)
            loss = torch.nn.functional.mse_loss(z.float(), y)
            opt.zero_grad(set_to_none=True)
            loss.backward()  # type: ignore[no-untyped-call]
            opt.step()
            loss_sum += float(loss.detach())
            nb += 1
            step += 1
            samples += int(y.shape[0]) * world
            if nb % 10 == 0:
                bar.set_postfix(loss=f"{loss_sum / nb:.2e}")
            if budget_s is not None and now >= budget_s:
                stopped = "time budget"
                break
        bar.close()
        epoch += 1
        if dist_info.main:
            record: dict[str, Any] = {
                "epoch": epoch,
                "train_loss": loss_sum / max(nb, 1),
                "lr": opt.param_groups[0]["lr"],
                **evaluate(net, val_data, device),
                "epoch_s": time.perf_counter() - t_epoch,
                "elapsed_s": elapsed(),
            }
            history.append(record)
            is_best = record["val_mean_m"] < best
            best = min(best, record["val_mean_m"])
            common: dict[str, Any] = dict(
                model=net,
                optimizer=opt,
                model_config=model_config,
                train_config=cfg_dict,
                input_spec=spec,
                target_norm=norm,
                dataset_meta=ds.meta,
                epoch=epoch,
                best_val_m=best,
                history=history,
                heading=cfg.heading,
                extra={
                    "train_seconds": elapsed(),
                    "dataset_path": str(ds.path.resolve()),
                    "processes": world,
                },
            )
            write_epoch_files(out_path, save_checkpoint, common, is_best=is_best, train_config=cfg_dict,
                              history=history)  # fmt: skip
            if show:
                of = "" if cfg.epochs == UNLIMITED_EPOCHS else f"/{cfg.epochs}"
                tqdm.write(
                    f"epoch {epoch}{of}  loss {record['train_loss']:.3e}  "
                    f"val mean {record['val_mean_m'] * 100:.1f} cm  p99 {record['val_p99_m'] * 100:.1f} cm"
                    + ("  (best)" if is_best else "")
                )
        if world > 1:
            import torch.distributed as dist

            dist.barrier()
        if stopped != "epochs":
            break
    seconds = time.perf_counter() - t_start
    if not history:  # resumed a run that had already finished
        history = list(ckpt["history"]) if ckpt is not None else []
    if dist_info.main:
        from mapkit.train.plots import write_training_plots

        write_training_plots(out_path, history, val_data, device)  # <out>.curves.png, <out>.worst.png
    return TrainResult(
        best_path=out_path,
        last_path=last_file,
        history_path=hist_file,
        epochs=epoch,
        best_val_m=best,
        final=dict(history[-1]) if history else {},
        seconds=seconds,
        samples_per_s=samples / seconds if seconds > 0 else 0.0,
        stopped=stopped,
        history=history,
    )
