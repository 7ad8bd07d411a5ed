"""The evaluation report: numbers, per-scan tables, trajectories and pictures in one directory.

:func:`write_report` writes, **atomically as a directory** (built under a hidden
``.NAME.*.partial`` name beside ``out_dir`` and renamed when complete; an existing
``out_dir`` is refused unless ``force``, and then replaced only once the new one is
complete)::

    out_dir/
      summary.json          metrics (mapkit.evaluate.metrics) + inputs with sha256, tool, options
      errors.csv            one row per scan read, skipped scans with their reason
      trajectory_est.tum    TUM "timestamp tx ty tz qx qy qz qw" of the localized scans
      trajectory_gt.tum     the same for the ground truth of every scan that has one
      map_trajectory.png    the map with the ground-truth path and the estimates
      worst_estimates.png   the worst 10 % as arrows from ground truth to estimate (paper Fig. 4)
      error_cdf.png         cumulative distribution of the errors, success thresholds marked
      error_over_time.png   error per scan over the recording
      error_heatmap.png     mean error per cell over the map
      precision_coverage.png  (a localizer that decides) precision against coverage as a
                            score threshold moves, the calibrated rule marked
      worst_hypotheses.png  (a localizer that decides) the worst scans, each cropped around
                            its ground truth: best and runner-up, the scan at the best pose
      index.html            one self-contained page with the table and the pictures

``evo_ape tum trajectory_gt.tum trajectory_est.tum`` reads the TUM files. Their timestamps
are seconds written from the integer nanoseconds (no float rounding), ``z = 0`` and the yaw
as a quaternion about ``z``. When the heading came from ground truth (heading mode
``"gt"``) the estimated trajectory carries the ground-truth yaw.

This module writes the text files and the page; the pictures are drawn by
:mod:`mapkit.evaluate.figures`, which imports matplotlib only inside the functions that
draw. :func:`format_summary` gives the few lines a command prints.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import html
import json
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from mapkit.errors import UsageError
from mapkit.evaluate.figures import (
    covariance_png,
    error_cdf_png,
    error_heatmap_png,
    error_over_time_png,
    map_trajectory_png,
    precision_coverage_png,
    worst_estimates_png,
    worst_hypotheses_png,
)
from mapkit.evaluate.metrics import (
    GT_WORSE_BY,
    EvaluationSummary,
    PoseSuccess,
    ScanResults,
    SuccessRate,
    summarize,
)
from mapkit.fileio import atomic_directory, sha256_file
from mapkit.formats import json_safe, tum_text
from mapkit.localize.run import COVARIANCE_ENTRIES, DECISION_COLUMNS
from mapkit.occupancy.occmap import OccupancyMap
from mapkit.scans.scanner import ScannerModel

__all__ = [
    "CSV_COLUMNS",
    "PICTURES",
    "ErrorsTable",
    "Report",
    "ReportSources",
    "errors_csv_text",
    "format_summary",
    "index_html",
    "read_errors_csv",
    "sha256_path",
    "summary_dict",
    "write_report",
]

SUMMARY_JSON = "summary.json"
ERRORS_CSV = "errors.csv"
TRAJ_EST = "trajectory_est.tum"
TRAJ_GT = "trajectory_gt.tum"
INDEX_HTML = "index.html"

#: Columns of errors.csv, in order.
CSV_COLUMNS: tuple[str, ...] = (
    "stamp_ns",
    "gt_x_m",
    "gt_y_m",
    "gt_yaw_rad",
    "est_x_m",
    "est_y_m",
    "est_yaw_rad",
    "error_m",
    "heading_error_deg",
    *DECISION_COLUMNS,
    "gt_score",
    "not_localized_reason",
    "skip_reason",
)


@dataclass(frozen=True)
class ErrorsTable:
    """An errors.csv read back (:func:`read_errors_csv`), one entry per row, NaN where a field
    is empty.

    Attributes:
        stamp_ns: ``(N,)`` int64 scan stamps.
        gt_poses: ``(N, 3)`` ground-truth base poses ``[x_m, y_m, yaw_rad]``.
        error_m, heading_error_deg: ``(N,)`` errors (NaN: not localized, skipped).
        skipped: ``(N,)`` rows with a skip reason (False where the file has no such column).
    """

    stamp_ns: NDArray[np.int64]
    gt_poses: NDArray[np.float64]
    error_m: NDArray[np.float64]
    heading_error_deg: NDArray[np.float64]
    skipped: NDArray[np.bool_]


def read_errors_csv(path: str | Path) -> ErrorsTable:
    """Read the per-scan columns of an errors.csv (:func:`errors_csv_text`) that other tools use.

    Raises:
        UsageError: no such file, or not an errors.csv (a needed column missing, a field that
            is not a number).
    """
    import csv

    p = Path(path)
    if not p.is_file():
        raise UsageError(f"{p}: no such file (evaluate's errors.csv)")
    need = ("stamp_ns", "gt_x_m", "gt_y_m", "gt_yaw_rad", "error_m", "heading_error_deg")
    try:
        with p.open(newline="") as f:
            reader = csv.DictReader(f)
            if not set(need) <= set(reader.fieldnames or ()):
                raise UsageError(f"{p}: not an errors.csv of evaluate (no {', '.join(need)})")
            rows = list(reader)

        def col(name: str) -> NDArray[np.float64]:
            return np.array([float(r[name]) if r[name] else math.nan for r in rows], dtype=np.float64)

        return ErrorsTable(
            stamp_ns=np.array([int(r["stamp_ns"]) for r in rows], dtype=np.int64),
            gt_poses=np.stack([col("gt_x_m"), col("gt_y_m"), col("gt_yaw_rad")], axis=1).reshape(-1, 3),
            error_m=col("error_m"),
            heading_error_deg=col("heading_error_deg"),
            skipped=np.array([bool(r.get("skip_reason")) for r in rows], dtype=bool),
        )
    except (ValueError, UnicodeDecodeError, csv.Error) as e:
        raise UsageError(f"{p}: not an errors.csv of evaluate ({e})") from None


# =========================================================================== inputs and result


@dataclass(frozen=True)
class ReportSources:
    """The files an evaluation used; each is recorded in summary.json with its sha256.

    ``bag_path`` may be a ROS 2 bag directory (its checksum covers the files inside, see
    :func:`sha256_path`). ``map_path`` is the map YAML; its image is recorded too.
    """

    model_path: Path | None = None
    map_path: Path | None = None
    bag_path: Path | None = None


@dataclass(frozen=True)
class Report:
    """What :func:`write_report` wrote: the final directory, the file names inside it, the summary."""

    out_dir: Path
    files: tuple[str, ...]
    summary: EvaluationSummary

    @property
    def index_html(self) -> Path:
        return self.out_dir / INDEX_HTML


# =========================================================================== small text outputs


def sha256_path(path: Path) -> str:
    """Hex SHA-256 of a file, or of a directory: over its files' relative paths and checksums, sorted."""
    path = Path(path)
    if not path.is_dir():
        return sha256_file(path)
    h = hashlib.sha256()
    for f in sorted(p for p in path.rglob("*") if p.is_file()):
        h.update(f"{f.relative_to(path).as_posix()}\0{sha256_file(f)}\n".encode())
    return h.hexdigest()


def _tum_trajectories(results: ScanResults) -> tuple[str, str]:
    """(estimated, ground truth) TUM texts, in stamp order."""
    order = np.argsort(results.stamps_ns, kind="stable")
    loc = results.localized[order]
    est_idx = order[loc]
    est = results.est_poses[est_idx].copy()
    yaw_missing = ~np.isfinite(est[:, 2])
    est[yaw_missing, 2] = results.gt_poses[est_idx[yaw_missing], 2]  # heading mode "gt"
    est[~np.isfinite(est[:, 2]), 2] = 0.0
    gt_ok = np.isfinite(results.gt_poses[order, :2]).all(axis=1)
    gt_idx = order[gt_ok]
    gt = results.gt_poses[gt_idx].copy()
    gt[~np.isfinite(gt[:, 2]), 2] = 0.0
    return tum_text(results.stamps_ns[est_idx], est), tum_text(results.stamps_ns[gt_idx], gt)


def _csv_field(text: str) -> str:
    if any(ch in text for ch in ',"\n\r'):
        return '"' + text.replace('"', '""') + '"'
    return text


def _fmt_col(values: NDArray[np.float64], spec: str) -> list[str]:
    return [format(v, spec) if math.isfinite(v) else "" for v in values.tolist()]


def _bool_col(values: NDArray[np.bool_], present: NDArray[np.bool_]) -> list[str]:
    return [
        ("true" if v else "false") if p else ""
        for v, p in zip(values.tolist(), present.tolist(), strict=True)
    ]


def errors_csv_text(results: ScanResults) -> str:
    """errors.csv: a header (:data:`CSV_COLUMNS`) and one row per scan read, in input order.

    Empty fields where a value does not exist (no ground truth, no estimate, heading not
    estimated, a localizer that does not decide); the error columns are empty for skipped
    scans, which carry their reason, and for scans the localizer gave no pose, which carry
    its reason in ``not_localized_reason``. ``confident`` and ``ambiguous`` are ``true`` or
    ``false`` for the scans the localizer ran on; the covariance (m², m·rad, rad²) is the
    best pose's.
    """
    err_m = results.error_m
    err_deg = results.heading_error_deg
    gt, est = results.gt_poses, results.est_poses
    n = results.n_scans
    dec = results.decisions
    if dec is not None:
        ran = results.evaluated
        score, runner, runner_score = dec.score, dec.runner_up_poses, dec.runner_up_score
        lead = np.asarray(dec.runner_up_lead_z, dtype=np.float64)
        cov = dec.covariance
        flags = [_bool_col(dec.confident, ran), _bool_col(dec.ambiguous, ran)]
        gt_score = dec.gt_score if dec.gt_score is not None else np.full(n, np.nan)
    else:
        gt_score = np.full(n, np.nan)
        score, runner_score = np.full(n, np.nan), np.full(n, np.nan)
        runner, cov = np.full((n, 3), np.nan), np.full((n, 3, 3), np.nan)
        lead = np.full(n, np.nan)
        flags = [[""] * n, [""] * n]
    cols = [
        [str(s) for s in results.stamps_ns.tolist()],
        _fmt_col(gt[:, 0], ".6f"),
        _fmt_col(gt[:, 1], ".6f"),
        _fmt_col(gt[:, 2], ".6f"),
        _fmt_col(est[:, 0], ".6f"),
        _fmt_col(est[:, 1], ".6f"),
        _fmt_col(est[:, 2], ".6f"),
        _fmt_col(err_m, ".6f"),
        _fmt_col(err_deg, ".4f"),
        _fmt_col(score, ".4f"),
        *flags,
        _fmt_col(runner[:, 0], ".6f"),
        _fmt_col(runner[:, 1], ".6f"),
        _fmt_col(runner[:, 2], ".6f"),
        _fmt_col(runner_score, ".4f"),
        _fmt_col(lead, ".3f"),
        *(_fmt_col(cov[:, a, b], ".6e") for a, b in COVARIANCE_ENTRIES),
        _fmt_col(gt_score, ".4f"),
        [_csv_field(r) for r in results.not_localized_reasons],
        [_csv_field(r) for r in results.skip_reasons],
    ]
    rows = [",".join(CSV_COLUMNS)] + [",".join(r) for r in zip(*cols, strict=True)]
    return "\n".join(rows) + "\n"


def _source_info(path: Path | None) -> dict[str, Any] | None:
    if path is None:
        return None
    p = Path(path).expanduser().resolve()
    if not p.exists():
        raise UsageError(f"{path}: does not exist (cannot record its checksum in the report)")
    return {"path": str(p), "sha256": sha256_path(p), "kind": "directory" if p.is_dir() else "file"}


def _sources_dict(sources: ReportSources) -> dict[str, Any]:
    out = {
        "model": _source_info(sources.model_path),
        "map": _source_info(sources.map_path),
        "bag": _source_info(sources.bag_path),
    }
    if out["map"] is not None and sources.map_path is not None:
        from mapkit.errors import MapkitError
        from mapkit.occupancy.occmap import image_path_of

        try:
            image = image_path_of(sources.map_path)
        except MapkitError:
            image = None
        if image is not None and image.is_file():
            out["map"]["image_path"] = str(image)
            out["map"]["image_sha256"] = sha256_file(image)
    return out


def summary_dict(
    summary: EvaluationSummary,
    *,
    inputs: Mapping[str, Any] | None = None,
    options: Mapping[str, Any] | None = None,
    files: Sequence[str] = (),
) -> dict[str, Any]:
    """The content of summary.json: tool, inputs, options, then the metrics (``summary.to_dict()``)."""
    from mapkit import __version__

    doc: dict[str, Any] = json_safe(
        {
            "tool": {"name": "mapkit evaluate", "version": __version__},
            "created_utc": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
            "inputs": dict(inputs or {}),
            "options": dict(options or {}),
            **summary.to_dict(),
            "files": list(files),
        }
    )
    return doc


# =========================================================================== terminal summary


def _rates(rates: Sequence[SuccessRate | PoseSuccess]) -> str:
    return ", ".join(f"{100 * r.rate:.1f} % within {r.label[2:]}" for r in rates)


def _pct(v: float) -> str:
    return f"{100 * v:.1f} %" if math.isfinite(v) else "n/a"


def _counted(pairs: Sequence[tuple[str, int]]) -> str:
    return "; ".join(f"{r}: {n}" for r, n in pairs)


def format_summary(summary: EvaluationSummary, *, report_dir: Path | None = None) -> str:
    """A few plain lines for the terminal: counts, error statistics, success rates, confidence,
    the mean error vector, latency."""
    c = summary.counts
    first = f"scans: {c.read} read, {c.localized} localized"
    if c.not_localized:
        first += f", {c.not_localized} not localized ({_counted(c.not_localized_reasons)})"
    first += f", {c.skipped} skipped"
    if c.skipped_reasons:
        first += f" ({_counted(c.skipped_reasons)})"
    lines = [first]
    p = summary.position_error_m
    lines.append(
        f"position error: mean {p.mean:.3f} m, median {p.median:.3f} m, p90 {p.p90:.3f} m, "
        f"p99 {p.p99:.3f} m, max {p.max:.3f} m"
    )
    rates: list[SuccessRate | PoseSuccess] = list(summary.position_success)
    if summary.pose_success is not None:
        rates.append(summary.pose_success)
    miss = " (not localized = miss)" if c.not_localized else ""
    lines.append(f"success{miss}: {_rates(rates)}")
    h = summary.heading_error_deg
    if h is None:
        mode = summary.heading_mode
        lines.append(f"heading: taken from ground truth (heading mode {mode!r}), not measured")
    else:
        lines.append(
            f"heading error: mean {h.mean:.2f}°, median {h.median:.2f}°, p90 {h.p90:.2f}°, "
            f"p99 {h.p99:.2f}°; {_rates(summary.heading_success)}"
        )
    conf = summary.confidence
    if conf is not None:
        what = f"within {conf.success_m:g} m" + (
            f" and {conf.success_deg:g}°" if conf.success_deg is not None else ""
        )
        text = (
            f"confidence: {_pct(conf.coverage)} of the scans confident, {_pct(conf.precision)} of them "
            f"{what}; {conf.ambiguous} ambiguous"
        )
        cal = conf.calibration
        if cal is not None:
            text += (
                f"; calibration: {_pct(cal.coverage)} at {_pct(cal.precision)} on {cal.n_scans} "
                "synthetic scans"
            )
        if conf.misses_gt_worse:
            text += (
                f"; {conf.misses_gt_worse} misses ({conf.confident_misses_gt_worse} confident) where the "
                f"ground truth explains the scan worse than the estimate (score lower by > {GT_WORSE_BY:g})"
            )
        lines.append(text)
    cs = summary.covariance
    if cs is not None:
        lo, hi = cs.band(2, cs.right)
        lines.append(
            f"covariance: of {cs.right} right fixes, {_pct(cs.inside_95[2])} inside their 95 % ellipse "
            f"and {_pct(cs.inside_50[2])} inside 50 % (x, y; x, y, yaw: {_pct(cs.inside_95[3])}, "
            f"{_pct(cs.inside_50[3])}), mean NEES {cs.mean_nees[2]:.2f} (band {lo:.2f}-{hi:.2f}); "
            f"{cs.wrong} wrong fixes apart"
        )
    vec = summary.mean_error_vector
    if vec is not None and vec.scans:
        lines.append(
            f"mean error vector: x {vec.x_cm:+.1f} cm, y {vec.y_cm:+.1f} cm "
            f"({vec.scans} scans within {vec.within_m:g} m)"
        )
    lat = summary.latency
    if lat is not None:
        if lat.median_ms is not None and lat.p99_ms is not None:
            per = f"median {lat.median_ms:.2f} ms, p99 {lat.p99_ms:.2f} ms per scan"
        else:
            per = f"mean {lat.mean_ms:.2f} ms per scan"
        lines.append(f"inference: {per}, {lat.scans_per_s:.0f} scans/s")
    if report_dir is not None:
        lines.append(f"report: {Path(report_dir) / INDEX_HTML}")
    return "\n".join(lines)


# =========================================================================== HTML


#: The pictures, in page order: (file name, title, caption).
PICTURES: tuple[tuple[str, str, str], ...] = (
    (
        "map_trajectory.png",
        "Path and estimates",
        "The map (free white, walls black, unknown grey) in metres, the ground-truth path (blue line) and "
        "every estimate as a dot coloured by its position error band, from green (within 0.1 m) to dark red "
        "(more than 1 m); crosses mark skipped scans at their ground truth.",
    ),
    (
        "worst_estimates.png",
        "Worst 10 % of estimates",
        "Each arrow runs from a scan's ground-truth position (green dot) to the estimate, for the 10 % of "
        "localized scans with the largest error (as in Figure 4 of Lindt et al.).",
    ),
    (
        "error_cdf.png",
        "Error distribution",
        "Share of localized scans whose error is at most x; the dotted lines are the success thresholds, "
        "with the success rates. The dashed curve, when shown, counts skipped scans as failures.",
    ),
    (
        "error_over_time.png",
        "Error over time",
        "Error of each scan against time since the first scan, with a running median; ticks along the "
        "bottom mark skipped scans.",
    ),
    (
        "error_heatmap.png",
        "Where the errors are",
        "Mean position error of the scans whose ground truth lies in each cell, over the faded map, in the "
        "same colour bands as the first picture. A cell with few scans can be dominated by one bad one.",
    ),
    (
        "covariance.png",
        "Does the covariance hold?",
        "For the right fixes, the share whose normalized estimation error squared (error against its own "
        "covariance) is at most a value, beside the chi-square curve a consistent covariance follows: a "
        "curve to the right is too sure (nav2's AMCL would start its particles too tight), to the left too "
        "wide. The dots: the share inside the fix's own 50 % and 95 % ellipses.",
    ),
    (
        "precision_coverage.png",
        "Precision against coverage",
        "Flagging every localized scan whose best score is at least a threshold, as the threshold moves "
        "down from the highest score: the share of all evaluated scans flagged (coverage) and the share of "
        "the flagged that are within 0.25 m and 5° (precision). The star is the localizer's calibrated "
        "confident rule (score and lead over the runner-up) on this recording, the diamond what it "
        "achieved on the synthetic scans it was calibrated on.",
    ),
    (
        "worst_hypotheses.png",
        "Worst scans and their hypotheses",
        "The localized scans with the largest position error, each cropped around its ground truth "
        "(green arrow): the best pose (red arrow) with the scan's endpoints drawn from it (red dots) and "
        "the runner-up, the second distinct place (blue arrow), over the map; the title gives the errors "
        "and the scores.",
    ),
)

_CSS = """
body{font-family:system-ui,-apple-system,"Segoe UI",Roboto,sans-serif;margin:0 auto;max-width:1100px;
padding:1.5em;color:#222;line-height:1.4}
h1{font-size:1.5em;margin-bottom:.2em}h2{font-size:1.15em;margin-top:1.6em;border-bottom:1px solid #ddd}
.sub{color:#666;margin-top:0}
table{border-collapse:collapse;margin:.5em 0}td,th{padding:.25em .8em;border-bottom:1px solid #eee;
text-align:left;vertical-align:top}th{background:#f5f5f5}td.num{text-align:right;font-variant-numeric:tabular-nums}
.grid{display:flex;flex-wrap:wrap;gap:2em}
figure{margin:1em 0}figure img{max-width:100%;border:1px solid #ddd}figcaption{color:#555;font-size:.92em}
code{background:#f3f3f3;padding:.1em .3em;border-radius:3px;word-break:break-all}
"""


def _row(label: str, *values: str, num: bool = True) -> str:
    cls = ' class="num"' if num else ""
    cells = "".join(f"<td{cls}>{html.escape(v)}</td>" for v in values)
    return f"<tr><th>{html.escape(label)}</th>{cells}</tr>"


def index_html(
    summary: EvaluationSummary,
    *,
    pictures: Sequence[str],
    inputs: Mapping[str, Any] | None = None,
    options: Mapping[str, Any] | None = None,
    title: str = "Evaluation report",
) -> str:
    """The one-page report: summary table, the pictures in ``pictures`` (file names relative to
    the page, in :data:`PICTURES` order) with captions, inputs and files."""
    from mapkit import __version__

    c = summary.counts
    p = summary.position_error_m
    rows = [
        _row("scans read", str(c.read)),
        _row("localized", f"{c.localized} ({100 * c.localized / c.read:.1f} %)"),
    ]
    if c.not_localized or summary.confidence is not None:
        rows.append(_row("not localized", str(c.not_localized)))
        rows += [_row(f"· {r}", str(n)) for r, n in c.not_localized_reasons]
    rows.append(_row("skipped", str(c.skipped)))
    rows += [_row(f"· {r}", str(n)) for r, n in c.skipped_reasons]
    stats = "".join(
        _row(label, f"{getattr(p, key):.3f} m")
        for label, key in (
            ("mean", "mean"),
            ("median", "median"),
            ("RMSE", "rmse"),
            ("p90", "p90"),
            ("p99", "p99"),
            ("max", "max"),
        )
    )
    vec = summary.mean_error_vector
    if vec is not None and vec.scans:
        stats += _row(
            f"mean error vector ({vec.scans} scans within {vec.within_m:g} m)",
            f"x {vec.x_cm:+.1f} cm, y {vec.y_cm:+.1f} cm",
        )
    pose = () if summary.pose_success is None else (summary.pose_success,)
    succ = "".join(
        _row(f"within {r.label[2:]}", f"{100 * r.rate:.1f} %", f"{r.count} / {r.total}")
        for r in (*summary.position_success, *summary.heading_success, *pose)
    )
    if c.not_localized:
        succ += _row("not localized", "counted as misses", num=False)
    conf = summary.confidence
    confidence = ""
    if conf is not None:
        what = f"within {conf.success_m:g} m" + (
            f" and {conf.success_deg:g}°" if conf.success_deg is not None else ""
        )
        conf_rows = [
            _row("confident (coverage)", _pct(conf.coverage), f"{conf.confident} / {conf.evaluated}"),
            _row(
                f"confident precision ({what})",
                _pct(conf.precision),
                f"{conf.confident_correct} / {conf.confident}",
            ),
            _row("ambiguous", str(conf.ambiguous), ""),
            _row(
                "misses where the ground truth explains the scan worse (confident ones)",
                "–"
                if conf.misses_gt_worse is None
                else f"{conf.misses_gt_worse} ({conf.confident_misses_gt_worse})",
                f"ground-truth pose scores > {GT_WORSE_BY:g} below the estimate: suspect the ground truth",
            ),
            _row(
                "best coverage at 99.5 % precision (score threshold)",
                _pct(conf.curve.best_coverage(0.995)),
                "",
            ),
        ]
        cal = conf.calibration
        if cal is not None:
            conf_rows += [
                _row(f"calibration ({cal.source})", f"{cal.n_scans} synthetic scans", "", num=False),
                _row("· coverage", _pct(cal.coverage), ""),
                _row("· precision", _pct(cal.precision), f"target {_pct(cal.target_precision)}"),
                _row(
                    "· rule",
                    f"score ≥ {cal.confident_score:.3f}",
                    f"lead ≥ {cal.confident_lead_z:.2f} standard errors, gap ≥ {cal.confident_gap:.3f}",
                ),
            ]
        confidence = f'<table><tr><th colspan="3">Confidence</th></tr>{"".join(conf_rows)}</table>'

    h = summary.heading_error_deg
    if h is None:
        mode = summary.heading_mode
        heading = _row("heading", f"taken from ground truth (mode {mode!r}), not measured", num=False)
    else:
        heading = "".join(
            _row(f"|heading error| {label}", f"{getattr(h, key):.2f}°")
            for label, key in (
                ("mean", "mean"),
                ("median", "median"),
                ("p90", "p90"),
                ("p99", "p99"),
                ("max", "max"),
            )
        )
    lat = summary.latency
    if lat is None:
        latency = _row("inference", "not measured", num=False)
    else:
        latency = "".join(
            [
                _row("latency median", f"{lat.median_ms:.2f} ms") if lat.median_ms is not None else "",
                _row("latency p99", f"{lat.p99_ms:.2f} ms") if lat.p99_ms is not None else "",
                _row("latency mean", f"{lat.mean_ms:.2f} ms"),
                _row("throughput", f"{lat.scans_per_s:.0f} scans/s"),
            ]
        )
    in_rows = []
    for key, info in (inputs or {}).items():
        if isinstance(info, Mapping):
            in_rows.append(
                _row(key, str(info.get("path", "")), f"sha256 {str(info.get('sha256', ''))[:16]}…", num=False)
            )
    opt_rows = [
        _row(str(k), v if isinstance(v, str) else json.dumps(json_safe(v)), num=False)
        for k, v in (options or {}).items()
    ]
    figs = []
    by_name = {f: (t, cap) for f, t, cap in PICTURES}
    for f in pictures:
        t, cap = by_name.get(f, (f, ""))
        figs.append(
            f'<h2>{html.escape(t)}</h2><figure><img src="{html.escape(f)}" alt="{html.escape(t)}">'
            f"<figcaption>{html.escape(cap)}</figcaption></figure>"
        )
    files = "".join(
        f'<li><a href="{f}">{f}</a> {html.escape(d)}</li>'
        for f, d in (
            (SUMMARY_JSON, "all numbers, inputs with checksums, options"),
            (
                ERRORS_CSV,
                "one row per scan: stamp, ground truth, estimate, errors, score, confident, ambiguous, "
                "runner-up, covariance, why not localized or skipped",
            ),
            (TRAJ_EST, "estimated trajectory (TUM)"),
            (TRAJ_GT, "ground-truth trajectory (TUM)"),
        )
    )
    inputs_html = "".join(in_rows) or _row("inputs", "not recorded", num=False)
    options_html = "".join(opt_rows) or _row("options", "none recorded", num=False)
    resolved = (options or {}).get("method_resolved")
    method = f" · method {html.escape(str(resolved))}" if resolved else ""
    heading_mode = html.escape(summary.heading_mode)
    evo = f"evo_ape tum {TRAJ_GT} {TRAJ_EST} --plot --plot_mode xy"
    evo_note = (
        " (the heading came from ground truth, so the estimated trajectory carries the ground-truth yaw)"
        if h is None
        else ""
    )
    return f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8">
<meta name="viewport" content="width=device-width, initial-scale=1">
<title>{html.escape(title)}</title><style>{_CSS}</style></head>
<body>
<h1>{html.escape(title)}</h1>
<p class="sub">mapkit {html.escape(__version__)}{method} · heading mode {heading_mode}</p>
<h2>Summary</h2>
<div class="grid">
<table><tr><th colspan="2">Scans</th></tr>{"".join(rows)}</table>
<table><tr><th colspan="2">Position error</th></tr>{stats}</table>
<table><tr><th colspan="3">Success rate</th></tr>{succ}</table>
<table><tr><th colspan="2">Heading and inference</th></tr>{heading}{latency}</table>
{confidence}
</div>
{"".join(figs)}
<h2>Inputs and files</h2>
<table><tr><th colspan="3">Inputs</th></tr>{inputs_html}</table>
<table><tr><th colspan="2">Options</th></tr>{options_html}</table>
<ul>{files}</ul>
<p>Compare with evo: <code>{html.escape(evo)}</code>{evo_note}</p>
</body></html>
"""


# =========================================================================== the report


def _check_not_an_input(out_dir: Path, sources: ReportSources) -> None:
    out = out_dir.expanduser().resolve()
    for label, p in (("model", sources.model_path), ("map", sources.map_path), ("bag", sources.bag_path)):
        if p is None:
            continue
        src = Path(p).expanduser().resolve()
        if src == out or out in src.parents:
            raise UsageError(
                f"{out_dir}: the report directory would replace the {label} {p}; choose another directory"
            )


def write_report(
    out_dir: str | Path,
    results: ScanResults,
    occ_map: OccupancyMap,
    *,
    sources: ReportSources | None = None,
    options: Mapping[str, Any] | None = None,
    force: bool = False,
    title: str | None = None,
    progress: Callable[[str], None] | None = None,
    ranges_m: ArrayLike | None = None,
    scanner: ScannerModel | None = None,
) -> Report:
    """Write the evaluation report directory ``out_dir`` atomically and return what it holds.

    Args:
        out_dir: the report directory to create. Refused (:class:`OutputExistsError`) when it
            exists and ``force`` is not set; with ``force`` it is replaced only after the new
            one is complete. Its parent must exist.
        results: the per-scan outcome (:class:`mapkit.evaluate.metrics.ScanResults`: stamps,
            ground truth and estimated poses in the map frame, skip reasons, heading mode,
            latency).
        occ_map: the map the scans were localized in (:func:`mapkit.occupancy.occmap.load_map`); drawn
            in metres with its YAML origin.
        sources: model, map YAML and bag paths, recorded with their sha256 in summary.json;
            none may lie inside ``out_dir`` (:class:`UsageError`).
        options: the options the evaluation ran with (JSON-serializable values; paths are
            written as strings), recorded in summary.json and on the page.
        force: replace an existing ``out_dir``.
        title: page title (default: "Evaluation report: <bag name>").
        progress: called with the name of each file before it is written (for a progress line).
        ranges_m, scanner: the ``(N, B)`` scans (metres) and their scanner, to draw the worst
            scans' endpoints in ``worst_hypotheses.png`` (drawn without them when absent).

    ``precision_coverage.png`` and ``worst_hypotheses.png`` are drawn when ``results`` carry a
    localizer's decisions (``results.decisions``).

    Raises:
        NoLocalizedScansError: nothing was localized; nothing is written.
        OutputExistsError, UsageError: see above; nothing is written.
    """
    out_dir = Path(out_dir)
    sources = sources or ReportSources()
    summary = summarize(results)  # raises before anything is written
    _check_not_an_input(out_dir, sources)
    inputs = _sources_dict(sources)
    name = Path(sources.bag_path).name if sources.bag_path is not None else None
    page_title = title or (f"Evaluation report: {name}" if name else "Evaluation report")
    pictures: list[tuple[str, Callable[[], bytes]]] = [
        ("map_trajectory.png", lambda: map_trajectory_png(results, occ_map, summary, name=name)),
        ("worst_estimates.png", lambda: worst_estimates_png(results, occ_map, summary, name=name)),
        ("error_cdf.png", lambda: error_cdf_png(results, summary, name=name)),
        ("error_over_time.png", lambda: error_over_time_png(results, summary, name=name)),
        ("error_heatmap.png", lambda: error_heatmap_png(results, occ_map, summary, name=name)),
    ]
    if results.decisions is not None:
        pictures += [
            ("precision_coverage.png", lambda: precision_coverage_png(results, summary, name=name)),
            *(
                [("covariance.png", lambda: covariance_png(results, summary, name=name))]
                if summary.covariance is not None
                else []
            ),
            (
                "worst_hypotheses.png",
                lambda: worst_hypotheses_png(
                    results, occ_map, summary, ranges_m=ranges_m, scanner=scanner, name=name
                ),
            ),
        ]
    files = [SUMMARY_JSON, ERRORS_CSV, TRAJ_EST, TRAJ_GT, *(f for f, _ in pictures), INDEX_HTML]

    # JSON first: an option that cannot be written fails before anything is drawn
    doc = summary_dict(summary, inputs=inputs, options=options, files=files)
    summary_text = json.dumps(doc, indent=2, allow_nan=False) + "\n"

    def note(f: str) -> None:
        if progress is not None:
            progress(f)

    with atomic_directory(out_dir, force=force) as tmp:
        note(ERRORS_CSV)
        (tmp / ERRORS_CSV).write_text(errors_csv_text(results), encoding="utf-8")
        est_tum, gt_tum = _tum_trajectories(results)
        note(TRAJ_EST)
        (tmp / TRAJ_EST).write_text(est_tum, encoding="utf-8")
        note(TRAJ_GT)
        (tmp / TRAJ_GT).write_text(gt_tum, encoding="utf-8")
        for f, draw in pictures:
            note(f)
            (tmp / f).write_bytes(draw())
        note(INDEX_HTML)
        html_text = index_html(
            summary, pictures=[f for f, _ in pictures], inputs=inputs, options=options, title=page_title
        )
        (tmp / INDEX_HTML).write_text(html_text, encoding="utf-8")
        note(SUMMARY_JSON)
        (tmp / SUMMARY_JSON).write_text(summary_text, encoding="utf-8")
    return Report(out_dir=out_dir, files=tuple(files), summary=summary)
