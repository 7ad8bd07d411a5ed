"""The pose network: a 1D CNN over one LiDAR scan ring that regresses the robot position.

Two architectures, both from the paper's Keras code (svenschultze/Lidar-Localization-DL,
``lldl/model/residual.py`` and ``shallow.py``), re-written here in PyTorch:

``"resnet"`` (the paper's main model)::

    input (N, C, B)
    stem     ConvBlock(C -> 16, kernel 21)                       (N, 16, B)      maxpool 2
    stage 1  ResidualBlock(16) x 3                                (N, 16, B/2)    maxpool 2
    stage 2  ConvBlock(16 -> 32, 9), ResidualBlock(32) x 2       (N, 32, B/4)    maxpool 2
    stage 3  ConvBlock(32 -> 64, 9), ResidualBlock(64) x 2       (N, 64, B/8)
    head     flatten, Linear 128, ReLU, Linear 64, ReLU, Linear outputs

  Seven residual blocks and three plain conv blocks; every block holds two convolutions,
  each with cyclic padding ("same" length), no bias, batch norm, then ReLU (in a residual
  block the second ReLU comes after the add).

``"shallow"`` (the paper's comparison model, its Figure 3): four convolutions of 64 filters,
kernel 9, cyclic padding, *with* bias and ReLU and *without* batch norm, a max-pool of 2
after the second and the fourth, then the same dense head.

Parameter counts (360 beams, the paper's 1-channel input, 2 outputs; see
:meth:`ModelConfig.paper`): resnet **651,538** trainable parameters. Keras reports 652,946
because it counts batch norm's moving mean and variance as (non-trainable) parameters:
704 batch-norm channels x 2 = 1,408. PyTorch keeps those as buffers, not parameters.
shallow: **857,218**, the same as Keras (it has no batch norm).

Output convention (``ModelConfig.outputs``): the final linear layer's width, in the
normalized target space of :class:`mapkit.train.preprocess.TargetNorm`. ``2`` = (x, y);
``4`` = (x, y, cos yaw, sin yaw) for a model that also estimates the heading (yaw is then
``atan2(sin, cos)``; the vector need not be unit length). Mapping back to metres happens
outside this module, so the network stays a plain ``nn.Module``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch
import torch.nn.functional as F
from torch import nn

__all__ = [
    "ARCHS",
    "ConvBlock",
    "CyclicPad1d",
    "ModelConfig",
    "PoseNet",
    "ResidualBlock",
    "conv_bn",
]

Arch = Literal["resnet", "shallow"]
ARCHS: tuple[str, ...] = ("resnet", "shallow")


@dataclass(frozen=True)
class ModelConfig:
    """Everything that defines a :class:`PoseNet`'s shape. Stored in checkpoints.

    The defaults are the paper's resnet with one change: two input channels (normalized
    range + validity, see :mod:`mapkit.train.preprocess`) instead of the paper's one.
    """

    arch: Arch = "resnet"  # "resnet": the paper's model; "shallow": its 4-conv comparison model
    beams: int = 360  # B, the input length (ring cells); >= 2**len(filters) (resnet) / 4 (shallow)
    in_channels: int = 2  # C: normalized range + validity; the paper used 1 (ranges only)
    outputs: int = 2  # final linear width: 2 = (x, y); 4 = (x, y, cos yaw, sin yaw)
    filters: tuple[int, ...] = (16, 32, 64)  # resnet: width of each stage (stem uses filters[0])
    # shallow: all four convs use filters[-1] (the paper's 64)
    first_kernel: int = 21  # resnet stem kernel (odd); shallow ignores it
    kernel: int = 9  # every other conv (odd)
    blocks_per_stage: int = 3  # resnet: blocks in each stage after the stem (paper: 3)
    dense: tuple[int, ...] = (128, 64)  # hidden widths of the dense head (ReLU after each)
    cyclic: bool = True  # cyclic ("wrap") padding; False: zero padding (a ring that does not wrap)

    @classmethod
    def paper(cls, arch: Arch = "resnet") -> ModelConfig:
        """Exactly the paper's network: 360 beams of raw ranges (1 channel), (x, y) out."""
        return cls(arch=arch, beams=360, in_channels=1, outputs=2)

    def validate(self) -> None:
        """Raise ``ValueError`` for a configuration :class:`PoseNet` cannot build."""
        if self.arch not in ARCHS:
            raise ValueError(f"arch must be one of {', '.join(ARCHS)}, got {self.arch!r}")
        for name in ("beams", "in_channels", "outputs", "first_kernel", "kernel", "blocks_per_stage"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"{name} must be a positive integer, got {v!r}")
        for name in ("first_kernel", "kernel"):
            if getattr(self, name) % 2 == 0:
                raise ValueError(f"{name} must be odd (same-length padding), got {getattr(self, name)}")
        for name in ("filters", "dense"):
            v = getattr(self, name)
            if not isinstance(v, tuple) or not all(
                isinstance(w, int) and not isinstance(w, bool) and w >= 1 for w in v
            ):
                raise ValueError(f"{name} must be a tuple of positive integers, got {v!r}")
        if not self.filters:
            raise ValueError("filters must name at least one stage width")
        if self.cyclic:
            # Wrap padding copies kernel//2 cells from the other end: each stage needs that many.
            for length, k in self._stage_lengths_and_kernels():
                if length < k // 2:
                    raise ValueError(
                        f"beams={self.beams} is too short for {self.arch}: a stage of length {length} "
                        f"cannot be wrap-padded by {k // 2}"
                    )
        if self.flat_length < 1:
            raise ValueError(f"beams={self.beams} is too short: nothing is left after pooling")

    @property
    def num_pools(self) -> int:
        """How many max-pools of 2 the network applies (its downsampling is ``2**num_pools``)."""
        return len(self.filters) if self.arch == "resnet" else 2

    @property
    def flat_length(self) -> int:
        """Length of the last feature map, flattened into the head (pools floor odd lengths)."""
        return self.beams // (1 << self.num_pools)

    def _stage_lengths_and_kernels(self) -> list[tuple[int, int]]:
        if self.arch == "resnet":
            out = [(self.beams, self.first_kernel)]
            out += [(self.beams // 2 ** (i + 1), self.kernel) for i in range(len(self.filters))]
            return out
        return [(self.beams, self.kernel), (self.beams // 2, self.kernel)]


# -- building blocks -----------------------------------------------------------------------


class CyclicPad1d(nn.Module):
    """Pad the last axis by ``pad`` cells on each side, wrapping around (a scan ring's ends touch).

    ``(N, C, L) -> (N, C, L + 2 * pad)``; needs ``pad <= L``. ``cyclic=False`` pads with zeros
    instead (for a ring whose ends must not see each other).
    """

    def __init__(self, pad: int, cyclic: bool = True) -> None:
        super().__init__()
        if pad < 0:
            raise ValueError(f"pad must be >= 0, got {pad}")
        self.pad = pad
        self.cyclic = cyclic

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.pad == 0:
            return x
        if self.cyclic:
            # Slices + concat: the same as F.pad(mode="circular"), and plain ops for ONNX.
            return torch.cat([x[..., -self.pad :], x, x[..., : self.pad]], dim=-1)
        return F.pad(x, (self.pad, self.pad))

    def extra_repr(self) -> str:
        return f"pad={self.pad}, cyclic={self.cyclic}"


def conv_bn(in_ch: int, out_ch: int, kernel: int, cyclic: bool) -> nn.Sequential:
    """Pad -> Conv1d (no bias: batch norm has one) -> BatchNorm1d. Keeps the length."""
    return nn.Sequential(
        CyclicPad1d(kernel // 2, cyclic),
        nn.Conv1d(in_ch, out_ch, kernel, bias=False),
        nn.BatchNorm1d(out_ch),
    )


class ConvBlock(nn.Module):
    """The paper's plain conv block: (pad, conv, BN, ReLU) twice. ``(N, in, L) -> (N, out, L)``."""

    def __init__(self, in_ch: int, out_ch: int, kernel: int, cyclic: bool = True) -> None:
        super().__init__()
        self.conv1 = conv_bn(in_ch, out_ch, kernel, cyclic)
        self.conv2 = conv_bn(out_ch, out_ch, kernel, cyclic)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = F.relu(self.conv1(x))
        return F.relu(self.conv2(x))


class ResidualBlock(nn.Module):
    """The paper's residual block: ``relu(x + bn(conv(relu(bn(conv(x))))))``.

    ``(N, in, L) -> (N, out, L)``. The shortcut is the identity when ``in == out`` (always
    so in the paper's network) and a 1x1 conv + batch norm projection otherwise.
    """

    def __init__(self, in_ch: int, out_ch: int, kernel: int, cyclic: bool = True) -> None:
        super().__init__()
        self.conv1 = conv_bn(in_ch, out_ch, kernel, cyclic)
        self.conv2 = conv_bn(out_ch, out_ch, kernel, cyclic)
        self.shortcut: nn.Module = nn.Identity()
        if in_ch != out_ch:
            self.shortcut = nn.Sequential(nn.Conv1d(in_ch, out_ch, 1, bias=False), nn.BatchNorm1d(out_ch))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = F.relu(self.conv1(x))
        y = self.conv2(y)
        return F.relu(y + self.shortcut(x))


class _ShallowConv(nn.Module):
    """The shallow model's unit: pad -> Conv1d with bias -> ReLU (no batch norm, as in the paper)."""

    def __init__(self, in_ch: int, out_ch: int, kernel: int, cyclic: bool) -> None:
        super().__init__()
        self.pad = CyclicPad1d(kernel // 2, cyclic)
        self.conv = nn.Conv1d(in_ch, out_ch, kernel, bias=True)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.relu(self.conv(self.pad(x)))


# -- the network ---------------------------------------------------------------------------


class PoseNet(nn.Module):
    """Scan ring in, normalized pose out: ``(N, in_channels, beams) -> (N, outputs)``.

    A max-pool of 2 sits between consecutive ``stages`` (and, in the shallow model, after
    the last one too, as in the paper); :meth:`features` returns
    every stage's output (before its pooling) for tests and inspection.
    """

    def __init__(self, config: ModelConfig | None = None) -> None:
        super().__init__()
        config = ModelConfig() if config is None else config
        config.validate()
        self.config = config
        c = config
        stages: list[nn.Module] = []
        if c.arch == "resnet":
            f0 = c.filters[0]
            stages.append(ConvBlock(c.in_channels, f0, c.first_kernel, c.cyclic))  # (N, 16, B)
            prev = f0
            for width in c.filters:  # (N, 16, B/2), (N, 32, B/4), (N, 64, B/8)
                blocks: list[nn.Module] = []
                if width != prev:  # a plain conv block changes the width, as in the paper
                    blocks.append(ConvBlock(prev, width, c.kernel, c.cyclic))
                while len(blocks) < c.blocks_per_stage:
                    blocks.append(ResidualBlock(width, width, c.kernel, c.cyclic))
                stages.append(nn.Sequential(*blocks))
                prev = width
            last_width = prev
        else:
            w = c.filters[-1]
            stages.append(  # (N, 64, B)
                nn.Sequential(
                    _ShallowConv(c.in_channels, w, c.kernel, c.cyclic), _ShallowConv(w, w, c.kernel, c.cyclic)
                )
            )
            stages.append(  # (N, 64, B/2)
                nn.Sequential(_ShallowConv(w, w, c.kernel, c.cyclic), _ShallowConv(w, w, c.kernel, c.cyclic))
            )
            last_width = w
        self.stages = nn.ModuleList(stages)
        self.pool = nn.MaxPool1d(2)
        head: list[nn.Module] = [nn.Flatten()]
        width_in = last_width * c.flat_length
        for width in c.dense:
            head += [nn.Linear(width_in, width), nn.ReLU()]
            width_in = width
        head.append(nn.Linear(width_in, c.outputs))
        self.head = nn.Sequential(*head)

    def _check_input(self, x: torch.Tensor) -> None:
        c = self.config
        if x.dim() != 3 or x.shape[1] != c.in_channels or x.shape[2] != c.beams:
            raise ValueError(f"PoseNet expects input (N, {c.in_channels}, {c.beams}), got {tuple(x.shape)}")

    def _body(self, x: torch.Tensor) -> list[torch.Tensor]:
        feats: list[torch.Tensor] = []
        for i, stage in enumerate(self.stages):
            if i > 0:
                x = self.pool(x)  # halves the length (floors an odd one)
            x = stage(x)
            feats.append(x)
        return feats

    def features(self, x: torch.Tensor) -> list[torch.Tensor]:
        """Each stage's output before its pooling: resnet ``[(N,16,B), (N,16,B/2), (N,32,B/4), (N,64,B/8)]``.

        With ``cyclic=True`` the convolutions are equivariant to rolling the ring: rolling the
        input by ``k`` beams rolls ``features(x)[0]`` by ``k`` (and stage ``i`` by
        ``k / 2**i`` when that divides evenly).
        """
        self._check_input(x)
        return self._body(x)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``(N, in_channels, beams)`` float -> ``(N, outputs)`` in normalized target units."""
        self._check_input(x)
        x = self._body(x)[-1]  # resnet (N, 64, B/8); shallow (N, 64, B/2)
        if self.config.arch == "shallow":
            x = self.pool(x)  # the shallow model pools after its last conv too: (N, 64, B/4)
        # The head runs in fp32 even under bf16 autocast: bf16's 8-bit mantissa would round a
        # normalized coordinate near 1 to 1/256 of the map's half extent (~3 cm here).
        with torch.autocast(device_type=x.device.type, enabled=False):
            out: torch.Tensor = self.head(x.float())  # (N, outputs)
        return out

    def num_trainable_parameters(self) -> int:
        """Trainable parameters (batch norm's running statistics are buffers, not counted)."""
        return sum(p.numel() for p in self.parameters() if p.requires_grad)
