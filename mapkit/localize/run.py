"""Localize every scan of a recording with nothing but the map: what ``mapkit localize`` runs.

:func:`localize_recording` reads the LaserScans of a bag (ground truth, if the bag has
any, is not used), builds the correlative localizer for the map and the bag's scanner,
calibrates its ``confident`` rule on synthetic scans of the map (or loads a saved
calibration), localizes each scan (heading unknown) and writes one output directory,
atomically (:func:`mapkit.fileio.atomic_directory`):

* ``poses.csv``: one row per scan localized, in the bag's order (:data:`POSES_CSV_COLUMNS`): the
  best base pose ``T_map_base``, its score, ``confident``, ``ambiguous``, the runner-up (the
  second distinct place) and its score, the best pose's covariance (x, y in m², yaw in
  rad²), and ``reason``: empty fields and why, for a scan that was not localized;
* ``poses.tum``: the localized scans' poses as TUM text (``stamp_s x y z qx qy qz qw``, for
  evo), in time order;
* ``initialpose.mcap``: every localized scan (confident or not: the ``confident`` column
  and the covariance say how far to trust it) as a ``geometry_msgs/msg/PoseWithCovarianceStamped``
  on ``/initialpose`` in the ``map`` frame, in time order, stamped with the scan
  (:func:`mapkit.recordings.writer.write_initial_poses`); what nav2's AMCL takes. A fix whose
  refinement was too poorly constrained to give a covariance (NaN in poses.csv's empty
  ``cov_*`` fields) is left out: AMCL cannot take it (``counts.no_covariance`` says how many);
* ``calibration.json``: the :class:`~mapkit.localize.calibrate.Calibration` used (reuse it
  with ``calibration=``);
* ``summary.json``: counts (scans, localized, confident, ambiguous, not localized by
  reason), the window of scans used (``window``: ``from``, ``until``, ``limit``, the first and
  last stamp used and how many scans), the calibration's coverage and precision, timings and
  the options; with a ``--model``, ``trained_scans``: how many of the scans it was trained on
  (``mapkit train --real``) and whether ``--allow-trained-scans`` let them through.

The scans localized are every scan of the recording, or the window ``options.window`` picks
(:class:`~mapkit.recordings.window.ScanWindow`: ``--from F``, ``--until F``, ``--limit N``,
chosen on the stamps of the scans read), so that scans a model was trained on and the scans
it is tried on can be kept apart in time.

Bad input (a missing or unreadable bag, a map without free space, a scanner with fewer
beams than a scan needs returns, a calibration of another map or scanner, an existing
output without ``force``, a model trained on some of the scans without
``allow_trained_scans``: :func:`mapkit.scans.scanids.check_trained_scans`) raises a one-line
:class:`~mapkit.errors.MapkitError` before anything is written; the output is checked before
any work.

This module never imports :mod:`mapkit.evaluate` (the core does not depend on it).
"""

from __future__ import annotations

import csv
import io
import json
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from mapkit import __version__
from mapkit.errors import MapkitError, UsageError
from mapkit.localize.decide import reason_kind
from mapkit.localize.interface import Hypotheses
from mapkit.localize.pipeline import workers_for
from mapkit.progress import bar_to
from mapkit.recordings.window import ScanWindow

if TYPE_CHECKING:
    from mapkit.localize.calibrate import Calibration
    from mapkit.localize.pipeline import MapLocalizer
    from mapkit.occupancy.occmap import OccupancyMap
    from mapkit.scans.scanner import ScannerModel

__all__ = [
    "CALIBRATION_JSON",
    "COVARIANCE_ENTRIES",
    "DECISION_COLUMNS",
    "INITIALPOSE_MCAP",
    "NET_REFUSAL",
    "POSES_CSV",
    "POSES_CSV_COLUMNS",
    "POSES_TUM",
    "SUMMARY_JSON",
    "LocalizeOptions",
    "LocalizeResult",
    "PreparedLocalizer",
    "format_summary",
    "localize_recording",
    "poses_csv_text",
    "prepare_recording_localizer",
]

POSES_CSV = "poses.csv"
POSES_TUM = "poses.tum"
INITIALPOSE_MCAP = "initialpose.mcap"
CALIBRATION_JSON = "calibration.json"
SUMMARY_JSON = "summary.json"
_SUMMARY_FORMAT = "mapkit-localize-summary/1"

#: The covariance entries written to CSV: (row, column) of the (3, 3) matrix, in column order.
COVARIANCE_ENTRIES = ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))
#: What a scan's decision adds to a CSV row (poses.csv here, errors.csv of ``evaluate``).
DECISION_COLUMNS: tuple[str, ...] = (
    "score",
    "confident",
    "ambiguous",
    "runner_up_x_m",
    "runner_up_y_m",
    "runner_up_yaw_rad",
    "runner_up_score",
    "runner_up_lead_z",
    "cov_xx",
    "cov_xy",
    "cov_xyaw",
    "cov_yy",
    "cov_yyaw",
    "cov_yawyaw",
)
#: Columns of poses.csv, in order.
POSES_CSV_COLUMNS: tuple[str, ...] = ("stamp_ns", "x_m", "y_m", "yaw_rad", *DECISION_COLUMNS, "reason")
#: What ``--track`` adds to poses.csv, after the single-scan columns.
TRACK_CSV_COLUMNS: tuple[str, ...] = ("state", "track_score", "track_x_m", "track_y_m", "track_yaw_rad")

#: Why a known-heading model is refused for ``--method net``.
NET_REFUSAL = (
    "a known-heading network cannot localize without a heading; train a full-pose model on a "
    "mapkit synth --heading uniform dataset"
)

_SURFACES = ("auto", "centre", "boundary")


def check_proposer_model(path: Path, method: str) -> dict[str, Any]:
    """Refuse, in one line, a ``--model`` that is missing or not a full-pose model (before any
    work); returns the checkpoint read."""
    from mapkit.errors import MapkitError

    if not path.is_file():
        raise UsageError(f"--model {path}: no such file")
    try:
        from mapkit.train.checkpoint import load_checkpoint
    except ImportError:
        raise UsageError(f"--method {method} needs torch (pip install mapkit[train])") from None
    doc = load_checkpoint(path)
    if doc.get("kind") != "proposer":
        raise MapkitError(f"--method {method}: {path}: {NET_REFUSAL}")
    return doc


#: The robot base frame when ``--base-frame`` is not given (the laser when the recording lacks it).
DEFAULT_BASE_FRAME = "base_link"
#: ``--frame``: the frame of the output poses (:class:`LocalizeOptions`).
FRAMES = ("auto", "source", "clean")
#: ``--initialpose``: which fixes go to ``initialpose.mcap``.
INITIALPOSE_CHOICES = ("confident", "all")


@dataclass(frozen=True)
class LocalizeOptions:
    """How :func:`localize_recording` reads and localizes.

    Attributes:
        method: ``"correlative"`` (needs nothing but the map), ``"net"`` (the full-pose
            network's proposals, then the shared stages), ``"hybrid"`` (the network, and the
            correlative search for the scans it leaves unconfident; both need ``model``) or
            ``"retrieval"`` (scans rendered from the map matched to the scan; the map alone).
        model: the full-pose model (``mapkit train`` on a ``--heading uniform`` dataset).
        scan_topic: the LaserScan topic (``None``: the bag's only one).
        base_frame: the robot base frame (``None``: :data:`DEFAULT_BASE_FRAME` where the
            recording has it, else the laser, said in one line; a frame given and missing is
            refused); the laser mount is ``base_frame -> laser`` from
            ``/tf_static`` (identity when absent). Poses are of this frame.
        surface: the refinement's wall surface, ``auto`` (``boundary`` for a recording of
            ``mapkit simulate``, else ``centre``), ``centre`` or ``boundary``.
        calibration: a calibration file saved by an earlier run (same map and scanner);
            ``None`` calibrates now on ``calibration_scans`` synthetic scans.
        calibration_scans: synthetic scans of the calibration (at least 20).
        threads: worker processes (``None``: :func:`mapkit.threads.choose_threads`).
        seed: the calibration's random seed.
        window: which scans of the recording to localize (``--from``, ``--until``,
            ``--limit``: :class:`~mapkit.recordings.window.ScanWindow`); default every scan.
        limit: localize only the first ``limit`` scans of the window (``None``: all); the
            same as ``window``'s limit, which it is folded into (both say the same after
            construction; two different limits are refused).
        allow_trained_scans: localize scans the ``model`` was trained on (its checkpoint's
            ``real_scans``, ``mapkit train --real``) with a warning; without it they are refused.
        sensor_profile: a profile of ``mapkit fit-sensor``: the calibration scans get its
            effects instead of the hand-chosen ones (not with ``calibration``).
        frame: the frame every output pose is in: ``"auto"`` (the source map's when the map
            was written by ``mapkit clean``, which records ``T_clean_source``: the map the
            robot's nav2 uses; else the map's own), ``"source"`` (the same, said), or
            ``"clean"`` (the cleaned map's; refused for a map that is not a cleaned one).
        initialpose: which fixes ``initialpose.mcap`` holds: ``"confident"`` (default: AMCL
            must not lock onto a place the localizer is unsure of) or ``"all"`` (every
            localized scan; an ambiguous one with a covariance that spans its hypotheses).
        track: also carry the hypotheses across the scans (:mod:`mapkit.localize.track`):
            ``poses.csv`` gains ``state`` and ``track_score`` (and the tracked pose), and
            ``initialpose.mcap`` holds one pose each time the state turns ``fixed``.
        motion: with ``track``, where the motion between scans comes from: ``"odom"`` (the
            recording's odometry: refused when it has none), ``"scan"`` (scan-to-scan
            matching) or ``"auto"`` (odometry where the recording has it, else scans).
        index: the map index (``mapkit index``, :mod:`mapkit.localize.index`) to start from:
            ``"auto"`` (the map's ``<map>.mapkit-index.npz`` when it is there and built for
            this map, scanner, method, surface and calibration; one that is not is said and
            not used), ``"none"`` (build and calibrate now), or a path (refused, one line,
            when it was built for anything else).
    """

    method: str = "correlative"
    model: Path | None = None
    scan_topic: str | None = None
    base_frame: str | None = None
    surface: str = "auto"
    calibration: Path | None = None
    calibration_scans: int = 400
    threads: int | None = None
    seed: int = 0
    limit: int | None = None
    window: ScanWindow = field(default_factory=ScanWindow)
    allow_trained_scans: bool = False
    sensor_profile: Path | None = None
    frame: str = "auto"
    initialpose: str = "confident"
    track: bool = False
    motion: str = "auto"
    index: str = "auto"

    def __post_init__(self) -> None:
        from mapkit.localize.setup import ALL_METHODS, MAP_ONLY_METHODS
        from mapkit.localize.track import MOTIONS

        if self.motion not in MOTIONS:
            raise UsageError(f"--motion must be one of {', '.join(MOTIONS)}, got {self.motion!r}")
        if not isinstance(self.track, bool):
            raise UsageError(f"track must be true or false, got {self.track!r}")

        if self.sensor_profile is not None and self.calibration is not None:
            raise UsageError(
                "--sensor-profile says how to calibrate; --calibration loads one already made: give one"
            )

        if self.method not in ALL_METHODS:
            raise UsageError(f"unknown method {self.method!r} (known: {', '.join(ALL_METHODS)})")
        if self.method in MAP_ONLY_METHODS and self.model is not None:
            raise UsageError(f"--model is for --method net or hybrid; {self.method} needs only the map")
        if self.method not in MAP_ONLY_METHODS:
            if self.model is None:
                raise UsageError(
                    f"--method {self.method} needs --model (a full-pose model from mapkit train)"
                )
            if not Path(self.model).is_file():
                raise UsageError(f"--model {self.model}: no such file")
        if self.surface not in _SURFACES:
            raise UsageError(f"surface must be auto, centre or boundary, got {self.surface!r}")
        if self.base_frame is not None and not (
            isinstance(self.base_frame, str) and self.base_frame.strip("/ ")
        ):
            raise UsageError("the base frame must be a non-empty name")
        if self.frame not in FRAMES:
            raise UsageError(f"--frame must be one of {', '.join(FRAMES)}, got {self.frame!r}")
        if self.initialpose not in INITIALPOSE_CHOICES:
            raise UsageError(
                f"--initialpose must be one of {', '.join(INITIALPOSE_CHOICES)}, got {self.initialpose!r}"
            )
        checks = (
            ("calibration_scans", 20, "the calibration needs at least 20 scans (--calibration-scans)"),
            ("threads", 1, "threads must be a whole number >= 1"),
            ("limit", 1, "limit must be a whole number of scans >= 1"),
            ("seed", 0, "seed must be a whole number >= 0"),
        )
        for name, low, what in checks:
            v = getattr(self, name)
            if v is None and name in ("threads", "limit"):
                continue
            if isinstance(v, bool) or not isinstance(v, int) or v < low:
                raise UsageError(f"{what}, got {v!r}")
        if not isinstance(self.window, ScanWindow):
            raise UsageError(f"window must be a ScanWindow, got {self.window!r}")
        if not isinstance(self.allow_trained_scans, bool):
            raise UsageError(f"allow_trained_scans must be true or false, got {self.allow_trained_scans!r}")
        w = self.window
        if self.limit is not None and w.limit not in (None, self.limit):
            raise UsageError(f"two limits: limit {self.limit} and the window's --limit {w.limit}")
        if self.limit is not None:  # limit= of the library callers, as before: the window's limit
            object.__setattr__(self, "window", ScanWindow(w.start, w.stop, self.limit))
        object.__setattr__(self, "limit", self.window.limit)

    def as_dict(self) -> dict[str, Any]:
        d = {k: getattr(self, k) for k in self.__dataclass_fields__}
        d["calibration"] = None if self.calibration is None else str(self.calibration)
        d["sensor_profile"] = None if self.sensor_profile is None else str(self.sensor_profile)
        d["window"] = self.window.as_dict()
        return d


@dataclass(frozen=True, eq=False)
class LocalizeResult:
    """What :func:`localize_recording` did: the output directory and what is in it."""

    out_dir: Path
    files: tuple[str, ...]
    summary: dict[str, Any]
    stamp_ns: NDArray[np.int64] = field(repr=False)
    """``(N,)`` the localized scans' stamps, in the bag's order."""
    hypotheses: Hypotheses = field(repr=False)
    calibration: Calibration = field(repr=False)


# ------------------------------------------------------------------ the text outputs


def _num(v: float, spec: str) -> str:
    return format(v, spec) if math.isfinite(v) else ""


def poses_csv_text(stamps_ns: ArrayLike, hyp: Hypotheses, track: Any | None = None) -> str:
    """poses.csv (:data:`POSES_CSV_COLUMNS`): one row per scan of ``hyp``, in its order.

    Booleans are ``true``/``false``; a value that does not exist (a scan not localized, no
    runner-up) is an empty field; ``reason`` is empty for a localized scan. ``track`` (a
    :class:`~mapkit.localize.track.TrackRun` of the same scans in the same order, the tracked
    poses in the same frame) adds :data:`TRACK_CSV_COLUMNS`.
    """
    t = np.asarray(stamps_ns, dtype=np.int64).reshape(-1)
    if t.shape[0] != hyp.n:
        raise UsageError(f"{t.shape[0]} stamps for {hyp.n} scans")
    n = hyp.n
    best = hyp.best()
    runner, runner_score = hyp.runner_up()
    cov = hyp.covariance if hyp.covariance is not None else np.full((n, 3, 3), np.nan)
    confident = hyp.confident if hyp.confident is not None else np.zeros(n, dtype=bool)
    ambiguous = hyp.ambiguous if hyp.ambiguous is not None else np.zeros(n, dtype=bool)
    localized = hyp.localized()
    lead = hyp.lead_z if hyp.lead_z is not None else np.full(n, np.nan)
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(POSES_CSV_COLUMNS + (TRACK_CSV_COLUMNS if track is not None else ()))
    for i in range(n):
        ok = bool(localized[i])
        row = [str(int(t[i]))]
        row += [_num(float(v), ".6f") for v in best[i]] if ok else ["", "", ""]
        row.append(_num(float(hyp.scores[i, 0]), ".6f") if ok else "")
        row += ["true" if confident[i] else "false", "true" if ambiguous[i] else "false"]
        has_runner = ok and bool(np.isfinite(runner[i]).all())
        row += [_num(float(v), ".6f") for v in runner[i]] if has_runner else ["", "", ""]
        row.append(_num(float(runner_score[i]), ".6f") if has_runner else "")
        row.append(_num(float(lead[i]), ".3f") if has_runner else "")
        row += [_num(float(cov[i][a, b]), ".6e") if ok else "" for a, b in COVARIANCE_ENTRIES]
        row.append("" if ok else (hyp.reason(i) or "not localized"))
        if track is not None:
            row += [track.states[i], _num(float(track.track_score[i]), ".3f")]
            row += [_num(float(v), ".6f") for v in track.poses[i]]
        w.writerow(row)
    return buf.getvalue()


# ------------------------------------------------------------------ the run


def _pct(v: float) -> str:
    return f"{100 * v:.1f} %" if math.isfinite(v) else "n/a"


def _describe_scanner(s: ScannerModel) -> str:
    mount = s.T_base_laser
    return (
        f"{s.name}: {s.beam_count} beams over {math.degrees(s.fov_rad):.1f} deg, "
        f"{s.range_min_m:g}-{s.range_max_m:g} m, mount x {mount.x_m:g} m, y {mount.y_m:g} m, "
        f"yaw {math.degrees(mount.yaw_rad):.1f} deg"
    )


def _describe_calibration(cal: Calibration, source: str) -> str:
    reached = (
        "reached"
        if cal.reached
        else "NOT reached: the strictest rule was taken, and a confident fix is right less often than that"
    )
    return (
        f"{cal.n_scans} synthetic scans of the map ({source}): {_pct(cal.coverage)} flagged confident at "
        f"precision {_pct(cal.precision)} (target {_pct(cal.target_precision)}: {reached}); rule: "
        f"{cal.rule.confidence_text()}"
    )


def _refuse_output_over_inputs(out: Path, inputs: list[Path]) -> None:
    """Inputs are never overwritten: ``out`` (replaced with ``force``) must not be an input or
    hold one."""
    o = out.resolve()
    for p in inputs:
        r = p.resolve()
        if r == o or o in r.parents:
            raise UsageError(f"{out}: the output directory would replace the input {p}; choose another -o")


@dataclass(frozen=True, eq=False)
class PreparedLocalizer:
    """The calibrated localizer of one recording (:func:`prepare_recording_localizer`)."""

    localizer: MapLocalizer
    calibration: Calibration
    calibration_file: Path | None
    """The calibration loaded (``None``: calibrated now)."""
    surface: str
    simulated: bool
    """Whether ``mapkit simulate`` recorded the bag (its metadata says which map it drove in)."""
    threads: int

    def localize(self, ranges_m: ArrayLike, *, progress: bool = False) -> tuple[Hypotheses, int]:
        """``(N, B)`` scans (heading unknown) -> their hypotheses and the worker processes used
        (up to ``threads``, one per :data:`~mapkit.localize.pipeline.SCANS_PER_WORKER` scans)."""
        from tqdm import tqdm

        r = np.asarray(ranges_m, dtype=np.float64)
        n = int(r.shape[0])
        workers = workers_for(n, self.threads)
        with tqdm(total=n, unit="scan", desc="localize", disable=not progress, leave=False) as bar:
            hyp = self.localizer.localize_parallel(r, workers=workers, progress=bar_to(bar))
        return hyp, workers

    def calibration_summary(self) -> dict[str, Any]:
        """summary.json's ``calibration``: where the rule came from, coverage, precision, thresholds."""
        cal = self.calibration
        return {
            "source": "calibrated" if self.calibration_file is None else str(self.calibration_file),
            "n_scans": cal.n_scans,
            "coverage": cal.coverage,
            "precision": cal.precision,
            "correct": cal.correct,
            "target_precision": cal.target_precision,
            "reached": cal.reached,
            "confident_score": cal.rule.confident_score,
            "confident_gap": cal.rule.confident_gap,
            "confident_lead_z": cal.rule.confident_lead_z,
        }


def prepare_recording_localizer(
    bag: Path,
    m: OccupancyMap,
    scanner: ScannerModel,
    topic: str,
    opts: LocalizeOptions,
    *,
    progress: bool = False,
    info: Callable[[str], None] | None = None,
) -> PreparedLocalizer:
    """The localizer ``mapkit localize`` (and ``mapkit label``) uses for a recording's scans.

    Refuses a scanner with too few beams to localize a scan; picks the refinement surface
    (``opts.surface``, ``auto``: ``boundary`` for a recording of ``mapkit simulate``, else
    ``centre``); builds the stages of ``opts.method`` for the map ``m`` and calibrates their
    confident rule on ``opts.calibration_scans`` synthetic scans (or loads ``opts.calibration``,
    checked against the map, scanner, method and model), a tqdm bar when ``progress``. Says the
    method, surface and calibration to ``info``, one line each.

    Raises:
        MapkitError: bad input (one line).
    """
    from functools import partial

    from tqdm import tqdm

    from mapkit.localize.calibrate import calibration_options
    from mapkit.localize.decide import DecisionRule
    from mapkit.localize.index import find_index, index_key
    from mapkit.localize.setup import prepare_localizer, surface_for
    from mapkit.recordings.trajectories import read_map_frame
    from mapkit.threads import choose_threads

    say = info or (lambda _msg: None)
    need = DecisionRule().min_returns
    if scanner.beam_count < need:
        raise UsageError(
            f"the scanner on {topic} has {scanner.beam_count} beams; a scan needs at least "
            f"{need} returns to be localized in a map, so none of its scans could be"
        )
    simulated = read_map_frame(bag) is not None
    surface = surface_for(opts.surface, simulated)
    why = "given"
    if opts.surface == "auto":
        why = "auto: recorded by mapkit simulate" if simulated else "auto: a real recording"
    say(f"method   {opts.method}, refinement surface {surface} ({why})")

    workers = choose_threads(opts.threads)
    key = partial(
        index_key, m, scanner, method=opts.method, surface=surface, calibration_scans=opts.calibration_scans,
        seed=opts.seed, sensor_profile=opts.sensor_profile, model=opts.model,
    )  # fmt: skip
    index = find_index(m, opts.index, key, say)
    cal_opts = None if opts.calibration is not None or index is not None else calibration_options(
        opts.calibration_scans, opts.seed, opts.sensor_profile, scanner
    )  # fmt: skip
    with tqdm(
        total=cal_opts.n_scans if cal_opts else 0, unit="scan", desc="calibrate",
        disable=not progress or cal_opts is None, leave=False,
    ) as bar:  # fmt: skip
        loc, cal = prepare_localizer(
            m, scanner, surface=surface, calibration=opts.calibration, calibration_options=cal_opts,
            workers=workers, progress=bar_to(bar), method=opts.method, model=opts.model, index=index,
        )  # fmt: skip
    source = f"loaded from {opts.calibration}" if opts.calibration is not None else "calibrated now"
    if opts.calibration is None and index is not None:
        source = "from the map index"
    say(f"calibration {_describe_calibration(cal, source)}")
    file = None if opts.calibration is None else Path(opts.calibration)
    return PreparedLocalizer(loc, cal, file, surface, simulated, workers)


def localize_recording(
    bag: str | Path,
    map_path: str | Path,
    out_dir: str | Path,
    *,
    options: LocalizeOptions | None = None,
    force: bool = False,
    progress: bool = False,
    info: Callable[[str], None] | None = None,
    warn: Callable[[str], None] | None = None,
) -> LocalizeResult:
    """Localize every scan of ``bag`` in the map ``map_path``; write ``out_dir`` (module docstring).

    Args:
        bag: the recording (ROS 1 ``.bag``, ROS 2 bag directory, bare ``.mcap``).
        map_path: the map YAML (map_server format).
        out_dir: the output directory (made atomically; missing parents are made).
        options: what to read and how to localize.
        force: replace an existing ``out_dir``.
        progress: tqdm bars on stderr for reading, calibration and localization.
        info: called with one line for each thing used (bag, scanner, map, surface,
            calibration).
        warn: called with a warning line (default ``info``): scans the model was trained on,
            localized anyway with ``allow_trained_scans``.

    Raises:
        MapkitError: bad input, or scans the ``model`` was trained on without
            ``allow_trained_scans`` (one line; nothing written).
    """
    from mapkit.fileio import atomic_directory, check_writable
    from mapkit.formats import json_safe, tum_text
    from mapkit.localize.calibrate import Calibration
    from mapkit.occupancy.occmap import load_map
    from mapkit.recordings.laserscans import read_scans
    from mapkit.recordings.writer import write_initial_poses

    t_start = time.perf_counter()
    opts = options or LocalizeOptions()
    out = Path(out_dir).expanduser()
    bag_path, map_p = Path(bag).expanduser(), Path(map_path).expanduser()
    say = info or (lambda _msg: None)
    check_writable(out, force=force)
    _refuse_output_over_inputs(
        out, [bag_path, map_p] + ([Path(opts.calibration)] if opts.calibration else [])
    )
    m = load_map(map_p)
    frame, T_out_map = output_frame(m, map_p, opts.frame)  # --frame clean on a raw map: refused here
    doc: dict[str, Any] | None = None
    if opts.model is not None:  # a model of another map proposes places of that map
        from mapkit.scans.synth import grid_sha256

        doc = check_proposer_model(Path(opts.model), opts.method)
        trained = doc.get("dataset_meta", {}).get("map", {})
        if trained.get("grid_sha256") != grid_sha256(m):
            raise MapkitError(
                f"--model {opts.model} was trained on another map ({trained.get('path')}), not {map_p}"
            )
    if opts.calibration is not None:  # refused early: before reading the bag
        from mapkit.scans.synth import grid_sha256

        if Calibration.load(opts.calibration).map_sha256 != grid_sha256(m):
            raise MapkitError(f"{opts.calibration}: calibrated for another map (its grid checksum differs)")
    base = opts.base_frame if opts.base_frame is not None else DEFAULT_BASE_FRAME
    scans = read_scans(bag_path, opts.scan_topic, base_frame=base, progress=progress)
    if scans.mount_from is None and opts.base_frame is not None:  # asked for, and not there
        raise UsageError(
            f"--base-frame {opts.base_frame}: {bag_path} has no transform {opts.base_frame} -> "
            f"{scans.frame_id} (/tf_static or a constant /tf); give the robot's base frame, or leave "
            "--base-frame out to take the laser as the base"
        )
    n_total = len(scans)
    picked = opts.window.select(scans.stamp_ns)  # an empty window: one line, before any work
    n = int(picked.size)
    ranges = np.asarray(scans.ranges_m[picked], dtype=np.float64)
    stamps = np.asarray(scans.stamp_ns[picked], dtype=np.int64)
    beam_dt = np.zeros(n) if scans.time_increment_s is None else scans.time_increment_s[picked]
    scanner = scans.scanner
    t_read = time.perf_counter()
    say(
        f"bag      {bag_path}: {scans.topic} (frame {scans.frame_id}), "
        + opts.window.used(scans.stamp_ns, picked)
    )
    say(f"scanner  {_describe_scanner(scanner)}")
    if scans.mount_from is None:
        say(
            f"mount    no {base} -> {scans.frame_id} transform in the recording: poses are of the laser "
            f"frame {scans.frame_id} (--base-frame names the robot's base frame)"
        )
    say(f"map      {map_p}: {m.grid.shape[1]} x {m.grid.shape[0]} cells of {m.resolution_m:g} m")
    say(f"frame    {_describe_frame(frame, m, T_out_map)}")
    if n == 0:
        raise UsageError(f"{bag_path}: no scans on {scans.topic} to localize")
    trained_scans: dict[str, Any] | None = None
    if doc is not None:  # no scoring a model on the scans it trained on (mapkit train --real)
        from mapkit.scans.scanids import check_trained_scans

        trained_scans = check_trained_scans(
            doc.get("real_scans"), str(opts.model), stamps, scans.ranges_m[picked],
            allow=opts.allow_trained_scans, warn=warn or say,
        )  # fmt: skip
    odometry: NDArray[np.float64] | None = None
    if opts.track and opts.motion in ("odom", "auto"):  # before the long work: refused in one line
        from mapkit.recordings.trajectories import read_odometry

        odo = read_odometry(bag_path, base_frame=base)
        if odo is None and opts.motion == "odom":
            raise UsageError(
                f"--motion odom: {bag_path} has no odometry (no nav_msgs/Odometry topic, no /tf chain "
                f"odom -> {base}); use --motion scan"
            )
        if odo is not None:
            odometry = odo.at(stamps, ODOM_MAX_DT_NS)
            say(f"motion   {odo.source}: {int(np.isfinite(odometry).all(axis=1).sum())} of {n} scans")
    if opts.track and odometry is None:
        say("motion   scan-to-scan matching (the correlative search over the previous scan)")
    prepared = prepare_recording_localizer(
        bag_path, m, scanner, scans.topic, opts, progress=progress, info=say
    )
    cal, surface, simulated = prepared.calibration, prepared.surface, prepared.simulated
    workers = prepared.threads
    t_prepare = time.perf_counter()

    hyp, loc_workers = prepared.localize(ranges, progress=progress)
    track_run, track_cov, track_summary = None, np.zeros((0, 3, 3)), None
    if opts.track:
        track_run, track_cov, track_summary = _track(
            prepared.localizer, ranges, stamps, odometry, T_out_map, progress, beam_dt
        )
    t_localize = time.perf_counter()
    if T_out_map is not None:  # every pose written in the frame of the map the robot uses
        hyp = hyp.in_frame(T_out_map)

    localized = hyp.localized()
    assert hyp.confident is not None and hyp.ambiguous is not None and hyp.covariance is not None
    reasons: dict[str, int] = {}
    for i in np.flatnonzero(~localized).tolist():
        kind = reason_kind(hyp.reason(i)) or "not localized"
        reasons[kind] = reasons.get(kind, 0) + 1
    loc_idx = np.flatnonzero(localized)
    loc_idx = loc_idx[np.argsort(stamps[loc_idx], kind="stable")]  # time order
    has_cov = np.isfinite(hyp.covariance[loc_idx]).all(axis=(1, 2))
    pose_idx = loc_idx[has_cov]  # initialpose.mcap: the fixes with a covariance ...
    if opts.initialpose == "confident":  # ... and, unless asked for all, confident
        pose_idx = pose_idx[hyp.confident[pose_idx]]
    pose_cov = initialpose_covariances(hyp, pose_idx, cal.rule.ambiguity_gap)
    pose_out = hyp.best()[pose_idx]
    if track_run is not None:  # --track: one /initialpose each time the state turns fixed
        pose_idx = np.flatnonzero(track_run.fixed_now)
        pose_out, pose_cov = track_run.poses[pose_idx], track_cov
    files = (POSES_CSV, POSES_TUM, INITIALPOSE_MCAP, CALIBRATION_JSON, SUMMARY_JSON)
    summary: dict[str, Any] = {
        "format": _SUMMARY_FORMAT,
        "mapkit_version": __version__,
        "bag": str(bag_path),
        "topic": scans.topic,
        "frame_id": scans.frame_id,
        "stamp_source": scans.stamp_source,
        "map": str(map_p),
        "map_sha256": cal.map_sha256,
        "scanner": {
            "name": scanner.name,
            "beams": scanner.beam_count,
            "fov_deg": math.degrees(scanner.fov_rad),
            "range_min_m": scanner.range_min_m,
            "range_max_m": scanner.range_max_m,
            "T_base_laser": scanner.T_base_laser.as_array().tolist(),
        },
        "method": opts.method,
        "frame": frame,
        "T_out_map": None if T_out_map is None else [float(v) for v in T_out_map],
        "model": None if opts.model is None else str(opts.model),
        "surface": surface,
        "simulated_recording": simulated,
        "window": opts.window.record(scans.stamp_ns, picked),
        "trained_scans": trained_scans,
        "counts": {
            "scans_in_topic": n_total,
            "scans": n,
            "localized": int(localized.sum()),
            "confident": int(hyp.confident.sum()),
            "ambiguous": int(hyp.ambiguous.sum()),
            "not_localized": int(n - localized.sum()),
            "no_covariance": int((~has_cov).sum()),
            "initialposes": int(pose_idx.size),
            "not_localized_reasons": reasons,
        },
        "calibration": prepared.calibration_summary(),
        "track": track_summary,
        "timings": {},
        "options": {**opts.as_dict(), "force": force},
        "files": list(files),
    }
    with atomic_directory(out, force=force) as tmp:
        (tmp / POSES_CSV).write_text(poses_csv_text(stamps, hyp, track_run), encoding="utf-8")
        best = hyp.best()
        (tmp / POSES_TUM).write_text(tum_text(stamps[loc_idx], best[loc_idx]), encoding="utf-8")
        write_initial_poses(tmp / INITIALPOSE_MCAP, stamps[pose_idx], pose_out, pose_cov, frame_id="map")
        cal.save(tmp / CALIBRATION_JSON)
        t_end = time.perf_counter()
        summary["timings"] = {
            "total_s": t_end - t_start,
            "read_s": t_read - t_start,
            "prepare_s": t_prepare - t_read,
            "localize_s": t_localize - t_prepare,
            "ms_per_scan": 1000.0 * (t_end - t_start) / n,
            "localize_ms_per_scan": 1000.0 * (t_localize - t_prepare) / n,
            "workers": loc_workers,
            "threads": workers,
        }
        (tmp / SUMMARY_JSON).write_text(json.dumps(json_safe(summary), indent=2) + "\n", encoding="utf-8")
    return LocalizeResult(out, files, summary, stamps, hyp, cal)


#: Odometry is interpolated at a scan's stamp from samples at most this far from it.
ODOM_MAX_DT_NS = 200_000_000


def _track(
    loc: MapLocalizer,
    ranges: NDArray[np.float64],
    stamps: NDArray[np.int64],
    odometry: NDArray[np.float64] | None,
    T_out_map: NDArray[np.float64] | None,
    progress: bool,
    beam_dt_s: NDArray[np.float64],
) -> tuple[Any, NDArray[np.float64], dict[str, Any]]:
    """The tracker over the scans in time order (``--track``): its run in the scans' own order
    with the poses in the output frame, the covariance of each new fix (the refinement's at
    the tracked pose, rotated alike), and summary.json's ``track`` (the motion used, the time
    to the first fix, the states). ``beam_dt_s`` ``(N,)``: each scan's ``time_increment``, by
    which the tracker de-skews it with the motion."""
    from dataclasses import replace

    from tqdm import tqdm

    from mapkit.geometry import se2_compose, se2_rotate_covariance
    from mapkit.localize.track import track_scans

    order = np.argsort(stamps, kind="stable")
    odo = None if odometry is None else odometry[order]
    with tqdm(total=len(order), unit="scan", desc="track", disable=not progress, leave=False) as bar:
        run = track_scans(
            loc, ranges[order], odometry=odo, progress=bar,
            beam_dt_s=beam_dt_s[order], stamps_ns=stamps[order],
        )
    skewed = (beam_dt_s[order] != 0) & np.isfinite(run.motion).all(axis=1)
    skewed[:1] = False
    summary = {
        "motion": run.motion_source,
        "deskewed_scans": int(skewed.sum()),  # by time_increment, where the motion was known
        "first_fix": run.first_fix(stamps[order]),
        "fixes": int(run.fixed_now.sum()),
        "lost": run.states.count("lost"),
        "states": {k: run.states.count(k) for k in ("searching", "fixed", "lost")},
    }
    back = np.empty_like(order)
    back[order] = np.arange(order.size)
    run = replace(
        run, states=tuple(run.states[i] for i in back), poses=run.poses[back],
        track_score=run.track_score[back], fixed_now=run.fixed_now[back], motion=run.motion[back],
    )  # fmt: skip
    T_bl = loc.scanner.T_base_laser.as_array()
    covs = []
    for i in np.flatnonzero(run.fixed_now):
        fix = loc.fix(ranges[i], candidates=se2_compose(run.poses[i], T_bl)[None])
        covs.append(fix.covariance if fix.localized else np.full((3, 3), np.nan))
    cov = np.asarray(covs, dtype=np.float64).reshape(-1, 3, 3)
    if T_out_map is not None:  # NaN poses (no track) stay NaN
        run = replace(run, poses=se2_compose(T_out_map, run.poses))
        cov = se2_rotate_covariance(cov, float(T_out_map[2]))
    return run, cov, summary


def output_frame(m: OccupancyMap, map_path: Path, choice: str) -> tuple[str, NDArray[np.float64] | None]:
    """``(frame, T_out_map)`` for ``--frame``: ``"source"`` with ``T_source_clean`` for a map of
    ``mapkit clean`` (``None`` when the map is not a cleaned one: its frame is the source's),
    ``"clean"`` with ``None``. Raises :class:`UsageError` for ``clean`` on a map that is not."""
    from mapkit.geometry import se2_inverse
    from mapkit.occupancy.clean import source_link

    cleaned = "T_clean_source" in m.mapkit_meta
    if choice == "clean":
        if not cleaned:
            raise UsageError(
                f"--frame clean: {map_path} was not written by mapkit clean (no T_clean_source): "
                "its own frame is the only one"
            )
        return "clean", None
    if not cleaned:
        return "source", None
    T_clean_source, _ = source_link(m)
    return "source", np.asarray(se2_inverse(T_clean_source.as_array()), dtype=np.float64)


def _describe_frame(frame: str, m: OccupancyMap, T_out_map: NDArray[np.float64] | None) -> str:
    from mapkit.occupancy.clean import source_link

    if frame == "clean":
        return "the cleaned map's (--frame clean): poses as the cleaned map draws them"
    if T_out_map is None:
        return "the map's own (not a cleaned map)"
    _, source = source_link(m)
    return (
        f"the source map's ({source or 'its source'}; --frame clean for the cleaned map's): "
        f"T_source_clean [{T_out_map[0]:.3f} m, {T_out_map[1]:.3f} m, {math.degrees(T_out_map[2]):.2f} deg]"
    )


def initialpose_covariances(
    hyp: Hypotheses, idx: NDArray[np.intp], ambiguity_gap: float
) -> NDArray[np.float64]:
    """``(len(idx), 3, 3)`` covariances for ``initialpose.mcap``: the fix's own, and for an
    ambiguous fix the spread of every hypothesis that scores within ``ambiguity_gap`` of the
    best added to it (so AMCL spreads its particles over the places the scan cannot tell apart)."""
    assert hyp.covariance is not None and hyp.ambiguous is not None
    from mapkit.geometry import wrap_angle

    out = np.array(hyp.covariance[idx], dtype=np.float64)
    for row, i in enumerate(idx.tolist()):  # a few ambiguous fixes, K hypotheses each
        if not hyp.ambiguous[i]:
            continue
        near = np.isfinite(hyp.scores[i]) & (hyp.scores[i] >= hyp.scores[i, 0] - ambiguity_gap)
        d = hyp.poses[i, near] - hyp.poses[i, 0]
        d[:, 2] = wrap_angle(d[:, 2])
        out[row] += d.T @ d / max(int(near.sum()) - 1, 1)
    return out


def format_summary(summary: dict[str, Any], out_dir: Path | None = None) -> str:
    """What a run found, in a few lines: counts, reasons, time per scan (and where it wrote)."""
    c, t = summary["counts"], summary["timings"]
    n = max(int(c["scans"]), 1)
    lines = [
        f"localized {c['localized']} of {c['scans']} scans ({_pct(c['localized'] / n)}): "
        f"{c['confident']} confident ({_pct(c['confident'] / n)}), {c['ambiguous']} ambiguous, "
        f"{c['not_localized']} not localized"
        + (
            " (" + ", ".join(f"{k}: {v}" for k, v in sorted(c["not_localized_reasons"].items())) + ")"
            if c["not_localized_reasons"]
            else ""
        ),
        f"time     {t['total_s']:.1f} s, {t['ms_per_scan']:.1f} ms per scan in all "
        f"(localizing {t['localize_ms_per_scan']:.1f} ms per scan on {t['workers']} "
        f"worker{'s' if t['workers'] != 1 else ''})",
    ]
    tr = summary.get("track")
    if tr is not None:
        f = tr["first_fix"]
        when = (
            f"first fix at scan {f['scans']} ({f['seconds']:.1f} s, {f['metres']:.1f} m driven)"
            if f["scan"] is not None
            else "never fixed"
        )
        st = tr["states"]
        lines.append(
            f"track    motion {tr['motion']}: {when}; {st['fixed']} scans fixed, {st['searching']} "
            f"searching, {tr['lost']} lost; {tr['fixes']} /initialpose"
        )
    if out_dir is not None:
        lines.append(f"wrote    {out_dir}/ ({', '.join(summary['files'])})")
    return "\n".join(lines)
