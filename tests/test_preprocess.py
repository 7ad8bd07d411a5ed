"""Preprocessing: no-return mapping, validity, ring placement, heading, numpy/torch parity."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from mapkit.geometry import Pose2D
from mapkit.scans.scanner import ScannerModel, scanner_preset
from mapkit.train.preprocess import InputSpec, TargetNorm, preprocess_ranges, preprocess_ranges_torch

torch.set_num_threads(1)

DEG = math.pi / 180.0


def intel_spec(**kw: object) -> InputSpec:
    """Intel-like: 180 beams from -90 degrees, 1 degree apart, placed on a 360-cell ring."""
    sc = ScannerModel.from_increment("intel", -90 * DEG, 1 * DEG, 180, 0.1, 10.0)
    return InputSpec.from_scanner_meta(sc.as_dict(), **kw)  # type: ignore[arg-type]


def lds01_spec() -> InputSpec:
    return InputSpec.from_scanner_meta(scanner_preset("lds-01").as_dict())


def test_from_scanner_meta_picks_modes() -> None:
    p = lds01_spec()
    assert (p.ring_mode, p.ring_beams, p.range_max_m, p.range_min_m) == ("native", 360, 3.5, 0.12)
    s = intel_spec()
    assert (s.ring_mode, s.ring_beams, s.beams) == ("ring", 360, 180)
    hok = InputSpec.from_scanner_meta(scanner_preset("hokuyo-utm-30lx").as_dict())
    assert (hok.ring_mode, hok.ring_beams) == ("ring", 1440)
    a2 = InputSpec.from_scanner_meta(scanner_preset("rplidar-a2").as_dict())
    assert (a2.ring_mode, a2.ring_beams) == ("native", 800)
    # A full-circle scanner on a ring of a different size is resampled.
    assert (
        InputSpec.from_scanner_meta(scanner_preset("rplidar-a2").as_dict(), ring_beams=360).ring_mode
        == "ring"
    )


def test_native_rejects_partial_scans() -> None:
    with pytest.raises(ValueError, match="native"):
        intel_spec(ring_mode="native")


@pytest.mark.parametrize(
    ("kw", "match"),
    [
        ({"range_max_m": 0.0}, "range_max_m"),
        ({"range_min_m": 5.0}, "range_min_m"),
        ({"ring_beams": 0}, "ring_beams"),
        ({"ring_mode": "polar"}, "ring_mode"),
        ({"no_return_value": math.nan}, "no_return_value"),
    ],
)
def test_bad_spec_raises(kw: dict[str, object], match: str) -> None:
    args: dict[str, object] = {"angles_rad": (0.0, 0.1), "range_min_m": 0.1, "range_max_m": 4.0}
    args.update(kw)
    with pytest.raises(ValueError, match=match):
        InputSpec(**args)  # type: ignore[arg-type]


def test_no_return_mapping_and_validity() -> None:
    spec = lds01_spec()  # range 0.12 .. 3.5 m
    r = np.full((1, 360), 1.75, dtype=np.float32)
    bad = {0: np.inf, 1: -np.inf, 2: np.nan, 3: 0.0, 4: 0.05, 5: 3.6, 6: -1.0}
    for i, v in bad.items():
        r[0, i] = v
    r[0, 7] = 3.5  # exactly range_max: a real return
    r[0, 8] = 0.12  # exactly range_min: a real return
    x = preprocess_ranges(r, spec)
    assert x.shape == (1, 2, 360) and x.dtype == np.float32
    for i in bad:
        assert x[0, 0, i] == 1.0 and x[0, 1, i] == 0.0
    assert x[0, 0, 7] == 1.0 and x[0, 1, 7] == 1.0
    assert x[0, 0, 8] == pytest.approx(0.12 / 3.5) and x[0, 1, 8] == 1.0
    assert np.allclose(x[0, 0, 9:], 0.5) and np.all(x[0, 1, 9:] == 1.0)
    # Another fixed value for no returns.
    spec0 = InputSpec.from_scanner_meta(scanner_preset("lds-01").as_dict(), no_return_value=0.0)
    assert preprocess_ranges(r, spec0)[0, 0, 0] == 0.0


def test_range_max_written_as_miss() -> None:
    sc = ScannerModel.from_increment("x", 0.0, 2 * math.pi / 8, 8, 0.1, 4.0, no_return="range_max")
    spec = InputSpec.from_scanner_meta(sc.as_dict())
    assert spec.max_is_no_return
    x = preprocess_ranges(np.array([[4.0, 2.0, 4.0, 2.0, 2.0, 2.0, 2.0, 2.0]]), spec)
    assert x[0, 1].tolist() == [0, 1, 0, 1, 1, 1, 1, 1]


def test_native_keeps_beam_order() -> None:
    spec = lds01_spec()
    r = np.random.default_rng(0).uniform(0.2, 3.0, (4, 360))
    x = preprocess_ranges(r, spec)
    np.testing.assert_allclose(x[:, 0], r / 3.5, rtol=1e-6)


def test_intel_ring_placement_without_yaw() -> None:
    spec = intel_spec()
    r = np.full((1, 180), 5.0)
    r[0, 0] = 1.0  # beam 0 at -90 deg -> cell 270
    r[0, 90] = 2.0  # beam 90 at 0 deg -> cell 0
    r[0, 179] = np.inf  # beam 179 at +89 deg -> cell 89: seen, no return
    x = preprocess_ranges(r, spec)
    seen = np.r_[0:90, 270:360]
    unseen = np.r_[90:270]
    assert x[0, 0, 270] == pytest.approx(0.1) and x[0, 0, 0] == pytest.approx(0.2)
    assert x[0, 0, 89] == 1.0 and x[0, 1, 89] == 0.0
    assert np.all(x[0, 1, seen[seen != 89]] == 1.0)
    assert np.all(x[0, 1, unseen] == 0.0) and np.all(x[0, 0, unseen] == 0.0)
    # The scan's two ends are 180 degrees apart on the ring, unseen cells between them.
    assert x[0, 1].sum() == 179


def test_intel_ring_placement_with_yaw() -> None:
    spec = intel_spec()
    r = np.full((2, 180), 5.0)
    r[:, 90] = 2.0  # the beam straight ahead
    x = preprocess_ranges(r, spec, yaw_rad=np.array([90 * DEG, -45 * DEG]))
    # Facing +y (90 deg): straight ahead is map angle 90 -> cell 90; the scan covers 0..179.
    assert x[0, 0, 90] == pytest.approx(0.2)
    assert np.all(x[0, 1, 0:180] == 1.0) and np.all(x[0, 1, 180:] == 0.0)
    # Facing -45 deg: ahead -> cell 315; covers 225..359 and 0..44.
    assert x[1, 0, 315] == pytest.approx(0.2)
    assert np.all(x[1, 1, np.r_[225:360, 0:45]] == 1.0) and x[1, 1].sum() == 180


def test_mount_yaw_is_added() -> None:
    sc = ScannerModel.from_increment(
        "back", -90 * DEG, 1 * DEG, 180, 0.1, 10.0, T_base_laser=Pose2D(0.0, 0.0, math.pi)
    )
    spec = InputSpec.from_scanner_meta(sc.as_dict())
    r = np.full((1, 180), 5.0)
    r[0, 90] = 2.0
    x = preprocess_ranges(r, spec)
    assert x[0, 0, 180] == pytest.approx(0.2)  # a backwards-facing laser looks at cell 180


@pytest.mark.parametrize("make_spec", [intel_spec, lds01_spec])
def test_yaw_change_of_k_cells_rolls_the_ring(make_spec: object) -> None:
    spec = make_spec()  # type: ignore[operator]
    rng = np.random.default_rng(1)
    r = rng.uniform(0.3, 3.0, (3, spec.beams))
    r[:, ::7] = np.inf
    yaw = np.array([0.3 * DEG, 10.2 * DEG, -170.1 * DEG])  # away from the rounding ties
    base = preprocess_ranges(r, spec, yaw_rad=yaw)
    for k in (1, 5, 90, -33):
        rolled = preprocess_ranges(r, spec, yaw_rad=yaw + k * spec.cell_rad)
        np.testing.assert_array_equal(rolled, np.roll(base, k, axis=-1))


def test_yaw_zero_matches_heading_aligned_ring_mode() -> None:
    spec = intel_spec()
    r = np.random.default_rng(2).uniform(0.3, 3.0, (2, 180))
    np.testing.assert_array_equal(preprocess_ranges(r, spec), preprocess_ranges(r, spec, yaw_rad=np.zeros(2)))


def test_fine_scanner_keeps_nearest_return_per_cell() -> None:
    # Two beams per cell: the nearer real return wins; a no return does not hide a return.
    angles = tuple((i * 0.5 - 0.25) * DEG for i in range(720))
    spec = InputSpec(angles_rad=angles, range_min_m=0.1, range_max_m=10.0, ring_beams=360)
    r = np.full((1, 720), 5.0)
    r[0, 20], r[0, 21] = 3.0, 1.0  # 9.75 deg and 10.25 deg: both in cell 10
    r[0, 40], r[0, 41] = np.inf, 2.0  # 19.75 and 20.25 deg: cell 20
    x = preprocess_ranges(r, spec)
    assert x[0, 0, 10] == pytest.approx(0.1)
    assert x[0, 0, 20] == pytest.approx(0.2) and x[0, 1, 20] == 1.0


def test_bad_shapes_raise() -> None:
    spec = lds01_spec()
    with pytest.raises(ValueError, match=r"shape \(N, 360\)"):
        preprocess_ranges(np.zeros((2, 180)), spec)
    with pytest.raises(ValueError, match="yaw_rad"):
        preprocess_ranges(np.zeros((2, 360)), spec, yaw_rad=np.zeros(3))


@pytest.mark.parametrize("make_spec", [intel_spec, lds01_spec])
@pytest.mark.parametrize("with_yaw", [False, True])
def test_numpy_torch_parity(make_spec: object, with_yaw: bool) -> None:
    spec = make_spec()  # type: ignore[operator]
    rng = np.random.default_rng(3)
    r = rng.uniform(0.0, 4.0 if spec.range_max_m < 5 else 12.0, (16, spec.beams)).astype(np.float32)
    r[rng.random(r.shape) < 0.1] = np.inf
    r[rng.random(r.shape) < 0.05] = np.nan
    yaw = rng.uniform(-math.pi, math.pi, 16) if with_yaw else None
    a = preprocess_ranges(r, spec, yaw_rad=yaw)
    b = preprocess_ranges_torch(
        torch.from_numpy(r), spec, None if yaw is None else torch.from_numpy(yaw).to(torch.float32)
    )
    if yaw is not None:  # compare with the yaw the torch side saw
        a = preprocess_ranges(r, spec, yaw_rad=yaw.astype(np.float32))
    assert b.dtype == torch.float32 and tuple(b.shape) == a.shape
    np.testing.assert_allclose(b.numpy(), a, atol=1e-6, rtol=0)


@pytest.mark.parametrize("make_spec", [intel_spec, lds01_spec])
def test_one_channel_is_channel_zero_of_two(make_spec: object) -> None:
    import dataclasses

    spec2 = make_spec()  # type: ignore[operator]
    spec1 = dataclasses.replace(spec2, channels=1)
    rng = np.random.default_rng(4)
    r = rng.uniform(0.0, 4.0, (8, spec2.beams)).astype(np.float32)
    r[rng.random(r.shape) < 0.1] = np.inf
    yaw = rng.uniform(-math.pi, math.pi, 8).astype(np.float32)
    two = preprocess_ranges(r, spec2, yaw_rad=yaw)
    one = preprocess_ranges(r, spec1, yaw_rad=yaw)
    assert one.shape == (8, 1, spec2.ring_beams)
    np.testing.assert_array_equal(one[:, 0], two[:, 0])
    t = preprocess_ranges_torch(torch.from_numpy(r), spec1, torch.from_numpy(yaw))
    np.testing.assert_allclose(t.numpy(), one, atol=1e-6, rtol=0)
    with pytest.raises(ValueError, match="channels"):
        dataclasses.replace(spec2, channels=3)


def test_target_norm_round_trip() -> None:
    tn = TargetNorm.from_extent((-2.0, 1.0, 10.0, 17.0))  # 12 x 16 m
    assert tn.center_xy == (4.0, 9.0) and tn.scale_m == 8.0
    corners = np.array([[-2.0, 1.0], [10.0, 17.0]])
    z = tn.normalize(corners)
    np.testing.assert_allclose(z, [[-0.75, -1.0], [0.75, 1.0]])
    xy = np.random.default_rng(4).uniform(-5, 20, (10, 2))
    np.testing.assert_allclose(tn.denormalize(tn.normalize(xy)), xy, atol=1e-12)
    t = torch.from_numpy(xy)
    torch.testing.assert_close(tn.normalize_torch(t), torch.from_numpy(tn.normalize(xy)))
    torch.testing.assert_close(tn.denormalize_torch(tn.normalize_torch(t)), t)
    with pytest.raises(ValueError, match="extent"):
        TargetNorm.from_extent((0.0, 0.0, 0.0, 1.0))
    with pytest.raises(ValueError, match="scale_m"):
        TargetNorm((0.0, 0.0), 0.0)
