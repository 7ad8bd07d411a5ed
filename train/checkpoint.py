"""Checkpoints: one ``torch.save`` file that holds everything to resume or to run a model.

Layout (plain types only, so :func:`load_checkpoint` uses ``torch.load(weights_only=True)``)::

    format            "mapkit-checkpoint"
    format_version    1
    model_state       PoseNet.state_dict()            (tensors)
    optimizer_state   optimizer.state_dict()          (tensors, numbers, lists)
    model_config      dataclasses.asdict(ModelConfig) (tuples as lists)
    train_config      dict of the training config (see mapkit.train.loop.TrainConfig)
    input_spec        dataclasses.asdict(InputSpec)   (angles_rad as a list)
    target_norm       {"center_xy": [x, y], "scale_m": s}
    heading           "known": the model needs the robot yaw to place the ring
    dataset_meta      the dataset's meta.json (scanner, map checksums, options)
    epoch             epochs finished
    best_val_m        best mean validation error so far, metres
    history           one dict per epoch (losses, validation errors, seconds)

Inference needs only this module, :mod:`mapkit.train.model` and
:mod:`mapkit.train.preprocess`: :func:`load_model`.
"""

from __future__ import annotations

import dataclasses
import io
import pickle
import zipfile
from pathlib import Path
from typing import Any

import torch

from mapkit.errors import MapkitError
from mapkit.fileio import atomic_write_bytes
from mapkit.train.model import ModelConfig, PoseNet
from mapkit.train.preprocess import InputSpec, TargetNorm

__all__ = [
    "FORMAT",
    "FORMAT_VERSION",
    "CheckpointError",
    "load_checkpoint",
    "load_model",
    "model_config_from_dict",
    "save_checkpoint",
]

FORMAT = "mapkit-checkpoint"
FORMAT_VERSION = 1


class CheckpointError(MapkitError):
    """A checkpoint file that is missing, unreadable or not a mapkit checkpoint."""


def _plain(value: Any) -> Any:
    """Tuples to lists, recursively (the checkpoint stores plain containers)."""
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    return value


def save_checkpoint(
    path: str | Path,
    *,
    model: PoseNet,
    optimizer: torch.optim.Optimizer | None,
    model_config: ModelConfig,
    train_config: dict[str, Any],
    input_spec: InputSpec,
    target_norm: TargetNorm,
    dataset_meta: dict[str, Any],
    epoch: int,
    best_val_m: float,
    history: list[dict[str, Any]],
    heading: str = "known",
    extra: dict[str, Any] | None = None,
) -> Path:
    """Write a checkpoint atomically (serialized in memory, then temp file + rename)."""
    path = Path(path)
    state = {k: v.detach().cpu() for k, v in model.state_dict().items()}
    doc: dict[str, Any] = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "model_state": state,
        "optimizer_state": optimizer.state_dict() if optimizer is not None else None,
        "model_config": _plain(dataclasses.asdict(model_config)),
        "train_config": _plain(train_config),
        "input_spec": _plain(dataclasses.asdict(input_spec)),
        "target_norm": {"center_xy": list(target_norm.center_xy), "scale_m": float(target_norm.scale_m)},
        "heading": heading,
        "dataset_meta": _plain(dataset_meta),
        "epoch": int(epoch),
        "best_val_m": float(best_val_m),
        "history": _plain(history),
        "extra": _plain(extra or {}),
    }
    return write_checkpoint_doc(path, doc)


def write_checkpoint_doc(path: str | Path, doc: dict[str, Any]) -> Path:
    """Serialize a checkpoint document in memory, then write it atomically (temp file + rename)."""
    buf = io.BytesIO()
    torch.save(doc, buf)
    atomic_write_bytes(Path(path), buf.getvalue())
    return Path(path)


def load_checkpoint(path: str | Path, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """Read a checkpoint written by :func:`save_checkpoint`; one-line :class:`CheckpointError` if not."""
    p = Path(path)
    if not p.exists():
        raise CheckpointError(f"{p}: no such checkpoint")
    if not p.is_file():
        raise CheckpointError(f"{p}: not a file (a checkpoint is a .pt file written by mapkit train)")
    try:
        doc = torch.load(p, map_location=map_location, weights_only=True)
    except (OSError, RuntimeError, EOFError, ValueError, pickle.UnpicklingError, zipfile.BadZipFile) as err:
        first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        raise CheckpointError(f"{p}: not a mapkit checkpoint ({first})") from err
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise CheckpointError(f"{p}: not a mapkit checkpoint (format is not {FORMAT!r})")
    if doc.get("format_version") != FORMAT_VERSION:
        raise CheckpointError(
            f"{p}: checkpoint format version {doc.get('format_version')} is not {FORMAT_VERSION}"
        )
    return doc


def model_config_from_dict(d: dict[str, Any]) -> ModelConfig:
    """The inverse of ``_plain(dataclasses.asdict(config))``: lists back to tuples."""
    fields = {f.name for f in dataclasses.fields(ModelConfig)}
    kwargs: dict[str, Any] = {
        k: (tuple(v) if isinstance(v, list) else v) for k, v in d.items() if k in fields
    }
    return ModelConfig(**kwargs)


def load_model(
    path: str | Path, map_location: str | torch.device = "cpu"
) -> tuple[PoseNet, InputSpec, TargetNorm, dict[str, Any]]:
    """A trained model for inference: ``(PoseNet in eval mode, InputSpec, TargetNorm, meta)``.

    ``meta`` holds ``heading``, ``epoch``, ``best_val_m``, ``train_config``, ``dataset_meta``
    and ``history``. Usage::

        net, spec, norm, meta = load_model("model.pt")
        x = torch.from_numpy(preprocess_ranges(ranges_m, spec, yaw_rad=yaw))  # heading "known"
        xy_m = norm.denormalize_torch(net(x))
    """
    doc = load_checkpoint(path, map_location)
    try:
        config = model_config_from_dict(doc["model_config"])
        net = PoseNet(config)
        net.load_state_dict(doc["model_state"])
        spec = InputSpec(**doc["input_spec"])
        tn = doc["target_norm"]
        norm = TargetNorm(
            center_xy=(float(tn["center_xy"][0]), float(tn["center_xy"][1])), scale_m=tn["scale_m"]
        )
    except (KeyError, TypeError, ValueError, RuntimeError) as err:
        first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        raise CheckpointError(f"{path}: checkpoint is inconsistent ({first})") from err
    net.eval()
    meta = {
        k: doc.get(k) for k in ("heading", "epoch", "best_val_m", "train_config", "dataset_meta", "history")
    }
    return net, spec, norm, meta
