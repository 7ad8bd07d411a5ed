"""The pose network as a :class:`mapkit.localize.interface.Localizer`: batched inference from raw ranges.

Uses the one preprocessing function training uses (:func:`mapkit.train.preprocess.preprocess_ranges`)
and the checkpoint's target normalization, so a scan goes in as metres and a pose comes out
in metres, exactly as during validation::

    loc = NetLocalizer.from_checkpoint("model.pt")
    hyp = loc.localize(ranges_m, yaw_rad=yaw)          # known-heading model: yaw required
    xy_yaw = hyp.best()                                # (N, 3) T_map_base
"""

from __future__ import annotations

import math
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

__all__ = ["PROPOSER_BACKENDS", "NetLocalizer", "NetProposer"]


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


#: Two proposals this close are one: the refinement takes both to the same pose.
SAME_XY_M = 0.2
SAME_YAW_RAD = math.radians(5.0)


#: The forward pass of :class:`NetProposer`: ``auto`` is onnxruntime for calls of up to
#: :data:`ONNX_MAX_BATCH` scans and torch for larger ones (torch where onnxruntime does not import).
PROPOSER_BACKENDS = ("auto", "torch", "onnx")

#: ``backend="auto"``: the most scans per call that go through onnxruntime. Measured on an
#: Intel-size proposer, one thread (docs/training.md): onnxruntime is faster per scan up to
#: 32 scans a call (1 scan: 1.8 against 5.7 ms; 32: 0.41 against 0.55 ms a scan), even at 64,
#: torch faster at 256 (0.31 against 0.38 ms a scan).
ONNX_MAX_BATCH = 32

#: ONNX graphs of proposers exported in this process, by (checkpoint, size, mtime, k): a second
#: NetProposer of the same checkpoint, and one unpickled in a worker (the graph travels in its
#: state), only builds its session. In memory only, the last few.
_GraphKey = tuple[str, int, int, int]
_GRAPHS: dict[_GraphKey, bytes] = {}
_GRAPHS_KEPT = 4


def _import_onnxruntime() -> Any:
    """The onnxruntime module, or the reason it does not import (one line)."""
    try:
        import onnxruntime
    except (ImportError, OSError) as err:  # OSError: a shared library that does not load
        return str(err).splitlines()[0] if str(err) else type(err).__name__
    return onnxruntime


class NetProposer:
    """The full-pose network as the proposal stage of :class:`~mapkit.localize.pipeline.MapLocalizer`.

    One forward pass per scan (or per chunk, :meth:`propose_batch`) gives the ``k`` most
    probable place-and-heading classes with their offsets; proposals whose probability is
    under ``min_ratio`` times the best one's are dropped (they rarely win and each costs a
    refinement). Returns laser poses ``T_map_laser`` as the protocol asks.

    The forward pass runs in PyTorch or in onnxruntime (``backend``): for ``onnx`` and
    ``auto`` the checkpoint is exported once, at construction, to an in-memory ONNX graph
    with the preprocessing and the decoding inside (:func:`mapkit.train.export.proposer_graph`,
    the graph of ``mapkit export``); one scan per call it runs several times faster there on
    one CPU thread, large batches are faster in torch, so ``auto`` picks by the call's size
    (:data:`ONNX_MAX_BATCH`, :meth:`engine_for`). Both give the same proposals (within 1e-4 m,
    1e-5 rad and 1e-4 in probability, in the same order but where two places tie within
    float32 rounding at the cut of the ``k`` best). A proposer pickles as its arguments and
    the graph, and rebuilds its network and session in a worker process without exporting.

    Args:
        path: a proposer checkpoint (:mod:`mapkit.train.proposer`).
        scanner: the scans' scanner (its mount turns base poses into laser poses).
        k: proposals per scan at most.
        min_ratio: drop proposals below this share of the best one's probability.
        mass: keep only the fewest best proposals that hold this share of the probability of
            the ``k`` (1: all ``k``).
        threads: CPU threads of the forward pass (torch threads, or onnxruntime's intra-op
            threads; 1: one scan per call is cheapest on one thread).
        backend: ``auto`` (onnxruntime for small calls where it imports, torch otherwise),
            ``torch`` or ``onnx`` (onnxruntime for every call; a :class:`UsageError` where
            it does not import).
    """

    def __init__(
        self,
        path: str | Path,
        scanner: ScannerModel,
        *,
        k: int = 8,
        min_ratio: float = 0.02,
        mass: float = 1.0,
        threads: int = 1,
        backend: str = "auto",
    ) -> None:
        from mapkit.train.proposer import load_proposer

        if k < 1:
            raise UsageError(f"proposals per scan must be >= 1, got {k}")
        if isinstance(threads, bool) or not isinstance(threads, int) or threads < 1:
            raise UsageError(f"proposer threads must be an integer >= 1, got {threads!r}")
        if backend not in PROPOSER_BACKENDS:
            choices = ", ".join(PROPOSER_BACKENDS)
            raise UsageError(f"proposer backend must be one of {choices}, got {backend!r}")
        ort = _import_onnxruntime() if backend != "torch" else None
        if backend == "onnx" and isinstance(ort, str):
            raise UsageError(f"the onnx proposer backend needs onnxruntime, which does not import: {ort}")
        self.path = Path(path)
        self.net, self.spec, _ = load_proposer(path)
        if self.spec.beams != scanner.beam_count:
            raise UsageError(
                f"{path}: the model was trained for {self.spec.beams} beams, "
                f"the scans have {scanner.beam_count}"
            )
        self.scanner = scanner
        self.k = min(k, self.net.grid.n_classes)
        self.min_ratio = float(min_ratio)
        self.mass = float(mass)
        self.threads = threads
        self.requested_backend = backend
        #: the backend in use: ``torch``, ``onnx`` or ``auto`` (both, by the call's size);
        #: ``auto`` without onnxruntime is ``torch``
        self.backend = "torch" if ort is None or isinstance(ort, str) else backend
        self._T_base_laser = scanner.T_base_laser.as_array()
        self._graph: tuple[_GraphKey, bytes] | None = None  # (cache key, graph)
        self._session: Any = None
        if self.backend != "torch":
            self._graph = self._onnx_graph()
            self._session = self._onnx_session(ort, self._graph[1])

    def engine_for(self, n_scans: int) -> str:
        """Where a call of ``n_scans`` scans runs its forward pass: ``torch`` or ``onnx``."""
        if self.backend == "auto":
            return "onnx" if n_scans <= ONNX_MAX_BATCH else "torch"
        return self.backend

    def _graph_key(self) -> _GraphKey:
        st = self.path.stat()
        return (str(self.path.resolve()), st.st_size, st.st_mtime_ns, self.k)

    def _onnx_graph(self) -> tuple[_GraphKey, bytes]:
        """This checkpoint's ONNX graph for ``k`` proposals (and its cache key): exported once per process."""
        key = self._graph_key()
        graph = _GRAPHS.get(key)
        if graph is None:  # torch's exporter imports onnx (seconds: docs/training.md): only here
            from mapkit.train.export import proposer_graph

            graph = proposer_graph(self.net, self.spec, self.k)
        _remember_graph(key, graph)
        return key, graph

    def _onnx_session(self, ort: Any, graph: bytes) -> Any:
        so = ort.SessionOptions()
        so.intra_op_num_threads = self.threads
        so.inter_op_num_threads = 1
        so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        # between two calls the localizer refines and scores: threads spinning for the next
        # call would take the cores those stages (and other workers) run on
        so.add_session_config_entry("session.intra_op.allow_spinning", "0")
        return ort.InferenceSession(graph, so, providers=["CPUExecutionProvider"])

    def __getstate__(self) -> dict[str, Any]:
        return {"path": self.path, "scanner": self.scanner, "k": self.k, "min_ratio": self.min_ratio,
                "mass": self.mass, "threads": self.threads, "backend": self.requested_backend,
                "graph": self._graph}  # fmt: skip

    def __setstate__(self, state: dict[str, Any]) -> None:
        if state.get("graph") is not None:  # the worker skips the export (its key: the same file)
            _remember_graph(*state["graph"])
        self.__init__(  # type: ignore[misc]
            state["path"],
            state["scanner"],
            k=state["k"],
            min_ratio=state["min_ratio"],
            mass=state["mass"],
            threads=state["threads"],
            backend=state.get("backend", "auto"),
        )

    @torch.inference_mode()
    def proposals(self, ranges_m: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Scans ``(N, B)`` -> ``(probabilities (N, k), base poses (N, k, 3))``, best first."""
        r = np.ascontiguousarray(ranges_m, dtype=np.float32)
        if r.ndim != 2 or r.shape[1] != self.spec.beams:
            raise UsageError(f"the proposer expects scans of {self.spec.beams} beams, got shape {r.shape}")
        if r.shape[0] == 0:
            return np.zeros((0, self.k)), np.zeros((0, self.k, 3))
        if self.engine_for(r.shape[0]) == "onnx":
            poses, p = self._session.run(["poses", "scores"], {"ranges": r})
            return np.asarray(p, dtype=np.float64), np.asarray(poses, dtype=np.float64)
        if torch.get_num_threads() != self.threads:
            torch.set_num_threads(self.threads)
        x = torch.from_numpy(preprocess_ranges(r, self.spec))
        p, poses = self.net.propose(x, self.k)
        return p.numpy().astype(np.float64), poses.numpy()

    def _laser(self, prob: NDArray[np.float64], base: NDArray[np.float64]) -> NDArray[np.float64]:
        """The kept proposals as laser poses: above ``min_ratio`` of the best, and none within
        ``SAME_XY_M`` and ``SAME_YAW_RAD`` of a better one (both would refine to one pose)."""
        from mapkit.geometry import se2_compose, wrap_angle

        keep: list[int] = []
        cand = np.flatnonzero(prob >= self.min_ratio * prob[0])
        if self.mass < 1.0:  # the fewest proposals that hold `mass` of the probability
            held = np.cumsum(prob[cand]) / max(float(prob.sum()), 1e-12)
            cand = cand[: int(np.searchsorted(held, self.mass)) + 1]
        for i in cand.tolist():
            d_xy = np.hypot(base[keep, 0] - base[i, 0], base[keep, 1] - base[i, 1])
            d_yaw = np.abs(wrap_angle(base[keep, 2] - base[i, 2]))
            if not np.any((d_xy < SAME_XY_M) & (d_yaw < SAME_YAW_RAD)):
                keep.append(i)
        return np.asarray(se2_compose(base[keep], self._T_base_laser), dtype=np.float64)

    def propose(
        self, points_laser_m: NDArray[np.float64], yaw_rad: float | None, ranges_m: NDArray[np.float64]
    ) -> NDArray[np.float64]:
        prob, base = self.proposals(np.asarray(ranges_m)[None, :])
        return self._laser(prob[0], base[0])

    def propose_batch(
        self, ranges_m: NDArray[np.float64], yaw_rad: NDArray[np.float64] | None
    ) -> list[NDArray[np.float64]]:
        prob, base = self.proposals(ranges_m)
        return [self._laser(prob[i], base[i]) for i in range(prob.shape[0])]


def _remember_graph(key: _GraphKey, graph: bytes) -> None:
    _GRAPHS.pop(key, None)
    _GRAPHS[key] = graph  # the newest last
    while len(_GRAPHS) > _GRAPHS_KEPT:
        del _GRAPHS[next(iter(_GRAPHS))]
