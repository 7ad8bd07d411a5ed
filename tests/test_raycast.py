"""Raycasting: both backends against the slow exact reference, degenerate rays, the naive baseline."""

from __future__ import annotations

import math
import subprocess
import sys

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import mapkit.scans.raycast as rc_mod
from mapkit.geometry import Pose2D, se2_compose
from mapkit.occupancy.generate import generate_apartment
from mapkit.occupancy.occmap import FREE, OCCUPIED, UNKNOWN, OccupancyMap
from mapkit.scans.raycast import Raycaster, naive_raycast, numba_available, reference_raycast
from tests.conftest import box_map

BACKENDS = [
    pytest.param("numba", marks=pytest.mark.skipif(not numba_available(), reason="numba is not installed")),
    "numpy",
]
DIAG = math.sqrt(2.0)


def image_poses(m: OccupancyMap, uv: np.ndarray, yaw_grid: np.ndarray) -> np.ndarray:
    """Map-frame poses ``(n, 3)`` from image coordinates ``(n, 2)`` (px) and grid-frame yaws."""
    xy = m.grid_to_world(uv)
    return np.c_[xy, np.asarray(yaw_grid, dtype=np.float64) + m.origin.yaw_rad]


def noise_map(origin: Pose2D | None = None, seed: int = 3) -> OccupancyMap:
    rng = np.random.default_rng(seed)
    grid = rng.choice(np.array([FREE, OCCUPIED, UNKNOWN], dtype=np.int8), size=(45, 60), p=[0.75, 0.17, 0.08])
    return OccupancyMap(grid=grid, resolution_m=0.05, origin=origin or Pose2D())


@pytest.fixture(scope="module")
def apartment() -> OccupancyMap:
    return generate_apartment()


def random_poses(m: OccupancyMap, n: int, seed: int, margin_px: float = 3.0) -> np.ndarray:
    """Poses anywhere over the image and a little around it (some inside walls, some outside)."""
    rng = np.random.default_rng(seed)
    uv = np.c_[
        rng.uniform(-margin_px, m.width_px + margin_px, n),
        rng.uniform(-margin_px, m.height_px + margin_px, n),
    ]
    return image_poses(m, uv, rng.uniform(-math.pi, math.pi, n))


def assert_exact(got: np.ndarray, ref: np.ndarray) -> None:
    """The issue's exactness targets, and more: same misses, float32-rounding agreement."""
    assert got.shape == ref.shape
    assert np.array_equal(np.isinf(got), np.isinf(ref)), "different rays without a return"
    fin = np.isfinite(ref)
    err = np.abs(got[fin].astype(np.float64) - ref[fin])
    if err.size:
        assert err.mean() < 1e-4  # mean error under 0.1 mm
        assert np.mean(err <= 1e-3) >= 0.9999  # 99.99 % within 1 mm
        assert err.max() < 1e-5  # in fact: float32 rounding of the float64 range


# ------------------------------------------------------------ against the reference


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("unknown", ["occupied", "free"])
@pytest.mark.parametrize("which", ["apartment", "noise", "yawed"])
def test_random_rays_match_reference(backend: str, unknown: str, which: str, apartment: OccupancyMap) -> None:
    if which == "apartment":
        m = apartment
    elif which == "noise":
        m = noise_map()
    else:
        m = noise_map(origin=Pose2D(1.3, -2.1, 0.7), seed=4)
    poses = random_poses(m, 40, seed=len(which) + (unknown == "free"))
    angles = np.linspace(-math.pi, math.pi, 36, endpoint=False) + 0.013
    range_max = 0.6 if which != "apartment" else 30.0  # short enough for some misses
    ref = reference_raycast(m, poses, angles, range_max, unknown=unknown)  # type: ignore[arg-type]
    got = Raycaster(m, unknown=unknown, backend=backend).cast(poses, angles, range_max)  # type: ignore[arg-type]
    assert got.dtype == np.float32
    assert_exact(got, ref)
    if which != "apartment":  # the random maps exercise every kind of ray
        assert np.isinf(ref).any() and (ref == 0).any() and ((ref > 0) & np.isfinite(ref)).any()


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("unknown", ["occupied", "free"])
def test_axis_aligned_and_diagonal_rays_from_edges_and_corners(backend: str, unknown: str) -> None:
    m = noise_map(seed=5)
    # cell centres, points on vertical / horizontal cell edges, cell corners, the grid border
    us = [0.0, 0.5, 7.0, 7.5, 12.0, 59.0, 60.0]
    vs = [0.0, 0.5, 9.0, 9.5, 20.0, 44.5, 45.0]
    uv = np.array([(u, v) for u in us for v in vs], dtype=np.float64)
    yaws = np.zeros(len(uv))
    angles = np.deg2rad(np.arange(0.0, 360.0, 45.0))  # axis-aligned and exactly through corners
    poses = image_poses(m, uv, yaws)
    ref = reference_raycast(m, poses, angles, 3.0, unknown=unknown)  # type: ignore[arg-type]
    got = Raycaster(m, unknown=unknown, backend=backend).cast(poses, angles, 3.0)  # type: ignore[arg-type]
    assert_exact(got, ref)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    seed=st.integers(0, 2**16),
    u2=st.integers(-4, 44),
    v2=st.integers(-4, 34),
    eighth=st.integers(0, 15),
    unknown=st.sampled_from(["occupied", "free"]),
)
def test_half_cell_poses_at_multiples_of_22_5_degrees(
    seed: int, u2: int, v2: int, eighth: int, unknown: str
) -> None:
    """Poses on the half-cell lattice, headings on multiples of 22.5 degrees: ties everywhere."""
    rng = np.random.default_rng(seed)
    grid = rng.choice(np.array([FREE, OCCUPIED, UNKNOWN], dtype=np.int8), size=(16, 20), p=[0.7, 0.2, 0.1])
    m = OccupancyMap(grid=grid, resolution_m=0.25)
    poses = image_poses(m, np.array([[u2 / 2.0, v2 / 2.0]]), np.array([eighth * math.pi / 8.0]))
    angles = np.deg2rad(np.arange(0.0, 360.0, 45.0))
    ref = reference_raycast(m, poses, angles, 4.0, unknown=unknown)  # type: ignore[arg-type]
    for backend in ("numba", "numpy") if numba_available() else ("numpy",):
        got = Raycaster(m, unknown=unknown, backend=backend).cast(poses, angles, 4.0)  # type: ignore[arg-type]
        assert_exact(got, ref)


# ------------------------------------------------------------ hand-checked values


@pytest.mark.parametrize("backend", BACKENDS)
def test_ranges_by_hand_in_a_box(backend: str) -> None:
    # box_map: 40 x 30 cells of 0.1 m, walls in columns 2 and 37 and rows 2 and 27, free inside
    m = box_map()
    caster = Raycaster(m, backend=backend)
    # centre of cell (col 10, row 15) = image (10.5, 15.5), heading +x: the wall starts at u = 37
    pose = image_poses(m, np.array([[10.5, 15.5]]), np.array([0.0]))
    got = caster.cast(pose, [0.0, math.pi / 2, math.pi, -math.pi / 2], 10.0)[0]
    # +x: 37 - 10.5; +y (up = towards row 2, whose lower edge is v = 3): 15.5 - 3; -x: 10.5 - 3; -y: 27 - 15.5
    np.testing.assert_allclose(got, [2.65, 1.25, 0.75, 1.15], atol=1e-6)
    # range_max clips to +inf, a hit exactly within range is kept
    assert np.isinf(caster.cast(pose, [0.0], 2.6)[0, 0])
    assert caster.cast(pose, [0.0], 2.7)[0, 0] == pytest.approx(2.65, abs=1e-6)
    # a pose inside the wall, and one exactly on the wall's face, see 0.0 in every direction
    inside = image_poses(m, np.array([[37.5, 15.5], [37.0, 15.5]]), np.zeros(2))
    np.testing.assert_array_equal(caster.cast(inside, np.linspace(0, 6, 7), 10.0), 0.0)


@pytest.mark.parametrize("backend", BACKENDS)
def test_diagonal_wall_does_not_leak_through_corners(backend: str) -> None:
    grid = np.full((20, 20), FREE, dtype=np.int8)
    for k in range(20):
        grid[19 - k, k] = OCCUPIED  # an 8-connected anti-diagonal: cells meet at corners only
    m = OccupancyMap(grid=grid, resolution_m=1.0)
    # from the cell corner (5, 5) heading down-right in the image (yaw -45 deg) the ray runs
    # through the corners (k, k); the wall cells (9, 10) and (10, 9) meet at the corner
    # (10, 10), which the ray touches first: 5 * sqrt(2) cells away
    pose = image_poses(m, np.array([[5.0, 5.0]]), np.array([-math.pi / 4]))
    got = Raycaster(m, backend=backend).cast(pose, [0.0], 100.0)[0, 0]
    ref = reference_raycast(m, pose, [0.0], 100.0)[0, 0]
    assert got == pytest.approx(5.0 * DIAG, abs=1e-5)
    assert ref == pytest.approx(5.0 * DIAG, abs=1e-9)


@pytest.mark.parametrize("backend", BACKENDS)
def test_ray_along_a_grid_line_touches_both_sides(backend: str) -> None:
    grid = np.full((10, 10), FREE, dtype=np.int8)
    grid[2, 3] = OCCUPIED  # cell [3, 4] x [2, 3]
    m = OccupancyMap(grid=grid, resolution_m=0.5)
    caster = Raycaster(m, unknown="free", backend=backend)
    # up the image (yaw +90 deg) along u = 4 (the cell's right edge) and u = 3 (its left edge)
    poses = image_poses(m, np.array([[4.0, 8.0], [3.0, 8.0], [4.5, 8.0]]), np.full(3, math.pi / 2))
    got = caster.cast(poses, [0.0], 100.0)[:, 0]
    # the edge rays touch the cell's bottom at v = 3 (5 cells = 2.5 m); a ray half a cell off misses
    np.testing.assert_allclose(got[:2], [2.5, 2.5], atol=1e-6)
    assert np.isinf(got[2])


@pytest.mark.parametrize("backend", BACKENDS)
def test_unknown_free_or_occupied_and_rays_leaving_the_grid(backend: str) -> None:
    grid = np.full((10, 20), FREE, dtype=np.int8)
    grid[:, 10:13] = UNKNOWN  # an unknown band in columns 10..12
    grid[:, 16] = OCCUPIED
    m = OccupancyMap(grid=grid, resolution_m=0.1, origin=Pose2D(-1.0, 2.0, 0.0))
    pose = image_poses(m, np.array([[5.5, 5.5]]), np.array([0.0]))
    east_west = [0.0, math.pi]
    occ = Raycaster(m, unknown="occupied", backend=backend).cast(pose, east_west, 10.0)[0]
    free = Raycaster(m, unknown="free", backend=backend).cast(pose, east_west, 10.0)[0]
    np.testing.assert_allclose(occ, [0.45, 0.55], atol=1e-6)  # unknown at u = 10; the border at u = 0
    assert free[0] == pytest.approx(1.05, abs=1e-6)  # through the band to the wall at u = 16
    assert np.isinf(free[1])  # leaves the grid at u = 0 into free space
    # from outside the grid: 0.0 when the outside blocks; with a free outside the ray enters
    outside = image_poses(
        m, np.array([[25.0, 5.5], [-3.0, 5.5], [-3.0, 20.0]]), np.array([math.pi, 0.0, 0.0])
    )
    np.testing.assert_array_equal(Raycaster(m, backend=backend).cast(outside, [0.0], 10.0), 0.0)
    got = Raycaster(m, unknown="free", backend=backend).cast(outside, [0.0], 10.0)[:, 0]
    np.testing.assert_allclose(got[:2], [0.8, 1.9], atol=1e-6)  # the wall's far face u = 17; u = 16
    assert np.isinf(got[2])  # passes below the grid


@pytest.mark.parametrize("backend", BACKENDS)
def test_origin_yaw_is_a_rigid_motion(backend: str) -> None:
    """The same image under a rotated, shifted origin gives the same ranges at moved poses."""
    base = noise_map(seed=7)
    T = Pose2D(2.5, -1.25, 0.7)
    moved = OccupancyMap(grid=base.grid, resolution_m=base.resolution_m, origin=T)
    poses = random_poses(base, 50, seed=9, margin_px=0.0)
    angles = np.linspace(0, 2 * math.pi, 24, endpoint=False)
    a = Raycaster(base, backend=backend).cast(poses, angles, 2.0)
    b = Raycaster(moved, backend=backend).cast(se2_compose(T.as_array(), poses), angles, 2.0)
    fin = np.isfinite(a)
    assert np.array_equal(fin, np.isfinite(b))
    assert np.max(np.abs(a[fin] - b[fin])) < 1e-4


# ------------------------------------------------------------ backends, chunks, threads


@pytest.mark.skipif(not numba_available(), reason="numba is not installed")
def test_backends_agree_on_the_apartment(apartment: OccupancyMap, monkeypatch: pytest.MonkeyPatch) -> None:
    rng = np.random.default_rng(11)
    free = np.argwhere(apartment.free_mask)
    cells = free[rng.integers(0, len(free), 250)]
    poses = image_poses(apartment, cells[:, ::-1] + rng.random((250, 2)), rng.uniform(0, 2 * math.pi, 250))
    angles = np.deg2rad(np.arange(360.0))
    fast = Raycaster(apartment, backend="numba").cast(poses, angles, 30.0, threads=1)
    np.testing.assert_array_equal(fast, Raycaster(apartment).cast(poses, angles, 30.0, threads=2))
    # small chunks change nothing
    monkeypatch.setattr(rc_mod, "_CHUNK_RAYS_NUMBA", 1000)
    monkeypatch.setattr(rc_mod, "_CHUNK_RAYS_NUMPY", 5000)
    np.testing.assert_array_equal(fast, Raycaster(apartment, backend="numba").cast(poses, angles, 30.0))
    slow = Raycaster(apartment, backend="numpy").cast(poses, angles, 30.0)
    assert np.array_equal(np.isinf(fast), np.isinf(slow))
    assert np.max(np.abs(fast - slow)) <= 1e-5


@pytest.mark.skipif(not numba_available(), reason="numba is not installed")
def test_one_thread_warns_nothing_and_survives_a_fork() -> None:
    """The serial kernel (compiled with numba's parallel pipeline, without a prange) says
    nothing, runs no parallel region, and a process forked after it still casts on one thread."""
    code = (
        "import multiprocessing as mp, warnings\n"
        "warnings.simplefilter('error')\n"
        "import numpy as np\n"
        "from mapkit.occupancy.generate import generate_apartment\n"
        "from mapkit.scans.raycast import Raycaster\n"
        "r = Raycaster(generate_apartment(3, seed=1), backend='numba')\n"
        "pose, angles = np.array([[6.0, 8.0, 0.3]]), np.linspace(0, 6, 90)\n"
        "out = r.cast(pose, angles, 30.0, threads=1)\n"
        "def child(q):\n"
        "    q.put(r.cast(pose, angles, 30.0, threads=1))\n"
        "if __name__ == '__main__':\n"
        "    ctx = mp.get_context('fork'); q = ctx.Queue(); p = ctx.Process(target=child, args=(q,))\n"
        "    p.start(); again = q.get(timeout=120); p.join(120)\n"
        "    assert p.exitcode == 0 and np.array_equal(out, again, equal_nan=True)\n"
        "    print('ok', int(np.isfinite(out).sum()))\n"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert done.stdout.startswith("ok ") and int(done.stdout.split()[1]) > 0, done.stdout + done.stderr


@pytest.mark.parametrize("unknown", ["occupied", "free"])
def test_leaps_never_reach_a_wall(unknown: str) -> None:
    """The table's leap is at most the distance from the cell's square to every stopping square."""
    m = noise_map(seed=8)
    table = Raycaster(m, unknown=unknown, backend="numpy").lookup_table  # type: ignore[arg-type]
    assert not table.flags.writeable
    stop_r, stop_c = np.nonzero(table < 0)  # blocking cells and the padding
    free_r, free_c = np.nonzero(table >= 0)
    gap_r = np.maximum(np.abs(free_r[:, None] - stop_r[None, :]) - 1, 0)
    gap_c = np.maximum(np.abs(free_c[:, None] - stop_c[None, :]) - 1, 0)
    square_dist = np.sqrt(gap_r**2 + gap_c**2).min(axis=1)
    leap = table[free_r, free_c].astype(np.float64)
    assert np.all((leap < square_dist) | (leap == 0.0))  # never touches (0: no leap)
    assert np.all(leap > square_dist - 1e-3)  # and gives away almost nothing
    assert np.array_equal(table[1:-1, 1:-1] == -1.0, rc_mod._blocking_mask(m, unknown))  # type: ignore[arg-type]


@pytest.mark.skipif(not numba_available(), reason="numba is not installed")
def test_kernel_constants_match_the_module() -> None:
    from mapkit.scans import _raycast_numba as kernels

    assert kernels.TIE_EPS == rc_mod.TIE_EPS
    assert kernels.AXIS_EPS == rc_mod.AXIS_EPS
    assert (kernels.BLOCK, kernels.EXIT) == (rc_mod._BLOCK, rc_mod._EXIT)


def test_auto_backend_and_bad_arguments(apartment: OccupancyMap) -> None:
    caster = Raycaster(apartment)
    assert caster.backend == ("numba" if numba_available() else "numpy")
    assert caster.cast(np.zeros((0, 3)), [0.0], 5.0).shape == (0, 1)
    assert caster.cast([[6.0, 8.0, 0.0]], [], 5.0).shape == (1, 0)
    with pytest.raises(ValueError, match=r"shape \(N, 3\)"):
        caster.cast([1.0, 2.0, 3.0], [0.0], 5.0)
    with pytest.raises(ValueError, match="angles_rad"):
        caster.cast([[1.0, 2.0, 3.0]], [[0.0]], 5.0)
    with pytest.raises(ValueError, match="finite"):
        caster.cast([[np.nan, 2.0, 3.0]], [0.0], 5.0)
    with pytest.raises(ValueError, match="range_max_m"):
        caster.cast([[1.0, 2.0, 3.0]], [0.0], 0.0)
    with pytest.raises(ValueError, match="unknown"):
        Raycaster(apartment, unknown="maybe")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="backend"):
        Raycaster(apartment, backend="cuda")  # type: ignore[arg-type]


# ------------------------------------------------------------ the naive baseline


def test_naive_marching_is_what_it_says(apartment: OccupancyMap) -> None:
    m = box_map()
    pose = image_poses(m, np.array([[10.32, 15.5]]), np.array([0.0]))
    # exact: 37 - 10.32 cells = 2.668 m; samples every 0.05 m = 0.5 cells reach u >= 37 at k = 54
    assert naive_raycast(m, pose, [0.0], 10.0)[0, 0] == pytest.approx(2.70, abs=1e-6)
    assert naive_raycast(m, pose, [0.0], 10.0, step_m=0.01)[0, 0] == pytest.approx(2.67, abs=1e-6)
    assert np.isinf(naive_raycast(m, pose, [0.0], 2.65)[0, 0])  # the hit sample lies beyond range
    # on the apartment: never short, under one step long for nearly every ray, centimetres on average
    rng = np.random.default_rng(5)
    free = np.argwhere(apartment.free_mask)
    cells = free[rng.integers(0, len(free), 60)]
    poses = image_poses(apartment, cells[:, ::-1] + rng.random((60, 2)), rng.uniform(0, 2 * math.pi, 60))
    angles = np.deg2rad(np.arange(0.0, 360.0, 6.0))
    exact = Raycaster(apartment).cast(poses, angles, 30.0).astype(np.float64)
    naive = naive_raycast(apartment, poses, angles, 30.0).astype(np.float64)
    step = apartment.resolution_m / 2
    over = naive - exact
    assert over.min() >= -1e-5
    assert np.mean(over < step) > 0.99
    assert 0.25 * step < over.mean() < 0.75 * step
