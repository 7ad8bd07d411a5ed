"""``mapkit train``: train the pose network on a dataset."""

from __future__ import annotations

import argparse
import dataclasses
import math
import os
from pathlib import Path
from typing import TYPE_CHECKING

from mapkit.cli import common
from mapkit.cli.common import (
    Parser,
    add_run_options,
    add_sensor_profile_option,
    fraction,
    given_or_recorded,
    help_formatter,
    non_negative_float,
    positive_float,
    positive_int,
)
from mapkit.errors import UsageError

if TYPE_CHECKING:
    from mapkit.scans.effects import SensorEffects

__all__ = ["add_parser"]


def int_tuple(text: str) -> tuple[int, ...]:
    """argparse type: ``"16,32,64"`` -> ``(16, 32, 64)``, each a whole number >= 1."""
    try:
        return tuple(positive_int(v) for v in text.split(","))
    except argparse.ArgumentTypeError:
        raise argparse.ArgumentTypeError(
            f"must be whole numbers >= 1 separated by commas, got {text!r}"
        ) from None


def _ratio(text: str) -> float:
    """argparse type: a share in [0, 1) (``--real-ratio``)."""
    v = fraction(text)
    if v >= 1.0:
        raise argparse.ArgumentTypeError(
            f"must be a number in [0, 1) (a batch keeps some synthetic scans), got {text!r}"
        )
    return v


def _train_effects(args: argparse.Namespace, dataset: Path) -> SensorEffects | None:
    """The on-the-fly sensor effects of ``mapkit train`` (None: the preset's, i.e. none), or the
    fitted ones of ``--sensor-profile`` (checked against the dataset's scanner)."""
    from mapkit.scans.effects import SensorEffects

    given = {
        "noise_sigma_m": args.aug_noise_sigma,
        "dropout_prob": args.aug_dropout,
        "spurious_prob": args.aug_spurious,
        "obstacle_fraction": args.aug_obstacles,
        "vanished_fraction": args.aug_vanished,
    }
    given = {k: v for k, v in given.items() if v is not None}
    if args.sensor_profile is not None:
        if given:
            raise UsageError("--sensor-profile gives every training effect; drop the --aug-* options")
        from mapkit.scans.dataset import open_dataset
        from mapkit.scans.profile import load_profile
        from mapkit.scans.scanner import ScannerModel

        prof = load_profile(args.sensor_profile)
        ds = open_dataset(dataset)
        prof.check_scanner(ScannerModel.from_dict(ds.meta["scanner"]), what=f"the dataset {ds.path}")
        effects: SensorEffects = prof.effects
        return effects
    return SensorEffects(**given) if given else None


def _cmd_train(args: argparse.Namespace) -> int:
    from mapkit.threads import choose_threads
    from mapkit.train.loop import (
        UNLIMITED_EPOCHS,
        TrainConfig,
        check_outputs,
        last_path,
        resolve_config,
        train,
    )
    from mapkit.workspace import record

    dataset = given_or_recorded(args.dataset, ("dataset",), "dataset", "mapkit train DATASET -o model.pt")
    out: Path = args.output
    if args.resume and args.force:
        raise UsageError("--resume and --force do not go together (--force starts over)")
    check_outputs(out, resume=args.resume, force=args.force)
    config = TrainConfig.preset_config(
        args.preset,
        epochs=args.epochs,
        time_budget_min=args.time_budget_min,
        split=args.split,
        seed=args.seed,
        device=args.device,
        threads=choose_threads(args.threads),
        batch_size=args.batch_size,
        lr=args.lr,
        precision=args.precision,
        arch=args.arch,
        filters=args.filters,
        blocks_per_stage=args.blocks_per_stage,
        fresh_poses=True if args.fresh_poses else None,
        augment=_train_effects(args, dataset),
        heading=args.heading,
        real=tuple(str(p) for p in args.real) if args.real else None,
        real_ratio=args.real_ratio,
    )
    ckpt = None
    if args.resume:  # read once: its config is shown here and train() continues from it
        from mapkit.train.checkpoint import load_checkpoint

        ckpt = load_checkpoint(last_path(out))
    # a resumed run keeps the saved config; epochs, budget, device and threads may change
    config = resolve_config(config, ckpt)
    rank0 = int(os.environ.get("RANK", "0")) == 0  # under torchrun only rank 0 talks
    say = common.say if rank0 else (lambda _msg: None)
    say(f"dataset {dataset}")
    say(
        f"preset  {config.preset}: "
        + ("epochs until the budget" if config.epochs == UNLIMITED_EPOCHS else f"{config.epochs} epochs")
        + (f", budget {config.time_budget_min:g} min" if config.time_budget_min else "")
        + f", batch {config.batch_size}, {config.optimizer} lr {config.lr:g}, split {config.split}, "
        f"seed {config.seed}, {config.threads} threads"
        + (f", resuming from {last_path(out)}" if args.resume else "")
    )
    from mapkit.train.loop import resolve_heading
    from mapkit.train.proposer import ProposerConfig

    heading = resolve_heading(config.heading, dataset)
    if heading == "estimate" and config.augment.is_noop():
        from mapkit.scans.effects import training_effects

        config = dataclasses.replace(config, augment=training_effects())  # what train() would use
    if config.fresh_poses or not config.augment.is_noop():
        default = type(config.augment)().as_dict()
        fx = {k: v for k, v in config.augment.as_dict().items() if v != default[k]}
        what = f"effects {fx or 'none'}"
        if args.sensor_profile is not None:
            a = config.augment
            what = (
                f"the effects of the sensor profile {args.sensor_profile} (noise {100 * a.noise_sigma_m:.1f} cm, "
                f"bias {100 * a.range_bias_m:+.1f} cm, objects in {100 * a.obstacle_fraction:.0f} % of scans, "
                f"vanished structure in {100 * a.vanished_fraction:.0f} %, a no-return table)"
            )
        say(f"data    {'fresh poses every epoch' if config.fresh_poses else 'stored scans'}; {what}")
    if config.real:
        say(
            f"real    {', '.join(config.real)}: {100 * config.real_ratio:g} % of every batch "
            "(labelled real scans, dropped beams only; mapkit label)"
        )
    proposer = ProposerConfig(cell_m=args.place_cell, headings=args.heading_bins)
    if heading == "estimate":
        say(
            f"model   full pose (heading estimated): {args.place_cell:g} m places x {args.heading_bins} "
            "heading bins, proposals refined and scored by the localizer"
        )
    else:
        say("model   the paper's: position, heading known")
    res = train(
        dataset,
        out,
        config,
        resume=args.resume,
        checkpoint=ckpt,
        force=args.force,
        progress=not args.quiet and rank0,
        proposer=proposer,
    )
    f = res.final
    if heading == "estimate":
        rec = ", ".join(
            f"{100 * v:.1f} % in the top {k.rsplit('_', 1)[1]}"
            for k, v in f.items()
            if k.startswith("val_recall_at_")
        )
        quality = (
            f"validation: true pose within reach of a proposal {rec}; top-1 median "
            f"{f.get('val_top1_median_m', math.nan) * 100:.1f} cm, {f.get('val_top1_yaw_median_deg', math.nan):.1f} deg"
        )
        real_rec = ", ".join(
            f"{100 * v:.1f} % in the top {k.rsplit('_', 1)[1]}"
            for k, v in f.items()
            if k.startswith("real_val_recall_at_")
        )
        if real_rec:
            quality += f"; real validation scans ({f.get('real_val_scans', 0)}): {real_rec}"
    else:
        quality = (
            f"best val mean {res.best_val_m * 100:.2f} cm; last: mean {f.get('val_mean_m', math.nan) * 100:.2f} cm, "
            f"median {f.get('val_median_m', math.nan) * 100:.2f}, p90 {f.get('val_p90_m', math.nan) * 100:.2f}, "
            f"p99 {f.get('val_p99_m', math.nan) * 100:.2f} cm"
        )
    say(
        f"trained {res.epochs} epochs ({res.stopped}) in {res.seconds:.1f} s, {res.samples_per_s:.0f} samples/s; {quality}"
    )
    say(f"wrote   {res.best_path} (best), {res.last_path} (last), {res.history_path}")
    if rank0:
        ws = record(model=res.best_path)
        say(f"recorded model in {ws.path}")
    return 0


def add_parser(sub: argparse._SubParsersAction[Parser]) -> None:
    p = sub.add_parser(
        "train",
        help="train the pose network on a synth dataset",
        description="Train the pose network (the paper's residual 1D CNN) on a `mapkit synth` dataset. "
        "Writes the best checkpoint to -o, the latest to its .last.pt sibling (what --resume continues) "
        "and the per-epoch history to its .history.json sibling, every epoch and atomically. Validation "
        "reports mean, median, p90 and p99 position error in metres. On a dataset made with --heading uniform "
        "it trains the full-pose model by default: the scan in the robot's frame in, place-and-heading "
        "proposals out (docs/training.md), for mapkit localize --method net; on a --heading fixed dataset "
        "the paper's known-heading model.",
        epilog="examples:\n"
        "  mapkit train -o model.pt                          # the dataset in mapkit.yaml, fast preset\n"
        "  mapkit train data/apartment -o model.pt --time-budget-min 15\n"
        "  mapkit train data/intel_uniform -o intel_full.pt --time-budget-min 15 --fresh-poses  # full pose\n"
        "  mapkit train data/apartment -o paper.pt --preset paper --device cuda\n"
        "  mapkit train data/apartment -o model.pt --resume  # continue a killed run\n"
        "  mapkit train data/office -o robust.pt --fresh-poses --aug-noise-sigma 0.02 --aug-obstacles 0.3\n"
        "  mapkit train data/intel_uniform -o intel_real.pt --fresh-poses --real data/intel_label  # + real scans\n"
        "  mapkit train data/intel_uniform -o mix.pt --real data/run1 --real data/run2 --real-ratio 0.5\n"
        "  torchrun --nproc_per_node 2 -m mapkit.train data/apartment -o model.pt  # DDP, 2 processes",
        formatter_class=help_formatter(),
    )
    p.add_argument(
        "dataset", nargs="?", type=Path, help="dataset directory (default: the one in mapkit.yaml)"
    )
    p.add_argument(
        "-o", "--output", type=Path, default=Path("model.pt"), help="checkpoint (default %(default)s)"
    )
    p.add_argument(
        "--preset",
        choices=["fast", "paper"],
        default="fast",
        help="fast: AdamW, batch 128, one-cycle, a smaller network (default); paper: the paper's recipe "
        "(Adam lr 1e-3, batch 50, MSE, 500 epochs)",
    )
    p.add_argument(
        "--epochs", type=positive_int, metavar="N", help="number of epochs (default: the preset's)"
    )
    p.add_argument(
        "--time-budget-min", type=positive_float, metavar="M", help="stop after M minutes of training"
    )
    p.add_argument("--split", choices=["random", "spatial"], default="random", help="validation split")
    p.add_argument("--device", choices=["auto", "cpu", "cuda"], default="auto", help="default %(default)s")
    add_run_options(p, "torch CPU threads")
    p.add_argument(
        "--batch-size", type=positive_int, metavar="N", help="global batch size (default: the preset's)"
    )
    p.add_argument(
        "--lr", type=positive_float, metavar="LR", help="(peak) learning rate (default: the preset's)"
    )
    p.add_argument(
        "--precision",
        choices=["auto", "fp32", "bf16"],
        help="bf16 autocast; auto: on CUDA and on CPUs with native bf16 (default: the preset's)",
    )
    aug = p.add_argument_group("data beyond the stored scans (all off by default; docs/training.md)")
    aug.add_argument(
        "--fresh-poses",
        action="store_true",
        help="new training poses every epoch, raycast in the dataset's map",
    )
    add_sensor_profile_option(
        aug,
        "; the full-pose model trains with them on every batch (fresh poses and stored scans alike)",
    )
    aug.add_argument(
        "--aug-noise-sigma", type=non_negative_float, metavar="M", help="Gaussian range noise on every batch"
    )
    aug.add_argument(
        "--aug-dropout", type=fraction, metavar="P", help="probability that a beam returns nothing"
    )
    aug.add_argument(
        "--aug-spurious", type=fraction, metavar="P", help="probability of a spurious short return"
    )
    aug.add_argument(
        "--aug-obstacles", type=fraction, metavar="F", help="fraction of scans with unmapped people and boxes"
    )
    aug.add_argument(
        "--aug-vanished", type=fraction, metavar="F",
        help="fraction of scans in which mapped things are gone (needs the map: --fresh-poses or a dataset's map)",
    )  # fmt: skip
    real = p.add_argument_group("real scans (the full-pose model; docs/training.md)")
    real.add_argument(
        "--real",
        type=Path,
        action="append",
        metavar="DATASET",
        help="a labelled real dataset (mapkit label BAG --map MAP -o DATASET) of the same map and "
        "scanner, mixed into every batch; give it again for more",
    )
    real.add_argument(
        "--real-ratio",
        type=_ratio,
        default=0.05,
        metavar="R",
        help="the share of each training batch drawn from the real scans, in [0, 1) (default "
        "%(default)s: on Intel's held-out half 0.05 scored 67.7 %% where 0.25 scored 36.7 %%, docs/real_world.md)",
    )
    net = p.add_argument_group("network (default: the preset's)")
    net.add_argument("--arch", choices=["resnet", "shallow"], help="the paper's resnet or its shallow model")
    net.add_argument(
        "--heading",
        choices=["auto", "known", "estimate"],
        default="auto",
        help="estimate: the full-pose model; known: the paper's model (heading given); auto: estimate on a "
        "--heading uniform dataset, else known (default %(default)s)",
    )
    net.add_argument(
        "--place-cell",
        type=positive_float,
        default=1.5,
        metavar="M",
        help="full-pose model: side of its place cells (default %(default)s m)",
    )
    net.add_argument(
        "--heading-bins",
        type=positive_int,
        default=12,
        metavar="N",
        help="full-pose model: heading classes (default %(default)s)",
    )
    net.add_argument(
        "--filters", type=int_tuple, metavar="W,W,W", help="stage widths, e.g. 16,32,64 (shallow: one width)"
    )
    net.add_argument(
        "--blocks-per-stage", type=positive_int, metavar="N", help="resnet blocks per stage (paper: 3)"
    )
    p.add_argument("--resume", action="store_true", help="continue from the .last.pt checkpoint")
    p.add_argument("--force", action="store_true", help="overwrite an existing checkpoint")
    p.set_defaults(func=_cmd_train)
