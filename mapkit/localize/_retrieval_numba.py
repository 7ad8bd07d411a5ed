"""numba kernels of :mod:`mapkit.localize.retrieval`: the beam re-ranking and the distinct
places, one scan at a time (compiled once at install, ``python -m mapkit.warmup``)."""

from __future__ import annotations

import math

import numpy as np
from numba import njit


@njit(cache=True, nogil=True)
def rerank_costs(ring_log, beam_at, nn, positions, qb, tau2):  # type: ignore[no-untyped-def]  # pragma: no cover
    """``(M,)`` truncated costs ``sum_b min((ring[p, beam_at[h, b]] - qb[b])^2, tau2)`` of the
    shortlist ``nn`` (``p = nn % positions``, ``h = nn // positions``) over the beams with a
    return (``qb`` not NaN)."""
    out = np.empty(nn.shape[0], dtype=np.float32)
    for m in range(nn.shape[0]):
        p = nn[m] % positions
        h = nn[m] // positions
        acc = 0.0
        for b in range(qb.shape[0]):
            q = qb[b]
            if q != q:  # NaN: no return
                continue
            e = ring_log[p, beam_at[h, b]] - q
            e = e * e
            acc += e if e < tau2 else tau2
        out[m] = acc
    return out


@njit(cache=True, nogil=True)
def distinct(x, y, yaw, k, r2, yaw_rad):  # type: ignore[no-untyped-def]  # pragma: no cover
    """Greedy non-maximum suppression over poses best first: indices of at most ``k`` of them,
    each farther than ``sqrt(r2)`` from or turned ``yaw_rad`` or more from every earlier one."""
    keep = np.empty(k, dtype=np.int64)
    n = 0
    for i in range(x.shape[0]):
        ok = True
        for j in range(n):
            a = keep[j]
            dyaw = abs((yaw[i] - yaw[a] + math.pi) % (2.0 * math.pi) - math.pi)
            if (x[i] - x[a]) ** 2 + (y[i] - y[a]) ** 2 < r2 and dyaw < yaw_rad:
                ok = False
                break
        if ok:
            keep[n] = i
            n += 1
            if n == k:
                break
    return keep[:n]
