"""Cold starts and kidnaps: the tracker (``mapkit localize --track``) against single scans.

Issue 19, part 2. On every real map + recording pair in ``../shared/data`` (Intel, CSAIL; the
maps cleaned with ``mapkit clean`` defaults, heading unknown, nothing trained, motion from
scan-to-scan matching: these recordings have no odometry), in this one run:

* **starts**: ``N_STARTS`` cold starts spread evenly over each recording; from each the tracker
  runs forward for up to ``WINDOW`` scans knowing nothing before. Per start: scans, seconds and
  metres driven (ground truth) to the first ``fixed`` state, and whether the run made a wrong
  fix (any ``fixed`` scan farther than 0.25 m or 5 deg from the ground truth before the window
  ends: a wrong fix counts against the method however soon it is corrected);
* the same starts for **single-scan** ``localize``: the first ``confident`` scan from the start,
  and whether it is right;
* **kidnaps**: ``N_KIDNAPS`` splices of two segments of a recording whose places are at least
  5 m apart (``KIDNAP_BEFORE`` scans, then ``KIDNAP_AFTER`` from elsewhere; the motion across
  the splice is whatever scan matching makes of it); the delay until ``lost`` and until the
  new right fix, in scans and metres driven after the splice.

* **the bundled apartment** (``maps/apartment.yaml``): one simulated 300 s drive (``mapkit
  simulate``: RPLIDAR A1, a scan every 0.25 m, range noise, dropouts, people and boxes), the same
  starts and kidnaps once with scan-to-scan motion and once with wheel odometry (the ground
  truth's steps with 2 % scale and 5 mm / 5 mrad errors a step; a kidnap's odometry says the
  wheels did not turn). A start's wrong fix where every wrong ``fixed`` scan's ground truth
  scores ``GT_WORSE_BY`` below the tracked pose (the evaluation's suspect ground truth) is
  counted apart as well.

Writes benchmarks/results/track.json (``python benchmarks/bench_track.py [intel|csail|apartment]``
runs some parts only, and replaces only those in it). Every figure is from this machine's run; the tracked
pose's error once fixed is over every fixed scan of every start.
"""

from __future__ import annotations

import json
import math
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
from realpairs import PAIRS, cleaned  # noqa: E402  (benchmarks/ is not a package)

N_STARTS = 50
WINDOW = 40
N_KIDNAPS = 20
KIDNAP_BEFORE = 15
KIDNAP_AFTER = 30
SUCCESS_M, SUCCESS_DEG = 0.25, 5.0


def _right(est: np.ndarray, gt: np.ndarray) -> np.ndarray:
    from mapkit.geometry import wrap_angle

    d = np.hypot(est[..., 0] - gt[..., 0], est[..., 1] - gt[..., 1])
    a = np.degrees(np.abs(wrap_angle(est[..., 2] - gt[..., 2])))
    return np.asarray((d <= SUCCESS_M) & (a <= SUCCESS_DEG))


def _driven(gt: np.ndarray, a: int, b: int) -> float:
    """Metres driven (ground truth) from scan ``a`` to scan ``b``."""
    return float(np.hypot(*np.diff(gt[a : b + 1, :2], axis=0).T).sum()) if b > a else 0.0


def _pct(v: list[float], q: float) -> float | None:
    return float(np.percentile(v, q)) if v else None


def pair(name: str, tmp: Path) -> dict[str, Any]:
    """A real pair: motion from scan-to-scan matching (the recordings have no odometry)."""
    from mapkit.localize.run import LocalizeOptions, prepare_recording_localizer

    p = cleaned(name, tmp)
    if p is None:
        return {"skipped": f"{PAIRS[name][0]} is missing"}
    scans = p.scans
    opts = LocalizeOptions(threads=2)
    prepared = prepare_recording_localizer(p.bag, p.map, scans.scanner, scans.topic, opts)
    gt = p.ground_truth_base()
    return {"bag": p.label, **measure(prepared, scans.ranges_m.astype(np.float64), scans.stamp_ns, gt)}


#: The simulated drive: the bundled apartment, SIM_RATE_HZ scans a second at 0.5 m/s (one every
#: 0.25 m, like the shared recordings), 2 cm range noise, 3 % dropouts, people and boxes in 30 %
#: of the scans.
SIM_MAP = HERE.parent / "maps" / "apartment.yaml"
SIM_DURATION_S, SIM_RATE_HZ = 300.0, 2.0
SIM_SCANNER = "rplidar-a1"
#: Wheel odometry's errors per step: a fraction of the step (scale) and a floor (m, m, rad).
ODOM_SCALE_SIGMA = 0.02
ODOM_SIGMA = (0.005, 0.005, 0.005)


def noisy_odometry(gt: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """``(N, 3)`` ``T_odom_base``: the ground truth's steps with wheel-odometry errors, chained."""
    from mapkit.localize.track import relative_motion

    u = relative_motion(gt[:-1], gt[1:])
    scale = 1.0 + rng.normal(0.0, ODOM_SCALE_SIGMA, size=(u.shape[0], 1))
    u = u * scale + rng.normal(0.0, ODOM_SIGMA, u.shape)
    return chain(u)


def chain(u: np.ndarray) -> np.ndarray:
    """``(N + 1, 3)`` poses from the identity by the motions ``u`` ``(N, 3)``."""
    from mapkit.geometry import se2_compose

    out = np.zeros((u.shape[0] + 1, 3))
    for i in range(u.shape[0]):
        out[i + 1] = se2_compose(out[i], u[i])
    return out


def simulated(tmp: Path) -> dict[str, Any]:
    """The bundled apartment: one simulated drive (``mapkit simulate``), tracked with the scans'
    motion and with noisy wheel odometry."""
    from mapkit.localize.run import LocalizeOptions, prepare_recording_localizer
    from mapkit.occupancy.occmap import load_map
    from mapkit.recordings.laserscans import read_scans
    from mapkit.recordings.simulate import SimulateOptions, simulate
    from mapkit.recordings.trajectories import read_ground_truth
    from mapkit.scans.effects import SensorEffects
    from mapkit.scans.scanner import scanner_preset

    m = load_map(SIM_MAP)
    bag = tmp / "apartment_drive.mcap"
    effects = SensorEffects(noise_sigma_m=0.02, dropout_prob=0.03, obstacle_fraction=0.3)
    res = simulate(
        m, scanner_preset(SIM_SCANNER), bag,
        SimulateOptions(duration_s=SIM_DURATION_S, rate_hz=SIM_RATE_HZ, effects=effects, seed=3), threads=2,
    )  # fmt: skip
    scans = read_scans(bag)
    prepared = prepare_recording_localizer(bag, m, scans.scanner, scans.topic, LocalizeOptions(threads=2))
    gt = read_ground_truth(bag).at(scans.stamp_ns, 50_000_000)
    r = scans.ranges_m.astype(np.float64)
    odo = noisy_odometry(gt, np.random.default_rng(7))
    return {
        "map": str(SIM_MAP.relative_to(HERE.parent)),
        "scanner": SIM_SCANNER,
        "sensor_effects": effects.as_dict(),
        "drive": {"seconds": SIM_DURATION_S, "rate_hz": SIM_RATE_HZ, "metres": res.length_m, "scans": res.n},
        "odometry_noise": {"scale_sigma": ODOM_SCALE_SIGMA, "sigma_x_y_yaw": list(ODOM_SIGMA)},
        "scan_motion": measure(prepared, r, scans.stamp_ns, gt),
        "odometry": measure(prepared, r, scans.stamp_ns, gt, odometry=odo),
    }


def measure(
    prepared: Any, r: np.ndarray, t_ns: np.ndarray, gt: np.ndarray, odometry: np.ndarray | None = None
) -> dict[str, Any]:
    """Starts, the single scan's first confident answers and kidnaps on one recording: scans
    ``r`` ``(N, B)`` at ``t_ns``, ground truth ``gt`` ``(N, 3)`` (NaN rows: none); the motion from
    ``odometry`` ``(N, 3)`` (``T_odom_base``) or else from scan-to-scan matching."""
    from mapkit.evaluate.metrics import GT_WORSE_BY
    from mapkit.geometry import wrap_angle
    from mapkit.localize.track import odometry_motion, scan_motions, track_scans

    loc = prepared.localizer
    ok_gt = np.all(np.isfinite(gt), axis=1)
    n = r.shape[0]

    t0 = time.perf_counter()
    single, _ = prepared.localize(r)
    single_s = time.perf_counter() - t0
    assert single.confident is not None
    s_right = _right(single.best(), gt)
    t0 = time.perf_counter()
    motion = scan_motions(loc, r) if odometry is None else odometry_motion(odometry)
    motion_s = time.perf_counter() - t0

    def run_on(idx: np.ndarray, mot: np.ndarray) -> Any:
        if odometry is None:
            return track_scans(loc, r[idx], motion=mot)
        return track_scans(loc, r[idx], odometry=chain(mot[1:]))

    def suspect(k: int, pose: np.ndarray) -> bool:
        """The ground truth explains scan ``k`` clearly worse than the tracked pose."""
        s = loc.scorer.score(r[k][None], np.stack([pose, gt[k]])[None])[0]
        return bool(s[1] < s[0] - GT_WORSE_BY)

    # the whole recording from its first scan: the steady state (most scans fixed)
    t0 = time.perf_counter()
    whole = run_on(np.arange(n), np.vstack([np.full((1, 3), np.nan), motion[1:]]))
    whole_s = time.perf_counter() - t0
    w_fixed = np.array([st == "fixed" for st in whole.states])
    w_wrong = np.flatnonzero(w_fixed & ~_right(whole.poses, gt) & ok_gt)
    whole_sum = {
        "ms_per_scan_one_thread": 1e3 * whole_s / n,
        "scans_per_s": n / whole_s,
        "fixed": int(w_fixed.sum()),
        "lost_spells": whole.states.count("lost"),
        "wrong_fixed_scans": [int(k) for k in w_wrong],
        "wrong_fixed_scans_at_suspect_ground_truth": [
            int(k) for k in w_wrong if suspect(int(k), whole.poses[k])
        ],
    }

    starts = np.linspace(0, n - WINDOW - 1, N_STARTS).astype(int)
    rows: list[dict[str, Any]] = []
    err_cm: list[float] = []
    err_deg: list[float] = []
    t_track = 0.0
    scans_tracked = 0
    for s in starts.tolist():
        sl = slice(s, s + WINDOW)
        mot = np.vstack([np.full((1, 3), np.nan), motion[s + 1 : s + WINDOW]])
        t0 = time.perf_counter()
        run = run_on(np.arange(s, s + WINDOW), mot)
        t_track += time.perf_counter() - t0
        scans_tracked += WINDOW
        fixed = np.array([st == "fixed" for st in run.states])
        right = _right(run.poses, gt[sl])
        first = int(np.flatnonzero(fixed)[0]) if fixed.any() else None
        wrong_at = np.flatnonzero(fixed & ~right & ok_gt[sl])
        good = fixed & right & ok_gt[sl]
        e = np.hypot(*(run.poses[good, :2] - gt[sl][good, :2]).T) * 100.0
        err_cm += e.tolist()
        err_deg += np.degrees(np.abs(wrap_angle(run.poses[good, 2] - gt[sl][good, 2]))).tolist()
        conf = np.flatnonzero(single.confident[sl])
        s_first = int(conf[0]) if conf.size else None
        rows.append(
            {
                "start": s,
                "track_first_fix_scans": None if first is None else first + 1,
                "track_first_fix_s": None if first is None else float((t_ns[s + first] - t_ns[s]) / 1e9),
                "track_first_fix_m": None if first is None else _driven(gt, s, s + first),
                "track_first_fix_right": None if first is None else bool(right[first]),
                "track_wrong_fix": bool(wrong_at.size),
                "track_wrong_fix_scans": [int(s + k) for k in wrong_at],
                "track_wrong_fix_only_where_ground_truth_is_suspect": bool(wrong_at.size)
                and all(suspect(s + int(k), run.poses[k]) for k in wrong_at),
                "single_first_confident_scans": None if s_first is None else s_first + 1,
                "single_first_confident_m": None if s_first is None else _driven(gt, s, s + s_first),
                "single_first_confident_right": None if s_first is None else bool(s_right[s + s_first]),
            }
        )

    def summary(prefix: str, right_key: str) -> dict[str, Any]:
        fixed = [x for x in rows if x[f"{prefix}_scans"] is not None]
        m_list = [x[f"{prefix}_m"] for x in fixed]
        sc = [x[f"{prefix}_scans"] for x in fixed]
        return {
            "starts": len(rows),
            "fixed": len(fixed),
            "right_first": sum(bool(x[right_key]) for x in fixed),
            "median_scans": _pct(sc, 50), "p95_scans": _pct(sc, 95),
            "median_m": _pct(m_list, 50), "p95_m": _pct(m_list, 95),
        }  # fmt: skip

    track_sum = summary("track_first_fix", "track_first_fix_right")
    track_sum["starts_with_a_wrong_fix"] = sum(x["track_wrong_fix"] for x in rows)
    track_sum["starts_with_a_wrong_fix_not_only_at_suspect_ground_truth"] = sum(
        x["track_wrong_fix"] and not x["track_wrong_fix_only_where_ground_truth_is_suspect"] for x in rows
    )
    track_sum["ground_truth_suspect_when_it_scores_lower_by"] = GT_WORSE_BY
    track_sum["right_fix_share"] = sum(
        bool(x["track_first_fix_right"]) and not x["track_wrong_fix"] for x in rows
    ) / len(rows)
    single_sum = summary("single_first_confident", "single_first_confident_right")

    # kidnaps: two segments at least 5 m apart
    rng = np.random.default_rng(0)
    kid: list[dict[str, Any]] = []
    tries = 0
    while len(kid) < N_KIDNAPS and tries < 1000:
        tries += 1
        a, b = (int(v) for v in rng.integers(0, n - KIDNAP_AFTER - 1, size=2))
        if not (ok_gt[a + KIDNAP_BEFORE - 1] and ok_gt[b]):
            continue
        if abs(a - b) < KIDNAP_BEFORE + KIDNAP_AFTER:
            continue
        if math.hypot(*(gt[a + KIDNAP_BEFORE - 1, :2] - gt[b, :2])) < 5.0:
            continue
        idx = np.r_[a : a + KIDNAP_BEFORE, b : b + KIDNAP_AFTER]
        if odometry is None:  # the motion across the splice: whatever scan matching makes of it
            u_splice = scan_motions(loc, r[[a + KIDNAP_BEFORE - 1, b]])[1]
        else:  # picked up and put down: the wheels did not turn
            u_splice = np.zeros(3)
        mot = np.vstack([
            np.full((1, 3), np.nan), motion[a + 1 : a + KIDNAP_BEFORE], u_splice[None],
            motion[b + 1 : b + KIDNAP_AFTER],
        ])  # fmt: skip
        run = run_on(idx, mot)
        st = list(run.states)
        fixed_before = "fixed" in st[:KIDNAP_BEFORE]
        after = st[KIDNAP_BEFORE:]
        lost = after.index("lost") if "lost" in after else None
        right = _right(run.poses[KIDNAP_BEFORE:], gt[b : b + KIDNAP_AFTER])
        refix = next(
            (
                j
                for j in range(lost + 1 if lost is not None else 0, len(after))
                if after[j] == "fixed" and right[j]
            ),
            None,
        )
        wrong_after = any(after[j] == "fixed" and not right[j] for j in range(len(after)))
        kid.append(
            {
                "a": a,
                "b": b,
                "fixed_before": fixed_before,
                "lost_after_scans": None if lost is None else lost + 1,
                "lost_after_m": None if lost is None else _driven(gt, b, b + lost),
                "right_fix_after_scans": None if refix is None else refix + 1,
                "right_fix_after_m": None if refix is None else _driven(gt, b, b + refix),
                "wrong_fix_after_splice": wrong_after,
            }
        )
    lost_m = [k["lost_after_m"] for k in kid if k["lost_after_m"] is not None]
    refix_m = [k["right_fix_after_m"] for k in kid if k["right_fix_after_m"] is not None]
    return {
        "scans": n,
        "motion": "scan" if odometry is None else "odom",
        "single_scan_ms_per_scan_2_workers": 1e3 * single_s / n,
        "scan_motion_ms_per_scan": 1e3 * motion_s / n if odometry is None else None,
        "track_ms_per_scan_one_thread": 1e3 * t_track / scans_tracked,
        "whole_recording": whole_sum,
        "starts": {"track": track_sum, "single_scan": single_sum, "per_start": rows},
        "tracked_error_once_fixed": {
            "median_cm": _pct(err_cm, 50),
            "p99_cm": _pct(err_cm, 99),
            "heading_median_deg": _pct(err_deg, 50),
        },
        "kidnaps": {
            "n": len(kid),
            "fixed_before": sum(k["fixed_before"] for k in kid),
            "detected_lost": len(lost_m),
            "lost_median_m": _pct(lost_m, 50),
            "right_fix_again": len(refix_m),
            "right_fix_median_m": _pct(refix_m, 50),
            "wrong_fix_after_splice": sum(k["wrong_fix_after_splice"] for k in kid),
            "per_kidnap": kid,
        },
    }


def say(name: str, res: dict[str, Any]) -> None:
    t, s, k = res["starts"]["track"], res["starts"]["single_scan"], res["kidnaps"]
    e, w = res["tracked_error_once_fixed"], res["whole_recording"]
    print(
        f"{name}: track right {100 * t['right_fix_share']:.1f} % of {t['starts']} starts, "
        f"{t['starts_with_a_wrong_fix']} with a wrong fix "
        f"({t['starts_with_a_wrong_fix_not_only_at_suspect_ground_truth']} not only at suspect "
        "ground truth), "
        f"median {t['median_scans']} scans / {t['median_m']:.2f} m, p95 {t['p95_m']:.2f} m; "
        f"single scan: {s['fixed']} confident, {s['right_first']} right first; kidnaps "
        f"{k['detected_lost']}/{k['n']} lost (median {k['lost_median_m']}), {k['right_fix_again']} right "
        f"again (median {k['right_fix_median_m']} m), {k['wrong_fix_after_splice']} wrong after; "
        f"error {e['median_cm']:.2f} cm / p99 {e['p99_cm']:.1f} cm / {e['heading_median_deg']:.2f} deg; "
        f"{res['track_ms_per_scan_one_thread']:.1f} ms a scan; whole recording: {w['fixed']} of "
        f"{res['scans']} fixed, {w['lost_spells']} lost, wrong {w['wrong_fixed_scans']} (suspect ground "
        f"truth {w['wrong_fixed_scans_at_suspect_ground_truth']}), "
        f"{w['ms_per_scan_one_thread']:.1f} ms a scan",
        flush=True,
    )


def main() -> None:
    from mapkit import __version__
    from mapkit.fileio import atomic_write_text

    t0 = time.perf_counter()
    result: dict[str, Any] = {
        "tool": f"mapkit {__version__}",
        "targets": {
            "right_fix_share": ">= 99.5 % of starts, no wrong fix",
            "median_fix": "the first scan",
            "p95_fix_m": "<= 2 m",
            "kidnap_lost_median_m": "<= 2 m",
            "kidnap_refix_median_m": "<= 5 m",
            "tracked_error": "median <= 2 cm, heading <= 0.3 deg, p99 <= 10 cm",
            "ms_per_scan": "<= 10 ms, one thread",
        },
        "window_scans": WINDOW,
    }
    only = sys.argv[1:]  # e.g. `python benchmarks/bench_track.py apartment`: one part
    with tempfile.TemporaryDirectory() as d:
        for name in [*PAIRS, "apartment"]:
            if only and name not in only:
                continue
            if name == "apartment":
                res = simulated(Path(d))
                result[name] = res
                for kind in ("scan_motion", "odometry"):
                    say(f"{name} ({kind})", res[kind])
                continue
            res = pair(name, Path(d))
            result[name] = res
            if "skipped" not in res:
                say(name, res)
    result["bench_wall_s"] = time.perf_counter() - t0
    out = HERE / "results" / "track.json"
    if only and out.exists():  # some parts: the others kept from the last run
        kept = json.loads(out.read_text())
        kept.update({k: v for k, v in result.items() if k in only})
        result = kept
    atomic_write_text(out, json.dumps(result, indent=2) + "\n")
    print(f"wrote {out}", file=sys.stderr)


if __name__ == "__main__":
    main()
