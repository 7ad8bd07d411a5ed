"""Several localization methods on the same recording, in one report (``evaluate --method a,b``).

Each method is evaluated on the same scans with the same ground truth and association, as
:func:`mapkit.evaluate.run.evaluate_recording` does for one (its full report goes to
``OUT/<method>/``); this module then writes, beside them:

* ``OUT/comparison.json``: per method the headline figures (success within 0.25 m and 5 deg,
  median position and heading error, confident coverage and precision, ambiguous count,
  one-scan latency and its speed-up over ``correlative``), and the per-scan agreement
  (scans right by one method and wrong by another);
* ``OUT/methods_cdf.png``: the position error CDF of every method on one plot;
* ``OUT/index.html``: the table, the plot and links to each method's own report.

The whole directory is written atomically: a failure in any method leaves nothing behind.
"""

from __future__ import annotations

import io
import json
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from html import escape
from pathlib import Path
from typing import Any

import numpy as np

from mapkit.errors import UsageError
from mapkit.evaluate.metrics import pose_success_mask
from mapkit.evaluate.report import read_errors_csv

__all__ = ["COMPARISON_JSON", "Comparison", "compare_methods"]

COMPARISON_JSON = "comparison.json"
METHODS_CDF_PNG = "methods_cdf.png"
INDEX_HTML = "index.html"
SUCCESS_KEY = "within_0.25_m_and_5_deg"


@dataclass(frozen=True)
class Comparison:
    """What :func:`compare_methods` wrote: the directory, the per-method figures, a terminal text."""

    out_dir: Path
    figures: dict[str, dict[str, Any]]
    text: str


def _figures(summary: dict[str, Any]) -> dict[str, Any]:
    conf = summary.get("confidence") or {}
    lat = summary.get("latency") or {}
    return {
        "scans_evaluated": summary["scans"]["evaluated"],
        "success_0.25_m_5_deg": summary["success_rate"].get(SUCCESS_KEY),
        "position_median_m": summary["position_error_m"]["median"],
        "position_p99_m": summary["position_error_m"]["p99"],
        "heading_median_deg": (summary.get("heading_error_deg") or {}).get("median"),
        "confident_coverage": conf.get("coverage"),
        "confident_precision": conf.get("precision"),
        "ambiguous": conf.get("ambiguous"),
        "latency_median_ms": lat.get("median_ms"),
        "latency_p99_ms": lat.get("p99_ms"),
    }


def _cdf_png(errors: dict[str, np.ndarray]) -> bytes:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7.0, 4.2), dpi=110)
    for name, err in errors.items():
        n = err.size
        e = np.sort(err[np.isfinite(err)])
        if e.size == 0:
            continue
        share = np.arange(1, e.size + 1) / max(n, 1)  # not localized scans never reach the top
        ax.step(np.maximum(e * 100.0, 1e-3), share * 100.0, where="post", label=name)
    ax.set_xscale("log")
    ax.set_xlabel("position error (cm, log)")
    ax.set_ylabel("scans within (%)")
    ax.axvline(25.0, color="0.6", lw=0.8, ls="--")
    ax.set_ylim(0, 100)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(loc="lower right")
    ax.set_title("position error of every method on the same scans")
    buf = io.BytesIO()
    fig.tight_layout()
    fig.savefig(buf, format="png")
    plt.close(fig)
    return buf.getvalue()


def _pct(v: Any) -> str:
    return "–" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{100 * v:.1f} %"


def _num(v: Any, fmt: str, scale: float = 1.0) -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "–"
    return format(round(v * scale) if fmt == "d" else v * scale, fmt)


def _html(figures: dict[str, dict[str, Any]], agreement: dict[str, Any], bag: Path) -> str:
    head = (
        "<tr><th>method</th><th>within 0.25 m and 5°</th><th>median position</th><th>median heading</th>"
        "<th>confident</th><th>confident precision</th><th>ambiguous</th><th>latency (1 scan, median)</th>"
        "<th>vs correlative</th><th>report</th></tr>"
    )
    rows = []
    for name, f in figures.items():
        speed = f.get("speedup_vs_correlative")
        rows.append(
            f"<tr><td>{escape(name)}</td><td>{_pct(f['success_0.25_m_5_deg'])}</td>"
            f"<td>{_num(f['position_median_m'], '.1f', 100)} cm</td>"
            f"<td>{_num(f['heading_median_deg'], '.2f')}°</td>"
            f"<td>{_pct(f['confident_coverage'])}</td><td>{_pct(f['confident_precision'])}</td>"
            f"<td>{_num(f['ambiguous'], 'd')}</td><td>{_num(f['latency_median_ms'], '.2f')} ms</td>"
            f"<td>{'–' if speed is None else f'{speed:.1f}x'}</td>"
            f"<td><a href='{escape(name)}/index.html'>{escape(name)}/</a></td></tr>"
        )
    pairs = "".join(f"<li>{escape(k)}: {v} scans</li>" for k, v in agreement.items() if k != "scans")
    return f"""<!doctype html>
<html><head><meta charset="utf-8"><title>mapkit: methods compared on {escape(bag.name)}</title>
<style>body{{font-family:sans-serif;max-width:1100px;margin:2em auto}}table{{border-collapse:collapse}}
td,th{{border:1px solid #ccc;padding:4px 8px;text-align:right}}
td:first-child,th:first-child{{text-align:left}}
</style></head><body>
<h1>Methods compared on {escape(bag.name)}</h1>
<p>Every method on the same {agreement["scans"]} scans with ground truth; a scan not localized counts
as a miss. Latency: one scan per call on one thread, search or network, refinement, scoring and decision.</p>
<table>{head}{"".join(rows)}</table>
<h2>Position error</h2><img src="{METHODS_CDF_PNG}" alt="position error CDF per method">
<h2>Where they disagree (within 0.25 m and 5°)</h2><ul>{pairs}</ul>
</body></html>
"""


def compare_methods(
    bag: str | Path,
    model: str | Path | None,
    out_dir: str | Path,
    methods: Sequence[str],
    *,
    map_path: str | Path | None,
    options: Callable[[str], Any],
    force: bool = False,
    progress: bool = True,
    warn: Callable[[str], None] | None = None,
    info: Callable[[str], None] | None = None,
) -> Comparison:
    """Evaluate ``methods`` on ``bag`` into ``out_dir`` (module docstring).

    ``options(method)`` gives each method's :class:`~mapkit.evaluate.run.EvaluateOptions`;
    ``model`` is used by the methods that need one (``net``, ``hybrid``).
    """
    from mapkit.evaluate.report import format_summary
    from mapkit.evaluate.run import evaluate_recording
    from mapkit.fileio import atomic_directory, check_writable
    from mapkit.formats import json_safe

    if len(methods) < 2:
        raise UsageError("compare needs at least two methods")
    out = Path(out_dir)
    check_writable(out, force=force)
    net = [name for name in methods if name in ("net", "hybrid")]
    if net and isinstance(model, (str, Path)):  # refused before the first method localizes
        from mapkit.evaluate.run import refuse_trained_scans

        refuse_trained_scans(bag, model, options(net[0]))
    tell = info or (lambda _m: None)
    figures: dict[str, dict[str, Any]] = {}
    errors: dict[str, np.ndarray] = {}
    ok: dict[str, np.ndarray] = {}
    stamps_ref: np.ndarray | None = None
    lines: list[str] = []
    with atomic_directory(out, force=force) as tmp:
        for name in methods:
            tell(f"--- {name}")
            rep = evaluate_recording(
                bag, model if name in ("net", "hybrid") else None, tmp / name, map_path=map_path,
                options=options(name), force=False, progress=progress, warn=warn, info=info,
            )  # fmt: skip
            lines.append(
                f"{name}: " + format_summary(rep.summary).replace("\n", f"\n{' ' * (len(name) + 2)}")
            )
            summary = json.loads((tmp / name / "summary.json").read_text())
            figures[name] = _figures(summary)
            per_scan = read_errors_csv(tmp / name / "errors.csv")
            if stamps_ref is None:
                stamps_ref = per_scan.stamp_ns
            elif not np.array_equal(per_scan.stamp_ns, stamps_ref):
                raise UsageError(f"method {name} read other scans than {methods[0]}")  # cannot happen
            evaluated = ~per_scan.skipped
            errors[name] = per_scan.error_m[evaluated]
            ok[name] = pose_success_mask(per_scan.error_m, per_scan.heading_error_deg)[evaluated]
        base = figures.get("correlative", {}).get("latency_median_ms")
        for f in figures.values():
            lat = f.get("latency_median_ms")
            f["speedup_vs_correlative"] = base / lat if base and lat else None
        n = next(iter(ok.values())).size
        agreement: dict[str, Any] = {"scans": int(n)}
        for a in methods:
            for b in methods:
                if a != b:
                    agreement[f"right by {a}, wrong by {b}"] = int((ok[a] & ~ok[b]).sum())
        doc = {
            "bag": str(bag),
            "map": None if map_path is None else str(map_path),
            "model": None if model is None else str(model),
            "methods": figures,
            "agreement": agreement,
        }
        (tmp / COMPARISON_JSON).write_text(json.dumps(json_safe(doc), indent=2, allow_nan=False) + "\n")
        (tmp / METHODS_CDF_PNG).write_bytes(_cdf_png(errors))
        (tmp / INDEX_HTML).write_text(_html(figures, agreement, Path(bag)))
    head = f"{'method':<12} {'success':>8} {'median':>8} {'heading':>8} {'confident':>10} {'precision':>10} "
    table = [head + f"{'latency':>9} {'speed':>6}"]
    for name, f in figures.items():
        sp = f["speedup_vs_correlative"]
        table.append(
            f"{name:<12} {_pct(f['success_0.25_m_5_deg']):>8} "
            f"{_num(f['position_median_m'], '.1f', 100):>5} cm "
            f"{_num(f['heading_median_deg'], '.2f'):>7}° {_pct(f['confident_coverage']):>10} "
            f"{_pct(f['confident_precision']):>10} {_num(f['latency_median_ms'], '.1f'):>6} ms "
            f"{'' if sp is None else f'{sp:.1f}x':>6}"
        )
    text = "\n".join([*lines, "", *table, f"report: {out / INDEX_HTML}"])
    return Comparison(out, figures, text)
