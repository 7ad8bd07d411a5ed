"""Sensor effects: noise, dropouts, spurious returns, quantization and unmapped obstacles."""

from __future__ import annotations

import math

import numpy as np
import pytest
from numpy.typing import NDArray

from mapkit.errors import UsageError
from mapkit.occupancy.generate import generate_apartment
from mapkit.scans.effects import (
    PERSON_RADIUS_RANGE_M,
    SensorEffects,
    UnmappedObstacles,
    apply_effects,
    obstacle_ranges,
    place_obstacles,
)
from mapkit.scans.sampling import sample_poses
from tests.brute_geometry import brute_clearance_m, to_image_coords

APARTMENT = generate_apartment()
POSES = sample_poses(APARTMENT, 2000, np.random.default_rng(0), clearance_m=0.3)
ANGLES = np.linspace(-math.pi, math.pi, 360, endpoint=False)
LIMITS = {"range_min_m": 0.1, "range_max_m": 12.0}


def rng(seed: int = 0) -> np.random.Generator:
    return np.random.default_rng(seed)


def const_ranges(value: float, n: int = 2000, b: int = 360) -> NDArray[np.float32]:
    return np.full((n, b), value, dtype=np.float32)


def run(ranges: NDArray[np.float32], effects: SensorEffects, seed: int = 0) -> NDArray[np.float32]:
    n, b = ranges.shape
    return apply_effects(ranges, POSES[:n], ANGLES[:b], APARTMENT, effects, rng(seed), **LIMITS)


# ================================================================ the options


def test_defaults_are_a_noop_and_round_trip() -> None:
    e = SensorEffects()
    assert e.is_noop()
    assert SensorEffects.from_dict(e.as_dict()) == e
    f = SensorEffects(noise_sigma_m=0.02, dropout_prob=0.1, obstacle_fraction=0.5, people_max=2)
    assert not f.is_noop()
    d = f.as_dict()
    assert isinstance(d["people_max"], int) and isinstance(d["noise_sigma_m"], float)
    assert SensorEffects.from_dict(d) == f
    assert SensorEffects.from_dict({"quantization_m": 0.01}) == SensorEffects(quantization_m=0.01)


@pytest.mark.parametrize(
    ("kwargs", "needle"),
    [
        ({"noise_sigma_m": -0.1}, "noise_sigma_m"),
        ({"noise_sigma_rel": math.nan}, "noise_sigma_rel"),
        ({"dropout_prob": 1.5}, "dropout_prob"),
        ({"spurious_prob": -0.01}, "spurious_prob"),
        ({"quantization_m": math.inf}, "quantization_m"),
        ({"obstacle_fraction": 2.0}, "obstacle_fraction"),
        ({"people_max": -1}, "people_max"),
        ({"people_max": 2.5}, "people_max"),
        ({"boxes_max": True}, "boxes_max"),
        ({"boxes_max": 100}, "boxes_max"),
        ({"obstacle_radius_m": 0.0}, "obstacle_radius_m"),
        ({"robot_radius_m": -1.0}, "robot_radius_m"),
        ({"obstacle_fraction": 0.5, "people_max": 0, "boxes_max": 0}, "needs people_max or boxes_max"),
        ({"obstacle_fraction": 0.5, "obstacle_radius_m": 0.4}, "leaves no room"),
        ({"dropout_prob": "0.1"}, "dropout_prob"),
        ({"vanished_fraction": 1.5}, "vanished_fraction"),
        ({"vanished_max": 9}, "vanished_max"),
        ({"vanished_fraction": 0.5, "vanished_max": 0}, "needs vanished_max"),
    ],
)
def test_bad_options(kwargs: dict[str, object], needle: str) -> None:
    with pytest.raises(UsageError, match=needle):
        SensorEffects(**kwargs)  # type: ignore[arg-type]


def test_from_dict_rejects_unknown_keys() -> None:
    with pytest.raises(UsageError, match=r"unknown sensor effect.*noise_sigma"):
        SensorEffects.from_dict({"noise_sigma": 0.1})


# ================================================================ no-op and limits


def test_noop_returns_a_new_equal_array() -> None:
    raw = np.random.default_rng(1).uniform(0.1, 12.0, (300, 360)).astype(np.float32)
    raw[::7, ::5] = np.inf
    before = raw.copy()
    out = run(raw, SensorEffects())
    assert out.dtype == np.float32 and out.shape == raw.shape
    assert np.array_equal(out, raw) and out is not raw
    assert np.array_equal(raw, before)


def test_readings_outside_the_limits_become_no_return() -> None:
    raw = np.array([[0.05, 0.1, 5.0, 12.0, 12.5, np.inf]], dtype=np.float32)
    out = run(raw, SensorEffects())
    assert np.array_equal(np.isinf(out), [[True, False, False, False, True, True]])


def test_bad_call_arguments() -> None:
    e = SensorEffects(noise_sigma_m=0.01)
    raw = const_ranges(5.0, 10, 360)
    with pytest.raises(UsageError, match="need 10 poses and 360 beam angles"):
        apply_effects(raw, POSES[:9], ANGLES, APARTMENT, e, rng(), **LIMITS)
    with pytest.raises(UsageError, match="need 10 poses and 360 beam angles"):
        apply_effects(raw, POSES[:10], ANGLES[:5], APARTMENT, e, rng(), **LIMITS)
    with pytest.raises(UsageError, match=r"\(N, B\)"):
        apply_effects(raw[0], POSES[:10], ANGLES, APARTMENT, e, rng(), **LIMITS)
    bad = raw.copy()
    bad[0, 0] = np.nan
    with pytest.raises(UsageError, match="NaN"):
        apply_effects(bad, POSES[:10], ANGLES, APARTMENT, e, rng(), **LIMITS)
    with pytest.raises(UsageError, match="must be greater than range_min_m"):
        apply_effects(raw, POSES[:10], ANGLES, APARTMENT, e, rng(), range_min_m=5.0, range_max_m=5.0)
    with pytest.raises(UsageError, match=r"\(N, 3\)"):
        apply_effects(raw, POSES[:10, :2], ANGLES, APARTMENT, e, rng(), **LIMITS)


# ================================================================ each effect's statistics


def test_constant_noise_has_the_asked_sigma() -> None:
    out = run(const_ranges(5.0), SensorEffects(noise_sigma_m=0.05)).astype(np.float64)
    err = out - 5.0
    assert abs(err.std() / 0.05 - 1) < 0.05
    assert abs(err.mean()) < 0.001


def test_relative_and_combined_noise() -> None:
    raw = const_ranges(2.0)
    raw[:, 180:] = 10.0
    out = run(raw, SensorEffects(noise_sigma_m=0.03, noise_sigma_rel=0.01)).astype(np.float64)
    for r, cols in ((2.0, slice(0, 180)), (10.0, slice(180, 360))):
        expect = math.hypot(0.03, 0.01 * r)
        assert abs((out[:, cols] - r).std() / expect - 1) < 0.05
    rel = run(const_ranges(8.0), SensorEffects(noise_sigma_rel=0.01)).astype(np.float64)
    assert abs((rel - 8.0).std() / 0.08 - 1) < 0.05


def test_noise_keeps_no_return() -> None:
    raw = const_ranges(np.inf, 100)
    assert np.all(np.isinf(run(raw, SensorEffects(noise_sigma_m=0.5))))


def test_dropout_rate() -> None:
    p = 0.1
    out = run(const_ranges(5.0), SensorEffects(dropout_prob=p))
    rate = np.isinf(out).mean()
    sd = math.sqrt(p * (1 - p) / out.size)
    assert abs(rate - p) < 4 * sd
    assert np.all(out[np.isfinite(out)] == 5.0)


def test_quantization_gives_exact_multiples() -> None:
    raw = np.random.default_rng(2).uniform(0.2, 11.9, (500, 360)).astype(np.float32)
    q = 0.05
    out = run(raw, SensorEffects(quantization_m=q)).astype(np.float64)
    k = out / q
    assert np.all(np.abs(k - np.round(k)) < 1e-4)
    assert np.abs(out - raw).max() <= q / 2 + 1e-6
    assert np.abs(out - raw).mean() == pytest.approx(q / 4, rel=0.05)


def test_spurious_returns_are_short_and_at_the_rate() -> None:
    p = 0.2
    raw = np.random.default_rng(3).uniform(1.0, 11.0, (2000, 360)).astype(np.float32)
    raw[:, :36] = np.inf  # no return: spurious readings anywhere in the sensor's range
    out = run(raw, SensorEffects(spurious_prob=p))
    changed = out != raw
    rate = changed.mean()
    assert abs(rate - p) < 4 * math.sqrt(p * (1 - p) / out.size)
    assert np.all(out[changed] <= raw[changed])
    assert np.mean(out[changed] < raw[changed]) > 0.9999
    assert np.all(out[changed] >= LIMITS["range_min_m"])
    assert np.all(out[:, :36][changed[:, :36]] < LIMITS["range_max_m"])
    # uniform in [range_min, measured): the mean fraction of the way is one half
    frac = (out[:, 36:][changed[:, 36:]] - 0.1) / (raw[:, 36:][changed[:, 36:]] - 0.1)
    assert frac.mean() == pytest.approx(0.5, abs=0.01)


def test_effects_are_deterministic_for_the_rng_state() -> None:
    e = SensorEffects(
        noise_sigma_m=0.01,
        noise_sigma_rel=0.005,
        dropout_prob=0.05,
        spurious_prob=0.02,
        quantization_m=0.01,
        obstacle_fraction=0.5,
    )
    raw = const_ranges(6.0, 500)
    a, b, c = run(raw, e, 4), run(raw, e, 4), run(raw, e, 5)
    assert np.array_equal(a, b) and not np.array_equal(a, c)


# ================================================================ unmapped obstacles

OBST = SensorEffects(obstacle_fraction=0.6, people_max=3, boxes_max=2)


def brute_first_hit(obs: UnmappedObstacles, scan: int, angle: float, t_max: float = 4.0) -> float:
    """March a ray in 0.2 mm steps and report the first step inside any obstacle of the scan."""
    x, y, yaw = POSES[scan]
    t = np.arange(0.0, t_max, 2e-4)
    px = x + t * math.cos(yaw + angle)
    py = y + t * math.sin(yaw + angle)
    inside = np.zeros(t.size, dtype=bool)
    for j in np.flatnonzero(obs.circle_valid[scan]):
        cx, cy = obs.circle_xy_m[scan, j]
        inside |= np.hypot(px - cx, py - cy) <= obs.circle_radius_m[scan, j]
    for j in np.flatnonzero(obs.box_valid[scan]):
        cx, cy, a = obs.box_pose[scan, j]
        lx = math.cos(a) * (px - cx) + math.sin(a) * (py - cy)
        ly = -math.sin(a) * (px - cx) + math.cos(a) * (py - cy)
        hx, hy = obs.box_half_m[scan, j]
        inside |= (np.abs(lx) <= hx) & (np.abs(ly) <= hy)
    hits = np.flatnonzero(inside)
    return float(t[hits[0]]) if hits.size else math.inf


def test_obstacle_hits_match_brute_force_marching() -> None:
    obs = place_obstacles(POSES, APARTMENT, OBST, rng(1))
    hits = obstacle_ranges(obs, POSES, ANGLES)
    r = rng(2)
    scans = np.flatnonzero(obs.circle_valid.any(axis=1) | obs.box_valid.any(axis=1))
    checked_hits = 0
    for scan in r.choice(scans, 40, replace=False):
        # beams that hit something, and a few that miss
        hit_beams = np.flatnonzero(np.isfinite(hits[scan]))
        beams = np.concatenate([r.choice(hit_beams, min(6, hit_beams.size), replace=False), r.choice(360, 3)])
        for beam in beams:
            ref = brute_first_hit(obs, scan, ANGLES[beam])
            got = hits[scan, beam]
            if math.isinf(ref):
                assert math.isinf(got) or got > 3.99, (scan, beam, got)
            else:
                assert abs(got - ref) < 3e-4, (scan, beam, got, ref)
                checked_hits += 1
    assert checked_hits > 150


def test_obstacles_only_shorten_beams_that_hit_them() -> None:
    raw = np.random.default_rng(4).uniform(0.5, 11.0, (2000, 360)).astype(np.float32)
    e = SensorEffects(obstacle_fraction=0.5)
    out = run(raw, e, seed=7)
    obs = place_obstacles(POSES, APARTMENT, e, rng(7))  # apply_effects places them first
    hits = obstacle_ranges(obs, POSES, ANGLES)
    shorter = hits < raw
    assert shorter.mean() > 0.02
    assert np.allclose(out[shorter], hits[shorter], rtol=1e-6)
    assert np.array_equal(out[~shorter], raw[~shorter])
    assert np.all(out <= raw)
    unaffected = ~obs.affected
    assert np.array_equal(out[unaffected], raw[unaffected])


def test_obstacles_hidden_behind_the_map_do_not_show() -> None:
    # obstacles keep out of the robot's radius, so a wall at that distance hides them all
    raw = const_ranges(0.3)
    out = run(raw, SensorEffects(obstacle_fraction=1.0, robot_radius_m=0.3), seed=3)
    assert np.array_equal(out, raw)
    # one a little farther out: some beams now see people
    assert (
        run(const_ranges(0.6), SensorEffects(obstacle_fraction=1.0, robot_radius_m=0.3), seed=3) < 0.6
    ).any()


def test_obstacle_placement_rules() -> None:
    e = SensorEffects(
        obstacle_fraction=0.7, people_max=3, boxes_max=2, obstacle_radius_m=2.5, robot_radius_m=0.35
    )
    obs = place_obstacles(POSES, APARTMENT, e, rng(5))
    n = POSES.shape[0]
    assert abs(obs.affected.mean() - 0.7) < 4 * math.sqrt(0.21 / n)
    assert not obs.circle_valid[~obs.affected].any() and not obs.box_valid[~obs.affected].any()
    people = obs.circle_valid.sum(axis=1)
    boxes = obs.box_valid.sum(axis=1)
    assert people[obs.affected].max() == 3 and boxes[obs.affected].max() == 2
    assert (people[obs.affected] >= 1).mean() > 0.95  # a person fails to fit only rarely
    assert obs.unplaced < 0.05 * (people.sum() + boxes.sum())
    radii = obs.circle_radius_m[obs.circle_valid]
    assert radii.min() >= PERSON_RADIUS_RANGE_M[0] and radii.max() <= PERSON_RADIUS_RANGE_M[1]
    sides = 2 * obs.box_half_m[obs.box_valid]
    assert sides.min() >= 0.3 and sides.max() <= 1.0
    # never overlapping the robot, within the radius
    sensor = np.broadcast_to(POSES[:, None, :2], obs.circle_xy_m.shape)
    dc = np.linalg.norm(obs.circle_xy_m - sensor, axis=-1)[obs.circle_valid]
    assert np.all(dc > radii + e.robot_radius_m) and np.all(dc <= e.obstacle_radius_m + 1e-9)
    half_diag = np.hypot(obs.box_half_m[..., 0], obs.box_half_m[..., 1])[obs.box_valid]
    sensor_b = np.broadcast_to(POSES[:, None, :2], obs.box_pose[..., :2].shape)
    db = np.linalg.norm(obs.box_pose[..., :2] - sensor_b, axis=-1)[obs.box_valid]
    assert np.all(db > half_diag + e.robot_radius_m) and np.all(db <= e.obstacle_radius_m + 1e-9)
    # never inside walls: footprints clear of every non-free cell (brute-force distances)
    assert np.all(brute_clearance_m(APARTMENT, obs.circle_xy_m[obs.circle_valid]) >= radii)
    box_xy = obs.box_pose[..., :2][obs.box_valid]
    assert np.all(brute_clearance_m(APARTMENT, box_xy) >= half_diag)
    # and every point of a box footprint lies in a free cell
    yaw = obs.box_pose[..., 2][obs.box_valid]
    half = obs.box_half_m[obs.box_valid]
    g = np.linspace(-1, 1, 9)
    for fx in g:
        for fy in g:
            lx, ly = fx * half[:, 0], fy * half[:, 1]
            pts = box_xy + np.column_stack(
                [np.cos(yaw) * lx - np.sin(yaw) * ly, np.sin(yaw) * lx + np.cos(yaw) * ly]
            )
            uv = np.floor(to_image_coords(APARTMENT, pts)).astype(int)
            assert APARTMENT.free_mask[uv[:, 1], uv[:, 0]].all()


def test_placement_is_deterministic() -> None:
    a = place_obstacles(POSES, APARTMENT, OBST, rng(9))
    b = place_obstacles(POSES, APARTMENT, OBST, rng(9))
    for name in (
        "affected",
        "circle_xy_m",
        "circle_radius_m",
        "circle_valid",
        "box_pose",
        "box_half_m",
        "box_valid",
    ):
        assert np.array_equal(getattr(a, name), getattr(b, name))


def test_no_obstacles_when_the_fraction_is_zero() -> None:
    obs = place_obstacles(POSES, APARTMENT, SensorEffects(), rng())
    assert not obs.affected.any() and not obs.circle_valid.any() and not obs.box_valid.any()
    assert np.all(np.isinf(obstacle_ranges(obs, POSES, ANGLES)))


# ================================================================ vanished map structure


def test_vanished_structure_lengthens_beams_to_the_next_surface() -> None:
    from mapkit.scans.raycast import Raycaster

    caster = Raycaster(APARTMENT)
    poses = POSES[:300]
    raw = caster.cast(poses, ANGLES, LIMITS["range_max_m"])
    eff = SensorEffects(vanished_fraction=1.0, vanished_max=2)
    out = apply_effects(raw, poses, ANGLES, APARTMENT, eff, rng(3), caster=caster, **LIMITS)
    finite = np.isfinite(raw)
    changed = finite & ~(out == raw)
    assert not (np.isfinite(out) & (out < raw - 1e-5)).any()  # never shorter
    share = changed.mean()
    assert 0.02 < share < 0.3  # one or two sectors per scan, not the whole scan
    assert changed.any(axis=1).mean() > 0.9  # (nearly) every scan: the fraction is 1
    longer = out[changed & np.isfinite(out)] - raw[changed & np.isfinite(out)]
    assert longer.min() >= 0.15 - 1e-4 and np.median(longer) > 0.5  # through the wall, to what lies beyond
    # the sectors are contiguous runs of beams (a vanished thing), not scattered beams
    runs = np.diff(changed.astype(np.int8), axis=1)
    assert (runs == 1).sum() <= 2 * 300 + 300
    # the same generator state gives the same scans; a fraction of 0 is a no-op
    again = apply_effects(raw, poses, ANGLES, APARTMENT, eff, rng(3), **LIMITS)  # builds its own caster
    np.testing.assert_array_equal(out, again)
    none = apply_effects(raw, poses, ANGLES, APARTMENT, SensorEffects(), rng(3), **LIMITS)
    np.testing.assert_array_equal(none, np.where(raw > LIMITS["range_max_m"], np.inf, raw))
    half = apply_effects(
        raw, poses, ANGLES, APARTMENT, SensorEffects(vanished_fraction=0.5), rng(3), **LIMITS
    )
    assert 0.3 < (half != raw).any(axis=1).mean() < 0.7
