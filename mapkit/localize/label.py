"""Real scans labelled with their confident fixes: what ``mapkit label`` runs.

:func:`label_recording` reads the LaserScans of a recording, keeps the scans of a window
(:class:`~mapkit.recordings.window.ScanWindow`: ``--from``, ``--until``, ``--limit``),
localizes them exactly as ``mapkit localize`` does with its correlative method (the same
localizer, surface and calibration: :func:`mapkit.localize.run.prepare_recording_localizer`),
and keeps the scans whose fix is **confident** (calibrated to be right about 99.9 % of the
time on the real recordings, docs/localization.md). They become a dataset directory in the
format ``mapkit synth`` writes (:mod:`mapkit.scans.dataset`), written atomically:

* ``ranges.npy`` ``(N, B)`` float32: the recorded ranges, no return as ``+inf`` and the range
  limits applied as synth applies them (a reading below ``range_min_m`` or above
  ``range_max_m`` is no return);
* ``poses.npy`` ``(N, 3)`` float64: the fixes, ``T_map_base`` (the base frame of
  ``base_frame``; the scanner's mount ``T_base_laser`` is in ``meta.json``);
* ``split.npy`` (random) and ``split_spatial.npy`` (2 m blocks), seeded, as synth makes them;
* ``stamps_ns.npy`` ``(N,)`` int64, ``scores.npy`` ``(N,)`` float32 (the fix's score) and
  ``scan_ids.npy`` ``(N,)`` uint64 (:func:`mapkit.scans.scanids.scan_ids`: a model trained on
  these scans records them, and ``localize`` and ``evaluate`` refuse to score it on them);
* ``meta.json``: synth's keys (scanner, map with ``grid_sha256``, options with
  ``heading_resolved: "uniform"``, seed, splits) and a ``"real"`` record: the bag, topic,
  window, counts (scans read, in the window, localized, confident kept), the calibration;
* ``preview.png``: the map with the fixes and a few scans as rays.

A recording with no confident fix in the window is refused in one line (nothing written);
so is every bad input ``mapkit localize`` refuses, and an existing output without
``force`` (checked before any work).
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from mapkit.errors import MapkitError, UsageError
from mapkit.recordings.window import ScanWindow

__all__ = ["LABEL_FILES", "LabelOptions", "LabelResult", "format_label_summary", "label_recording"]

#: The files of a labelled dataset, in the order they are written (meta.json last).
LABEL_FILES = (
    "ranges.npy",
    "poses.npy",
    "split.npy",
    "split_spatial.npy",
    "stamps_ns.npy",
    "scores.npy",
    "scan_ids.npy",
    "preview.png",
    "meta.json",
)
_STREAM_SPLIT, _STREAM_SPATIAL = 1, 2  # as mapkit.scans.synth numbers its streams


@dataclass(frozen=True)
class LabelOptions:
    """How :func:`label_recording` reads, localizes and splits.

    Attributes:
        window: which scans of the recording (``--from``, ``--until``, ``--limit``).
        scan_topic: the LaserScan topic (``None``: the bag's only one).
        base_frame: the robot base frame; the poses are of this frame (mount from ``/tf_static``).
        surface: the refinement's wall surface (``auto``: ``boundary`` for a recording of
            ``mapkit simulate``, else ``centre``), as ``mapkit localize``.
        calibration: a ``calibration.json`` of an earlier run with the same map and scanner
            (``None``: calibrate now on ``calibration_scans`` synthetic scans).
        calibration_scans: synthetic scans of the calibration (at least 20).
        threads: worker processes (``None``: :func:`mapkit.threads.choose_threads`).
        seed: the calibration's and the splits' seed.
        val_fraction: the validation share of both splits, in (0, 1).
        split_block_m: the block side of the spatial split.
    """

    window: ScanWindow = field(default_factory=ScanWindow)
    scan_topic: str | None = None
    base_frame: str = "base_link"
    surface: str = "auto"
    calibration: Path | None = None
    calibration_scans: int = 400
    threads: int | None = None
    seed: int = 0
    val_fraction: float = 0.2
    split_block_m: float = 2.0

    def __post_init__(self) -> None:
        if not isinstance(self.window, ScanWindow):
            raise UsageError(f"window must be a ScanWindow, got {type(self.window).__name__}")
        if not (isinstance(self.val_fraction, float | int) and 0.0 < float(self.val_fraction) < 1.0):
            raise UsageError(f"the validation fraction must lie in (0, 1), got {self.val_fraction!r}")
        if not (isinstance(self.split_block_m, float | int) and math.isfinite(self.split_block_m)
                and self.split_block_m > 0):  # fmt: skip
            raise UsageError(f"the split block size must be > 0 m, got {self.split_block_m!r}")
        self.localize_options()  # the shared checks: surface, base frame, calibration, threads, seed

    def localize_options(self) -> Any:
        """The :class:`~mapkit.localize.run.LocalizeOptions` of the correlative run (checked)."""
        from mapkit.localize.run import LocalizeOptions

        return LocalizeOptions(
            method="correlative",
            scan_topic=self.scan_topic,
            base_frame=self.base_frame,
            surface=self.surface,
            calibration=self.calibration,
            calibration_scans=self.calibration_scans,
            threads=self.threads,
            seed=self.seed,
        )

    def as_dict(self) -> dict[str, Any]:
        d = {k: getattr(self, k) for k in self.__dataclass_fields__}
        d["window"] = self.window.as_dict()
        d["calibration"] = None if self.calibration is None else str(self.calibration)
        return d


@dataclass(frozen=True, eq=False)
class LabelResult:
    """What :func:`label_recording` wrote: the dataset directory and its meta.json."""

    out_dir: Path
    n: int
    """Scans kept (confident fixes)."""
    meta: dict[str, Any]
    files: tuple[str, ...] = LABEL_FILES


def _rng(seed: int, stream: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence(entropy=seed, spawn_key=(stream,)))


def _limited(ranges_m: NDArray[np.float32], range_min_m: float, range_max_m: float) -> NDArray[np.float32]:
    """``(N, B)`` float32 with synth's range limits: a reading that is not finite, below the
    minimum or above the maximum is no return, written ``+inf``."""
    r = np.array(ranges_m, dtype=np.float32)
    with np.errstate(invalid="ignore"):
        miss = ~np.isfinite(r) | (r < range_min_m) | (r > range_max_m)
    r[miss] = np.inf
    return r


def label_recording(
    bag: str | Path,
    map_path: str | Path,
    out_dir: str | Path,
    *,
    options: LabelOptions | None = None,
    force: bool = False,
    progress: bool = False,
    info: Callable[[str], None] | None = None,
) -> LabelResult:
    """Label the confident scans of ``bag`` in the map ``map_path``; write the dataset ``out_dir``.

    Args:
        bag: the recording (ROS 1 ``.bag``, ROS 2 bag directory, bare ``.mcap``).
        map_path: the map YAML the fixes are in (the map ``mapkit train`` will train in).
        out_dir: the dataset directory (made atomically; missing parents are made).
        options: the window, topic, calibration and splits.
        force: replace an existing ``out_dir``.
        progress: tqdm bars on stderr for reading, calibration and localization.
        info: called with one line for each thing used (bag, scanner, map, surface,
            calibration).

    Raises:
        MapkitError: bad input, or no confident fix in the window (one line; nothing written).
    """
    from mapkit.fileio import atomic_directory, check_writable
    from mapkit.formats import json_safe
    from mapkit.localize.calibrate import Calibration
    from mapkit.localize.run import _describe_scanner, _refuse_output_over_inputs, prepare_recording_localizer
    from mapkit.occupancy.occmap import load_map
    from mapkit.recordings.laserscans import read_scans
    from mapkit.scans.preview import dataset_preview_png
    from mapkit.scans.sampling import split_random, split_spatial
    from mapkit.scans.scanids import SCAN_ID_DEFINITION, scan_ids
    from mapkit.scans.synth import dataset_meta, grid_sha256

    t_start = time.perf_counter()
    opts = options or LabelOptions()
    out = Path(out_dir).expanduser()
    bag_path, map_p = Path(bag).expanduser(), Path(map_path).expanduser()
    say = info or (lambda _msg: None)
    check_writable(out, force=force)  # before any work
    _refuse_output_over_inputs(
        out, [bag_path, map_p] + ([Path(opts.calibration)] if opts.calibration else [])
    )
    m = load_map(map_p)
    if opts.calibration is not None and Calibration.load(opts.calibration).map_sha256 != grid_sha256(m):
        raise MapkitError(f"{opts.calibration}: calibrated for another map (its grid checksum differs)")
    scans = read_scans(bag_path, opts.scan_topic, base_frame=opts.base_frame, progress=progress)
    n_read = len(scans)
    if n_read == 0:
        raise UsageError(f"{bag_path}: no scans on {scans.topic} to label")
    sel = opts.window.select(scans.stamp_ns)
    n = int(sel.size)
    scanner = scans.scanner
    used = opts.window.used(scans.stamp_ns, sel)
    say(f"bag      {bag_path}: {scans.topic} (frame {scans.frame_id}), {used}")
    say(f"scanner  {_describe_scanner(scanner)}")
    say(f"map      {map_p}: {m.grid.shape[1]} x {m.grid.shape[0]} cells of {m.resolution_m:g} m")
    t_read = time.perf_counter()
    prepared = prepare_recording_localizer(
        bag_path, m, scanner, scans.topic, opts.localize_options(), progress=progress, info=say
    )
    t_prepare = time.perf_counter()
    read_ranges = np.asarray(scans.ranges_m[sel], dtype=np.float32)
    stamps = np.asarray(scans.stamp_ns[sel], dtype=np.int64)
    hyp, workers = prepared.localize(read_ranges, progress=progress)
    t_localize = time.perf_counter()

    assert hyp.confident is not None and hyp.ambiguous is not None
    localized = hyp.localized()
    keep = localized & hyp.confident & ~hyp.ambiguous
    k = int(keep.sum())
    counts = {
        "scans_read": n_read,
        "in_window": n,
        "localized": int(localized.sum()),
        "confident": int((localized & hyp.confident).sum()),
        "ambiguous": int((localized & hyp.ambiguous).sum()),
        "not_confident": int((localized & ~hyp.confident & ~hyp.ambiguous).sum()),
        "not_localized": int(n - localized.sum()),
        "kept": k,
    }
    if k == 0:
        raise MapkitError(f"no confident fix in {n} scans: the recording cannot be labelled in this map")
    poses = np.ascontiguousarray(hyp.best()[keep], dtype=np.float64)
    ranges = _limited(read_ranges[keep], scanner.range_min_m, scanner.range_max_m)
    kept_stamps = stamps[keep]
    scores = np.asarray(hyp.scores[keep, 0], dtype=np.float32)
    ids = scan_ids(kept_stamps, read_ranges[keep])  # the scans as read: what localize computes again
    split = split_random(k, _rng(opts.seed, _STREAM_SPLIT), val_fraction=opts.val_fraction)
    split_sp = split_spatial(
        poses, m, _rng(opts.seed, _STREAM_SPATIAL), val_fraction=opts.val_fraction, block_m=opts.split_block_m
    )
    meta = dataset_meta(
        m, scanner, {**opts.as_dict(), "heading_resolved": "uniform"}, split, split_sp,
        seed=opts.seed, block_m=opts.split_block_m,
    )  # fmt: skip
    meta["real"] = {
        "bag": str(bag_path.resolve()),
        "topic": scans.topic,
        "frame_id": scans.frame_id,
        "stamp_source": scans.stamp_source,
        "base_frame": opts.base_frame,
        "window": opts.window.as_dict(),
        "window_scans": opts.window.record(scans.stamp_ns, sel),
        "first_stamp_ns": int(kept_stamps.min()),
        "last_stamp_ns": int(kept_stamps.max()),
        "counts": counts,
        "method": "correlative",
        "surface": prepared.surface,
        "simulated_recording": prepared.simulated,
        "calibration": prepared.calibration_summary(),
        "labels": "poses.npy: the confident (not ambiguous) fixes of mapkit localize's correlative method",
        "ranges": "recorded ranges, no return as +inf, range limits applied as mapkit synth applies them",
        "scan_ids": SCAN_ID_DEFINITION,
    }
    with atomic_directory(out, force=force) as tmp:
        np.save(tmp / "ranges.npy", ranges)
        np.save(tmp / "poses.npy", poses)
        np.save(tmp / "split.npy", split)
        np.save(tmp / "split_spatial.npy", split_sp)
        np.save(tmp / "stamps_ns.npy", kept_stamps)
        np.save(tmp / "scores.npy", scores)
        np.save(tmp / "scan_ids.npy", ids)
        shown = min(6, k)
        (tmp / "preview.png").write_bytes(dataset_preview_png(m, poses, ranges[:shown], scanner, shown))
        t_end = time.perf_counter()
        meta["timing"] = {
            "seconds": t_end - t_start,
            "read_s": t_read - t_start,
            "prepare_s": t_prepare - t_read,
            "localize_s": t_localize - t_prepare,
            "workers": workers,
            "threads": prepared.threads,
        }
        (tmp / "meta.json").write_text(json.dumps(json_safe(meta), indent=2) + "\n", encoding="utf-8")
    return LabelResult(out, k, meta)


def format_label_summary(result: LabelResult) -> str:
    """What a run kept, in two lines: the counts and where it wrote."""
    c = result.meta["real"]["counts"]
    n = max(int(c["in_window"]), 1)
    sp = result.meta["splits"]["split.npy"]
    return "\n".join(
        [
            f"labelled {c['kept']} of {c['in_window']} scans ({100 * c['kept'] / n:.1f} %) with a confident "
            f"fix; left out {c['ambiguous']} ambiguous, {c['not_confident']} not confident, "
            f"{c['not_localized']} not localized; split {sp['train']} train / {sp['val']} validation",
            f"wrote    {result.out_dir}/ ({', '.join(result.files)})",
        ]
    )
