"""The picture in docs/tracking.md: the tracker's hypotheses over time through a kidnap.

    .venv/bin/python tools/track_picture.py            # writes docs/img/tracking/csail_kidnap.png

The first kidnap of the benchmark (benchmarks/results/track.json) on the CSAIL recording
(../shared/data/bags/csail_ros1.bag, its map cleaned with ``mapkit clean`` defaults, motion
from scan-to-scan matching): a cold start, ``KIDNAP_BEFORE`` scans, then the robot put down
elsewhere. Left, every track's position on the map scan by scan (grey: the others, coloured:
the best, the ground truth of both segments in black), the first fix, the ``lost`` scan and
the fix after it; right, the best track's evidence against the fix threshold, the number of
tracks and the state.
"""

from __future__ import annotations

import json
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
from realpairs import PAIRS, cleaned  # noqa: E402  (benchmarks/ is not a package)

OUT = ROOT / "docs" / "img" / "tracking" / "csail_kidnap.png"
KIDNAP_BEFORE, AFTER = 15, 15


def main() -> None:
    from matplotlib.figure import Figure

    from mapkit.localize.run import LocalizeOptions, prepare_recording_localizer
    from mapkit.localize.track import Tracker, scan_motions

    bench = json.loads((ROOT / "benchmarks" / "results" / "track.json").read_text())
    kid = bench["csail"]["kidnaps"]["per_kidnap"][0]
    a, b = int(kid["a"]), int(kid["b"])
    idx = np.r_[a : a + KIDNAP_BEFORE, b : b + AFTER]
    steps = idx.size
    with tempfile.TemporaryDirectory() as d:
        pair = cleaned("csail", Path(d))
    if pair is None:
        sys.exit(f"track_picture: {PAIRS['csail'][0]} is missing")
    bag, m, scans = pair.bag, pair.map, pair.scans
    prepared = prepare_recording_localizer(bag, m, scans.scanner, scans.topic, LocalizeOptions(threads=2))
    loc = prepared.localizer
    r = scans.ranges_m.astype(np.float64)[idx]
    gt = pair.ground_truth_base()[idx]
    motion = scan_motions(loc, r)  # across the splice: whatever scan matching makes of it
    tr = Tracker(loc)
    tracks, best, ev, n_tr, states = [], [], [], [], []
    for i in range(steps):
        u = motion[i] if i and np.all(np.isfinite(motion[i])) else None
        st = tr.step(r[i], u, from_scans=True)
        tracks.append(np.array([t.pose for t in tr.tracks]).reshape(-1, 3))
        best.append(st.pose)
        ev.append(st.evidence)
        n_tr.append(st.tracks)
        states.append(st.state)
    best_a = np.array(best)
    fig = Figure(figsize=(12.0, 5.0), layout="constrained")
    ax, ax2 = fig.subplots(1, 2, gridspec_kw={"width_ratios": [1.3, 1.0]})
    img = np.where(m.free_mask, 1.0, np.where(m.occupied_mask, 0.0, 0.75))
    x0, y0 = m.origin.x_m, m.origin.y_m
    ext = (x0, x0 + m.width_px * m.resolution_m, y0, y0 + m.height_px * m.resolution_m)
    ax.imshow(img, cmap="gray", vmin=0, vmax=1, extent=ext, origin="upper")
    for i, t in enumerate(tracks):
        ax.plot(t[:, 0], t[:, 1], ".", color="#999999", ms=3, zorder=2, label="tracks" if i == 0 else None)
    sc = ax.scatter(
        best_a[:, 0], best_a[:, 1], c=np.arange(steps), cmap="viridis", s=14, zorder=3, label="best"
    )
    for seg, lab in ((slice(0, KIDNAP_BEFORE), "ground truth"), (slice(KIDNAP_BEFORE, steps), None)):
        ax.plot(gt[seg, 0], gt[seg, 1], "-", color="k", lw=1.0, zorder=4, label=lab)
    fixes = [i for i in range(steps) if states[i] == "fixed" and (i == 0 or states[i - 1] != "fixed")]
    for k in fixes[:2]:
        ax.plot(*best_a[k, :2], "*", color="#d62728", ms=16, zorder=5, label=f"fixed (scan {k + 1})")
    if "lost" in states:
        k = states.index("lost")
        ax.plot(*gt[k, :2], "X", color="#ff7f0e", ms=12, zorder=5, label=f"lost (scan {k + 1})")
    ax.annotate(
        "put down here", gt[KIDNAP_BEFORE, :2], xytext=(8, -14), textcoords="offset points", fontsize=8
    )
    fig.colorbar(sc, ax=ax, label="scan since the start", shrink=0.8)
    lo = np.nanmin(np.vstack([gt[:, :2], best_a[:, :2]]), axis=0) - 3.0
    hi = np.nanmax(np.vstack([gt[:, :2], best_a[:, :2]]), axis=0) + 3.0
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_title(
        f"CSAIL: a cold start at scan {a}, after {KIDNAP_BEFORE} scans put down at scan {b}", fontsize=10
    )
    ax.legend(loc="upper left", bbox_to_anchor=(0.0, -0.1), ncol=3, fontsize=8)
    k = np.arange(1, steps + 1)
    ax2.step(k, ev, where="mid", color="#1f77b4", label="best track's evidence (standard errors)")
    z = loc.options.rule.confident_lead_z
    ax2.axhline(z, color="#d62728", ls="--", lw=1.0, label=f"calibrated lead threshold {z:.2f}")
    ax2.step(k, n_tr, where="mid", color="#999999", label="tracks kept")
    for i, s in enumerate(states):
        colour = {"fixed": "#2ca02c", "lost": "#d62728"}.get(s, "#ffffff")
        ax2.axvspan(i + 0.5, i + 1.5, color=colour, alpha=0.12)
    ax2.axvline(KIDNAP_BEFORE + 0.5, color="k", lw=1.0, ls=":")
    ax2.set_xlabel("scan since the start (green: fixed, red: lost; dotted: the kidnap)")
    ax2.set_title("evidence and the state", fontsize=10)
    ax2.legend(fontsize=8)
    OUT.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(OUT, dpi=110)
    print(OUT)


if __name__ == "__main__":
    main()
