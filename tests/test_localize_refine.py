"""Refinement (LM on the distance field, and the Open3D ICP reference) on a small asymmetric map
with ray-marched scans: convergence from perturbed starts, too few points, rotated origins."""

from __future__ import annotations

import math

import numpy as np
import pytest
from numpy.typing import ArrayLike

from mapkit.geometry import se2_compose, se2_inverse, wrap_angle
from mapkit.localize import field, icp, refine


def _scan_to_points(range_m: ArrayLike, angle_rad: ArrayLike) -> np.ndarray:
    r = np.asarray(range_m, dtype=np.float64)
    a = np.asarray(angle_rad, dtype=np.float64)
    ok = np.isfinite(r) & (r > 0.05) & (r < 79.0)  # CARMEN logs write 81.83 m for no return
    return np.stack([r[ok] * np.cos(a[ok]), r[ok] * np.sin(a[ok])], axis=1)


def _pose_errors(T_est: ArrayLike, T_true: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
    a, b = np.asarray(T_est, dtype=np.float64), np.asarray(T_true, dtype=np.float64)
    return np.hypot(a[..., 0] - b[..., 0], a[..., 1] - b[..., 1]), np.abs(wrap_angle(a[..., 2] - b[..., 2]))


class rf:
    se2_compose = staticmethod(se2_compose)
    se2_inverse = staticmethod(se2_inverse)
    scan_to_points = staticmethod(_scan_to_points)
    pose_errors = staticmethod(_pose_errors)
    distance_field = staticmethod(field.distance_field)
    prepare_lm = staticmethod(refine.prepare_lm)
    refine_lm = staticmethod(refine.refine_lm)
    LMField = refine.LMField
    prepare_icp = staticmethod(icp.prepare_icp)
    refine_icp = staticmethod(icp.refine_icp)
    IcpTarget = icp.IcpTarget
    boundary_points = staticmethod(icp.boundary_points)

RES_M = 0.05
ORIGIN = np.array([-1.0, 0.5, 0.0])  # T_map_grid (lower-left corner), not at zero on purpose


def make_test_map() -> np.ndarray:
    """(80, 100) bool occupied grid, image order (row 0 = top): 5 m x 4 m, three rooms."""
    H, W = 80, 100
    occ = np.zeros((H, W), dtype=bool)
    occ[:2, :] = occ[-2:, :] = True
    occ[:, :2] = occ[:, -2:] = True
    occ[:, 40:42] = True  # vertical wall at x ~ 2 m
    occ[30:42, 40:42] = False  # door
    occ[45:47, 42:] = True  # horizontal wall in the right part
    occ[45:47, 70:80] = False  # door
    occ[12:20, 14:18] = True  # pillar in the left room
    occ[60:66, 12:30] = True  # low-left block
    occ[8:20, 80:83] = True  # L-shape upper right
    occ[8:11, 70:83] = True
    occ[58:70, 88:92] = True  # stub lower right
    return occ


def raymarch(
    occ: np.ndarray,
    T_map_grid: np.ndarray,
    res_m: float,
    T_map_laser: np.ndarray,
    angle_rad: np.ndarray,
    max_range_m: float = 8.0,
    step_m: float = 0.005,
) -> np.ndarray:
    """Ranges (m) to the first occupied cell along each beam (``inf`` = no return).

    Marches ``step_m`` steps (exact to ``step_m``); cells outside the grid end the beam
    without a return. Works in the grid frame, so any origin yaw is handled.
    """
    H, W = occ.shape
    T_grid_laser = rf.se2_compose(rf.se2_inverse(T_map_grid), T_map_laser)
    t = np.arange(step_m, max_range_m, step_m)
    a = T_grid_laser[2] + np.asarray(angle_rad)
    x = T_grid_laser[0] + np.cos(a)[:, None] * t[None, :]
    y = T_grid_laser[1] + np.sin(a)[:, None] * t[None, :]
    col = np.floor(x / res_m).astype(np.int64)
    row = H - 1 - np.floor(y / res_m).astype(np.int64)
    inside = (col >= 0) & (col < W) & (row >= 0) & (row < H)
    hit = np.zeros_like(inside)
    hit[inside] = occ[row[inside], col[inside]]
    stop = hit | ~inside
    first = np.argmax(stop, axis=1)
    any_stop = stop[np.arange(len(a)), first]
    is_hit = hit[np.arange(len(a)), first] & any_stop
    return np.where(is_hit, t[first], np.inf)


TRUE_POSES = np.array([[0.0, 2.6, 0.3], [2.5, 1.3, -2.0], [2.2, 3.3, 1.2]])


def perturbed_starts(T: np.ndarray, d_m: float = 0.3, d_rad: float = math.radians(10)) -> np.ndarray:
    """8 starts: +-d_m along 4 diagonal directions, each with +-d_rad."""
    out = []
    for k, phi in enumerate(np.deg2rad([45, 135, 225, 315])):
        for sgn in (1, -1):
            step = np.array([d_m * math.cos(phi), d_m * math.sin(phi), sgn * d_rad * (1 if k % 2 else -1)])
            out.append(T + step)
    return np.array(out)


@pytest.fixture(scope="module")
def occ() -> np.ndarray:
    return make_test_map()


@pytest.fixture(scope="module")
def lm_field(occ: np.ndarray) -> rf.LMField:
    return rf.prepare_lm(occ, RES_M, ORIGIN, max_distance_m=1.0, surface="boundary")


@pytest.fixture(scope="module")
def icp_target(occ: np.ndarray) -> rf.IcpTarget:
    return rf.prepare_icp(occ, RES_M, ORIGIN, surface="boundary")


def scan(occ: np.ndarray, T: np.ndarray, fov: str) -> np.ndarray:
    if fov == "360":
        ang = np.deg2rad(np.arange(360.0))
        r = raymarch(occ, ORIGIN, RES_M, T, ang)
    else:  # 180 deg FoV, 1 deg apart, every 7th beam and a 15-beam block missing
        ang = np.deg2rad(np.arange(-90.0, 90.0))
        r = raymarch(occ, ORIGIN, RES_M, T, ang)
        r[::7] = np.inf
        r[100:115] = np.nan
    return rf.scan_to_points(r, ang)


def test_distance_field_values() -> None:
    occ = np.zeros((9, 9), dtype=bool)
    occ[4, 4] = True
    d = rf.distance_field(occ, 0.1, 0.25)
    assert d.dtype == np.float32 and d.shape == (9, 9)
    assert d[4, 4] == 0.0
    assert d[4, 5] == pytest.approx(0.1, abs=1e-6)
    assert d[5, 5] == pytest.approx(math.sqrt(2) * 0.1, abs=1e-5)
    assert d.max() == pytest.approx(0.25)
    s = rf.distance_field(occ, 0.1, 0.25, signed=True)
    assert s[4, 4] == pytest.approx(-0.05) and s[4, 5] == pytest.approx(0.05)


def test_raymarch_sane(occ: np.ndarray) -> None:
    # laser at grid (0.5 m, 2.0 m) looking -x: wall cells 0..1 end at x = 0.1 m
    T = rf.se2_compose(ORIGIN, [0.5, 2.0, math.pi])
    r = raymarch(occ, ORIGIN, RES_M, T, np.array([0.0]))
    assert r[0] == pytest.approx(0.4, abs=0.006)


@pytest.mark.parametrize("fov", ["360", "180"])
@pytest.mark.parametrize("method", ["lm", "icp"])
def test_converges_from_perturbed_starts(occ, lm_field, icp_target, fov: str, method: str) -> None:
    for T in TRUE_POSES:
        pts = scan(occ, T, fov)
        if method == "icp" and fov == "180":
            # ICP's basin is narrower: from the 8 extreme 0.3 m + 10 deg starts it misses 1-2
            # per pose in this map's 180 deg views (LM: none); see measure.py for the shares
            starts = perturbed_starts(T, 0.2, math.radians(7))
        else:
            starts = perturbed_starts(T)
        if method == "lm":
            res = rf.refine_lm(lm_field, pts, starts)
        else:
            res = rf.refine_icp(icp_target, pts, starts)
        pos, yaw = rf.pose_errors(res.T_map_laser, T)
        assert res.T_map_laser.shape == (8, 3)
        assert np.all(pos < 0.02), (T, fov, method, pos)
        assert np.all(np.rad2deg(yaw) < 0.5), (T, fov, method, np.rad2deg(yaw))
        assert np.all(res.inlier_fraction > 0.9)
        cov = res.covariance
        assert np.all(np.isfinite(cov))
        assert np.all(np.linalg.eigvalsh(cov) > 0)
        assert np.all(np.sqrt(cov[:, 0, 0]) < 0.02)


def test_too_few_points_refused(lm_field, icp_target) -> None:
    pts = np.array([[1.0, 0.0], [0.0, 1.0], [1.0, 1.0]])
    with pytest.raises(ValueError, match="valid points"):
        rf.refine_lm(lm_field, pts, np.zeros(3))
    with pytest.raises(ValueError, match="valid points"):
        rf.refine_icp(icp_target, pts, np.zeros(3))
    ranges = np.full(180, 81.83)  # all "no return"
    ranges[:5] = 2.0
    p = rf.scan_to_points(ranges, np.deg2rad(np.arange(-90.0, 90.0)))
    assert p.shape == (5, 2)
    with pytest.raises(ValueError):
        rf.refine_lm(lm_field, p, np.zeros((2, 3)))


def test_batch_equals_single_and_deterministic(occ, lm_field) -> None:
    T = TRUE_POSES[0]
    pts = scan(occ, T, "360")
    starts = perturbed_starts(T, 0.1, math.radians(3))
    batch = rf.refine_lm(lm_field, pts, starts)
    again = rf.refine_lm(lm_field, pts, starts)
    np.testing.assert_array_equal(batch.T_map_laser, again.T_map_laser)
    one = rf.refine_lm(lm_field, pts, starts[3])
    np.testing.assert_allclose(one.T_map_laser[0], batch.T_map_laser[3], atol=1e-12)
    assert one.information.shape == (1, 3, 3) and one.iterations[0] > 0


def test_rotated_origin(occ) -> None:
    """A map origin with yaw: results and covariances come back in the map frame."""
    origin = np.array([3.0, -2.0, 0.7])
    field = rf.prepare_lm(occ, RES_M, origin, surface="boundary")
    T_grid = rf.se2_compose(rf.se2_inverse(ORIGIN), TRUE_POSES[1])
    T = rf.se2_compose(origin, T_grid)
    ang = np.deg2rad(np.arange(360.0))
    pts = rf.scan_to_points(raymarch(occ, origin, RES_M, T, ang), ang)
    res = rf.refine_lm(field, pts, perturbed_starts(T, 0.2, math.radians(5)))
    pos, yaw = rf.pose_errors(res.T_map_laser, T)
    assert np.all(pos < 0.02) and np.all(np.rad2deg(yaw) < 0.5)
    tgt = rf.prepare_icp(occ, RES_M, origin, surface="boundary")
    res2 = rf.refine_icp(tgt, pts, perturbed_starts(T, 0.2, math.radians(5)))
    pos2, yaw2 = rf.pose_errors(res2.T_map_laser, T)
    assert np.all(pos2 < 0.02) and np.all(np.rad2deg(yaw2) < 0.5)


def test_normals_perpendicular_to_walls(occ) -> None:
    pts, nrm, two_sided = rf.boundary_points(occ, RES_M, ORIGIN)
    assert two_sided.mean() < 0.1  # walls >= 2 cells thick: only a few corner / end cells
    np.testing.assert_allclose(np.hypot(nrm[:, 0], nrm[:, 1]), 1.0, atol=1e-9)
    # inner face of the left outer wall (col 1, rows away from corners): normal = +x
    x_face = ORIGIN[0] + 1.5 * RES_M
    sel = (np.abs(pts[:, 0] - x_face) < 1e-9) & (pts[:, 1] > ORIGIN[1] + 1.2) & (pts[:, 1] < ORIGIN[1] + 2.0)
    assert sel.sum() > 5
    np.testing.assert_allclose(nrm[sel], np.tile([1.0, 0.0], (sel.sum(), 1)), atol=1e-6)
