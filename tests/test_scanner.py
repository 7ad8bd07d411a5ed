"""Scanner models: presets against their datasheets, validation, no-return encoding, JSON."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mapkit.errors import MapkitError, UsageError
from mapkit.geometry import Pose2D
from mapkit.scans.scanner import PRESETS, ScannerModel, preset_names, scanner_preset

DEG = math.pi / 180


# -- presets ------------------------------------------------------------------------------------

# name: (beams, first beam deg, increment deg, span deg, fov deg, full circle, range min, range max)
DATASHEET = {
    "paper": (360, 0.0, 1.0, 359.0, 360.0, True, 0.0, 30.0),
    "lds-01": (360, 0.0, 1.0, 359.0, 360.0, True, 0.12, 3.5),
    "rplidar-a1": (360, -180.0, 1.0, 359.0, 360.0, True, 0.15, 12.0),
    "rplidar-a2": (800, -180.0, 0.45, 359.55, 360.0, True, 0.2, 12.0),
    "hokuyo-utm-30lx": (1081, -135.0, 0.25, 270.0, 270.25, False, 0.1, 30.0),
    "sick-lms200": (181, -90.0, 1.0, 180.0, 181.0, False, 0.0, 80.0),
    "sick-lms291": (181, -90.0, 1.0, 180.0, 181.0, False, 0.0, 80.0),
}


def test_every_preset_is_described() -> None:
    assert set(DATASHEET) == set(PRESETS) == set(preset_names())


@pytest.mark.parametrize("name", sorted(DATASHEET))
def test_preset_matches_its_datasheet(name: str) -> None:
    beams, first_deg, inc_deg, span_deg, fov_deg, full, rmin, rmax = DATASHEET[name]
    s = scanner_preset(name)
    assert s.name == name
    assert s.beam_count == beams
    assert s.angle_min_rad == pytest.approx(first_deg * DEG)
    assert s.angle_increment_rad == pytest.approx(inc_deg * DEG)
    assert math.degrees(s.span_rad) == pytest.approx(span_deg)
    assert math.degrees(s.fov_rad) == pytest.approx(fov_deg)
    assert s.is_full_circle is full
    assert (s.range_min_m, s.range_max_m) == (rmin, rmax)
    assert s.no_return == "inf"
    assert s.T_base_laser == Pose2D()


def test_paper_scanner_is_heading_aligned_and_counter_clockwise() -> None:
    a = scanner_preset("paper").angles_array()
    assert a[0] == 0.0  # beam 0 straight ahead
    assert a[90] == pytest.approx(math.pi / 2)  # beam 90 to the left (REP 103)
    assert np.all(np.diff(a) > 0)


def test_sensors_that_do_not_see_all_around_are_centred_on_the_heading() -> None:
    for name in ("hokuyo-utm-30lx", "sick-lms200", "sick-lms291"):
        a = scanner_preset(name).angles_array()
        assert a[0] == pytest.approx(-a[-1])


def test_preset_lookup_is_forgiving_about_case_and_underscores() -> None:
    assert scanner_preset("Hokuyo_UTM-30LX") is PRESETS["hokuyo-utm-30lx"]


def test_unknown_preset_lists_the_known_ones() -> None:
    with pytest.raises(
        UsageError, match=r"unknown scanner preset 'velodyne'.*paper.*rplidar-a1.*sick-lms291"
    ):
        scanner_preset("velodyne")


# -- validation ---------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"angles_rad": ()}, "beam count 0"),
        ({"range_min_m": 2.0, "range_max_m": 2.0}, r"range_max_m \(2 m\) must be greater than range_min_m"),
        ({"range_min_m": 3.0, "range_max_m": 2.0}, "must be greater than"),
        ({"range_min_m": -0.1}, "range_min_m must be >= 0"),
        ({"range_max_m": math.inf}, "range_max_m must be finite"),
        ({"range_min_m": math.nan}, "range_min_m must be finite"),
        ({"range_max_m": "far"}, "range_max_m must be a number"),
        ({"angles_rad": (0.0, math.nan)}, "beam angles must be finite"),
        ({"angles_rad": (0.0, math.inf)}, "beam angles must be finite"),
        ({"angles_rad": ("a", "b")}, "beam angles must be numbers"),
        ({"no_return": "zero"}, "no_return must be one of inf, range_max, nan"),
        ({"name": " "}, "non-empty name"),
        ({"T_base_laser": Pose2D(math.nan, 0.0, 0.0)}, "T_base_laser must be finite"),
        ({"T_base_laser": (0.0, 0.0, 0.0)}, "T_base_laser must be a Pose2D"),
    ],
)
def test_invalid_models_raise_usage_errors(kwargs: dict[str, object], message: str) -> None:
    base: dict[str, object] = {"name": "x", "angles_rad": (0.0, 0.1), "range_min_m": 0.1, "range_max_m": 5.0}
    base.update(kwargs)
    with pytest.raises(UsageError, match=message):
        ScannerModel(**base)  # type: ignore[arg-type]


@pytest.mark.parametrize(
    ("args", "message"),
    [
        ((0.0, 0.1, 0, 0.1, 5.0), "beam count 0"),
        ((0.0, 0.1, -3, 0.1, 5.0), "beam count -3"),
        ((0.0, 0.1, 2.5, 0.1, 5.0), "beam count must be an integer"),
        ((0.0, 0.0, 10, 0.1, 5.0), "angle_increment_rad is 0 with 10 beams"),
        ((math.nan, 0.1, 10, 0.1, 5.0), "angle_min_rad must be finite"),
        ((0.0, 0.1, 10, 5.0, 5.0), "must be greater than"),
    ],
)
def test_from_increment_rejects_bad_fields(
    args: tuple[float, float, int, float, float], message: str
) -> None:
    with pytest.raises(UsageError, match=message):
        ScannerModel.from_increment("x", *args)


def test_usage_errors_are_mapkit_errors() -> None:
    assert issubclass(UsageError, MapkitError)


def test_models_are_frozen_and_hashable() -> None:
    s = scanner_preset("paper")
    with pytest.raises(AttributeError):
        s.range_max_m = 4.0  # type: ignore[misc]
    assert hash(s) == hash(ScannerModel.from_dict(s.as_dict()))


# -- geometry of the beams ----------------------------------------------------------------------


def test_explicit_angles_are_kept_in_order_and_converted_to_floats() -> None:
    s = ScannerModel("odd", [0.5, -0.2, 0.1], 0.0, 4.0)  # type: ignore[arg-type]
    assert s.angles_rad == (0.5, -0.2, 0.1)
    assert all(type(a) is float for a in s.angles_rad)
    assert s.angle_increment_rad is None and not s.is_evenly_spaced
    assert s.fov_rad == pytest.approx(0.7)  # max - min when not evenly spaced
    assert not s.is_full_circle


def test_a_single_beam() -> None:
    s = ScannerModel.from_increment("one", 0.3, 0.0, 1, 0.0, 1.0)
    assert s.beam_count == 1 and s.angle_increment_rad is None and s.fov_rad == 0.0


def test_clockwise_driver_keeps_its_order() -> None:
    s = ScannerModel.from_increment("cw", math.pi / 2, -DEG, 181, 0.0, 10.0)
    assert s.angle_increment_rad == pytest.approx(-DEG)
    assert math.degrees(s.fov_rad) == pytest.approx(181.0)
    assert s.angles_rad[-1] == pytest.approx(-math.pi / 2)


@pytest.mark.parametrize(
    ("count", "increment", "full"),
    [
        (360, 2 * math.pi / 360, True),
        (720, 2 * math.pi / 721, True),  # the turtlebot4 RPLIDAR driver: one beam short of a turn
        (361, 2 * math.pi / 360, True),  # first and last beam in the same direction
        (359, 2 * math.pi / 360, True),  # one missing beam
        (358, 2 * math.pi / 360, False),
        (180, 2 * math.pi / 360, False),
    ],
)
def test_full_circle_allows_one_beam_of_slack(count: int, increment: float, full: bool) -> None:
    s = ScannerModel.from_increment("c", -math.pi, increment, count, 0.1, 10.0)
    assert s.is_full_circle is full
    assert s.fov_rad <= 2 * math.pi


def test_float32_increments_still_count_as_evenly_spaced() -> None:
    inc = float(np.float32(2 * math.pi / 721))
    s = ScannerModel.from_increment("f32", float(np.float32(-3.1241393)), inc, 720, 0.15, 12.0)
    assert s.is_evenly_spaced and s.is_full_circle


def test_angles_in_base_frame_and_laser_poses() -> None:
    s = ScannerModel.from_increment(
        "m", 0.0, math.pi / 2, 4, 0.1, 5.0, T_base_laser=Pose2D(0.2, 0.0, math.pi / 2)
    )
    np.testing.assert_allclose(s.angles_in_base_rad(), [math.pi / 2, math.pi, 1.5 * math.pi, 2 * math.pi])
    T_world_base = np.array([[1.0, 2.0, math.pi / 2], [0.0, 0.0, 0.0]])
    laser = s.laser_poses(T_world_base)
    np.testing.assert_allclose(laser[0], [1.0, 2.2, -math.pi], atol=1e-12)
    np.testing.assert_allclose(laser[1], [0.2, 0.0, math.pi / 2], atol=1e-12)
    assert s.angles_array() is not s.angles_array()


# -- no return ----------------------------------------------------------------------------------


@pytest.fixture
def five_beams() -> ScannerModel:
    return ScannerModel.from_increment("five", -0.2, 0.1, 5, 0.5, 10.0)


RAW = np.array([[1.0, np.inf, 0.2, 12.0, np.nan], [10.0, 0.5, -1.0, 3.25, -np.inf]])


@pytest.mark.parametrize(
    ("mode", "fill"),
    [("inf", np.inf), ("range_max", 10.0), ("nan", np.nan)],
)
def test_no_return_encoding(five_beams: ScannerModel, mode: str, fill: float) -> None:
    s = ScannerModel(five_beams.name, five_beams.angles_rad, 0.5, 10.0, no_return=mode)  # type: ignore[arg-type]
    raw = RAW.copy()
    out = s.encode_no_return(raw)
    assert out.dtype == np.float32 and out.shape == RAW.shape
    np.testing.assert_array_equal(raw, RAW)  # the input is not changed
    kept = np.array([[True, False, False, False, False], [True, True, False, True, False]])
    np.testing.assert_array_equal(out[kept], RAW[kept].astype(np.float32))  # range_min and range_max stay
    np.testing.assert_array_equal(out[~kept], np.full((~kept).sum(), fill, dtype=np.float32))


@pytest.mark.parametrize(("range_min", "range_max"), [(0.1, 5.6), (0.5, 10.0), (0.0, 30.0), (0.02, 1e39)])
def test_float32_ranges_are_encoded_as_their_float64_values(range_min: float, range_max: float) -> None:
    """float32 input is compared in float32 (no float64 copy): the same beams are no returns."""
    s = ScannerModel("f", tuple(np.linspace(0.0, 6.0, 8)), range_min, range_max)
    edges = [range_min, min(range_max, 3e38)]
    near = np.array(
        [np.nextafter(np.float32(e), np.float32(d)) for e in edges for d in (-np.inf, np.inf)]
        + [np.float32(e) for e in edges],
        dtype=np.float32,
    )
    raw32 = np.resize(np.concatenate([near, np.array([np.inf, np.nan, 1.0], np.float32)]), (3, 8))
    np.testing.assert_array_equal(s.encode_no_return(raw32), s.encode_no_return(raw32.astype(np.float64)))


def test_no_return_value(five_beams: ScannerModel) -> None:
    assert five_beams.no_return_value == math.inf
    assert math.isnan(ScannerModel("n", (0.0,), 0.0, 1.0, no_return="nan").no_return_value)
    assert ScannerModel("m", (0.0,), 0.0, 5.6, no_return="range_max").no_return_value == np.float32(5.6)


def test_encoding_checks_the_beam_count(five_beams: ScannerModel) -> None:
    with pytest.raises(UsageError, match=r"has 5 beams, but the ranges have shape \(4,\)"):
        five_beams.encode_no_return(np.ones(4))
    with pytest.raises(UsageError, match="has 5 beams"):
        five_beams.encode_no_return(1.0)


# -- dictionaries -------------------------------------------------------------------------------


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_presets_round_trip_through_json(name: str) -> None:
    s = PRESETS[name]
    d = json.loads(json.dumps(s.as_dict(), allow_nan=False))
    assert {"angles_rad", "range_max_m", "range_min_m", "no_return", "T_base_laser"} <= set(d)
    assert len(d["angles_rad"]) == d["beam_count"] == s.beam_count
    assert ScannerModel.from_dict(d) == s


def test_custom_model_round_trips() -> None:
    s = ScannerModel(
        "custom", (0.3, -0.1, 0.2), 0.05, 7.5, no_return="nan", T_base_laser=Pose2D(0.1, -0.2, 3.0)
    )
    d = json.loads(json.dumps(s.as_dict()))
    assert d["angle_increment_rad"] is None
    assert ScannerModel.from_dict(d) == s


def test_from_dict_needs_only_the_defining_keys() -> None:
    s = ScannerModel.from_dict({"name": "min", "angles_rad": [0.0, 0.5], "range_min_m": 0, "range_max_m": 3})
    assert s.no_return == "inf" and s.T_base_laser == Pose2D() and s.range_max_m == 3.0


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"angles_rad": None}, "lacks angles_rad"),
        ({"colour": "red"}, "unknown keys: colour"),
        ({"beam_count": 3}, "beam_count 3 but 360 angles"),
        ({"angles_rad": "0 1 2"}, "angles_rad must be a list"),
        ({"T_base_laser": [1, 2, 3]}, "T_base_laser must be a mapping"),
        ({"T_base_laser": {"x_m": "left"}}, "T_base_laser is not numeric"),
        ({"range_max_m": 0.0}, "must be greater than"),
    ],
)
def test_from_dict_rejects_bad_descriptions(change: dict[str, object], message: str) -> None:
    d = scanner_preset("paper").as_dict()
    for k, v in change.items():
        if v is None:
            del d[k]
        else:
            d[k] = v
    with pytest.raises(UsageError, match=message):
        ScannerModel.from_dict(d)


def test_from_dict_wants_a_mapping() -> None:
    with pytest.raises(UsageError, match="must be a mapping"):
        ScannerModel.from_dict([1, 2])  # type: ignore[arg-type]


@settings(max_examples=60, deadline=None)
@given(
    angle_min=st.floats(-math.pi, math.pi),
    increment=st.floats(1e-3, 0.2) | st.floats(-0.2, -1e-3),
    count=st.integers(1, 400),
    range_min=st.floats(0.0, 1.0),
    extra=st.floats(0.01, 100.0),
    mode=st.sampled_from(["inf", "range_max", "nan"]),
)
def test_round_trip_and_encoding_properties(
    angle_min: float, increment: float, count: int, range_min: float, extra: float, mode: str
) -> None:
    kw = {"no_return": mode}
    s = ScannerModel.from_increment("h", angle_min, increment, count, range_min, range_min + extra, **kw)
    assert ScannerModel.from_dict(json.loads(json.dumps(s.as_dict()))) == s
    assert 0.0 <= s.fov_rad <= 2 * math.pi
    rng = np.random.default_rng(count)
    raw = rng.uniform(0.0, 1.5 * s.range_max_m, size=(3, count))
    raw[:, ::5] = np.inf
    out = s.encode_no_return(raw)
    valid = (raw >= s.range_min_m) & (raw <= s.range_max_m)
    np.testing.assert_array_equal(out[valid], raw[valid].astype(np.float32))
    if mode == "nan":
        assert np.isnan(out[~valid]).all()
    else:
        assert (out[~valid] == np.float32(s.no_return_value)).all()


def test_scanner_module_is_core() -> None:
    code = (
        "import sys, mapkit.scans.scanner\n"
        "print(','.join(sorted(m for m in sys.modules if m.split('.')[0] in "
        "('torch', 'rosbags', 'matplotlib', 'open3d'))))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == ""
