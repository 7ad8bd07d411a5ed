"""Evaluate a localizer on a recording: read, associate, localize, report.

:func:`evaluate_recording` is what ``evaluate BAG --model model.pt --map clean.yaml -o report/``
(method ``net``: the trained pose network) and ``evaluate BAG --map clean.yaml -o report/``
(method ``correlative``: nothing trained, the map alone) run:

1. **Scans** from the bag (:func:`mapkit.recordings.laserscans.read_scans`), in the scanner's beam order.
   When their beams differ from the model's, each model beam takes the nearest recorded beam
   by direction in the robot base frame (mount yaw included) if one lies within half a
   recorded beam spacing (:func:`resample_to_model`); a model beam the recording does not
   cover refuses the bag. ``options.window`` (``--from``, ``--until``, ``--limit``:
   :class:`~mapkit.recordings.window.ScanWindow`) keeps a part of them, chosen on the
   LaserScan stamps exactly as ``mapkit localize`` chooses, before anything else: only those
   scans are associated, localized and reported (summary.json ``options.window`` says which).
   A model trained on some of them (its checkpoint's ``real_scans``, ``mapkit train --real``)
   is refused in one line before any localizing, or, with ``allow_trained_scans``, scores them
   with a warning (summary.json ``options.trained_scans``: how many, from which bags).
2. **Ground truth** of the laser (:func:`mapkit.recordings.trajectories.read_ground_truth`), associated with
   each scan by time (:func:`mapkit.evaluate.groundtruth.associate`: linear position,
   shortest-arc yaw, ``max_dt``), carried into the evaluation map's frame
   (:func:`mapkit.evaluate.groundtruth.ground_truth_frame`, ``gt_in``: as the recording says
   which map's frame it is in, else from the source map with the ``T_clean_source`` that
   ``mapkit clean`` stored), then from the laser to the robot base with
   the recording's mount (``T_map_base = T_map_laser * T_base_laser^-1``): the frame the model
   was trained in (``poses.npy`` is ``T_map_base``).
3. **Localizing** the scans that have ground truth through the
   :class:`~mapkit.localize.interface.Localizer` interface.

   * ``net``: batched (the network's preprocessing is the training code's own). Heading
     ``gt``: each scan is placed on the ring with the ground-truth yaw (the paper's
     assumption of a heading from another sensor).
   * ``correlative``: :func:`mapkit.localize.setup.prepare_localizer` builds the localizer
     for the map and the recording's scanner (no resampling: it takes the recorded beams)
     and calibrates its ``confident`` rule on synthetic scans of the map (or loads a saved
     calibration); refinement surface ``auto``: ``boundary`` for a recording of ``mapkit
     simulate`` (its metadata says which map it drove in), else ``centre``. The scans go
     through :meth:`~mapkit.localize.pipeline.MapLocalizer.localize_parallel` on up to
     ``threads`` spawned workers (one per 100 scans), heading unknown (``--heading gt``
     gives the search the ground-truth yaw instead). A scan it gives no pose is kept, with
     its reason, as a miss in every success rate.

   Latency: scans also go through alone (one scan per call, one thread, in this process),
   for the median and p99: the first :data:`LATENCY_SCANS` for the network, and
   :data:`CORRELATIVE_LATENCY_SCANS` spread evenly over the recording for the correlative
   method (a few seconds on the Intel lab, so an evaluation of it stays near a minute);
   throughput comes from the batched (parallel) pass, workers' start-up included.
4. **Report** (:func:`mapkit.evaluate.report.write_report`): summary.json, errors.csv, TUM
   trajectories, pictures, index.html, written atomically.

Errors are :class:`~mapkit.errors.MapkitError` with one line each; warnings (a model trained
on another scanner whose beams could be resampled, another laser mount) go to ``warn``, and
what it used (device, map, ground truth source and frame; one line each) to ``info``.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from mapkit.errors import MapkitError, UsageError
from mapkit.geometry import se2_compose, se2_inverse, wrap_angle
from mapkit.localize.interface import Localizer
from mapkit.localize.pipeline import workers_for
from mapkit.localize.setup import ALL_METHODS
from mapkit.occupancy.occmap import OccupancyMap, load_map
from mapkit.progress import bar_to
from mapkit.recordings.window import ScanWindow
from mapkit.scans.scanner import ScannerModel

if TYPE_CHECKING:
    from mapkit.evaluate.metrics import LocalizerDecisions

__all__ = [
    "CORRELATIVE_LATENCY_SCANS",
    "LATENCY_SCANS",
    "METHODS",
    "EvaluateOptions",
    "EvaluationError",
    "evaluate_recording",
    "refuse_trained_scans",
    "resample_to_model",
    "resolve_device",
    "resolve_method",
]

#: Scans timed one by one for the latency figures of the network (the first this many).
LATENCY_SCANS = 500
#: The same for the correlative method (20-40 ms a scan on the Intel lab): this many, spread
#: evenly over the recording.
CORRELATIVE_LATENCY_SCANS = 150
#: The methods: the trained network (a full-pose proposer through the shared stages, or the
#: paper's known-heading regression), global correlative matching in the map, and the hybrid
#: (the network first, the correlative search for the scans it leaves unconfident): the
#: localizer's own list, one definition for ``mapkit localize`` and ``evaluate``.
METHODS = ALL_METHODS


class EvaluationError(MapkitError):
    """The recording, model and map do not fit together (one line says how)."""


@dataclass(frozen=True)
class EvaluateOptions:
    scan_topic: str | None = None
    gt_topic: str | None = None
    gt_frame: str = "map"
    base_frame: str = "base_link"
    max_dt_s: float = 0.05
    method: str = "auto"  # "net", "correlative"; auto: net when a model is given, else correlative
    heading: str = "auto"  # "gt" (yaw from ground truth) or "model" (estimated); auto: what the method needs
    gt_in: str = "auto"  # the ground truth's map frame: "map", "source", auto: what the recording says
    device: str = "auto"  # "cpu", "cuda"; auto: cuda when available, else cpu
    batch_size: int = 256
    threads: int | None = None
    check_map: bool = True  # refuse a model trained on another map
    # the correlative method
    surface: str = "auto"  # refinement surface: "centre", "boundary"; auto: boundary for mapkit simulate
    calibration: Path | None = None  # a saved calibration (default: calibrate now)
    calibration_scans: int = 400  # synthetic scans to calibrate the confident rule on
    index: str = "auto"  # the map index (mapkit index): auto (beside the map, if its key), none, or a path
    seed: int = 0  # of the calibration scans
    # which scans of the recording: --from, --until, --limit (default every scan)
    window: ScanWindow = field(default_factory=ScanWindow)
    # score scans the model was trained on (checkpoint["real_scans"], mapkit train --real), with a
    # warning; without it they are refused before any localizing
    allow_trained_scans: bool = False
    # the calibration scans get the effects of this mapkit fit-sensor profile (not with calibration)
    sensor_profile: Path | None = None

    def __post_init__(self) -> None:
        if self.sensor_profile is not None and self.calibration is not None:
            raise UsageError(
                "--sensor-profile says how to calibrate; --calibration loads one already made: give one"
            )
        if not isinstance(self.window, ScanWindow):
            raise UsageError(f"window must be a ScanWindow, got {self.window!r}")
        if not isinstance(self.allow_trained_scans, bool):
            raise UsageError(f"allow_trained_scans must be true or false, got {self.allow_trained_scans!r}")

    def as_dict(self) -> dict[str, Any]:
        d = {k: getattr(self, k) for k in self.__dataclass_fields__}
        d["window"] = self.window.as_dict()
        return d


def resolve_device(name: str) -> str:
    """``auto``, ``cpu`` or ``cuda`` -> ``cpu`` or ``cuda`` (``auto``: cuda when available).

    Raises :class:`UsageError` for ``cuda`` on a machine without CUDA, and for other names.
    """
    import torch

    if name not in ("auto", "cpu", "cuda"):
        raise UsageError(f"--device must be auto, cpu or cuda, got {name!r}")
    available = bool(torch.cuda.is_available())
    if name == "cuda" and not available:
        raise UsageError("CUDA is not available on this machine; use --device cpu")
    if name == "auto":
        return "cuda" if available else "cpu"
    return name


def resample_to_model(
    ranges_m: NDArray[np.float32], recorded: ScannerModel, model: ScannerModel
) -> tuple[NDArray[np.float32], float]:
    """Recorded scans ``(N, B_rec)`` -> ``(N, B_model)`` in the model's beam order.

    Matching is by beam direction in the base frame (``angles + mount yaw``): each model beam
    takes the nearest recorded beam. Returns the resampled ranges and the largest angular
    mismatch (radians). Raises :class:`EvaluationError` when a model beam has no recorded
    beam within half the recorded spacing (the recording's field of view does not cover it).
    """
    rec = np.asarray(recorded.angles_array(), dtype=np.float64) + recorded.T_base_laser.yaw_rad
    want = np.asarray(model.angles_array(), dtype=np.float64) + model.T_base_laser.yaw_rad
    diff = np.abs(wrap_angle(want[:, None] - rec[None, :]))  # (B_model, B_rec)
    nearest = diff.argmin(axis=1)
    miss = diff[np.arange(want.size), nearest]
    spacing = float(np.median(np.abs(np.diff(rec)))) if rec.size > 1 else math.pi
    tol = 0.5 * spacing + 1e-6
    if (miss > tol).any():
        k = int((miss > tol).sum())
        raise EvaluationError(
            f"the recording's scanner ({recorded.beam_count} beams over "
            f"{math.degrees(recorded.fov_rad):.0f} deg) "
            f"does not cover {k} of the model's {model.beam_count} beams "
            f"({math.degrees(model.fov_rad):.0f} deg); train a model for this scanner "
            "(mapkit synth --scanner-from BAG)"
        )
    return np.ascontiguousarray(ranges_m[:, nearest]), float(miss.max())


def resolve_method(method: str, model: object) -> str:
    """``auto``, ``net`` or ``correlative`` -> ``net`` or ``correlative`` (``auto``: ``net`` when
    a model is given, else ``correlative``). Raises :class:`UsageError` for a method that does
    not fit the model argument."""
    if method == "auto":
        return "net" if model is not None else "correlative"
    if method not in METHODS:
        raise UsageError(f"--method must be one of {', '.join(METHODS)}, got {method!r}")
    if method in ("net", "hybrid") and model is None:
        raise UsageError(f"--method {method} needs a model: evaluate BAG --method {method} --model model.pt")
    if method in ("correlative", "retrieval") and model is not None:
        raise UsageError(f"--model is for --method net or hybrid; {method} needs only --map")
    return method


def is_proposer(path: Path) -> bool:
    """Whether the checkpoint at ``path`` is a full-pose proposal model (it goes through the
    shared stages) rather than the paper's known-heading regression."""
    from mapkit.train.checkpoint import load_checkpoint

    return load_checkpoint(path).get("kind") == "proposer"


def _same_beams(a: ScannerModel, b: ScannerModel) -> bool:
    if a.beam_count != b.beam_count:
        return False
    da = np.asarray(a.angles_array()) + a.T_base_laser.yaw_rad
    db = np.asarray(b.angles_array()) + b.T_base_laser.yaw_rad
    return bool(np.all(np.abs(wrap_angle(da - db)) < 1e-6))


def trained_scans_record(
    ckpt: dict[str, Any],
    model: str,
    stamps_ns: NDArray[np.int64],
    ranges_m: NDArray[np.float32],
    opts: EvaluateOptions,
    warn: Callable[[str], None] | None,
) -> dict[str, Any]:
    """Refuse (one line) to score ``model`` on scans of the window it was trained on, unless
    ``opts.allow_trained_scans`` (then one warning line); the summary's ``trained_scans``
    record (:func:`mapkit.scans.scanids.check_trained_scans`)."""
    from mapkit.scans.scanids import check_trained_scans

    return check_trained_scans(
        ckpt.get("real_scans"), model, stamps_ns, ranges_m, allow=opts.allow_trained_scans, warn=warn
    )


def refuse_trained_scans(bag: str | Path, model: str | Path, opts: EvaluateOptions) -> None:
    """:func:`trained_scans_record`'s refusal alone, before several methods run on ``bag``
    (``evaluate --method correlative,net``): the window's scans are read only when the model's
    checkpoint records real scans; nothing is said when they are allowed (each method's run
    warns)."""
    from mapkit.recordings.laserscans import read_scans
    from mapkit.train.checkpoint import load_checkpoint

    ckpt = load_checkpoint(Path(model))
    if not ckpt.get("real_scans") or opts.allow_trained_scans:
        return
    scans = read_scans(bag, opts.scan_topic, base_frame=opts.base_frame)
    kept = opts.window.select(scans.stamp_ns)
    trained_scans_record(ckpt, str(model), scans.stamp_ns[kept], scans.ranges_m[kept], opts, None)


def evaluate_recording(
    bag: str | Path,
    model: str | Path | Localizer | None,
    out_dir: str | Path,
    *,
    map_path: str | Path | None = None,
    options: EvaluateOptions | None = None,
    force: bool = False,
    progress: bool = True,
    warn: Callable[[str], None] | None = None,
    info: Callable[[str], None] | None = None,
) -> Any:
    """Run the whole evaluation (module docstring) and return the written report
    (:class:`mapkit.evaluate.report.Report`: ``out_dir``, ``files``, ``summary``).

    ``model`` is a checkpoint path (the pose network, checked against ``map_path``), or any
    :class:`~mapkit.localize.interface.Localizer` (then ``map_path`` is required and not
    checked), for the method ``net``; ``None`` for the method ``correlative`` (then
    ``map_path`` is required). ``options.method`` ``auto`` picks by that.
    Missing parent directories of ``out_dir`` are created when the report is written.
    """
    from mapkit.evaluate.groundtruth import REASONS, associate, ground_truth_frame, to_clean_frame
    from mapkit.evaluate.metrics import ScanResults
    from mapkit.evaluate.report import ReportSources, write_report
    from mapkit.fileio import check_writable
    from mapkit.recordings.laserscans import read_scans
    from mapkit.recordings.trajectories import read_ground_truth, read_map_frame
    from mapkit.scans.synth import grid_sha256

    opts = options or EvaluateOptions()
    say = warn or (lambda _m: None)
    tell = info or (lambda _m: None)
    bag, out_dir = Path(bag), Path(out_dir)
    if opts.max_dt_s < 0 or not math.isfinite(opts.max_dt_s):
        raise UsageError(f"--max-dt must be a finite number of seconds >= 0, got {opts.max_dt_s}")
    method = resolve_method(opts.method, model)
    if opts.heading not in ("auto", "gt", "model"):
        raise UsageError(f"--heading must be auto, gt or model, got {opts.heading!r}")
    ckpt: dict[str, Any] | None = None
    if method in ("net", "hybrid") and isinstance(model, (str, Path)):
        from mapkit.train.checkpoint import load_checkpoint

        ckpt = load_checkpoint(Path(model))  # read once: its kind picks the path, its dataset the map
    proposer = ckpt is not None and ckpt.get("kind") == "proposer"
    staged = method in ("correlative", "hybrid", "retrieval") or (method == "net" and proposer)
    if method == "hybrid" and not proposer:
        raise UsageError(f"--method hybrid: {model}: not a full-pose model (trained with the heading known)")
    device = resolve_device(opts.device) if method == "net" and not staged else None
    if staged:
        from mapkit.localize.calibrate import calibration_options
        from mapkit.localize.setup import surface_for

        surface_for(opts.surface, False)  # a bad --surface is refused before any work
        if opts.calibration is None:  # refuses bad counts and a bad profile before any work
            calibration_options(opts.calibration_scans, opts.seed, opts.sensor_profile)
        if map_path is None:
            raise UsageError(f"--method {method} needs the map: evaluate BAG --map map.yaml")
    # refuse an existing report, or one below a file, before any work
    check_writable(out_dir, force=force)

    model_path: Path | None = None
    loc: Localizer | None = None
    trained_map: dict[str, Any] | None = None
    if staged and ckpt is not None:
        model_path = Path(str(model))
        trained_map = ckpt["dataset_meta"].get("map", {})
    elif isinstance(model, (str, Path)):
        from mapkit.train.infer import NetLocalizer

        model_path = Path(model)
        net = NetLocalizer.from_checkpoint(model_path, device=device or "cpu", batch_size=opts.batch_size)
        trained_map = net.meta["dataset_meta"].get("map", {})
        loc = net
    elif model is not None:
        loc = model
    picked = ""
    if map_path is None:
        if trained_map is None or not trained_map.get("path"):
            raise UsageError("no --map given and the model does not record its map")
        map_path = Path(trained_map["path"])
        if not map_path.exists():
            raise UsageError(f"the model's map {map_path} is not there any more; pass --map")
        picked = " (the map the model was trained on)"
    m: OccupancyMap = load_map(map_path)
    if trained_map is not None and grid_sha256(m) != trained_map.get("grid_sha256"):
        msg = f"the model {model_path} was trained on another map ({trained_map.get('path')}), not {map_path}"
        if opts.check_map:
            raise EvaluationError(msg + " (use --ignore-map-mismatch to evaluate anyway)")
        say("warning: " + msg)
    if staged and opts.calibration is not None:
        from mapkit.localize.calibrate import Calibration

        # refused early: before reading the bag
        if Calibration.load(opts.calibration).map_sha256 != grid_sha256(m):
            raise EvaluationError(
                f"{opts.calibration}: calibrated for another map (its grid checksum differs)"
            )

    heading = opts.heading
    if loc is not None:
        if heading == "auto":
            heading = "gt" if loc.needs_yaw else "model"
        if heading == "model" and loc.needs_yaw:
            raise UsageError(
                "this model was trained with the heading known and cannot estimate it: use --heading gt"
            )
    elif heading == "auto":
        heading = "model"  # the correlative method estimates the heading: unknown by default

    map_frame = read_map_frame(bag)
    frame = ground_truth_frame(m, map_frame, opts.gt_in, map_name=str(map_path))
    if device is not None:
        tell(f"device  {device}")
    tell(f"map     {map_path}{picked}")

    scans = read_scans(bag, opts.scan_topic, base_frame=opts.base_frame, progress=progress)
    if len(scans) == 0:
        raise EvaluationError(f"{bag}: the topic {scans.topic} holds no scans")
    # the window on the LaserScan stamps, as mapkit localize picks it: the same scans
    kept = opts.window.select(scans.stamp_ns)  # an empty window: one line, before any work
    window_doc = opts.window.record(scans.stamp_ns, kept)
    tell(f"scans   {scans.topic}: {opts.window.used(scans.stamp_ns, kept)}")
    if kept.size < len(scans):
        scans = dataclasses.replace(
            scans,
            stamp_ns=scans.stamp_ns[kept],
            log_time_ns=scans.log_time_ns[kept],
            ranges_m=scans.ranges_m[kept],
        )
    trained_scans: dict[str, Any] | None = None
    if ckpt is not None:  # no scoring a model on the scans it trained on (mapkit train --real)
        trained_scans = trained_scans_record(ckpt, str(model), scans.stamp_ns, scans.ranges_m, opts, say)
    ranges = scans.ranges_m
    if loc is not None:
        model_scanner = loc.scanner
        if not _same_beams(scans.scanner, model_scanner):
            ranges, mismatch = resample_to_model(ranges, scans.scanner, model_scanner)
            say(
                f"warning: the recording's beams ({scans.scanner.beam_count}) differ from the model's "
                f"({model_scanner.beam_count}); resampled to the nearest beam "
                f"(up to {math.degrees(mismatch):.2f} deg off)"
            )
        dxy = np.hypot(
            scans.scanner.T_base_laser.x_m - model_scanner.T_base_laser.x_m,
            scans.scanner.T_base_laser.y_m - model_scanner.T_base_laser.y_m,
        )
        if dxy > 0.01:
            say(f"warning: the recording's laser mount differs from the model's by {dxy * 100:.0f} cm")
    else:
        from mapkit.localize.decide import DecisionRule

        need = DecisionRule().min_returns
        if scans.scanner.beam_count < need:
            raise UsageError(
                f"the scanner on {scans.topic} has {scans.scanner.beam_count} beams; a scan needs at "
                f"least {need} returns to be localized in a map, so none of its scans could be"
            )

    traj = read_ground_truth(
        bag,
        topic=opts.gt_topic,
        gt_frame=opts.gt_frame,
        scan_topic=scans.topic,
        target_frame=scans.frame_id,  # known: no second look at the first scan
        base_frame=opts.base_frame,
        progress=progress,
    )
    tell(f"truth   {traj.source}")
    tell(f"frame   {frame.text}")
    assoc = associate(scans.stamp_ns, traj, round(opts.max_dt_s * 1e9))
    if assoc.n_valid == 0:
        counts = ", ".join(f"{k}: {v}" for k, v in assoc.reason_counts().items())
        raise EvaluationError(
            f"{bag}: no scan has ground truth within --max-dt {opts.max_dt_s:g} s ({traj.source}; {counts})"
        )
    T_map_laser = to_clean_frame(assoc.xy_yaw, frame.T_map_gt)  # (N, 3), NaN where no ground truth
    gt_base = se2_compose(T_map_laser, se2_inverse(scans.scanner.T_base_laser.as_array()))
    reasons = ["" if ok else REASONS[int(c)] for ok, c in zip(assoc.valid, assoc.reason, strict=True)]
    rows = np.flatnonzero(assoc.valid)
    yaw = gt_base[rows, 2] if heading == "gt" else None

    decisions: LocalizerDecisions | None = None
    if loc is not None:
        run = _localize_net(loc, ranges, rows, yaw, opts, progress)
    else:
        run, decisions = _localize_staged(
            method, model_path, m, scans.scanner, ranges, rows, yaw, gt_base, opts, map_frame is not None,
            progress, say, tell,
        )  # fmt: skip
    est = run.est
    if heading == "gt":
        est[rows, 2] = np.nan  # not estimated: the report measures no heading error
    results = ScanResults(
        stamps_ns=scans.stamp_ns,
        gt_poses=gt_base,
        est_poses=est,
        skip_reasons=tuple(reasons),
        heading_mode="gt" if heading == "gt" else "model",
        latency_s=run.latency_s,
        total_inference_s=run.total_s,
        decisions=decisions,
    )
    opt_doc = {
        **opts.as_dict(),
        "method_resolved": method,
        "heading_resolved": heading,
        "scan_topic_resolved": scans.topic,
        "ground_truth": traj.source,
        "ground_truth_frame": frame.text,
        "gt_in_resolved": frame.used,
        "poses": "T_map_base: robot base in the map frame (ground truth carried from the laser "
        "with the recording's mount)",
        "window": window_doc,
        "trained_scans": trained_scans,
        **run.options,
    }
    if device is not None:
        opt_doc["device_resolved"] = device
    return write_report(
        out_dir,
        results,
        m,
        sources=ReportSources(model_path=model_path, map_path=Path(map_path), bag_path=bag),
        options=opt_doc,
        force=force,
        ranges_m=ranges,
        scanner=scans.scanner if loc is None else loc.scanner,
    )


@dataclass(frozen=True)
class _Run:
    """What localizing gave: ``(N, 3)`` estimates (NaN rows where none), ``(N,)`` one-scan
    latencies (NaN where not timed), the batched pass's time, and options to record."""

    est: NDArray[np.float64]
    latency_s: NDArray[np.float64]
    total_s: float
    options: dict[str, Any]


def _localize_net(
    loc: Localizer,
    ranges: NDArray[np.float32],
    rows: NDArray[np.intp],
    yaw: NDArray[np.float64] | None,
    opts: EvaluateOptions,
    progress: bool,
) -> _Run:
    """The network (or any given Localizer): batched in chunks, then the latency probe."""
    import torch
    from tqdm import tqdm

    from mapkit.threads import choose_threads

    n = ranges.shape[0]
    torch.set_num_threads(choose_threads(opts.threads))
    est = np.full((n, 3), np.nan)
    total_s = 0.0
    chunk = 2048  # scans per progress step (the localizer batches inside)
    with tqdm(total=rows.size, unit="scan", desc="localize", disable=not progress, leave=False) as bar:
        for start in range(0, rows.size, chunk):
            part = rows[start : start + chunk]
            t0 = time.perf_counter()
            hyp = loc.localize(ranges[part], yaw_rad=None if yaw is None else yaw[start : start + chunk])
            total_s += time.perf_counter() - t0
            est[part] = hyp.best()
            bar.update(part.size)
    latency = np.full(n, np.nan)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        for k, i in enumerate(rows[:LATENCY_SCANS]):
            t1 = time.perf_counter()
            loc.localize(ranges[i : i + 1], yaw_rad=None if yaw is None else yaw[k : k + 1])
            latency[i] = time.perf_counter() - t1
    finally:
        torch.set_num_threads(threads)
    return _Run(est, latency, total_s, {"batched_inference_threads": threads})


def _localize_staged(
    method: str,
    model_path: Path | None,
    m: OccupancyMap,
    scanner: ScannerModel,
    ranges: NDArray[np.float32],
    rows: NDArray[np.intp],
    yaw: NDArray[np.float64] | None,
    gt_base: NDArray[np.float64],
    opts: EvaluateOptions,
    simulated: bool,
    progress: bool,
    say: Callable[[str], None],
    tell: Callable[[str], None],
) -> tuple[_Run, LocalizerDecisions]:
    """A localizer of the shared stages (``correlative``, ``net`` with a full-pose model,
    ``hybrid``): prepared (calibrated) for the map and the recording's scanner, run on worker
    processes, then the latency probe in this process."""
    from functools import partial

    from tqdm import tqdm

    from mapkit.evaluate.metrics import CalibrationFigures, LocalizerDecisions
    from mapkit.localize.calibrate import calibration_options
    from mapkit.localize.index import find_index, index_key
    from mapkit.localize.setup import prepare_localizer, surface_for
    from mapkit.threads import choose_threads

    n = ranges.shape[0]
    surface = surface_for(opts.surface, simulated)
    why = "given"
    if opts.surface == "auto":
        why = "auto: recorded by mapkit simulate" if simulated else "auto: a real recording"
    what = method if model_path is None else f"{method} ({model_path})"
    tell(f"method  {what}, refinement surface {surface} ({why})")
    threads = choose_threads(opts.threads)
    key = partial(
        index_key, m, scanner, method=method, surface=surface, calibration_scans=opts.calibration_scans,
        seed=opts.seed, sensor_profile=opts.sensor_profile, model=model_path,
    )  # fmt: skip
    index = find_index(m, opts.index, key, tell)
    cal_opts = (
        None
        if opts.calibration is not None or index is not None
        else calibration_options(opts.calibration_scans, opts.seed, opts.sensor_profile, scanner)
    )
    n_cal = cal_opts.n_scans if cal_opts is not None else 0
    with tqdm(
        total=n_cal, unit="scan", desc="calibrate", disable=not progress or cal_opts is None, leave=False
    ) as bar:
        loc, cal = prepare_localizer(
            m,
            scanner,
            surface=surface,
            calibration=opts.calibration,
            calibration_options=cal_opts,
            workers=threads,
            progress=bar_to(bar),
            method=method,
            model=model_path,
            index=index,
        )
    source = f"loaded from {opts.calibration}" if opts.calibration is not None else "calibrated now"
    if opts.calibration is None and index is not None:
        source = "from the map index"
    figures = CalibrationFigures.from_calibration(cal, source)
    tell(
        f"calib   {source} on {cal.n_scans} synthetic scans: {100 * cal.coverage:.1f} % confident at "
        f"{100 * cal.precision:.1f} % precision ({cal.rule.confidence_text()})"
    )
    if not cal.reached:
        say(
            f"warning: the calibration did not reach {100 * cal.target_precision:.1f} % precision on "
            "the synthetic scans; the strictest rule was taken (confident flags are few)"
        )
    workers = workers_for(rows.size, threads)
    r = np.asarray(ranges[rows], dtype=np.float64)
    t0 = time.perf_counter()
    with tqdm(total=rows.size, unit="scan", desc="localize", disable=not progress, leave=False) as bar:
        hyp = loc.localize_parallel(r, yaw_rad=yaw, workers=workers, progress=bar_to(bar))
    total_s = time.perf_counter() - t0
    est = np.full((n, 3), np.nan)
    est[rows] = hyp.best()
    # the ground truth scored like the estimates: a miss whose ground truth explains the scan
    # worse than the estimate points at the ground truth (e.g. stamps lagging in fast turns)
    gt_score = loc.scorer.score(r, gt_base[rows][:, None, :], threads=threads)[:, 0]
    decisions = LocalizerDecisions.from_hypotheses(hyp, rows, n, calibration=figures, gt_score=gt_score)
    # latency: one scan per call, one thread, this process; spread over the recording
    k = min(rows.size, CORRELATIVE_LATENCY_SCANS)
    pick = np.unique(np.linspace(0, rows.size - 1, k).round().astype(np.intp)) if k else rows[:0]
    latency = np.full(n, np.nan)
    for j in pick.tolist():
        i = int(rows[j])
        t1 = time.perf_counter()
        loc.localize(r[j : j + 1], yaw_rad=None if yaw is None else yaw[j : j + 1])
        latency[i] = time.perf_counter() - t1
    doc = {
        "surface_resolved": surface,
        "calibration_resolved": source,
        "localize_workers": workers,
        "latency_scans": int(pick.size),
    }
    return _Run(est, latency, total_s, doc), decisions
