"""``mapkit fit-sensor``: a sensor profile fitted from the robot's own unlabelled drive.

No ground truth is read. :func:`fit_sensor` localizes the recording with the correlative
method (the calibrated ``confident`` flag is right on 99-100 % of the scans it flags on real
recordings), keeps the confident fixes, raycasts the map at each fix and compares every real
beam with the beam the map predicts (:func:`measure`):

* **agree** (``|real - map| <= threshold_m``): their residuals give the range bias and the
  noise spread by range, fitted as ``sigma(r) = sqrt(a**2 + (b r)**2)``;
* **no return** where the map has a surface within range: the rate by the map's range and by
  the angle of incidence on the wall (:mod:`mapkit.scans.incidence`), kept as the profile's
  no-return table; where the map has nothing within range, the rate of returns anyway;
* **longer** than the map allows (a door open now, furniture moved, glass): runs of
  neighbouring beams are the vanished sectors (rate per scan, sectors per scan, width at their
  range, how far the beams got past the map's surface and how thick the wall they passed was);
  whether the map's surface was a wall or unknown space (returns past the map's walls);
* **shorter** (people, boxes, anything the map lacks): runs of at least two beams are objects
  (rate per scan, objects per scan, their width and distance); single short beams are
  spurious returns;
* the range residual and no-return rate by beam angle (a scanner's cover or a mount that cuts
  off part of the field shows there), and max-range behaviour.

:func:`fit_effects` turns the measurement into :class:`~mapkit.scans.effects.SensorEffects`,
the generator every command takes (``--sensor-profile``). The same measurement of synthetic
scans made with the fitted effects at the same poses (:func:`compare_synthetic`) is the check
the profile's picture shows, and the test that a profile fitted from a simulated drive with
known effects recovers them.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from mapkit import __version__
from mapkit.errors import MapkitError, UsageError
from mapkit.geometry import se2_compose, se2_inverse, wrap_angle
from mapkit.occupancy.occmap import OccupancyMap
from mapkit.recordings.window import ScanWindow
from mapkit.scans.effects import MAX_SLOTS, MAX_VANISHED, SensorEffects
from mapkit.scans.profile import SensorProfile, scanner_record
from mapkit.scans.scanner import ScannerModel

if TYPE_CHECKING:
    from mapkit.scans.incidence import IncidenceField
    from mapkit.scans.raycast import Raycaster

__all__ = [
    "FitOptions",
    "FitResult",
    "Measurement",
    "compare_synthetic",
    "fit_effects",
    "fit_profile",
    "fit_sensor",
    "measure",
]

#: A beam departs from the map when real and predicted ranges differ by more than this.
THRESHOLD_M = 0.3
#: Fewest confident fixes a profile is fitted from.
MIN_FIXES = 20
#: Range bins of the no-return table and the noise fit (metres; the last edge becomes range_max).
RANGE_EDGES_M = (0.0, 1.0, 2.0, 3.0, 5.0, 8.0, 12.0, 20.0, 40.0)
#: Incidence bins of the no-return table (degrees).
INCIDENCE_EDGES_DEG = (0.0, 30.0, 50.0, 65.0, 75.0, 90.0)
#: A table cell with fewer beams than this takes its range bin's rate.
MIN_CELL_BEAMS = 200
#: Beam-angle sectors of the residual-by-angle record.
ANGLE_SECTORS = 12


# ============================================================ measuring


def _runs(flag: NDArray[np.bool_]) -> tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.int64]]:
    """Runs of True along the beams of each scan: ``(scan, first beam, length)`` of each run."""
    n, b = flag.shape
    f = np.zeros((n, b + 2), dtype=np.int8)
    f[:, 1:-1] = flag
    d = np.diff(f, axis=1)
    si, sj = np.nonzero(d == 1)
    _ei, ej = np.nonzero(d == -1)
    # starts and ends come in the same (row-major) order: one end per start
    return si.astype(np.int64), sj.astype(np.int64), (ej - sj).astype(np.int64)


def _q(a: NDArray[Any], qs: tuple[float, ...]) -> list[float | None]:
    a = np.asarray(a, dtype=np.float64)
    a = a[np.isfinite(a)]
    if a.size == 0:
        return [None for _ in qs]
    return [float(v) for v in np.quantile(a, qs)]


@dataclass(frozen=True)
class Measurement:
    """How a set of scans departs from the map at their poses (:func:`measure`).

    ``stats`` holds plain data (the profile's ``measured`` block); the arrays keep what the
    fit and the picture need.
    """

    stats: dict[str, Any]
    range_edges_m: NDArray[np.float64]
    incidence_edges_deg: NDArray[np.float64]
    no_return_table: NDArray[np.float64]  # (R, I) rate, NaN where no beam
    table_beams: NDArray[np.int64]  # (R, I) beams behind each rate
    noise_by_range: NDArray[np.float64]  # (R, 3) centre range, robust sigma, beams
    object_radius_m: NDArray[np.float64] = field(repr=False)
    object_distance_m: NDArray[np.float64] = field(repr=False)
    vanished_width_m: NDArray[np.float64] = field(repr=False)
    wall_thickness_m: NDArray[np.float64] = field(repr=False)
    objects_per_scan: NDArray[np.int64] = field(repr=False)  # (N,)
    vanished_per_scan: NDArray[np.int64] = field(repr=False)  # (N,)


def _wall_thickness(
    m: OccupancyMap, T_map_laser: NDArray[np.float64], angles: NDArray[np.float64],
    si: NDArray[np.int64], sj: NDArray[np.int64], map_r: NDArray[np.float64],
) -> NDArray[np.float64]:  # fmt: skip
    """How far past the map's surface each beam ``(si, sj)`` stays in occupied cells (metres, at
    most 1 m): the depth a synthetic beam must pass to see beyond."""
    if si.size == 0:
        return np.zeros(0)
    step = 0.5 * m.resolution_m
    k = math.ceil(1.0 / step)
    heading = T_map_laser[si, 2] + angles[sj]
    r0 = map_r[si, sj]
    t = r0[:, None] + step * (np.arange(k)[None, :] + 0.5)
    xy = np.stack(
        [
            T_map_laser[si, 0:1] + t * np.cos(heading)[:, None],
            T_map_laser[si, 1:2] + t * np.sin(heading)[:, None],
        ],
        axis=-1,
    )
    rows, cols = m.world_to_cell(xy)
    inside = m.in_bounds(rows, cols)
    free = np.ones(rows.shape, dtype=bool)  # off the map: past the wall
    free[inside] = ~m.occupied_mask[rows[inside], cols[inside]]
    first_free = np.where(free.any(axis=1), free.argmax(axis=1), k)
    out: NDArray[np.float64] = first_free * step
    return out


def measure(
    m: OccupancyMap,
    scanner: ScannerModel,
    ranges_m: NDArray[np.floating[Any]],
    T_map_laser: NDArray[np.float64],
    *,
    threshold_m: float = THRESHOLD_M,
    caster: Raycaster | None = None,
    incidence: IncidenceField | None = None,
    threads: int | None = 1,
) -> Measurement:
    """Compare ``(N, B)`` scans (metres, no return as ``+inf`` or the scanner's encoding) with
    the map's raycasts at their laser poses ``(N, 3)`` (module docstring)."""
    from mapkit.scans.incidence import IncidenceField
    from mapkit.scans.raycast import Raycaster

    sc = scanner
    angles = sc.angles_array()
    real = np.asarray(ranges_m, dtype=np.float64)
    if real.ndim != 2 or real.shape[1] != angles.size:
        raise UsageError(f"scans must be (N, {angles.size}) ranges, got {real.shape}")
    p = np.asarray(T_map_laser, dtype=np.float64).reshape(-1, 3)
    n, b = real.shape
    real = np.where(np.isfinite(real) & (real >= sc.range_min_m) & (real <= sc.range_max_m), real, np.inf)
    caster = caster or Raycaster(m)
    field_ = incidence or IncidenceField(m)
    mapr = caster.cast(p, angles, sc.range_max_m, threads=threads).astype(np.float64)
    mapr = np.where(mapr <= sc.range_max_m, mapr, np.inf)
    inc = field_.incidence_rad(p, angles, mapr)
    has_map = np.isfinite(mapr)
    has_real = np.isfinite(real)
    res = real - mapr
    agree = has_map & has_real & (np.abs(res) <= threshold_m)
    no_ret = has_map & ~has_real
    longer = has_map & has_real & (res > threshold_m)
    # a return where the map has nothing within range is "shorter than the map" too (an object)
    shorter = has_real & ((has_map & (res < -threshold_m)) | ~has_map)
    n_map = int(has_map.sum())

    # ---- range noise and bias, by range
    r_edges = np.array([e for e in RANGE_EDGES_M if e < sc.range_max_m] + [sc.range_max_m], dtype=np.float64)
    i_edges = np.asarray(INCIDENCE_EDGES_DEG, dtype=np.float64)
    nb_r, nb_i = r_edges.size - 1, i_edges.size - 1
    ri = np.clip(np.searchsorted(r_edges, np.where(has_map, mapr, 0.0), side="right") - 1, 0, nb_r - 1)
    ii = np.clip(np.searchsorted(np.radians(i_edges), inc, side="right") - 1, 0, nb_i - 1)
    noise = np.full((nb_r, 3), np.nan)
    res_ok = res[agree]
    bias = float(np.median(res_ok)) if res_ok.size else 0.0
    for k in range(nb_r):
        sel = agree & (ri == k)
        noise[k, 0] = 0.5 * (r_edges[k] + r_edges[k + 1])
        noise[k, 2] = int(sel.sum())
        if sel.sum() >= 30:
            rr = res[sel]
            noise[k, 1] = 1.4826 * float(np.median(np.abs(rr - np.median(rr))))
            noise[k, 0] = float(np.median(mapr[sel]))

    # ---- no-return table by range x incidence
    table = np.full((nb_r, nb_i), np.nan)
    beams = np.zeros((nb_r, nb_i), dtype=np.int64)
    flat = (ri * nb_i + ii)[has_map]
    cnt = np.bincount(flat, minlength=nb_r * nb_i).reshape(nb_r, nb_i)
    lost = np.bincount(flat, weights=no_ret[has_map].astype(np.float64), minlength=nb_r * nb_i).reshape(
        nb_r, nb_i
    )
    beams[:] = cnt
    with np.errstate(invalid="ignore", divide="ignore"):
        table = np.where(cnt > 0, lost / np.maximum(cnt, 1), np.nan)
        by_range = lost.sum(axis=1) / np.maximum(cnt.sum(axis=1), 1)
        by_inc = lost.sum(axis=0) / np.maximum(cnt.sum(axis=0), 1)

    # ---- objects the map lacks (shorter runs) and spurious single returns
    inc_rad = sc.angle_increment_rad or sc.fov_rad / sc.beam_count  # uneven beams: the mean spacing
    si, sj, ln = _runs(shorter)
    obj = ln >= 2
    centre = sj + ln // 2
    obj_r = real[si[obj], centre[obj]]
    width = ln[obj] * inc_rad * obj_r
    objects_per_scan = np.bincount(si[obj], minlength=n).astype(np.int64)
    spurious = int(ln[~obj].sum())

    # ---- vanished map structure (longer runs)
    vi, vj, vl = _runs(longer)
    van = vl >= 2
    vc = vj + vl // 2
    v_r = mapr[vi[van], vc[van]]
    v_width = vl[van] * inc_rad * v_r
    vanished_per_scan = np.bincount(vi[van], minlength=n).astype(np.int64)
    li, lj = np.nonzero(longer)
    extra = res[li, lj]
    thick = _wall_thickness(m, p, angles, li, lj, mapr)
    # what the map held where a beam got through: a wall (occupied) or unknown space
    hx = p[li, 0] + (mapr[li, lj] + 0.5 * m.resolution_m) * np.cos(p[li, 2] + angles[lj])
    hy = p[li, 1] + (mapr[li, lj] + 0.5 * m.resolution_m) * np.sin(p[li, 2] + angles[lj])
    rows, cols = m.world_to_cell(np.stack([hx, hy], axis=-1))
    inb = m.in_bounds(rows, cols)
    through_wall = np.zeros(li.size, dtype=bool)
    through_wall[inb] = m.occupied_mask[rows[inb], cols[inb]]

    # ---- by beam angle
    sector = np.minimum((np.arange(b) * ANGLE_SECTORS) // b, ANGLE_SECTORS - 1)
    by_angle = []
    for s in range(ANGLE_SECTORS):
        cols_s = sector == s
        a_ok = agree[:, cols_s]
        rr = res[:, cols_s][a_ok]
        hm = has_map[:, cols_s]
        by_angle.append(
            {
                "angle_deg": float(np.degrees(np.mean(angles[cols_s]))),
                "residual_median_m": float(np.median(rr)) if rr.size else None,
                "no_return_rate": float(no_ret[:, cols_s][hm].mean()) if hm.any() else None,
            }
        )

    real_finite = real[has_real]
    no_map = ~has_map
    stats: dict[str, Any] = {
        "scans": n,
        "beams": int(n * b),
        "beams_with_map_surface": n_map,
        "threshold_m": threshold_m,
        "shares_of_beams_with_map_surface": {
            "agree": float(agree.sum() / max(n_map, 1)),
            "no_return": float(no_ret.sum() / max(n_map, 1)),
            "longer": float(longer.sum() / max(n_map, 1)),
            "shorter": float((shorter & has_map).sum() / max(n_map, 1)),
        },
        "noise": {
            "bias_m": bias,
            "robust_sigma_m": float(1.4826 * np.median(np.abs(res_ok - bias))) if res_ok.size else None,
            "by_range": [
                {
                    "range_m": float(noise[k, 0]),
                    "sigma_m": None if np.isnan(noise[k, 1]) else float(noise[k, 1]),
                    "beams": int(noise[k, 2]),
                }
                for k in range(nb_r)
            ],
        },
        "no_return": {
            "range_edges_m": r_edges.tolist(),
            "incidence_edges_deg": i_edges.tolist(),
            "rate_by_range": [float(v) for v in by_range],
            "rate_by_incidence": [float(v) for v in by_inc],
            "beams_by_range": [int(v) for v in cnt.sum(axis=1)],
            "beams_by_incidence": [int(v) for v in cnt.sum(axis=0)],
        },
        "objects": {
            "scans_with_objects": float((objects_per_scan > 0).mean()) if n else 0.0,
            "objects_per_scan_with_any": _q(objects_per_scan[objects_per_scan > 0], (0.5, 0.9)),
            "radius_m_p10_p50_p90": _q(0.5 * width, (0.1, 0.5, 0.9)),
            "distance_m_p05_p50_p90": _q(obj_r, (0.05, 0.5, 0.9)),
            "spurious_single_beam_rate": float(spurious / max(n * b, 1)),
        },
        "vanished": {
            "scans_with_vanished": float((vanished_per_scan > 0).mean()) if n else 0.0,
            "sectors_per_scan_with_any": _q(vanished_per_scan[vanished_per_scan > 0], (0.5, 0.9)),
            "width_m_p10_p50_p90": _q(v_width, (0.1, 0.5, 0.9)),
            "extra_range_m_p10_p50_p90": _q(extra, (0.1, 0.5, 0.9)),
            "wall_thickness_m_p10_p50_p90": _q(thick, (0.1, 0.5, 0.9)),
        },
        "past_map_surface": {
            "longer_beam_rate": float(longer.sum() / max(n_map, 1)),
            "share_through_walls": float(through_wall.mean()) if through_wall.size else None,
            "share_through_unknown": float(1 - through_wall.mean()) if through_wall.size else None,
        },
        "max_range": {
            "range_max_m": sc.range_max_m,
            "real_range_p99_m": _q(real_finite, (0.99,))[0],
            "no_return_where_map_has_surface": float(no_ret.sum() / max(n_map, 1)),
            "return_where_map_has_none": float((has_real & no_map).sum() / max(int(no_map.sum()), 1)),
        },
        "by_beam_angle": by_angle,
    }
    return Measurement(
        stats=stats,
        range_edges_m=r_edges,
        incidence_edges_deg=i_edges,
        no_return_table=table,
        table_beams=beams,
        noise_by_range=noise,
        object_radius_m=0.5 * width,
        object_distance_m=obj_r,
        vanished_width_m=v_width,
        wall_thickness_m=thick,
        objects_per_scan=objects_per_scan,
        vanished_per_scan=vanished_per_scan,
    )


# ============================================================ fitting


def _fit_sigma(noise: NDArray[np.float64]) -> tuple[float, float]:
    """``(a, b)`` of ``sigma(r)**2 = a**2 + (b r)**2``, weighted least squares on the bins."""
    ok = np.isfinite(noise[:, 1]) & (noise[:, 2] >= 30)
    if not ok.any():
        return 0.01, 0.0
    r, s, w = noise[ok, 0], noise[ok, 1], noise[ok, 2]
    if ok.sum() == 1:
        return float(s[0]), 0.0
    A = np.stack([np.ones_like(r), r**2], axis=1) * np.sqrt(w)[:, None]
    y = s**2 * np.sqrt(w)
    coef, *_ = np.linalg.lstsq(A, y, rcond=None)
    a2, b2 = float(coef[0]), float(coef[1])
    if b2 < 0:  # no range-proportional part: the weighted mean variance
        return float(math.sqrt(max(np.average(s**2, weights=w), 0.0))), 0.0
    if a2 < 0:
        a2 = 0.0
    return math.sqrt(a2), math.sqrt(b2)


def _range(q: list[float | None], lo: float, hi: float, default: tuple[float, float]) -> tuple[float, float]:
    a, b = q[0], q[-1]
    if a is None or b is None:
        return default
    a = float(np.clip(a, lo, hi))
    b = float(np.clip(b, a, hi))
    return a, b


def fit_effects(meas: Measurement) -> SensorEffects:
    """The :class:`~mapkit.scans.effects.SensorEffects` that make synthetic scans depart from the
    map as the measured ones do."""
    st = meas.stats
    a, b = _fit_sigma(meas.noise_by_range)
    # the no-return table: cells with too few beams take their range bin's rate
    table = meas.no_return_table.copy()
    by_range = np.asarray(st["no_return"]["rate_by_range"], dtype=np.float64)
    thin = (meas.table_beams < MIN_CELL_BEAMS) | ~np.isfinite(table)
    table = np.where(thin, by_range[:, None], table)
    table = np.clip(np.nan_to_num(table, nan=0.0), 0.0, 1.0)
    obj, van = st["objects"], st["vanished"]
    obj_frac = float(obj["scans_with_objects"])
    per = meas.objects_per_scan[meas.objects_per_scan > 0]
    people_max = int(np.clip(math.ceil(np.quantile(per, 0.9)) if per.size else 1, 1, MAX_SLOTS))
    radius = _range(obj["radius_m_p10_p50_p90"], 0.03, 1.5, (0.15, 0.3))
    dist = obj["distance_m_p05_p50_p90"]
    robot_r = 0.3
    if dist[0] is not None:
        robot_r = float(np.clip(dist[0] - radius[0], 0.0, 0.3))
    far = float(dist[-1]) if dist[-1] is not None else 3.0
    obstacle_radius = max(far, robot_r + radius[0] + 0.1)
    vper = meas.vanished_per_scan[meas.vanished_per_scan > 0]
    vanished_max = int(np.clip(math.ceil(np.quantile(vper, 0.9)) if vper.size else 1, 1, MAX_VANISHED))
    v_frac = float(van["scans_with_vanished"])
    v_width = _range(van["width_m_p10_p50_p90"], 0.05, 5.0, (0.3, 1.5))
    # a vanished beam must pass the whole wall to read what lies behind it, as the real ones did
    th = van["wall_thickness_m_p10_p50_p90"]
    res_m = 0.05
    depth = (0.15, 0.6)
    if th[1] is not None and th[2] is not None:
        lo = float(np.clip(th[1] + res_m, 0.1, 1.0))
        depth = (lo, float(np.clip(th[2] + 2 * res_m, lo, 1.0)))
    return SensorEffects(
        noise_sigma_m=float(a),
        noise_sigma_rel=float(b),
        range_bias_m=float(st["noise"]["bias_m"]),
        spurious_prob=float(min(obj["spurious_single_beam_rate"], 1.0)),
        obstacle_fraction=float(np.clip(obj_frac, 0.0, 1.0)) if per.size else 0.0,
        people_max=people_max,
        boxes_max=0,
        person_radius_m=radius,
        obstacle_radius_m=float(obstacle_radius),
        robot_radius_m=robot_r,
        vanished_fraction=float(np.clip(v_frac, 0.0, 1.0)) if vper.size else 0.0,
        vanished_max=vanished_max,
        vanished_width_m=v_width,
        vanished_depth_m=depth,
        dropout_range_edges_m=tuple(float(e) for e in meas.range_edges_m),
        dropout_incidence_edges_deg=tuple(float(e) for e in meas.incidence_edges_deg),
        dropout_table=tuple(tuple(float(x) for x in row) for row in table),
    )


def _ratio(real: float | None, synth: float | None) -> float:
    if real is None or synth is None:
        return 1.0
    if synth <= 1e-4:
        return 4.0 if real > 1e-4 else 1.0
    return float(np.clip(real / synth, 0.25, 4.0))


def match_effects(real: Measurement, synth: Measurement, effects: SensorEffects) -> SensorEffects:
    """One step of matching by simulation: ``effects`` corrected so that the synthetic scans'
    measured rates move to the real ones (the generator's parameters do not map one to one onto
    what is measured: a small person far away hides no two beams, a thin wall passed by a
    vanished sector may still read short)."""
    import dataclasses

    rs, ss = real.stats, synth.stats
    k_obj = _ratio(rs["objects"]["scans_with_objects"], ss["objects"]["scans_with_objects"])
    k_van = _ratio(rs["vanished"]["scans_with_vanished"], ss["vanished"]["scans_with_vanished"])
    k_spur = _ratio(rs["objects"]["spurious_single_beam_rate"], ss["objects"]["spurious_single_beam_rate"])
    k_sig = _ratio(rs["noise"]["robust_sigma_m"], ss["noise"]["robust_sigma_m"])
    obj = min(1.0, effects.obstacle_fraction * k_obj)
    van = min(1.0, effects.vanished_fraction * k_van)
    people, sectors = effects.people_max, effects.vanished_max
    if effects.obstacle_fraction * k_obj > 1.0:  # every scan has objects: more of them per scan
        people = int(min(MAX_SLOTS, math.ceil(people * effects.obstacle_fraction * k_obj)))
    if effects.vanished_fraction * k_van > 1.0:
        sectors = int(min(MAX_VANISHED, math.ceil(sectors * effects.vanished_fraction * k_van)))
    bias = effects.range_bias_m + (float(rs["noise"]["bias_m"]) - float(ss["noise"]["bias_m"]))
    # once (nearly) every scan has vanished sectors, the share of longer beams is matched by their width
    width = effects.vanished_width_m
    if effects.vanished_fraction * k_van >= 0.95:
        rl = rs["shares_of_beams_with_map_surface"]["longer"]
        sl = ss["shares_of_beams_with_map_surface"]["longer"]
        k_w = _ratio(rl, sl)
        width = (min(width[0] * k_w, 5.0), min(width[1] * k_w, 5.0))
    return dataclasses.replace(
        effects,
        vanished_width_m=width,
        obstacle_fraction=obj,
        people_max=max(people, 1),
        vanished_fraction=van,
        vanished_max=max(sectors, 1),
        spurious_prob=float(min(1.0, effects.spurious_prob * k_spur)),
        noise_sigma_m=effects.noise_sigma_m * k_sig,
        noise_sigma_rel=effects.noise_sigma_rel * k_sig,
        range_bias_m=bias,
    )


def compare_synthetic(
    m: OccupancyMap,
    scanner: ScannerModel,
    T_map_laser: NDArray[np.float64],
    effects: SensorEffects,
    *,
    seed: int = 0,
    threads: int | None = 1,
) -> tuple[NDArray[np.float32], Measurement]:
    """Synthetic scans with ``effects`` at the same laser poses, and their :func:`measure`."""
    from mapkit.scans.synth import ScanMaker

    maker = ScanMaker(m, scanner, effects, threads=threads)
    scans = maker.scans_at(
        np.asarray(T_map_laser, dtype=np.float64), np.random.default_rng(seed), encode=False
    )
    return scans, measure(m, scanner, scans, T_map_laser, caster=maker.caster, threads=threads)


def fit_profile(
    m: OccupancyMap,
    scanner: ScannerModel,
    ranges_m: NDArray[np.floating[Any]],
    T_map_base: NDArray[np.float64],
    *,
    fitted_from: dict[str, Any] | None = None,
    T_map_laser_truth: NDArray[np.float64] | None = None,
    threshold_m: float = THRESHOLD_M,
    match_steps: int = 3,
    threads: int | None = 1,
) -> tuple[SensorProfile, Measurement]:
    """A :class:`~mapkit.scans.profile.SensorProfile` from scans at known base poses (the fixes).

    ``T_map_laser_truth`` (``--use-ground-truth``, for the comparison only): the scans' true
    laser poses; the profile then records the fixes' mean offset from them in the laser frame
    (``measured.mount``). Nothing else uses them. ``match_steps`` rounds of
    :func:`match_effects` follow the direct fit.
    """
    laser = se2_compose(np.asarray(T_map_base, dtype=np.float64), scanner.T_base_laser.as_array())
    meas = measure(m, scanner, ranges_m, laser, threshold_m=threshold_m, threads=threads)
    effects = fit_effects(meas)
    for it in range(match_steps):  # matching by simulation at the same poses
        _scans, syn = compare_synthetic(m, scanner, laser, effects, seed=1000 + it, threads=threads)
        effects = match_effects(meas, syn, effects)
    measured = dict(meas.stats)
    mount: dict[str, Any] = {
        "observable": False,
        "note": "a mount or angular offset moves the fix, not its fit: not seen from scans and a map "
        "alone; fit-sensor --use-ground-truth measures the fixes' offset from the ground truth",
    }
    if T_map_laser_truth is not None:
        truth = np.asarray(T_map_laser_truth, dtype=np.float64)
        ok = np.isfinite(truth).all(axis=1)
        if ok.any():
            rel = se2_compose(se2_inverse(truth[ok]), laser[ok])  # the fix in the true laser frame
            mount = {
                "observable": True,
                "from_ground_truth": True,
                "scans": int(ok.sum()),
                "x_m": float(np.median(rel[:, 0])),
                "y_m": float(np.median(rel[:, 1])),
                "yaw_deg": float(np.degrees(np.median(wrap_angle(rel[:, 2])))),
                "position_error_median_m": float(np.median(np.hypot(rel[:, 0], rel[:, 1]))),
            }
    measured["mount"] = mount
    prof = SensorProfile(
        effects=effects,
        scanner=scanner_record(scanner),
        fitted_from=dict(fitted_from or {}),
        measured=measured,
    )
    return prof, meas


# ============================================================ the command


@dataclass(frozen=True)
class FitOptions:
    """How :func:`fit_sensor` reads and localizes (see ``mapkit fit-sensor --help``)."""

    scan_topic: str | None = None
    base_frame: str = "base_link"
    window: ScanWindow = field(default_factory=ScanWindow)
    calibration: Path | None = None
    calibration_scans: int = 400
    threads: int | None = None
    seed: int = 0
    use_ground_truth: bool = False
    min_fixes: int = MIN_FIXES

    def __post_init__(self) -> None:
        if self.min_fixes < 1:
            raise UsageError(f"min_fixes must be >= 1, got {self.min_fixes!r}")
        self.localize_options()  # the shared checks: base frame, calibration, threads, seed

    def localize_options(self) -> Any:
        """The :class:`~mapkit.localize.run.LocalizeOptions` of the correlative run (checked)."""
        from mapkit.localize.run import LocalizeOptions

        return LocalizeOptions(
            method="correlative", scan_topic=self.scan_topic, base_frame=self.base_frame,
            calibration=self.calibration, calibration_scans=self.calibration_scans, threads=self.threads,
            seed=self.seed,
        )  # fmt: skip


@dataclass(frozen=True, eq=False)
class FitResult:
    profile: SensorProfile
    measurement: Measurement
    synthetic: Measurement
    path: Path
    picture: Path
    n_scans: int
    n_fixes: int
    seconds: float


def picture_path(profile_path: Path) -> Path:
    """``sensor.yaml`` -> ``sensor.png`` (beside it)."""
    return profile_path.with_suffix(".png")


def fit_sensor(
    bag: str | Path,
    map_path: str | Path,
    out_path: str | Path,
    *,
    options: FitOptions | None = None,
    force: bool = False,
    progress: bool = False,
    info: Callable[[str], None] | None = None,
) -> FitResult:
    """Fit a sensor profile from ``bag``'s scans in the map ``map_path``; write ``out_path`` (YAML)
    and its picture beside it (``.png``).

    Raises:
        MapkitError: bad input, or a recording that cannot be localized in the map (no or too
            few confident fixes), in one line, with nothing written.
    """
    from mapkit.fileio import check_writable, sha256_file
    from mapkit.localize.run import prepare_recording_localizer
    from mapkit.occupancy.occmap import load_map
    from mapkit.recordings.laserscans import read_scans
    from mapkit.scans.synth import grid_sha256

    t0 = time.perf_counter()
    opts = options or FitOptions()
    say = info or (lambda _m: None)
    out = Path(out_path).expanduser()
    png = picture_path(out)
    if out.suffix.lower() not in (".yaml", ".yml"):
        raise UsageError(f"-o {out}: a sensor profile is a .yaml file")
    bag_p, map_p = Path(bag).expanduser(), Path(map_path).expanduser()
    for p in (out, png):
        check_writable(p, force=force)
        if p.resolve() in (bag_p.resolve(), map_p.resolve()):
            raise UsageError(f"-o {out} would overwrite the input {p}")
    m = load_map(map_p)
    scans = read_scans(bag_p, opts.scan_topic, base_frame=opts.base_frame, progress=progress)
    if len(scans) == 0:
        raise MapkitError(f"{bag_p}: no scans on {scans.topic}")
    idx = opts.window.select(scans.stamp_ns)
    ranges = np.asarray(scans.ranges_m[idx], dtype=np.float64)
    stamps = np.asarray(scans.stamp_ns[idx], dtype=np.int64)
    sc = scans.scanner
    say(f"bag      {bag_p}: {scans.topic}, {idx.size} of {len(scans)} scans ({opts.window.describe()})")
    say(
        f"scanner  {sc.name}: {sc.beam_count} beams over {math.degrees(sc.fov_rad):.1f} deg, "
        f"{sc.range_min_m:g}-{sc.range_max_m:g} m"
    )
    prepared = prepare_recording_localizer(
        bag_p, m, sc, scans.topic, opts.localize_options(), progress=progress, info=say
    )
    simulated, cal = prepared.simulated, prepared.calibration
    hyp, _workers = prepared.localize(ranges, progress=progress)
    assert hyp.confident is not None and hyp.ambiguous is not None
    keep = hyp.confident & ~hyp.ambiguous & hyp.localized()
    k = int(keep.sum())
    say(f"fixes    {k} confident of {idx.size} scans (correlative method, calibrated: "
        f"precision {100 * cal.precision:.1f} % on its synthetic scans)")  # fmt: skip
    if k == 0:
        raise MapkitError(
            f"no confident fix in {idx.size} scans of {bag_p}: the recording cannot be localized in {map_p} "
            "(another building, another floor, or a map that no longer matches)"
        )
    if k < opts.min_fixes:
        raise MapkitError(
            f"only {k} confident fixes in {idx.size} scans of {bag_p}: too few to fit a sensor profile "
            f"(at least {opts.min_fixes}); use a longer stretch of the recording"
        )
    truth = None
    if opts.use_ground_truth:
        truth = _ground_truth_laser(
            bag_p, scans.topic, scans.frame_id, opts.base_frame, stamps[keep], m, simulated
        )
        say(
            f"truth    read for the comparison only: {int(np.isfinite(truth).all(axis=1).sum())} of {k} fixes"
        )
    fitted_from = {
        "bag": str(bag_p),
        "bag_name": bag_p.name,
        "topic": scans.topic,
        "window": opts.window.as_dict(),
        "first_stamp_ns": int(stamps.min()),
        "last_stamp_ns": int(stamps.max()),
        "map": str(map_p),
        "map_sha256": grid_sha256(m),
        "map_yaml_sha256": sha256_file(map_p),
        "scans_read": int(idx.size),
        "confident_fixes": k,
        "calibration": {"coverage": cal.coverage, "precision": cal.precision, "n_scans": cal.n_scans},
        "ground_truth_used": bool(opts.use_ground_truth),
        "mapkit_version": __version__,
    }
    threads = 1
    profile, meas = fit_profile(
        m,
        sc,
        ranges[keep],
        hyp.best()[keep],
        fitted_from=fitted_from,
        T_map_laser_truth=truth,
        threads=threads,
    )
    laser = se2_compose(hyp.best()[keep], sc.T_base_laser.as_array())
    synth_scans, synth = compare_synthetic(m, sc, laser, profile.effects, seed=opts.seed, threads=threads)
    profile = _with_check(profile, synth)
    from mapkit.localize.profile_png import profile_png

    png_bytes = profile_png(
        m, sc, meas, synth, ranges[keep], synth_scans, laser, title=f"{bag_p.name} in {map_p.name}"
    )
    from mapkit.fileio import atomic_write_bytes

    profile.save(out)
    atomic_write_bytes(png, png_bytes)
    return FitResult(
        profile=profile, measurement=meas, synthetic=synth, path=out, picture=png,
        n_scans=int(idx.size), n_fixes=k, seconds=time.perf_counter() - t0,
    )  # fmt: skip


def _with_check(profile: SensorProfile, synth: Measurement) -> SensorProfile:
    """The profile with the same measurement of synthetic scans made with it beside the real one."""
    import dataclasses

    st = synth.stats
    check = {
        "note": "the same measurement of synthetic scans made with these effects at the same poses",
        "shares_of_beams_with_map_surface": st["shares_of_beams_with_map_surface"],
        "noise_robust_sigma_m": st["noise"]["robust_sigma_m"],
        "no_return_rate_by_range": st["no_return"]["rate_by_range"],
        "scans_with_objects": st["objects"]["scans_with_objects"],
        "scans_with_vanished": st["vanished"]["scans_with_vanished"],
    }
    return dataclasses.replace(profile, measured={**profile.measured, "synthetic_check": check})


def _ground_truth_laser(
    bag: Path, topic: str, frame_id: str, base_frame: str, stamps: NDArray[np.int64], m: OccupancyMap,
    simulated: bool,
) -> NDArray[np.float64]:  # fmt: skip
    """``(K, 3)`` true laser poses at the stamps in ``m``'s frame (NaN where none within 0.1 s)."""
    from mapkit.occupancy.clean import source_link
    from mapkit.recordings.bagfile import BagError
    from mapkit.recordings.trajectories import read_ground_truth

    try:
        traj = read_ground_truth(bag, scan_topic=topic, target_frame=frame_id, base_frame=base_frame)
    except BagError as err:
        raise MapkitError(f"--use-ground-truth: {err}") from None
    poses = traj.at(stamps, round(0.1e9))
    if simulated:  # mapkit simulate records the ground truth in the map it drove in
        return poses
    T, _src = source_link(m)
    return se2_compose(T.as_array(), poses)
