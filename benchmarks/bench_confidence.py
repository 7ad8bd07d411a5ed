"""The confident rule on real recordings: the lead over the runner-up against the score gap.

Issue 18, part 1. For each real map + recording pair in ``../shared/data`` (Intel, CSAIL),
the map cleaned with ``mapkit clean`` defaults, side by side in this one run:

* ``gap`` (the rule before issue 18): calibrated on 400 synthetic scans at uniform poses,
  beams reaching unknown cells returning there, thresholds on the score and the score gap;
* ``lead`` (the default now): the same poses, beams reaching unknown cells returning nothing
  (nothing was measured there while mapping), thresholds on the score and the lead over the
  runner-up beam by beam (:func:`mapkit.localize.decide.lead_z`);
* ``lead_drive``: as ``lead``, calibrated at poses where robots drive
  (:func:`mapkit.scans.drive_poses.sample_drive_poses`): measured, not the default.

Each rule is saved and ``evaluate`` runs with it (``--calibration FILE``) on the whole
recording and on its held-out second half (``--from 0.5``): coverage (share of the scans
flagged confident), precision, precision without the confident misses whose ground truth
explains the scan worse than the estimate (suspect ground truth, counted apart), and the
precision-coverage curve of the lead threshold. Writes benchmarks/results/confidence.json.
"""

from __future__ import annotations

import json
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
from realpairs import PAIRS, cleaned  # noqa: E402  (benchmarks/ is not a package)

VARIANTS: dict[str, dict[str, str]] = {
    "gap": {"feature": "gap", "unknown": "occupied", "poses": "uniform"},
    "lead": {"feature": "lead", "unknown": "no_return", "poses": "uniform"},
    "lead_drive": {"feature": "lead", "unknown": "no_return", "poses": "drive"},
}
TARGET = {"coverage": 0.96, "precision": 0.997}


def _curve_points(summary: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in summary["confidence"].items() if "coverage_at" in k}


def pair(name: str, tmp: Path) -> dict[str, Any]:
    from mapkit.evaluate.run import EvaluateOptions, evaluate_recording
    from mapkit.localize.calibrate import CalibrationOptions, calibrate
    from mapkit.localize.setup import build_localizer
    from mapkit.recordings.window import ScanWindow, parse_window_bound

    p = cleaned(name, tmp)
    if p is None:
        return {"skipped": f"{PAIRS[name][0]} is missing"}
    bag, clean, m = p.bag, p.clean, p.map
    loc = build_localizer(m, p.scans.scanner)
    out: dict[str, Any] = {"bag": p.label}
    for label, v in VARIANTS.items():
        t0 = time.perf_counter()
        cal = calibrate(loc, CalibrationOptions(**v), workers=2)  # type: ignore[arg-type]
        cal_s = time.perf_counter() - t0
        path = cal.save(tmp / f"{name}_{label}.json")
        row: dict[str, Any] = {
            "calibration": {**v, "seconds": cal_s, "rule": cal.rule.confidence_text(),
                            "synthetic_correct": cal.correct, "synthetic_coverage": cal.coverage,
                            "synthetic_precision": cal.precision},
        }  # fmt: skip
        for part, window in (
            ("whole", ScanWindow()),
            ("second_half", ScanWindow(start=parse_window_bound("0.5"))),
        ):
            rep = tmp / f"{name}_{label}_{part}"
            opts = EvaluateOptions(method="correlative", calibration=path, window=window, threads=2)
            evaluate_recording(bag, None, rep, map_path=clean, options=opts, progress=False, force=True)
            s = json.loads((rep / "summary.json").read_text())
            c = s["confidence"]
            row[part] = {
                "scans": s["scans"]["evaluated"] if isinstance(s.get("scans"), dict) else None,
                "coverage": c["coverage"],
                "precision": c["precision"],
                "precision_without_suspect_ground_truth": c["precision_without_suspect_ground_truth"],
                "confident_misses_where_ground_truth_scores_lower": c[
                    "confident_misses_where_ground_truth_scores_lower"
                ],
                "curves": _curve_points(s),
                "met": bool(
                    c["coverage"] >= TARGET["coverage"]
                    and c["precision_without_suspect_ground_truth"] >= TARGET["precision"]
                ),
            }
            print(
                f"{name} {label:10s} {part:11s}: {100 * c['coverage']:.1f} % confident at "
                f"{100 * c['precision']:.2f} % ({100 * c['precision_without_suspect_ground_truth']:.2f} % "
                f"without suspect ground truth); {cal.rule.confidence_text()}",
                flush=True,
            )
        out[label] = row
    return out


def main() -> None:
    from mapkit import __version__
    from mapkit.fileio import atomic_write_text

    t0 = time.perf_counter()
    result: dict[str, Any] = {
        "tool": f"mapkit {__version__}",
        "target": "confident coverage >= 96 % at precision >= 99.7 % (suspect ground truth apart)",
        "variants": VARIANTS,
    }
    with tempfile.TemporaryDirectory() as d:
        for name in PAIRS:
            result[name] = pair(name, Path(d))
    result["bench_wall_s"] = time.perf_counter() - t0
    out = HERE / "results" / "confidence.json"
    atomic_write_text(out, json.dumps(result, indent=2) + "\n")
    print(f"wrote {out}", file=sys.stderr)


if __name__ == "__main__":
    main()
