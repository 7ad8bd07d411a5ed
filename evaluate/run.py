"""Evaluate a trained localizer on a recording: read, associate, localize, report.

:func:`evaluate_recording` is what ``evaluate BAG --model model.pt --map clean.yaml -o report/``
runs:

1. **Scans** from the bag (:func:`mapkit.recordings.laserscans.read_scans`), in the scanner's beam order.
   When their beams differ from the model's, each model beam takes the nearest recorded beam
   by direction in the robot base frame (mount yaw included) if one lies within half a
   recorded beam spacing (:func:`resample_to_model`); a model beam the recording does not
   cover refuses the bag.
2. **Ground truth** of the laser (:func:`mapkit.recordings.trajectories.read_ground_truth`), associated with
   each scan by time (:func:`mapkit.evaluate.groundtruth.associate`: linear position,
   shortest-arc yaw, ``max_dt``), carried into the evaluation map's frame
   (:func:`mapkit.evaluate.groundtruth.ground_truth_frame`, ``gt_in``: as the recording says
   which map's frame it is in, else from the source map with the ``T_clean_source`` that
   ``mapkit clean`` stored), then from the laser to the robot base with
   the recording's mount (``T_map_base = T_map_laser * T_base_laser^-1``): the frame the model
   was trained in (``poses.npy`` is ``T_map_base``).
3. **Localizing** the scans that have ground truth, batched, through the
   :class:`~mapkit.localize.interface.Localizer` interface (the network's preprocessing is the training
   code's own). Heading ``gt``: each scan is placed on the ring with the ground-truth yaw (the
   paper's assumption of a heading from another sensor). Latency: every localized scan also
   goes through alone (one scan per call, one thread), for the median and p99; throughput
   comes from the batched pass.
4. **Report** (:func:`mapkit.evaluate.report.write_report`): summary.json, errors.csv, TUM
   trajectories, pictures, index.html, written atomically.

Errors are :class:`~mapkit.errors.MapkitError` with one line each; warnings (a model trained
on another scanner whose beams could be resampled, another laser mount) go to ``warn``, and
what it used (device, map, ground truth source and frame; one line each) to ``info``.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from mapkit.errors import MapkitError, UsageError
from mapkit.geometry import se2_compose, se2_inverse, wrap_angle
from mapkit.localize.interface import Localizer
from mapkit.occupancy.occmap import OccupancyMap, load_map
from mapkit.scans.scanner import ScannerModel

__all__ = ["EvaluateOptions", "EvaluationError", "evaluate_recording", "resample_to_model", "resolve_device"]

#: Scans timed one by one for the latency figures (all of them up to this many).
LATENCY_SCANS = 500


class EvaluationError(MapkitError):
    """The recording, model and map do not fit together (one line says how)."""


@dataclass(frozen=True)
class EvaluateOptions:
    scan_topic: str | None = None
    gt_topic: str | None = None
    gt_frame: str = "map"
    base_frame: str = "base_link"
    max_dt_s: float = 0.05
    heading: str = "auto"  # "gt" (yaw from ground truth) or "model"; auto: what the model needs
    gt_in: str = "auto"  # the ground truth's map frame: "map", "source", auto: what the recording says
    device: str = "auto"  # "cpu", "cuda"; auto: cuda when available, else cpu
    batch_size: int = 256
    threads: int | None = None
    check_map: bool = True  # refuse a model trained on another map

    def as_dict(self) -> dict[str, Any]:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}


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


def _same_beams(a: ScannerModel, b: ScannerModel) -> bool:
    if a.beam_count != b.beam_count:
        return False
    da = np.asarray(a.angles_array()) + a.T_base_laser.yaw_rad
    db = np.asarray(b.angles_array()) + b.T_base_laser.yaw_rad
    return bool(np.all(np.abs(wrap_angle(da - db)) < 1e-6))


def evaluate_recording(
    bag: str | Path,
    model: str | Path | Localizer,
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
    :class:`~mapkit.localize.interface.Localizer` (then ``map_path`` is required and not checked).
    Missing parent directories of ``out_dir`` are created when the report is written.
    """
    import torch

    from mapkit.evaluate.groundtruth import REASONS, associate, ground_truth_frame, to_clean_frame
    from mapkit.evaluate.metrics import ScanResults
    from mapkit.evaluate.report import ReportSources, write_report
    from mapkit.fileio import check_writable
    from mapkit.recordings.laserscans import read_scans
    from mapkit.recordings.trajectories import read_ground_truth, read_map_frame
    from mapkit.scans.synth import grid_sha256
    from mapkit.threads import choose_threads
    from mapkit.train.infer import NetLocalizer

    opts = options or EvaluateOptions()
    say = warn or (lambda _m: None)
    tell = info or (lambda _m: None)
    bag, out_dir = Path(bag), Path(out_dir)
    if opts.max_dt_s < 0 or not math.isfinite(opts.max_dt_s):
        raise UsageError(f"--max-dt must be a finite number of seconds >= 0, got {opts.max_dt_s}")
    device = resolve_device(opts.device)
    # refuse an existing report, or one below a file, before any work
    check_writable(out_dir, force=force)

    model_path: Path | None = None
    loc: Localizer
    trained_map: dict[str, Any] | None = None
    if isinstance(model, (str, Path)):
        model_path = Path(model)
        net = NetLocalizer.from_checkpoint(model_path, device=device, batch_size=opts.batch_size)
        trained_map = net.meta["dataset_meta"].get("map", {})
        loc = net
    else:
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

    heading = opts.heading
    if heading == "auto":
        heading = "gt" if loc.needs_yaw else "model"
    if heading not in ("gt", "model"):
        raise UsageError(f"--heading must be gt or model, got {opts.heading!r}")
    if heading == "model" and loc.needs_yaw:
        raise UsageError(
            "this model was trained with the heading known and cannot estimate it: use --heading gt"
        )

    frame = ground_truth_frame(m, read_map_frame(bag), opts.gt_in, map_name=str(map_path))
    if model_path is not None:
        tell(f"device  {device}")
    tell(f"map     {map_path}{picked}")

    scans = read_scans(bag, opts.scan_topic, base_frame=opts.base_frame, progress=progress)
    if len(scans) == 0:
        raise EvaluationError(f"{bag}: the topic {scans.topic} holds no scans")
    model_scanner = loc.scanner
    ranges = scans.ranges_m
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

    torch.set_num_threads(choose_threads(opts.threads))
    rows = np.flatnonzero(assoc.valid)
    yaw = gt_base[rows, 2] if heading == "gt" else None
    est = np.full((len(scans), 3), np.nan)
    from tqdm import tqdm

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
    if heading == "gt":
        est[rows, 2] = np.nan  # not estimated: the report measures no heading error
    latency = np.full(len(scans), np.nan)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        for i in rows[:LATENCY_SCANS]:
            t1 = time.perf_counter()
            loc.localize(ranges[i : i + 1], yaw_rad=None if yaw is None else gt_base[i : i + 1, 2])
            latency[i] = time.perf_counter() - t1
    finally:
        torch.set_num_threads(threads)
    results = ScanResults(
        stamps_ns=scans.stamp_ns,
        gt_poses=gt_base,
        est_poses=est,
        skip_reasons=tuple(reasons),
        heading_mode="gt" if heading == "gt" else "model",
        latency_s=latency,
        total_inference_s=total_s,
    )
    opt_doc = {
        **opts.as_dict(),
        "heading_resolved": heading,
        "scan_topic_resolved": scans.topic,
        "ground_truth": traj.source,
        "ground_truth_frame": frame.text,
        "gt_in_resolved": frame.used,
        "device_resolved": device,
        "poses": "T_map_base: robot base in the map frame (ground truth carried from the laser "
        "with the recording's mount)",
        "batched_inference_threads": threads,
    }
    return write_report(
        out_dir,
        results,
        m,
        sources=ReportSources(model_path=model_path, map_path=Path(map_path), bag_path=bag),
        options=opt_doc,
        force=force,
    )
