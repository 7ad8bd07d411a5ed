"""ONNX export: a checkpoint -> one self-contained ONNX graph for small robots.

The graph holds everything between the raw scan and the pose in metres:

* :func:`~mapkit.train.preprocess.preprocess_ranges_torch` with the checkpoint's
  :class:`~mapkit.train.preprocess.InputSpec` (no-return handling, ring placement by the
  known heading, normalization by ``range_max``),
* the :class:`~mapkit.train.model.PoseNet`,
* :meth:`~mapkit.train.preprocess.TargetNorm.denormalize_torch` back to metres.

Inputs: ``ranges`` ``(N, B)`` float32 raw metres in the checkpoint's beam order (``+inf``,
NaN, 0 or anything outside ``[range_min, range_max]`` is a no return), and, for heading mode
``"known"``, ``yaw_rad`` ``(N,)`` float32, the robot base's yaw in the map frame. Output:
``pose`` ``(N, 2)`` ``(x_m, y_m)`` in the map frame. The batch axis is dynamic.

A full-pose proposal model (:mod:`mapkit.train.proposer`) exports the same way with its
proposals decoded in the graph: input ``ranges`` only (no heading), outputs ``poses``
``(N, K, 3)`` ``[x_m, y_m, yaw_rad]`` of the robot base in the map frame, best first, and
``scores`` ``(N, K)`` their probabilities (``K`` = ``--proposals``, 8 by default); the
localizer's refinement and scoring then run outside the graph.

The model's ``metadata_props`` record the mapkit version, the beam count, ``range_max_m``,
``range_min_m``, the heading mode and the input names.
"""

from __future__ import annotations

import io
import warnings
from pathlib import Path
from typing import Any

import torch
from torch import nn
from torch.jit._trace import TracerWarning

from mapkit import __version__
from mapkit.fileio import atomic_write_bytes, check_writable
from mapkit.train.checkpoint import CheckpointError, load_model
from mapkit.train.model import PoseNet
from mapkit.train.preprocess import InputSpec, TargetNorm, preprocess_ranges_torch

__all__ = ["OPSET", "ExportWrapper", "export_onnx", "proposer_graph"]

OPSET = 18
"""ONNX opset; 18 is the first with ScatterElements(reduction="min"), the ring merge."""

# Heading modes of a checkpoint and whether the graph takes ``yaw_rad``.
_NEEDS_YAW = {"known": True}


class ExportWrapper(nn.Module):
    """Raw ranges (+ yaw) -> pose in metres: preprocessing, network, denormalization."""

    def __init__(self, net: PoseNet, spec: InputSpec, norm: TargetNorm, *, needs_yaw: bool) -> None:
        super().__init__()
        self.net = net
        self.spec = spec
        self.norm = norm
        self.needs_yaw = needs_yaw
        outputs = net.config.outputs
        if outputs != 2:  # (x, y, cos, sin) heading models are not trained yet; no yaw output
            raise CheckpointError(f"export supports models with 2 outputs (x, y), this one has {outputs}")

    def forward(self, ranges: torch.Tensor, yaw_rad: torch.Tensor | None = None) -> torch.Tensor:
        x = preprocess_ranges_torch(ranges, self.spec, yaw_rad if self.needs_yaw else None)
        return self.norm.denormalize_torch(self.net(x))


def export_onnx(
    checkpoint_path: str | Path, onnx_path: str | Path, *, force: bool = False, proposals: int = 8
) -> Path:
    """Write the checkpoint's model as a self-contained ONNX file (atomically); returns its path.

    Raises :class:`~mapkit.errors.OutputExistsError` when ``onnx_path`` exists and ``force``
    is not set, and :class:`~mapkit.train.checkpoint.CheckpointError` (one line) for an
    input that is not a mapkit checkpoint.
    """

    out = Path(onnx_path)
    check_writable(out, force=force)
    from mapkit.train.checkpoint import load_checkpoint

    if load_checkpoint(checkpoint_path).get("kind") == "proposer":
        return _export_proposer(checkpoint_path, out, proposals)
    net, spec, norm, meta = load_model(checkpoint_path)
    heading = meta.get("heading") or "known"
    if heading not in _NEEDS_YAW:
        raise CheckpointError(f"{checkpoint_path}: heading mode {heading!r} is not supported by export")
    needs_yaw = _NEEDS_YAW[heading]
    wrapper = ExportWrapper(net, spec, norm, needs_yaw=needs_yaw)
    wrapper.eval()  # export can leave submodules in train mode otherwise (batch norm!)

    n = 3
    ranges = torch.full((n, spec.beams), spec.range_max_m / 2.0, dtype=torch.float32)
    yaw = torch.zeros(n, dtype=torch.float32)
    args: tuple[torch.Tensor, ...] = (ranges, yaw) if needs_yaw else (ranges,)
    names = ["ranges", "yaw_rad"] if needs_yaw else ["ranges"]
    dynamic = {name: {0: "batch"} for name in [*names, "pose"]}
    data = _trace(wrapper, args, names, ["pose"], dynamic)
    return _finish(data, out, spec, heading, names, "pose: x_m,y_m")


class ProposerWrapper(nn.Module):
    """Raw ranges -> ``(poses (N, K, 3), scores (N, K))``: preprocessing and the proposal network."""

    def __init__(self, net: Any, spec: InputSpec, k: int) -> None:
        super().__init__()
        self.net, self.spec, self.k = net, spec, k

    def forward(self, ranges: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        x = preprocess_ranges_torch(ranges, self.spec, None)
        p, poses = self.net.propose(x, self.k)
        return poses.to(torch.float32), p


def proposer_graph(net: Any, spec: InputSpec, k: int) -> bytes:
    """A proposal network as serialized ONNX bytes (opset :data:`OPSET`, dynamic batch axis):
    input ``ranges`` ``(N, B)`` float32 raw metres, outputs ``poses`` ``(N, k, 3)`` float32 and
    ``scores`` ``(N, k)``, the preprocessing and the decoding inside. ``mapkit export`` adds the
    metadata to it; :class:`~mapkit.train.infer.NetProposer` runs it in onnxruntime as it is."""
    import onnx

    wrapper = ProposerWrapper(net, spec, k).eval()
    ranges = torch.full((3, spec.beams), spec.range_max_m / 2.0, dtype=torch.float32)
    dynamic = {"ranges": {0: "batch"}, "poses": {0: "batch"}, "scores": {0: "batch"}}
    model = onnx.load_from_string(_trace(wrapper, (ranges,), ["ranges"], ["poses", "scores"], dynamic))
    _drop_branch_output_shapes(model.graph)
    data: bytes = model.SerializeToString()
    return data


def _export_proposer(checkpoint_path: str | Path, out: Path, proposals: int) -> Path:
    from mapkit.errors import UsageError
    from mapkit.train.proposer import load_proposer

    if proposals < 1:
        raise UsageError(f"--proposals must be >= 1, got {proposals}")
    net, spec, _ = load_proposer(checkpoint_path)
    k = min(proposals, net.grid.n_classes)
    return _finish(
        proposer_graph(net, spec, k),
        out,
        spec,
        "estimated",
        ["ranges"],
        f"poses: (K={k}) x_m,y_m,yaw_rad; scores: probability",
    )


def _trace(
    wrapper: nn.Module,
    args: tuple[torch.Tensor, ...],
    names: list[str],
    outputs: list[str],
    dynamic: dict[str, dict[int, str]],
) -> bytes:
    """``wrapper`` traced into ONNX bytes (opset :data:`OPSET`, dynamic batch axis)."""
    buf = io.BytesIO()
    with torch.no_grad(), warnings.catch_warnings():
        # The tracer warns about spec constants and shape checks: both are fixed per model.
        warnings.simplefilter("ignore", TracerWarning)
        # The legacy (TorchScript) exporter on purpose (the dynamo one needs onnxscript); it
        # warns that it is deprecated.
        warnings.simplefilter("ignore", DeprecationWarning)
        torch.onnx.export(
            wrapper,
            args,
            buf,  # type: ignore[arg-type]  # a file object works; the stub says paths only
            input_names=names,
            output_names=outputs,
            dynamic_axes=dynamic,
            opset_version=OPSET,
            dynamo=False,
        )
    return buf.getvalue()


def _finish(data: bytes, out: Path, spec: InputSpec, heading: str, names: list[str], output: str) -> Path:
    import onnx

    model = onnx.load_from_string(data)
    _drop_branch_output_shapes(model.graph)
    props = {
        "mapkit_version": __version__,
        "beams": str(spec.beams),
        "ring_beams": str(spec.ring_beams),
        "range_min_m": repr(spec.range_min_m),
        "range_max_m": repr(spec.range_max_m),
        "heading": heading,
        "inputs": ",".join(names),
        "output": output,
    }
    for key, value in props.items():
        entry = model.metadata_props.add()
        entry.key, entry.value = key, value
    model.producer_name = "mapkit"
    model.producer_version = __version__
    onnx.checker.check_model(model)
    atomic_write_bytes(out, model.SerializeToString())
    return out


def _drop_branch_output_shapes(graph: Any) -> None:
    """Clear the declared output shapes of ``If`` branches (element types stay).

    The legacy exporter's ``scatter_reduce`` wraps its input in an ``If`` (for 0-d inputs)
    whose branches declare a 1-d output; with a 2-d ring onnxruntime would warn about the
    mismatch on every run. Shapes are optional there; runtimes infer them.
    """
    for node in graph.node:
        for attr in node.attribute:
            for sub in [attr.g] if attr.HasField("g") else list(attr.graphs):
                for out in sub.output:
                    if out.type.HasField("tensor_type"):
                        out.type.tensor_type.ClearField("shape")
                _drop_branch_output_shapes(sub)
