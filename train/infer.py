"""The pose network as a :class:`mapkit.localize.interface.Localizer`: batched inference from raw ranges.

Uses the one preprocessing function training uses (:func:`mapkit.train.preprocess.preprocess_ranges`)
and the checkpoint's target normalization, so a scan goes in as metres and a pose comes out
in metres, exactly as during validation::

    loc = NetLocalizer.from_checkpoint("model.pt")
    hyp = loc.localize(ranges_m, yaw_rad=yaw)          # known-heading model: yaw required
    xy_yaw = hyp.best()                                # (N, 3) T_map_base
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from numpy.typing import ArrayLike, NDArray

from mapkit.errors import UsageError
from mapkit.localize.interface import Hypotheses
from mapkit.scans.scanner import ScannerModel
from mapkit.train.checkpoint import load_model
from mapkit.train.model import PoseNet
from mapkit.train.preprocess import InputSpec, TargetNorm, preprocess_ranges

__all__ = ["NetLocalizer"]


@dataclass
class NetLocalizer:
    """A trained PoseNet behind the Localizer interface (one hypothesis per scan, score 1)."""

    net: PoseNet
    spec: InputSpec
    norm: TargetNorm
    meta: dict[str, Any]
    device: torch.device
    batch_size: int = 256  # measured: 3x the scans/s of 4096 on CPU (the activations stay in cache)

    @classmethod
    def from_checkpoint(
        cls, path: str | Path, *, device: str | torch.device = "cpu", batch_size: int = 256
    ) -> NetLocalizer:
        dev = torch.device(device)
        net, spec, norm, meta = load_model(path, map_location=dev)
        return cls(net.to(dev), spec, norm, meta, dev, batch_size)

    @property
    def scanner(self) -> ScannerModel:
        return ScannerModel.from_dict(self.meta["dataset_meta"]["scanner"])

    @property
    def needs_yaw(self) -> bool:
        return self.meta.get("heading") == "known"

    @torch.inference_mode()
    def localize(self, ranges_m: ArrayLike, *, yaw_rad: ArrayLike | None = None) -> Hypotheses:
        r = np.asarray(ranges_m, dtype=np.float32)
        if r.ndim != 2 or r.shape[1] != self.spec.beams:
            raise UsageError(f"the model expects scans of {self.spec.beams} beams, got shape {r.shape}")
        yaw: NDArray[np.float64] | None = None
        if self.needs_yaw:
            if yaw_rad is None:
                raise UsageError("this model needs the heading (trained with heading known): pass yaw_rad")
            yaw = np.asarray(yaw_rad, dtype=np.float64).reshape(-1)
            if yaw.shape != (r.shape[0],):
                raise UsageError(f"yaw_rad must have one value per scan ({r.shape[0]}), got {yaw.shape}")
        out = np.empty((r.shape[0], 2), dtype=np.float64)
        for start in range(0, r.shape[0], self.batch_size):
            sl = slice(start, start + self.batch_size)
            part_yaw = None if yaw is None else yaw[sl]
            x = torch.from_numpy(preprocess_ranges(r[sl], self.spec, yaw_rad=part_yaw))
            z = self.net(x.to(self.device)).float().cpu().numpy()
            out[sl] = self.norm.denormalize(z[:, :2])
        heading = yaw if yaw is not None else np.full(r.shape[0], np.nan)
        poses = np.concatenate([out, heading[:, None]], axis=1)[:, None, :]  # (N, 1, 3)
        return Hypotheses(poses=poses, scores=np.ones((r.shape[0], 1)), heading_estimated=False)
