"""map_server maps in and out: nav2's pixel rule, pixel <-> world, lossless round trip, bad input."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from PIL import Image

from mapkit.errors import MapFormatError, OutputExistsError
from mapkit.geometry import Pose2D
from mapkit.occupancy.occmap import FREE, OCCUPIED, UNKNOWN, OccupancyMap, load_map, save_map
from tests.conftest import SHARED_DATA, box_map

STD = {
    "resolution": 0.05,
    "origin": [0.0, 0.0, 0.0],
    "negate": 0,
    "occupied_thresh": 0.65,
    "free_thresh": 0.196,
}


def write_map(tmp: Path, pixels: np.ndarray, name: str = "m", ext: str = "pgm", **keys: object) -> Path:
    img = tmp / f"{name}.{ext}"
    Image.fromarray(pixels).save(img)
    doc = {"image": img.name, **STD, **keys}
    y = tmp / f"{name}.yaml"
    y.write_text(yaml.safe_dump(doc))
    return y


# ------------------------------------------------------------ nav2's pixel rule


def test_trinary_thresholds_follow_map_server(tmp_path: Path) -> None:
    # p = (255 - v) / 255: 0 -> 1.0 (occupied), 254 -> 0.004 (free), 205 -> 0.196 (unknown at 0.196)
    px = np.array([[0, 254, 205, 255, 100]], dtype=np.uint8)
    m = load_map(write_map(tmp_path, px))
    assert m.grid.tolist() == [[OCCUPIED, FREE, UNKNOWN, FREE, UNKNOWN]]
    # with free_thresh 0.25 (Olin's maps) the saver's grey 205 reads as free, as in map_server
    m = load_map(write_map(tmp_path, px, name="b", free_thresh=0.25))
    assert m.grid[0, 2] == FREE


def test_negate_and_strict_comparisons(tmp_path: Path) -> None:
    px = np.array([[0, 254, 205]], dtype=np.uint8)
    m = load_map(write_map(tmp_path, px, negate=1))
    assert m.grid.tolist() == [[FREE, OCCUPIED, OCCUPIED]]
    # occupied iff p > occupied_thresh (strict): v = 51 gives p = 0.8 exactly
    px = np.array([[51]], dtype=np.uint8)
    assert load_map(write_map(tmp_path, px, name="c", occupied_thresh=0.8)).grid[0, 0] == UNKNOWN
    assert load_map(write_map(tmp_path, px, name="d", occupied_thresh=0.79)).grid[0, 0] == OCCUPIED


def test_scale_mode_and_alpha(tmp_path: Path) -> None:
    grey = np.array([[0, 255, 153, 153]], dtype=np.uint8)  # 153: p = 0.4
    alpha = np.array([[255, 255, 255, 0]], dtype=np.uint8)
    y = write_map(tmp_path, np.stack([grey, alpha], axis=-1), ext="png", mode="scale", free_thresh=0.2)
    m = load_map(y)
    expected = round((0.4 - 0.2) / (0.65 - 0.2) * 100)
    assert m.grid.tolist() == [[OCCUPIED, FREE, expected, UNKNOWN]]
    assert m.mode == "scale"
    assert m.unknown_mask.tolist() == [[False, False, True, True]]


def test_trinary_averages_alpha_in(tmp_path: Path) -> None:
    # map_server averages alpha with the colour channels in trinary mode: (3 * 0 + 0) / 4 -> black
    # but a transparent white pixel: (3 * 255 + 0) / 4 = 191.25 -> p = 0.25 -> unknown
    grey = np.array([[255, 255]], dtype=np.uint8)
    alpha = np.array([[255, 0]], dtype=np.uint8)
    m = load_map(write_map(tmp_path, np.stack([grey, alpha], axis=-1), ext="png"))
    assert m.grid.tolist() == [[FREE, UNKNOWN]]


def test_raw_mode(tmp_path: Path) -> None:
    px = np.array([[0, 50, 100, 101, 255]], dtype=np.uint8)
    m = load_map(write_map(tmp_path, px, mode="raw"))
    assert m.grid.tolist() == [[0, 50, 100, UNKNOWN, UNKNOWN]]


def test_colour_and_16_bit_and_ascii_pgm(tmp_path: Path) -> None:
    rgb = np.zeros((1, 2, 3), dtype=np.uint8)
    rgb[0, 1] = (254, 254, 254)
    assert load_map(write_map(tmp_path, rgb, name="rgb", ext="png")).grid.tolist() == [[OCCUPIED, FREE]]
    img16 = tmp_path / "w16.pgm"
    img16.write_bytes(b"P5\n2 1\n65535\n" + np.array([0, 65535], dtype=">u2").tobytes())
    y = tmp_path / "w16.yaml"
    y.write_text(yaml.safe_dump({"image": "w16.pgm", **STD}))
    assert load_map(y).grid.tolist() == [[OCCUPIED, FREE]]
    (tmp_path / "a.pgm").write_text("P2\n# ascii\n3 1\n255\n0 254 205")
    y = tmp_path / "a.yaml"
    y.write_text(yaml.safe_dump({"image": "a.pgm", **STD}))
    assert load_map(y).grid.tolist() == [[OCCUPIED, FREE, UNKNOWN]]


# ---------------------------------------------------------------- pixel <-> world


def test_pixel_world_convention() -> None:
    m = box_map(width_px=4, height_px=3, resolution_m=0.5, origin=Pose2D(10.0, 20.0, 0.0))
    # the lower-left corner of the image (u=0, v=H) is the origin
    np.testing.assert_allclose(m.grid_to_world([0.0, 3.0]), [10.0, 20.0])
    # row 0 is the top: cell (0, 0) centre is half a cell right of x0 and near the top
    np.testing.assert_allclose(m.cell_centers_world(0, 0), [10.25, 21.25])
    np.testing.assert_allclose(m.cell_centers_world(2, 3), [11.75, 20.25])
    rows, cols = m.world_to_cell([[10.25, 21.25], [11.75, 20.25], [9.9, 20.1]])
    assert rows.tolist() == [0, 2, 2] and cols.tolist() == [0, 3, -1]
    assert m.in_bounds(rows, cols).tolist() == [True, True, False]


def test_pixel_world_with_origin_yaw() -> None:
    m = box_map(width_px=4, height_px=2, resolution_m=1.0, origin=Pose2D(1.0, 2.0, math.pi / 2))
    # grid x axis points along map +y: the lower-right corner (u=4, v=2) is at (1, 6)
    np.testing.assert_allclose(m.grid_to_world([4.0, 2.0]), [1.0, 6.0], atol=1e-12)
    uv = np.random.default_rng(1).uniform(0, 4, (50, 2))
    np.testing.assert_allclose(m.world_to_grid(m.grid_to_world(uv)), uv, atol=1e-9)


# ------------------------------------------------------------------ round trip

grids = st.integers(1, 12).flatmap(
    lambda h: st.integers(1, 12).flatmap(
        lambda w: st.lists(st.sampled_from([UNKNOWN, FREE, OCCUPIED]), min_size=h * w, max_size=h * w).map(
            lambda v: np.array(v, dtype=np.int8).reshape(h, w)
        )
    )
)
thresholds = st.tuples(st.floats(0.01, 0.5), st.floats(0.5, 0.99)).filter(lambda t: t[0] < t[1])
origins = st.tuples(
    st.floats(-1e4, 1e4, allow_nan=False), st.floats(-1e4, 1e4, allow_nan=False), st.floats(-math.pi, math.pi)
)


@settings(max_examples=80, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    grid=grids,
    resolution=st.floats(1e-3, 10.0, allow_nan=False),
    origin=origins,
    th=thresholds,
    mode=st.sampled_from(["trinary", "scale", "raw"]),
    negate=st.booleans(),
    data=st.data(),
)
def test_load_save_load_is_lossless(
    tmp_path_factory: pytest.TempPathFactory,
    grid: np.ndarray,
    resolution: float,
    origin: tuple[float, float, float],
    th: tuple[float, float],
    mode: str,
    negate: bool,
    data: st.DataObject,
) -> None:
    tmp = tmp_path_factory.mktemp("rt")
    free_t, occ_t = th
    # an arbitrary source image in this mode (any grey level, some transparency in scale mode)
    h, w = grid.shape
    grey = np.array(data.draw(st.lists(st.integers(0, 255), min_size=h * w, max_size=h * w)), dtype=np.uint8)
    grey = grey.reshape(h, w)
    if mode == "scale":
        alpha = np.where(grid == UNKNOWN, 0, 255).astype(np.uint8)
        pixels, ext = np.stack([grey, alpha], axis=-1), "png"
    else:
        pixels, ext = grey, "pgm"
    y = write_map(
        tmp,
        pixels,
        ext=ext,
        resolution=resolution,
        origin=list(origin),
        mode=mode,
        negate=int(negate),
        occupied_thresh=occ_t,
        free_thresh=free_t,
    )
    first = load_map(y)
    out, _ = save_map(first, tmp / "out.yaml")
    second = load_map(out)
    np.testing.assert_array_equal(second.grid, first.grid)
    assert second.resolution_m == first.resolution_m
    assert second.origin == first.origin
    assert (second.occupied_thresh, second.free_thresh, second.mode) == (occ_t, free_t, mode)
    # and a third time, from our own output
    third = load_map(save_map(second, tmp / "out2.yaml")[0])
    np.testing.assert_array_equal(third.grid, first.grid)


def test_saved_trinary_is_map_saver_pgm(tmp_path: Path) -> None:
    m = box_map()
    y, img = save_map(m, tmp_path / "box.yaml")
    assert img.suffix == ".pgm" and img.read_bytes().startswith(b"P5")
    pixels = np.asarray(Image.open(img))
    assert set(np.unique(pixels).tolist()) == {0, 205, 254}
    doc = yaml.safe_load(y.read_text())
    assert doc["image"] == "box.pgm" and doc["mode"] == "trinary" and doc["negate"] == 0
    assert doc["occupied_thresh"] == 0.65 and doc["free_thresh"] == 0.196


def test_save_refuses_to_overwrite(tmp_path: Path) -> None:
    save_map(box_map(), tmp_path / "a.yaml")
    with pytest.raises(OutputExistsError, match="already exists"):
        save_map(box_map(), tmp_path / "a.yaml")
    save_map(box_map(), tmp_path / "a.yaml", force=True)


def test_mapkit_key_survives_round_trip(tmp_path: Path) -> None:
    m = OccupancyMap(grid=box_map().grid, resolution_m=0.1, mapkit_meta={"T_clean_source": [0.0, 0.0, 0.1]})
    out = load_map(save_map(m, tmp_path / "k.yaml")[0])
    assert out.mapkit_meta["T_clean_source"] == [0.0, 0.0, 0.1]


@pytest.mark.parametrize(
    "rel",
    sorted(str(p.relative_to(SHARED_DATA)) for p in SHARED_DATA.glob("**/*.yaml") if "bags" not in p.parts),
)
def test_real_maps_round_trip(tmp_path: Path, rel: str) -> None:
    m = load_map(SHARED_DATA / rel)
    again = load_map(save_map(m, tmp_path / "x.yaml")[0])
    np.testing.assert_array_equal(again.grid, m.grid)


# ------------------------------------------------------------------- bad input


def _bad(tmp_path: Path, text: str, image: bytes | None = b"P5\n2 2\n255\n\x00\x00\xfe\xfe") -> Path:
    if image is not None:
        (tmp_path / "img.pgm").write_bytes(image)
    y = tmp_path / "bad.yaml"
    y.write_text(text)
    return y


GOOD = (
    "image: img.pgm\nresolution: 0.05\norigin: [0, 0, 0]\nnegate: 0\n"
    "occupied_thresh: 0.65\nfree_thresh: 0.196\n"
)


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("- just\n- a list\n", "expected a YAML mapping"),
        ("image: [unclosed\n", "not valid YAML"),
        (GOOD.replace("image: img.pgm\n", ""), "missing key 'image'"),
        (GOOD.replace("resolution: 0.05", "resolution: fine"), "'resolution' must be a number > 0"),
        (GOOD.replace("resolution: 0.05", "resolution: 0"), "'resolution' must be a number > 0"),
        (GOOD.replace("resolution: 0.05", "resolution: -1"), "'resolution' must be a number > 0"),
        (GOOD.replace("origin: [0, 0, 0]", "origin: [0, 0]"), "'origin' must be a list of 3 numbers"),
        (GOOD.replace("origin: [0, 0, 0]", "origin: zero"), "'origin' must be a list of 3 numbers"),
        (
            GOOD.replace("occupied_thresh: 0.65", "occupied_thresh: 1.5"),
            "occupied_thresh must be a number in",
        ),
        (GOOD.replace("free_thresh: 0.196", "free_thresh: -0.1"), "free_thresh must be a number in"),
        (GOOD.replace("free_thresh: 0.196", "free_thresh: 0.7"), "must be smaller than occupied_thresh"),
        (GOOD.replace("occupied_thresh: 0.65\n", ""), "missing key 'occupied_thresh'"),
        (GOOD + "mode: fancy\n", "'mode' must be one of"),
        (GOOD.replace("negate: 0", "negate: 7"), "'negate' must be"),
        (GOOD.replace("image: img.pgm", "image: ../nowhere/x.pgm"), "does not exist"),
        (GOOD.replace("image: img.pgm", "image: other.pgm"), "no such file"),
        (GOOD.replace("image: img.pgm", "image: ''"), "'image' must be a non-empty"),
    ],
)
def test_bad_yaml(tmp_path: Path, text: str, message: str) -> None:
    y = _bad(tmp_path, text)
    with pytest.raises(MapFormatError, match=message) as info:
        load_map(y)
    assert str(y) in str(info.value) and "\n" not in str(info.value)


@pytest.mark.parametrize(
    ("image", "message"),
    [
        (b"P5\n4 4\n255\n\x00\x00", "cannot decode"),  # truncated
        (b"P5\n0 0\n255\n", "not an image format|zero size|cannot decode"),
        (b"", "not an image format|cannot decode"),
        (b"this is not an image", "not an image format|cannot decode"),
    ],
)
def test_bad_image(tmp_path: Path, image: bytes, message: str) -> None:
    y = _bad(tmp_path, GOOD, image)
    with pytest.raises(MapFormatError, match=message) as info:
        load_map(y)
    assert "img.pgm" in str(info.value)


def test_missing_yaml(tmp_path: Path) -> None:
    with pytest.raises(MapFormatError, match="no such file"):
        load_map(tmp_path / "nope.yaml")
    with pytest.raises(MapFormatError, match="is a directory"):
        load_map(tmp_path)
