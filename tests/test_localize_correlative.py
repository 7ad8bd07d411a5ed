"""The global correlative search: branch and bound returns what exhaustive search returns (small map)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mapkit.localize import correlative as cm

RES_M = 0.05
ORIGIN_XY_M = (-1.0, 0.5)


def _synthetic_map() -> tuple[np.ndarray, np.ndarray]:
    """80 x 60 cell image (row 0 = top): outer walls, inner walls, an asymmetric room."""
    h, w = 60, 80
    occ = np.zeros((h, w), bool)
    occ[0, :] = occ[-1, :] = True
    occ[:, 0] = occ[:, -1] = True
    occ[0:25, 30] = True  # wall from the top
    occ[35:60, 55] = True  # wall from the bottom
    occ[40, 5:22] = True  # horizontal wall, lower left
    occ[10:14, 60:64] = True  # pillar
    occ[20:22, 45:50] = True  # small block
    occ[45:52, 10:13] = True  # another block (breaks symmetry)
    occ[28, 65:79] = True  # shelf on the right
    free = ~occ
    return occ, free


def _pix_to_world(row: np.ndarray, col: np.ndarray, h: int) -> tuple[np.ndarray, np.ndarray]:
    return ORIGIN_XY_M[0] + (col + 0.5) * RES_M, ORIGIN_XY_M[1] + (h - row - 0.5) * RES_M


def _ray_march(
    occ: np.ndarray,
    pose_xyyaw: tuple[float, float, float],
    beam_angles_rad: np.ndarray,
    max_range_m: float = 6.0,
    step_m: float = 0.005,
) -> np.ndarray:
    """Ranges (n,) of the beams from the laser pose; inf where nothing is hit."""
    h, w = occ.shape
    x, y, yaw = pose_xyyaw
    t = np.arange(step_m, max_range_m, step_m)
    ang = yaw + beam_angles_rad
    px = x + np.cos(ang)[:, None] * t[None, :]
    py = y + np.sin(ang)[:, None] * t[None, :]
    col = np.floor((px - ORIGIN_XY_M[0]) / RES_M).astype(int)
    row = h - 1 - np.floor((py - ORIGIN_XY_M[1]) / RES_M).astype(int)
    inside = (row >= 0) & (row < h) & (col >= 0) & (col < w)
    hit = np.zeros_like(inside)
    hit[inside] = occ[row[inside], col[inside]]
    first = np.argmax(hit, axis=1)
    rng = t[first]
    rng[~hit.any(axis=1)] = np.inf
    return rng


def _scan(occ, pose, fov_deg=360.0, n_beams=180, drop_every=0, seed=None):
    a = np.deg2rad(np.linspace(-fov_deg / 2, fov_deg / 2, n_beams, endpoint=fov_deg < 360))
    r = _ray_march(occ, pose, a)
    if drop_every:
        r[::drop_every] = np.inf
        r[40:60] = np.inf  # a gap of missing beams
    if seed is not None:
        r = r + np.random.default_rng(seed).normal(0, 0.01, r.shape)
    return cm.scan_endpoints(r, a)


@pytest.fixture(scope="module")
def world():
    occ, free = _synthetic_map()
    return occ, free


PARAMS = cm.SearchParams(
    search_resolution_m=None,
    sigma_m=0.1,
    branch_and_bound_depth=4,
    voxel_m=None,
    top_k=4,
    bucket_xy_m=0.5,
    bucket_yaw_rad=math.pi / 4,
    n_buckets_kept=12,
    nms_xy_m=0.5,
    nms_yaw_rad=math.pi / 4,
    range_percentile=100.0,
    max_range_for_step_m=2.0,
    min_relative_score=0.0,
)

POSES = [
    ((1.0, 1.5, 0.3), dict(fov_deg=360.0)),
    ((2.4, 2.8, -2.0), dict(fov_deg=180.0)),
    ((0.3, 2.2, 1.2), dict(fov_deg=180.0, drop_every=3)),
    ((2.9, 1.0, 3.0), dict(fov_deg=270.0, n_beams=100, seed=1)),
]


def test_likelihood_field_bruteforce():
    rng = np.random.default_rng(0)
    occ = rng.random((23, 31)) < 0.05
    occ[3, 4] = True
    f = cm.likelihood_field(occ, 0.1, 0.2)
    oy, ox = np.nonzero(occ)
    yy, xx = np.mgrid[0:23, 0:31]
    d = np.sqrt(((yy[..., None] - oy) ** 2 + (xx[..., None] - ox) ** 2).min(axis=-1)) * 0.1
    assert f.dtype == np.float32 and f.shape == occ.shape
    np.testing.assert_allclose(f, np.exp(-(d**2) / (2 * 0.2**2)), atol=2e-3)
    assert np.all(f[occ] == 1.0)
    assert np.all(cm.likelihood_field(np.zeros((4, 5), bool), 0.1, 0.2) == 0)


@pytest.mark.parametrize("n_levels,pad", [(1, 0), (4, 7), (5, 0), (3, 2)])
def test_pyramid_equals_bruteforce_window_max(n_levels, pad):
    rng = np.random.default_rng(n_levels)
    g = rng.integers(0, 256, (13, 17)).astype(np.uint8)
    pyr = cm.max_pyramid(g, n_levels, pad)
    assert pyr.shape == (n_levels, 13 + pad, 17 + pad)
    for d in range(n_levels):
        wd = 1 << d
        for y in range(-pad, 13):
            for x in range(-pad, 17):
                win = g[max(y, 0) : max(y + wd, 0), max(x, 0) : max(x + wd, 0)]
                expect = win.max() if win.size else 0
                assert pyr[d, y + pad, x + pad] == expect, (d, y, x)


def test_pyramid_bool_and_float():
    m = np.zeros((6, 6), bool)
    m[5, 5] = True
    p = cm.max_pyramid(m, 3)
    assert p.dtype == np.uint8 and p[2, 2, 2] == 1 and p[2, 1, 1] == 0
    f = np.random.default_rng(3).random((9, 7)).astype(np.float32)
    pf = cm.max_pyramid(f, 3, 3)
    assert pf.dtype == np.float32 and pf[2, 3, 3] == f[0:4, 0:4].max()


@pytest.mark.parametrize("res_m,depth", [(None, 4), (0.1, 3)])
def test_bnb_equals_exhaustive(world, res_m, depth):
    occ, free = world
    params = PARAMS.with_(search_resolution_m=res_m, branch_and_bound_depth=depth)
    smap = cm.build_search_map(occ, free, RES_M, ORIGIN_XY_M, params)
    for pose, kw in POSES:
        pts = _scan(occ, pose, **kw)
        rb = cm.match_bnb(smap, pts)
        re = cm.match_exhaustive(smap, pts)
        np.testing.assert_array_equal(rb.bucket_scores_int, re.bucket_scores_int)
        np.testing.assert_array_equal(rb.bucket_keys, re.bucket_keys)
        np.testing.assert_array_equal(rb.poses_xyyaw, re.poses_xyyaw)
        np.testing.assert_array_equal(rb.scores, re.scores)
        assert len(rb.scores) == params.top_k
        assert np.all(np.diff(rb.scores) <= 0) and rb.scores[-1] >= 0 and rb.scores[0] <= 1
        assert rb.n_nodes < re.n_nodes
        # the best is the true place (sanity of the whole chain)
        dxy = np.hypot(*(rb.poses_xyyaw[0, :2] - np.asarray(pose[:2])))
        dyaw = abs((rb.poses_xyyaw[0, 2] - pose[2] + math.pi) % (2 * math.pi) - math.pi)
        assert dxy < smap.resolution_m + 0.02, (pose, rb.poses_xyyaw[0])
        assert dyaw < rb.angular_step_rad + math.radians(1), (pose, rb.poses_xyyaw[0])


def test_topk_exhaustive_bucket_rule_independent(world):
    """The exhaustive top buckets equal a plain numpy evaluation of the bucket rule."""
    occ, free = world
    params = PARAMS.with_(angular_step_rad=math.radians(10.0))
    smap = cm.build_search_map(occ, free, RES_M, ORIGIN_XY_M, params)
    pts = _scan(occ, (1.0, 1.5, 0.3), fov_deg=180.0)
    re = cm.match_exhaustive(smap, pts)
    rb = cm.match_bnb(smap, pts)
    hs, ws = smap.shape
    n_a = math.ceil(2 * math.pi / math.radians(10.0) - 1e-9)
    yaws = -math.pi + np.arange(n_a) * 2 * math.pi / n_a
    allowed = smap.allowed_pyramid[0].astype(bool)
    iy, ix = np.nonzero(allowed)
    best = {}
    for a, yaw in enumerate(yaws):
        qx = math.cos(yaw) * pts[:, 0] - math.sin(yaw) * pts[:, 1]
        qy = math.sin(yaw) * pts[:, 0] + math.cos(yaw) * pts[:, 1]
        dc = np.floor(qx / RES_M + 0.5).astype(int)
        dr = np.floor(qy / RES_M + 0.5).astype(int)
        yy = iy[:, None] + dr[None]
        xx = ix[:, None] + dc[None]
        ok = (yy >= 0) & (yy < hs) & (xx >= 0) & (xx < ws)
        v = np.where(ok, smap.field_u8[np.clip(yy, 0, hs - 1), np.clip(xx, 0, ws - 1)].astype(np.int64), 0)
        s = v.sum(axis=1)
        keys = (a * hs + iy) * ws + ix
        bk = (a * 8 // n_a, iy // 10, ix // 10)
        for j in range(len(s)):
            b = (bk[0], bk[1][j], bk[2][j])
            cur = best.get(b)
            if cur is None or (s[j], -keys[j]) > cur:
                best[b] = (s[j], -keys[j])
    ranked = sorted(best.values(), reverse=True)[: params.n_buckets_kept]
    np.testing.assert_array_equal(re.bucket_scores_int, [r[0] for r in ranked])
    np.testing.assert_array_equal(re.bucket_keys, [-r[1] for r in ranked])
    np.testing.assert_array_equal(rb.bucket_keys, re.bucket_keys)
    # suppression: returned hypotheses are pairwise distinct places
    P = re.poses_xyyaw
    for i in range(len(P)):
        for j in range(i):
            dyaw = abs((P[i, 2] - P[j, 2] + math.pi) % (2 * math.pi) - math.pi)
            assert np.hypot(*(P[i, :2] - P[j, :2])) > params.nms_xy_m or dyaw > params.nms_yaw_rad


def test_partial_yaw_window_and_min_score(world):
    occ, free = world
    smap = cm.build_search_map(occ, free, RES_M, ORIGIN_XY_M, PARAMS)
    pts = _scan(occ, (2.4, 2.8, -2.0), fov_deg=180.0)
    p = PARAMS.with_(yaw_center_rad=-1.9, yaw_window_rad=math.radians(40), min_score=0.3)
    rb = cm.match_bnb(smap, pts, p)
    re = cm.match_exhaustive(smap, pts, p)
    np.testing.assert_array_equal(rb.bucket_keys, re.bucket_keys)
    np.testing.assert_array_equal(rb.poses_xyyaw, re.poses_xyyaw)
    assert np.all(np.abs(rb.poses_xyyaw[:, 2] + 1.9) <= math.radians(20) + 1e-9)
    assert np.all(rb.scores >= 0.3)


def test_deterministic(world):
    occ, free = world
    smap = cm.build_search_map(occ, free, RES_M, ORIGIN_XY_M, PARAMS.with_(voxel_m=0.1))
    pts = _scan(occ, (1.0, 1.5, 0.3), seed=2)
    r1, r2 = cm.match_bnb(smap, pts), cm.match_bnb(smap, pts.copy())
    np.testing.assert_array_equal(r1.poses_xyyaw, r2.poses_xyyaw)
    np.testing.assert_array_equal(r1.scores, r2.scores)
    assert r1.n_nodes == r2.n_nodes


def test_too_few_points_refused(world):
    occ, free = world
    smap = cm.build_search_map(occ, free, RES_M, ORIGIN_XY_M, PARAMS)
    pts = _scan(occ, (1.0, 1.5, 0.3))[:9]
    with pytest.raises(ValueError):
        cm.match_bnb(smap, pts)
    with pytest.raises(ValueError):
        cm.match_exhaustive(smap, pts)
    with pytest.raises(ValueError):  # non-finite rows do not count
        cm.match_bnb(smap, np.vstack([pts, np.full((5, 2), np.nan)]))
    with pytest.raises(ValueError):  # too few after decimation
        cm.match_bnb(smap, np.tile(pts[:1], (40, 1)), PARAMS.with_(voxel_m=0.2))


def test_decimate_keeps_first_in_order():
    pts = np.array([[0.01, 0.01], [0.02, 0.02], [0.5, 0.5], [0.03, 0.0], [0.51, 0.52]])
    out = cm.decimate_points(pts, 0.1)
    np.testing.assert_array_equal(out, pts[[0, 2]])


def test_checked_path_equals_flat_path(world):
    """A map built with a tiny memory budget uses the bounds-checked kernel: same answers."""
    occ, free = world
    big = cm.build_search_map(occ, free, RES_M, ORIGIN_XY_M, PARAMS)
    small = cm.build_search_map(occ, free, RES_M, ORIGIN_XY_M, PARAMS.with_(max_pyramid_mb=0.0))
    assert big.pad_clamps and not small.pad_clamps and small.pad == 7
    for pose, kw in POSES[:2]:
        pts = _scan(occ, pose, **kw)
        rb, rs = cm.match_bnb(big, pts), cm.match_bnb(small, pts)
        np.testing.assert_array_equal(rb.bucket_keys, rs.bucket_keys)
        np.testing.assert_array_equal(rb.bucket_scores_int, rs.bucket_scores_int)
        np.testing.assert_array_equal(rb.poses_xyyaw, rs.poses_xyyaw)


@pytest.mark.parametrize("rel", [0.8, 0.95])
def test_relative_score_rule(world, rel):
    occ, free = world
    smap = cm.build_search_map(occ, free, RES_M, ORIGIN_XY_M, PARAMS)
    p = PARAMS.with_(min_relative_score=rel)
    for pose, kw in POSES:
        pts = _scan(occ, pose, **kw)
        rb, re, r0 = (
            cm.match_bnb(smap, pts, p),
            cm.match_exhaustive(smap, pts, p),
            cm.match_exhaustive(smap, pts),
        )
        np.testing.assert_array_equal(rb.bucket_keys, re.bucket_keys)
        np.testing.assert_array_equal(rb.bucket_scores_int, re.bucket_scores_int)
        np.testing.assert_array_equal(rb.poses_xyyaw, re.poses_xyyaw)
        assert np.all(rb.scores >= rel * rb.scores[0] - 1e-12)
        # same as filtering the unrestricted result (a prefix of it)
        m = len(rb.bucket_keys)
        np.testing.assert_array_equal(rb.bucket_keys, r0.bucket_keys[:m])


def test_module_defaults_bnb_equals_exhaustive(world):
    """With the module defaults (0.1 m search grid, relative-score rule, decimation)."""
    occ, free = world
    smap = cm.build_search_map(occ, free, RES_M, ORIGIN_XY_M)
    for pose, kw in POSES:
        pts = _scan(occ, pose, **kw)
        rb, re = cm.match_bnb(smap, pts), cm.match_exhaustive(smap, pts)
        np.testing.assert_array_equal(rb.bucket_keys, re.bucket_keys)
        np.testing.assert_array_equal(rb.bucket_scores_int, re.bucket_scores_int)
        np.testing.assert_array_equal(rb.poses_xyyaw, re.poses_xyyaw)
        np.testing.assert_array_equal(rb.scores, re.scores)
