"""Compiled kernels of :mod:`mapkit.localize.refine` (numba): robust Levenberg-Marquardt on a
distance field, in the padded grid frame (metres, x right, y up; field rows grow with y).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit
from numpy.typing import NDArray


@njit(cache=True, nogil=True)
def _sample(f: NDArray[np.float32], inv_res: float, out_value: float, x: float, y: float
            ) -> tuple[float, float, float]:  # pragma: no cover - compiled
    """Bilinear value and gradient (per metre) of ``f`` (row = grid y) at grid ``(x, y)``."""
    fx = x * inv_res - 0.5
    fy = y * inv_res - 0.5
    H, W = f.shape
    if not (fx >= 0.0 and fy >= 0.0 and fx < W - 1 and fy < H - 1):
        return out_value, 0.0, 0.0
    j = int(fx)
    i = int(fy)
    ax = fx - j
    ay = fy - i
    d00 = f[i, j]
    d01 = f[i, j + 1]
    d10 = f[i + 1, j]
    d11 = f[i + 1, j + 1]
    d = (1.0 - ay) * ((1.0 - ax) * d00 + ax * d01) + ay * ((1.0 - ax) * d10 + ax * d11)
    gx = ((1.0 - ay) * (d01 - d00) + ay * (d11 - d10)) * inv_res
    gy = ((1.0 - ax) * (d10 - d00) + ax * (d11 - d01)) * inv_res
    return d, gx, gy


@njit(cache=True, nogil=True)
def _rho_w(r: float, c: float, kernel: int) -> tuple[float, float]:  # pragma: no cover
    """Robust cost rho(r) and IRLS weight w(r) = rho'(r)/r."""
    a = abs(r)
    if kernel == 0:  # Huber
        if a <= c:
            return 0.5 * r * r, 1.0
        return c * (a - 0.5 * c), c / a
    if kernel == 1:  # Cauchy
        u = (r / c) ** 2
        return 0.5 * c * c * math.log1p(u), 1.0 / (1.0 + u)
    if kernel == 2:  # Tukey biweight
        if a <= c:
            u = 1.0 - (r / c) ** 2
            return c * c / 6.0 * (1.0 - u * u * u), u * u
        return c * c / 6.0, 0.0
    return 0.5 * r * r, 1.0  # plain least squares


@njit(cache=True, nogil=True)
def _evaluate(f, inv_res, out_value, pts, pre, pre_ok, interior, fs_level, fs_weight, x, y,  # type: ignore[no-untyped-def]
              yaw, c, kernel, inlier_m):  # pragma: no cover - compiled
    """Robust cost, normal equations and statistics at one pose (grid frame).

    Endpoint residuals ``r_i = D(T p_i)``; optional free-space hinge residuals
    ``s_i = max(0, I_q(T b_i) - fs_level)`` at points ``b_i`` a little before each endpoint,
    ``I_q`` the depth inside obstacles seen from the beam's quadrant ``q`` (weight
    ``fs_weight``; 0 disables). ``Hc`` (endpoints only) is the covariance Hessian.
    """
    cs = math.cos(yaw)
    sn = math.sin(yaw)
    cost = 0.0
    H = np.zeros((3, 3))
    Hc = np.zeros((3, 3))
    g = np.zeros(3)
    sw = 0.0
    swr2 = 0.0
    n_in = 0
    for i in range(pts.shape[0]):
        qx = cs * pts[i, 0] - sn * pts[i, 1]
        qy = sn * pts[i, 0] + cs * pts[i, 1]
        d, gx, gy = _sample(f, inv_res, out_value, x + qx, y + qy)
        rho, w = _rho_w(d, c, kernel)
        cost += rho
        if abs(d) < inlier_m:
            n_in += 1
        j0 = gx
        j1 = gy
        j2 = -gx * qy + gy * qx
        sw += w
        swr2 += w * d * d
        Hc[0, 0] += w * j0 * j0
        Hc[0, 1] += w * j0 * j1
        Hc[0, 2] += w * j0 * j2
        Hc[1, 1] += w * j1 * j1
        Hc[1, 2] += w * j1 * j2
        Hc[2, 2] += w * j2 * j2
        g[0] += w * j0 * d
        g[1] += w * j1 * d
        g[2] += w * j2 * d
        if fs_weight > 0.0 and pre_ok[i]:
            bx = cs * pre[i, 0] - sn * pre[i, 1]
            by = sn * pre[i, 0] + cs * pre[i, 1]
            q = 0
            if bx < 0.0:
                q = 1 if by >= 0.0 else 2
            elif by < 0.0:
                q = 3
            e, ex, ey = _sample(interior[q], inv_res, 0.0, x + bx, y + by)
            s = e - fs_level
            if s > 0.0:  # the beam passes through an obstacle just before its endpoint
                rho2, w2 = _rho_w(s, c, kernel)
                cost += fs_weight * rho2
                w2 *= fs_weight
                k0 = ex
                k1 = ey
                k2 = -ex * by + ey * bx
                H[0, 0] += w2 * k0 * k0
                H[0, 1] += w2 * k0 * k1
                H[0, 2] += w2 * k0 * k2
                H[1, 1] += w2 * k1 * k1
                H[1, 2] += w2 * k1 * k2
                H[2, 2] += w2 * k2 * k2
                g[0] += w2 * k0 * s
                g[1] += w2 * k1 * s
                g[2] += w2 * k2 * s
    Hc[1, 0] = Hc[0, 1]
    Hc[2, 0] = Hc[0, 2]
    Hc[2, 1] = Hc[1, 2]
    H[1, 0] = H[0, 1]
    H[2, 0] = H[0, 2]
    H[2, 1] = H[1, 2]
    H += Hc
    return cost, H, Hc, g, sw, swr2, n_in


@njit(cache=True, nogil=True)
def _solve3(A, b):  # type: ignore[no-untyped-def]  # pragma: no cover - compiled
    """Solve a 3x3 system by Cramer's rule; ok=False if (near) singular."""
    det = (A[0, 0] * (A[1, 1] * A[2, 2] - A[1, 2] * A[2, 1])
           - A[0, 1] * (A[1, 0] * A[2, 2] - A[1, 2] * A[2, 0])
           + A[0, 2] * (A[1, 0] * A[2, 1] - A[1, 1] * A[2, 0]))
    scale = abs(A[0, 0] * A[1, 1] * A[2, 2]) + 1e-300
    x = np.zeros(3)
    if not abs(det) > 1e-14 * scale:
        return x, False
    inv = 1.0 / det
    x[0] = (b[0] * (A[1, 1] * A[2, 2] - A[1, 2] * A[2, 1])
            - A[0, 1] * (b[1] * A[2, 2] - A[1, 2] * b[2])
            + A[0, 2] * (b[1] * A[2, 1] - A[1, 1] * b[2])) * inv
    x[1] = (A[0, 0] * (b[1] * A[2, 2] - A[1, 2] * b[2])
            - b[0] * (A[1, 0] * A[2, 2] - A[1, 2] * A[2, 0])
            + A[0, 2] * (A[1, 0] * b[2] - b[1] * A[2, 0])) * inv
    x[2] = (A[0, 0] * (A[1, 1] * b[2] - b[1] * A[2, 1])
            - A[0, 1] * (A[1, 0] * b[2] - b[1] * A[2, 0])
            + b[0] * (A[1, 0] * A[2, 1] - A[1, 1] * A[2, 0])) * inv
    return x, True


@njit(cache=True, nogil=True)
def _lm_batch(f, inv_res, out_value, pts, pre, pre_ok, interior, fs_level, fs_weight, starts, c,  # type: ignore[no-untyped-def]
              kernel, max_iters, tol_xy_m, tol_yaw_rad, inlier_m, lambda0
              ):  # pragma: no cover - compiled
    """Levenberg-Marquardt for each start; returns poses, cost, inliers, iterations, H, s2."""
    K = starts.shape[0]
    n = pts.shape[0]
    poses = starts.copy()
    costs = np.empty(K)
    inl = np.empty(K)
    iters = np.zeros(K, dtype=np.int64)
    Hs = np.zeros((K, 3, 3))
    s2 = np.empty(K)
    A = np.zeros((3, 3))
    rhs = np.zeros(3)
    for k in range(K):
        x = poses[k, 0]
        y = poses[k, 1]
        t = poses[k, 2]
        cost, H, Hc, g, sw, swr2, n_in = _evaluate(f, inv_res, out_value, pts, pre, pre_ok,
                                                   interior, fs_level, fs_weight, x, y, t, c,
                                                   kernel, inlier_m)
        lam = lambda0
        it = 0
        while it < max_iters:
            it += 1
            for a in range(3):
                for b in range(3):
                    A[a, b] = H[a, b]
                A[a, a] = H[a, a] * (1.0 + lam) + 1e-12
                rhs[a] = -g[a]
            dx, ok = _solve3(A, rhs)
            if not ok:
                break
            xn = x + dx[0]
            yn = y + dx[1]
            tn = t + dx[2]
            cn, Hn, Hcn, gn, swn, swr2n, n_inn = _evaluate(
                f, inv_res, out_value, pts, pre, pre_ok, interior, fs_level, fs_weight, xn, yn,
                tn, c, kernel, inlier_m)
            if cn <= cost:
                x, y, t = xn, yn, tn
                cost, H, Hc, g, sw, swr2, n_in = cn, Hn, Hcn, gn, swn, swr2n, n_inn
                lam = max(lam * 0.2, 1e-9)
                if math.hypot(dx[0], dx[1]) < tol_xy_m and abs(dx[2]) < tol_yaw_rad:
                    break
            else:
                lam *= 10.0
                if lam > 1e8:
                    break
        poses[k, 0] = x
        poses[k, 1] = y
        poses[k, 2] = math.atan2(math.sin(t), math.cos(t))
        costs[k] = cost / n
        inl[k] = n_in / n
        iters[k] = it
        Hs[k] = Hc
        s2[k] = swr2 / max(sw - 3.0, 1.0)
    return poses, costs, inl, iters, Hs, s2


@njit(cache=True, nogil=True)
def _cluster_sums(f, inv_res, out_value, pts, poses, c, kernel, cluster, n_clusters):  # type: ignore[no-untyped-def]  # pragma: no cover
    """Per cluster of points and each of the K poses: ``S[k, m] = sum_{i in m} psi(r_i) J_i``
    (``psi = w r``: what the residuals of the cluster push) and ``A[k, m] = sum_{i in m} w_i J_i``
    (how a common shift of the cluster's residuals, its wall drawn off, pushes)."""
    K = poses.shape[0]
    S = np.zeros((K, n_clusters, 3))
    A = np.zeros((K, n_clusters, 3))
    for k in range(K):
        cs = math.cos(poses[k, 2])
        sn = math.sin(poses[k, 2])
        for i in range(pts.shape[0]):
            qx = cs * pts[i, 0] - sn * pts[i, 1]
            qy = sn * pts[i, 0] + cs * pts[i, 1]
            d, gx, gy = _sample(f, inv_res, out_value, poses[k, 0] + qx, poses[k, 1] + qy)
            _, w = _rho_w(d, c, kernel)
            j0, j1, j2 = gx, gy, -gx * qy + gy * qx
            m = cluster[i]
            S[k, m, 0] += w * d * j0
            S[k, m, 1] += w * d * j1
            S[k, m, 2] += w * d * j2
            A[k, m, 0] += w * j0
            A[k, m, 1] += w * j1
            A[k, m, 2] += w * j2
    return S, A
