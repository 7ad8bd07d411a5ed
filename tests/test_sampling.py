"""Free-space pose sampling with clearance, regions, and train/validation splits."""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
import pytest
from numpy.typing import NDArray

from mapkit.errors import UsageError
from mapkit.geometry import Pose2D
from mapkit.occupancy.generate import apartment_layout, generate_apartment
from mapkit.occupancy.occmap import FREE, OCCUPIED, UNKNOWN, OccupancyMap
from mapkit.scans.sampling import (
    SPLIT_TRAIN,
    SPLIT_VAL,
    cell_clearance_m,
    clearance_ok,
    reachable_free_mask,
    region_mask_from_image,
    region_mask_from_polygon,
    sample_poses,
    split_random,
    split_spatial,
)
from tests.brute_geometry import brute_clearance_m, to_image_coords
from tests.conftest import box_map

APARTMENT = generate_apartment()  # 12 x 16 m, 0.05 m cells, seed 0


def rng(seed: int = 0) -> np.random.Generator:
    return np.random.default_rng(seed)


def messy_map() -> OccupancyMap:
    """The apartment with unknown blobs and occupied specks, rotated and shifted in the map frame."""
    g = APARTMENT.grid.copy()
    r = np.random.default_rng(7)
    free_r, free_c = np.nonzero(g == FREE)
    for i in r.choice(free_r.size, 40, replace=False):
        rr, cc = free_r[i], free_c[i]
        g[rr : rr + r.integers(1, 6), cc : cc + r.integers(1, 6)] = UNKNOWN if i % 2 else OCCUPIED
    return OccupancyMap(grid=g, resolution_m=0.05, origin=Pose2D(-3.2, 1.7, 0.6))


def two_rooms(door: bool) -> OccupancyMap:
    """Two 3 x 3 m rooms side by side (0.1 m cells), with or without a door between them."""
    g = np.full((32, 63), OCCUPIED, dtype=np.int8)
    g[1:31, 1:31] = FREE  # left room, x in [0.1, 3.1)
    g[1:31, 32:62] = FREE  # right room, x in [3.2, 6.2)
    if door:
        g[12:20, 31] = FREE
    return OccupancyMap(grid=g, resolution_m=0.1)


# ================================================================ clearance


def test_cell_clearance_is_the_centre_distance_minus_half_a_cell() -> None:
    m = box_map(40, 30, 0.1)  # free interior rows/cols 3..-4
    cl = cell_clearance_m(m)
    assert cl[15, 3] == pytest.approx(0.05)  # next to the wall ring, straight across
    assert cl[15, 10] == pytest.approx(0.75)  # wall ring at column 2
    assert np.all(cl[~m.free_mask] == 0)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_clearance_ok_agrees_with_brute_force(seed: int) -> None:
    r = rng(seed)
    g = np.where(r.random((40, 50)) < 0.08, OCCUPIED, FREE).astype(np.int8)
    g[r.random((40, 50)) < 0.03] = UNKNOWN
    m = OccupancyMap(grid=g, resolution_m=0.1, origin=Pose2D(1.3, -2.0, float(r.uniform(-3, 3))))
    uv = np.column_stack([r.uniform(-1, 51, 6000), r.uniform(-1, 41, 6000)])
    # put a third of the points exactly on cell edges and corners
    uv[:2000] = np.round(uv[:2000] * 2) / 2
    xy = m.grid_to_world(uv)
    clearance = r.uniform(0.0, 0.35, 6000)
    clearance[:500] = 0.0
    truth = brute_clearance_m(m, xy)
    got = clearance_ok(m, xy, clearance)
    decided = np.abs(truth - clearance) > 1e-9
    expect = (truth >= clearance) & (truth > 0)
    assert np.array_equal(got[decided], expect[decided])
    assert got.sum() > 1000 and (~got).sum() > 1000


@pytest.mark.parametrize("clearance_m", [0.0, 0.2, 0.33])
def test_every_sample_keeps_its_clearance(clearance_m: float) -> None:
    m = messy_map()
    poses = sample_poses(m, 4000, rng(1), clearance_m=clearance_m)
    d = brute_clearance_m(m, poses[:, :2])
    assert d.min() >= clearance_m - 1e-9
    assert d.min() > 0
    # and the test is not needlessly conservative: samples come within a cell of the limit
    assert d.min() < clearance_m + m.resolution_m


def test_samples_are_uniform_over_the_rooms() -> None:
    layout = apartment_layout(5, seed=0)
    clearance = 0.2
    n = 40_000
    poses = sample_poses(APARTMENT, n, rng(3), clearance_m=clearance)
    areas = []
    counts = []
    for s in layout.spaces:
        f = s.floor
        inside = (
            (poses[:, 0] >= f.x0_m)
            & (poses[:, 0] < f.x1_m)
            & (poses[:, 1] >= f.y0_m)
            & (poses[:, 1] < f.y1_m)
        )
        counts.append(int(inside.sum()))
        areas.append((f.width_m - 2 * clearance) * (f.height_m - 2 * clearance))
    # each door widens the allowed area of both spaces it joins by the strip in front of it
    # less two quarter discs around the jambs
    for d in layout.doors:
        for i in d.spaces:
            areas[i] += d.width_m * clearance - math.pi * clearance**2 / 2
    share = np.array(areas) / sum(areas)
    expected = share * n
    got = np.array(counts)
    tol = 0.01 * expected + 4 * np.sqrt(expected)
    assert np.all(np.abs(got - expected) < tol), (got, expected.round())
    assert got.sum() > 0.99 * n  # the rest stand in doorways


def test_samples_are_uniform_inside_one_room() -> None:
    m = box_map(60, 40, 0.1)  # free x in [0.3, 5.7), y in [0.3, 3.7)
    poses = sample_poses(m, 20_000, rng(4), clearance_m=0.25)
    x, y = poses[:, 0], poses[:, 1]
    assert x.min() >= 0.55 - 1e-9 and x.max() <= 5.45 + 1e-9
    assert y.min() >= 0.55 - 1e-9 and y.max() <= 3.45 + 1e-9
    for v, lo, hi in ((x, 0.55, 5.45), (y, 0.55, 3.45)):
        hist, _ = np.histogram(v, bins=20, range=(lo, hi))
        expected = v.size / 20
        chi2 = float(((hist - expected) ** 2 / expected).sum())
        assert chi2 < 45  # 19 dof: p ~ 1e-3


# ================================================================ regions


def test_closed_room_gets_no_samples_with_a_seed() -> None:
    m = two_rooms(door=False)
    left = sample_poses(m, 2000, rng(0), seed_xy=(1.0, 1.5))
    assert np.all(left[:, 0] < 3.1)
    both = sample_poses(m, 2000, rng(0))
    assert (both[:, 0] < 3.1).sum() > 800 and (both[:, 0] > 3.2).sum() > 800
    mask = reachable_free_mask(m, clearance_m=0.2, seed_xy=(5.0, 1.5))
    assert mask[:, 32:].any() and not mask[:, :31].any()
    # with a door, the seed reaches both rooms
    door = reachable_free_mask(two_rooms(door=True), clearance_m=0.2, seed_xy=(1.0, 1.5))
    assert door[:, :31].any() and door[:, 32:].any()


def test_a_door_too_narrow_for_the_clearance_separates_the_rooms() -> None:
    m = two_rooms(door=True)  # 0.8 m door
    mask = reachable_free_mask(m, clearance_m=0.45, seed_xy=(1.0, 1.5))
    assert mask[:, :31].any() and not mask[:, 32:].any()


def test_seed_near_a_wall_snaps_into_its_own_region() -> None:
    m = two_rooms(door=False)
    mask = reachable_free_mask(m, clearance_m=0.3, seed_xy=(0.12, 0.12))
    assert mask[:, :31].any() and not mask[:, 32:].any()


def test_small_free_specks_are_not_reachable() -> None:
    g = two_rooms(door=True).grid.copy()
    g[5:10, 40:45] = OCCUPIED
    g[6:9, 41:44] = FREE  # a 0.3 x 0.3 m pocket inside a pillar
    m = OccupancyMap(grid=g, resolution_m=0.1)
    mask = reachable_free_mask(m, clearance_m=0.0)
    assert not mask[6:9, 41:44].any()
    assert reachable_free_mask(m, clearance_m=0.0, min_region_area_m2=0.05)[6:9, 41:44].all()
    poses = sample_poses(m, 5000, rng(0), clearance_m=0.0)
    r, c = m.world_to_cell(poses[:, :2])
    assert not ((r >= 6) & (r < 9) & (c >= 41) & (c < 44)).any()


def test_polygon_region_holds_the_cells_whose_centre_is_inside() -> None:
    m = box_map(40, 30, 0.1)
    mask = region_mask_from_polygon(m, [(1.02, 0.97), (2.48, 0.97), (2.48, 2.03), (1.02, 2.03)])
    expect = np.zeros_like(mask)
    expect[30 - 20 : 30 - 10, 10:25] = True  # centres x in (1.02, 2.48), y in (0.97, 2.03)
    assert np.array_equal(mask, expect)


def _point_in_polygon(p: NDArray[np.float64], poly: NDArray[np.float64]) -> NDArray[np.bool_]:
    inside = np.zeros(p.shape[0], dtype=bool)
    for (x0, y0), (x1, y1) in zip(poly, np.roll(poly, -1, axis=0), strict=True):
        crosses = (y0 > p[:, 1]) != (y1 > p[:, 1])
        with np.errstate(divide="ignore", invalid="ignore"):
            x_at = x0 + (p[:, 1] - y0) * (x1 - x0) / (y1 - y0)
        inside ^= crosses & (p[:, 0] < x_at)
    return inside


def _distance_to_edges(p: NDArray[np.float64], poly: NDArray[np.float64]) -> NDArray[np.float64]:
    best = np.full(p.shape[0], np.inf)
    for a, b in zip(poly, np.roll(poly, -1, axis=0), strict=True):
        t = np.clip(((p - a) @ (b - a)) / ((b - a) @ (b - a)), 0, 1)
        best = np.minimum(best, np.linalg.norm(p - (a + t[:, None] * (b - a)), axis=1))
    return best


def test_polygon_region_on_a_rotated_map() -> None:
    m = OccupancyMap(grid=APARTMENT.grid, resolution_m=0.05, origin=Pose2D(2.0, -1.0, 0.4))
    poly = np.array([(3.0, 2.0), (9.0, 4.5), (4.0, 11.0), (5.0, 6.0)])  # concave
    mask = region_mask_from_polygon(m, [tuple(v) for v in poly])
    rr, cc = np.mgrid[0 : m.height_px, 0 : m.width_px]
    centres = m.cell_centers_world(rr.ravel(), cc.ravel())
    expect = _point_in_polygon(centres, poly).reshape(mask.shape)
    near_edge = (_distance_to_edges(centres, poly) < 0.02 * m.resolution_m).reshape(mask.shape)
    assert np.array_equal(mask[~near_edge], expect[~near_edge])
    poses = sample_poses(m, 3000, rng(2), region=mask)
    # whole cells are sampled: a pose may stick out of the polygon by less than a cell diagonal
    outside = ~_point_in_polygon(poses[:, :2], poly)
    assert np.all(_distance_to_edges(poses[outside, :2], poly) < math.sqrt(2) * m.resolution_m)
    assert outside.mean() < 0.03
    r, c = m.world_to_cell(poses[:, :2])
    assert mask[r, c].all()


@pytest.mark.parametrize("suffix", [".png", ".pgm"])
def test_region_mask_image_round_trip(tmp_path: Path, suffix: str) -> None:
    m = box_map(40, 30, 0.1)
    mask = np.zeros((30, 40), dtype=bool)
    mask[5:20, 8:30] = True
    path = tmp_path / f"region{suffix}"
    assert cv2.imwrite(str(path), mask.astype(np.uint8) * 255)
    assert np.array_equal(region_mask_from_image(m, path), mask)
    colour = np.zeros((30, 40, 3), dtype=np.uint8)
    colour[mask, 1] = 7
    cv2.imwrite(str(tmp_path / "colour.png"), colour)
    assert np.array_equal(region_mask_from_image(m, tmp_path / "colour.png"), mask)
    poses = sample_poses(m, 500, rng(0), region=mask, clearance_m=0.1)
    r, c = m.world_to_cell(poses[:, :2])
    assert mask[r, c].all()


def test_region_mask_image_errors(tmp_path: Path) -> None:
    m = box_map(40, 30, 0.1)
    cv2.imwrite(str(tmp_path / "small.png"), np.ones((10, 10), dtype=np.uint8))
    with pytest.raises(UsageError, match=r"is 10 x 10 px, but the map is 40 x 30 px"):
        region_mask_from_image(m, tmp_path / "small.png")
    (tmp_path / "junk.png").write_bytes(b"not an image")
    with pytest.raises(UsageError, match="not an image"):
        region_mask_from_image(m, tmp_path / "junk.png")
    with pytest.raises(UsageError, match="no such file"):
        region_mask_from_image(m, tmp_path / "missing.png")


def test_polygon_errors() -> None:
    m = box_map()
    with pytest.raises(UsageError, match="at least 3"):
        region_mask_from_polygon(m, [(0.0, 0.0), (1.0, 1.0)])
    with pytest.raises(UsageError, match="finite"):
        region_mask_from_polygon(m, [(0.0, 0.0), (1.0, math.nan), (1.0, 0.0)])


# ================================================================ grid, headings, determinism


def test_grid_sampling_is_a_lattice_with_clearance() -> None:
    step = 0.5
    full = sample_poses(APARTMENT, 10_000, rng(0), method="grid", grid_step_m=step, heading="fixed")
    # every lattice point ((i + 0.5) step, (j + 0.5) step) of the 12 x 16 m image in a
    # reachable cell with the clearance, found by brute force
    jj, ii = np.mgrid[0:32, 0:24]
    lattice = np.column_stack([(ii.ravel() + 0.5) * step, (jj.ravel() + 0.5) * step])
    reach = reachable_free_mask(APARTMENT, clearance_m=0.2)
    r, c = APARTMENT.world_to_cell(lattice)
    d = brute_clearance_m(APARTMENT, lattice)
    expect = lattice[reach[r, c] & (d >= 0.2)]
    assert np.allclose(full[:, :2], expect, atol=1e-12)
    assert np.all(full[:, 2] == 0.0)
    area = reach.sum() * APARTMENT.cell_area_m2
    assert abs(full.shape[0] - area / step**2) < 0.1 * area / step**2
    # fewer asked: a random subset of the same lattice, in lattice order
    sub = sample_poses(APARTMENT, 100, rng(1), method="grid", grid_step_m=step, heading="fixed")
    assert sub.shape == (100, 3)
    assert {tuple(p) for p in sub[:, :2].round(9)} <= {tuple(p) for p in full[:, :2].round(9)}
    assert np.all(np.diff(sub[:, 1]) >= 0)


def test_grid_sampling_without_a_step_gives_about_n_points() -> None:
    poses = sample_poses(APARTMENT, 2000, rng(0), method="grid")
    assert 1700 <= poses.shape[0] <= 2000
    assert brute_clearance_m(APARTMENT, poses[:, :2]).min() >= 0.2


def test_headings() -> None:
    fixed = sample_poses(APARTMENT, 100, rng(0), heading="fixed", fixed_yaw_rad=4.0)
    assert np.all(fixed[:, 2] == pytest.approx(4.0 - 2 * math.pi))
    uni = sample_poses(APARTMENT, 40_000, rng(0), heading="uniform")[:, 2]
    assert uni.min() >= -math.pi and uni.max() < math.pi
    hist, _ = np.histogram(uni, bins=8, range=(-math.pi, math.pi))
    assert np.all(np.abs(hist - 5000) < 5 * math.sqrt(5000))


def test_sampling_is_deterministic_for_a_seed() -> None:
    m = messy_map()
    for method in ("uniform", "grid"):
        a = sample_poses(m, 3000, rng(11), method=method)  # type: ignore[arg-type]
        b = sample_poses(m, 3000, rng(11), method=method)  # type: ignore[arg-type]
        c = sample_poses(m, 3000, rng(12), method=method)  # type: ignore[arg-type]
        assert np.array_equal(a, b) and not np.array_equal(a, c)


# ================================================================ bad input


@pytest.mark.parametrize("n", [0, -5, 2.5, True])
def test_bad_n(n: object) -> None:
    with pytest.raises(UsageError, match="number of poses"):
        sample_poses(APARTMENT, n, rng())  # type: ignore[arg-type]


@pytest.mark.parametrize(
    ("kwargs", "needle"),
    [
        ({"clearance_m": -0.1}, "clearance_m"),
        ({"clearance_m": math.nan}, "clearance_m"),
        ({"heading": "north"}, "heading"),
        ({"method": "poisson"}, "method"),
        ({"grid_step_m": 0.0, "method": "grid"}, "grid_step_m"),
        ({"grid_step_m": 1e-4, "method": "grid"}, "lattice of"),
        ({"fixed_yaw_rad": math.inf}, "fixed_yaw_rad"),
        ({"region": np.ones((3, 3), dtype=bool)}, "region mask has shape"),
        ({"region": np.zeros((320, 240), dtype=bool)}, "region holds no free cell"),
        ({"seed_xy": (0.02, 0.02)}, "not in a free cell"),
        ({"seed_xy": (100.0, 5.0)}, "not in a free cell"),
        ({"seed_xy": "here"}, "seed_xy must be"),
        ({"min_region_area_m2": 1000.0}, r"no reachable free region of at least 1000 m²"),
    ],
)
def test_bad_options(kwargs: dict[str, object], needle: str) -> None:
    with pytest.raises(UsageError, match=needle):
        sample_poses(APARTMENT, 10, rng(), **kwargs)  # type: ignore[arg-type]


def test_bad_rng() -> None:
    with pytest.raises(UsageError, match="Generator"):
        sample_poses(APARTMENT, 10, 3)  # type: ignore[arg-type]


def test_no_free_space_at_the_clearance_says_the_largest() -> None:
    best = float(cell_clearance_m(APARTMENT).max())
    with pytest.raises(
        UsageError,
        match=rf"^no free space with 3\.50 m clearance in the map \(largest clearance {best:.2f} m\)$",
    ):
        sample_poses(APARTMENT, 10, rng(), clearance_m=3.5)
    # also when the caller passes the (then empty) reachable mask as the region, as synth does
    reach = reachable_free_mask(APARTMENT, clearance_m=3.5)
    with pytest.raises(UsageError, match=r"^no free space with 3\.50 m clearance"):
        sample_poses(APARTMENT, 10, rng(), clearance_m=3.5, region=reach)
    m = OccupancyMap(grid=np.full((10, 10), OCCUPIED, dtype=np.int8), resolution_m=0.1)
    with pytest.raises(UsageError, match="no free space in the map"):
        sample_poses(m, 10, rng())


def test_region_that_leaves_nothing() -> None:
    near_walls = APARTMENT.free_mask & (cell_clearance_m(APARTMENT) < 0.15)
    with pytest.raises(UsageError, match=r"region leaves no reachable free space with 0\.20 m clearance"):
        sample_poses(APARTMENT, 10, rng(), region=near_walls | ~APARTMENT.free_mask)


# ================================================================ splits


def test_random_split_has_the_exact_fraction() -> None:
    for n, f in ((1001, 0.2), (10, 0.25), (7, 0.0), (7, 1.0), (0, 0.5)):
        s = split_random(n, rng(0), val_fraction=f)
        assert s.dtype == np.uint8 and s.shape == (n,)
        assert int((s == SPLIT_VAL).sum()) == round(n * f)
        assert set(np.unique(s).tolist()) <= {SPLIT_TRAIN, SPLIT_VAL}
    assert np.array_equal(split_random(500, rng(3)), split_random(500, rng(3)))
    assert not np.array_equal(split_random(500, rng(3)), split_random(500, rng(4)))


def _blocks(poses: NDArray[np.float64], block_m: float) -> NDArray[np.int64]:
    ij = np.floor(poses[:, :2] / block_m).astype(np.int64)  # the apartment's image starts at (0, 0)
    return ij[:, 0] * 100_000 + ij[:, 1]


@pytest.mark.parametrize(("block_m", "val_fraction"), [(2.0, 0.2), (1.0, 0.1), (0.5, 0.3), (4.0, 0.2)])
def test_spatial_split_is_disjoint_and_near_the_fraction(block_m: float, val_fraction: float) -> None:
    poses = sample_poses(APARTMENT, 20_000, rng(5))
    s = split_spatial(poses, APARTMENT, rng(6), val_fraction=val_fraction, block_m=block_m)
    blocks = _blocks(poses, block_m)
    val_blocks = set(blocks[s == SPLIT_VAL].tolist())
    train_blocks = set(blocks[s == SPLIT_TRAIN].tolist())
    assert val_blocks and train_blocks and not (val_blocks & train_blocks)
    _, counts = np.unique(blocks, return_counts=True)
    assert abs(int((s == SPLIT_VAL).sum()) - val_fraction * poses.shape[0]) <= counts.max() / 2
    assert np.array_equal(
        s, split_spatial(poses, APARTMENT, rng(6), val_fraction=val_fraction, block_m=block_m)
    )


def test_spatial_split_with_fine_blocks_hits_the_fraction_closely() -> None:
    poses = sample_poses(APARTMENT, 50_000, rng(5))
    s = split_spatial(poses, APARTMENT, rng(1), val_fraction=0.2, block_m=0.5)
    assert abs(s.mean() - 0.2) < 0.002


def test_spatial_split_edges() -> None:
    poses = sample_poses(APARTMENT, 1000, rng(5))
    assert np.all(split_spatial(poses, APARTMENT, rng(), val_fraction=0.0) == SPLIT_TRAIN)
    assert np.all(split_spatial(poses, APARTMENT, rng(), val_fraction=1.0) == SPLIT_VAL)
    # one huge block: everything in it
    one = split_spatial(poses, APARTMENT, rng(), val_fraction=0.2, block_m=100.0)
    assert np.all(one == one[0])
    # tiny fraction with big blocks still gives a non-empty validation set
    tiny = split_spatial(poses, APARTMENT, rng(), val_fraction=0.001, block_m=4.0)
    assert 0 < (tiny == SPLIT_VAL).sum() < 1000


@pytest.mark.parametrize(
    ("kwargs", "needle"),
    [
        ({"val_fraction": 1.5}, "val_fraction"),
        ({"val_fraction": -0.1}, "val_fraction"),
        ({"block_m": 0.0}, "block_m"),
    ],
)
def test_split_bad_input(kwargs: dict[str, float], needle: str) -> None:
    poses = np.zeros((4, 3))
    with pytest.raises(UsageError, match=needle):
        split_spatial(poses, APARTMENT, rng(), **kwargs)
    if "val_fraction" in kwargs:
        with pytest.raises(UsageError, match=needle):
            split_random(4, rng(), val_fraction=kwargs["val_fraction"])
    with pytest.raises(UsageError, match="poses must be"):
        split_spatial(np.zeros((4, 5)), APARTMENT, rng())
    with pytest.raises(UsageError, match="whole number"):
        split_random(-1, rng())


def test_reference_conversion_matches_the_map() -> None:
    """The brute-force helpers' hand-written pixel conversion is the map's (sanity check)."""
    m = messy_map()
    xy = np.random.default_rng(0).uniform(-5, 15, (100, 2))
    assert np.allclose(to_image_coords(m, xy), m.world_to_grid(xy))
