"""De-skewing a scan by the motion during it: every beam seen from the laser at the scan's stamp.

A spinning LiDAR takes its beams one after another: beam ``i`` at ``stamp + i * time_increment``
(``sensor_msgs/LaserScan``; the stamp is the first beam's time). A robot turning at 200°/s with
a 0.1 s sweep turns 20° during one scan, and the scan, read as if every beam left from one
pose, is bent. With the motion known (odometry, or the tracker's scan-to-scan motion, as a
constant velocity over the scan), :func:`deskew_ranges` moves each beam's endpoint into the
laser frame at the stamp (the motion interpolated linearly in ``x, y, yaw`` to each beam's
time, as LOAM and its descendants do) and reads the points back as ranges at the scanner's own
beam angles, so the single-scan stages (which assume one pose per scan) see the scan a scanner
standing still would have taken:

* a beam angle between two neighbouring de-skewed beams that hit the same surface (range step
  under :data:`JUMP_M` or :data:`JUMP_FRACTION`) gets the range interpolated between them;
* else the nearest de-skewed beam within half a beam step gives it (a return or a no return);
* else, at the edge of the field of view the sweep turned away from, it is a no return (``inf``).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = ["JUMP_FRACTION", "JUMP_M", "deskew_ranges"]

#: Two neighbouring beams are on one surface when their ranges differ by less than this (m) ...
JUMP_M = 0.1
#: ... or this fraction of the nearer range.
JUMP_FRACTION = 0.05


def deskew_ranges(
    ranges_m: ArrayLike,
    angles_rad: ArrayLike,
    beam_dt_s: float,
    T_stamp_next: ArrayLike,
    dt_s: float,
) -> NDArray[np.float64]:
    """One scan's ranges ``(B,)`` (``inf`` = no return) as the laser at the stamp would have read
    them, given the laser's motion ``T_stamp_next`` ``(3,)`` (``x, y, yaw`` in the laser frame at
    the stamp) over ``dt_s`` seconds at a constant velocity, and the time between beams
    ``beam_dt_s`` (``time_increment``; beam ``i`` at ``i * beam_dt_s``). ``angles_rad`` ``(B,)``:
    the beam directions, monotonic. Returns ``(B,)`` ranges at the same angles; the input
    unchanged when there is no motion or no time between beams."""
    r = np.asarray(ranges_m, dtype=np.float64).reshape(-1)
    th = np.asarray(angles_rad, dtype=np.float64).reshape(-1)
    u = np.asarray(T_stamp_next, dtype=np.float64).reshape(3)
    if r.shape != th.shape:
        raise ValueError(f"deskew: {r.shape[0]} ranges for {th.shape[0]} beam angles")
    if beam_dt_s == 0.0 or dt_s <= 0.0 or not np.all(np.isfinite(u)) or not np.any(u) or r.size < 2:
        return r.copy()
    f = np.arange(r.size) * (beam_dt_s / dt_s)  # (B,) each beam's share of the motion
    dx, dy, dyaw = f * u[0], f * u[1], f * u[2]
    hit = np.isfinite(r)
    rr = np.where(hit, r, 0.0)
    px, py = rr * np.cos(th), rr * np.sin(th)
    c, s = np.cos(dyaw), np.sin(dyaw)
    qx, qy = dx + c * px - s * py, dy + s * px + c * py
    rho = np.where(hit, np.hypot(qx, qy), np.inf)
    # a no return keeps its direction, turned with the laser
    phi = np.where(hit, np.arctan2(qy, qx), th + dyaw)
    mid = 0.5 * (th[0] + th[-1])  # the field of view's middle: angles wrapped around it
    phi = mid + np.mod(phi - mid + np.pi, 2.0 * np.pi) - np.pi
    order = np.argsort(phi, kind="stable")
    phi, rho = phi[order], rho[order]
    step = float(np.median(np.abs(np.diff(th))))
    k = np.clip(np.searchsorted(phi, th), 1, phi.size - 1)
    lo, hi = k - 1, k
    a, b = rho[lo], rho[hi]
    with np.errstate(invalid="ignore"):
        near = np.minimum(a, b)
        same = (
            np.isfinite(a) & np.isfinite(b) & (np.abs(a - b) <= np.maximum(JUMP_M, JUMP_FRACTION * near))
            & (phi[hi] - phi[lo] <= 2.0 * step) & (phi[lo] <= th) & (th <= phi[hi])
        )  # fmt: skip
        w = np.where(phi[hi] > phi[lo], (th - phi[lo]) / (phi[hi] - phi[lo]), 0.0)
    out = np.where(same, a + w * (b - a), np.inf)
    nearest = np.where(np.abs(phi[lo] - th) <= np.abs(phi[hi] - th), lo, hi)
    close = ~same & (np.abs(phi[nearest] - th) <= 0.5 * step + 1e-12)
    out[close] = rho[nearest[close]]
    return out
