"""``mapkit index``: a map's fields and calibration built once, used only for their own key."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from mapkit.localize.index import build_fields, index_path, load_index
from mapkit.localize.pipeline import LocalizerOptions, MapLocalizer
from tests.test_track import SCANNER, _drive, _recording, _scans, twin_rooms_and_corridor

FAST = ["--calibration-scans", "40", "--threads", "1", "--quiet"]


def test_a_localizer_from_built_fields_answers_exactly_as_one_built_from_the_map() -> None:
    m = twin_rooms_and_corridor()
    opts = LocalizerOptions(surface="boundary")
    own = MapLocalizer(m, SCANNER, options=opts)
    f = build_fields(m, opts)
    np.testing.assert_array_equal(f.lm.field_m, own.lm_field.field_m)
    np.testing.assert_array_equal(f.search.pyramid, own.proposer.search_map.pyramid)  # type: ignore[attr-defined]
    scans = _scans(m, _drive([(117, 30), (117.5, 58), (117.5, 75), (60, 75)]), seed=3)
    from_fields = MapLocalizer(m, SCANNER, options=opts, fields=f)
    a, b = own.localize(scans), from_fields.localize(scans)
    np.testing.assert_array_equal(a.poses, b.poses)
    np.testing.assert_array_equal(a.scores, b.scores)
    from mapkit.errors import MapkitError

    with pytest.raises(MapkitError, match="surface boundary"):  # fields of another surface
        MapLocalizer(m, SCANNER, options=LocalizerOptions(surface="centre"), fields=f)


def test_index_then_localize_starts_from_it_with_the_same_answers(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from mapkit.cli import main

    bag, map_yaml, _ = _recording(tmp_path, tf_parent=None)
    assert main(["index", str(map_yaml), "--scanner-from", str(bag), *FAST]) == 0
    idx = index_path(map_yaml)
    assert idx.exists() and idx.name == "twins.mapkit-index.npz"
    assert "index    " in capsys.readouterr().out
    loc = ["localize", str(bag), "--map", str(map_yaml), *FAST]
    assert main([*loc, "-o", str(tmp_path / "with")]) == 0
    text = capsys.readouterr().out
    assert f"index    {idx}" in text and "from the map index" in text, text
    assert main([*loc, "--index", "none", "-o", str(tmp_path / "without")]) == 0
    assert "index    " not in capsys.readouterr().out
    for name in ("poses.csv", "calibration.json"):  # the same answers, built or loaded
        assert (tmp_path / "with" / name).read_bytes() == (tmp_path / "without" / name).read_bytes(), name
    # the index says what it was built for
    ix = load_index(idx)
    assert ix.key.method == "correlative" and ix.key.surface == "boundary" and ix.key.calibration_scans == 40


def test_a_stale_or_foreign_index_is_never_used(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from mapkit.cli import main
    from mapkit.occupancy.occmap import OCCUPIED, OccupancyMap, load_map, save_map

    bag, map_yaml, _ = _recording(tmp_path, tf_parent=None)
    assert main(["index", str(map_yaml), "--scanner-from", str(bag), *FAST]) == 0
    idx = index_path(map_yaml)
    before = idx.read_bytes()
    # another number of calibration scans: auto says so and calibrates now
    assert main(["localize", str(bag), "--map", str(map_yaml), "-o", str(tmp_path / "o1"),
                 "--calibration-scans", "30", "--threads", "1", "--quiet"]) == 0  # fmt: skip
    text = capsys.readouterr().out
    assert "index    not used" in text and "another number of calibration scans" in text, text
    assert "calibrated now" in text
    # the map changed under the index: not used; given by name: refused in one line, nothing written
    m = load_map(map_yaml)
    grid = m.grid.copy()
    grid[70:75, 100:105] = OCCUPIED  # a box in the corridor
    save_map(OccupancyMap(grid=grid, resolution_m=m.resolution_m, origin=m.origin), map_yaml, force=True)
    assert main(["localize", str(bag), "--map", str(map_yaml), "-o", str(tmp_path / "o2"), *FAST]) == 0
    assert "another map (its grid checksum differs)" in capsys.readouterr().out
    out = tmp_path / "never"
    args = ["localize", str(bag), "--map", str(map_yaml), "--index", str(idx), "-o", str(out), *FAST]
    assert main(args) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "another map" in err and "rebuild it with mapkit index" in err, err
    assert not out.exists() and idx.read_bytes() == before  # the index is untouched


def test_index_refusals_are_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from mapkit.cli import main

    bag, map_yaml, _ = _recording(tmp_path, tf_parent=None)
    assert main(["index", str(map_yaml), "--scanner-from", str(bag), *FAST]) == 0
    capsys.readouterr()
    idx = index_path(map_yaml)
    before = idx.read_bytes()
    assert main(["index", str(map_yaml), "--scanner-from", str(bag), *FAST]) == 2  # exists, no --force
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "exists" in err, err
    assert idx.read_bytes() == before
    # a foreign scanner: an index built for the bag's 180 beams, asked for by a preset's
    other = tmp_path / "other.mapkit-index.npz"
    assert main(["index", str(map_yaml), "--scanner", "rplidar-a1", "--surface", "boundary", "-o", str(other),
                 *FAST]) == 0  # fmt: skip
    capsys.readouterr()
    out = tmp_path / "never"
    args = ["localize", str(bag), "--map", str(map_yaml), "--index", str(other), "-o", str(out), *FAST]
    assert main(args) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "another scanner" in err, err
    assert not out.exists()
    junk = tmp_path / "junk.mapkit-index.npz"
    junk.write_bytes(b"not an index")
    assert main([*args[:5], str(junk), *args[6:]]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "not a mapkit map index" in err, err
    np.savez(junk, head=np.frombuffer(json.dumps({"format": 99}).encode(), dtype=np.uint8))
    assert main([*args[:5], str(junk), *args[6:]]) == 2
    assert "format 99" in capsys.readouterr().err
    bad = ["index", str(map_yaml), "--scanner-from", str(bag), "-o", str(tmp_path / "x.idx"), *FAST]
    assert main(bad) == 2
    assert "an .npz file" in capsys.readouterr().err


def test_evaluate_starts_from_the_index_too(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from mapkit.cli import main
    from mapkit.evaluate.cli import main as evaluate_main

    bag, map_yaml, _ = _recording(tmp_path, tf_parent=None)
    assert main(["index", str(map_yaml), "--scanner-from", str(bag), *FAST]) == 0
    capsys.readouterr()
    args = [str(bag), "--map", str(map_yaml), "--calibration-scans", "40", "--threads", "1", "--quiet"]
    assert evaluate_main([*args, "-o", str(tmp_path / "rep")]) == 0
    text = capsys.readouterr().out
    assert f"index    {index_path(map_yaml)}" in text and "calib   from the map index on 40" in text, text
    assert evaluate_main([*args, "--index", "none", "-o", str(tmp_path / "rep2")]) == 0
    assert "calib   calibrated now on 40" in capsys.readouterr().out
    a = (tmp_path / "rep" / "errors.csv").read_bytes()
    assert a == (tmp_path / "rep2" / "errors.csv").read_bytes()


def test_localizability_starts_from_the_index(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from mapkit.cli import main

    bag, map_yaml, _ = _recording(tmp_path, tf_parent=None)
    assert main(["index", str(map_yaml), "--scanner-from", str(bag), *FAST]) == 0
    capsys.readouterr()
    args = ["localizability", str(map_yaml), "--scanner-from", str(bag), "--step", "1.0", "--headings", "2"]
    args += FAST
    assert main([*args, "-o", str(tmp_path / "loc")]) == 0
    assert f"index    {index_path(map_yaml)}" in capsys.readouterr().out
    assert main([*args, "--index", "none", "-o", str(tmp_path / "loc2")]) == 0
    assert "index    " not in capsys.readouterr().out
    a = json.loads((tmp_path / "loc" / "localizability.json").read_text())["summary"]
    assert a == json.loads((tmp_path / "loc2" / "localizability.json").read_text())["summary"]


def test_an_index_is_mapped_and_a_worker_gets_its_path_not_its_arrays(tmp_path: Path) -> None:
    import pickle

    from mapkit.cli import main

    bag, map_yaml, _ = _recording(tmp_path, tf_parent=None)
    assert main(["index", str(map_yaml), "--scanner-from", str(bag), *FAST]) == 0
    ix = load_index(index_path(map_yaml))
    assert isinstance(ix.fields.lm.field_m.base, np.memmap) or isinstance(ix.fields.lm.field_m, np.memmap)
    assert ix.fields.source == index_path(map_yaml).resolve()
    m = twin_rooms_and_corridor()
    loc = MapLocalizer(m, SCANNER, options=LocalizerOptions(surface="boundary"), fields=ix.fields)
    blob = pickle.dumps(loc)  # what a spawned worker receives
    built = pickle.dumps(MapLocalizer(m, SCANNER, options=LocalizerOptions(surface="boundary")))
    assert str(index_path(map_yaml).resolve()).encode() in blob and len(blob) <= len(built) + 2000
    again = pickle.loads(blob)
    assert isinstance(again.proposer.search_map.pyramid.base, np.memmap) or isinstance(
        again.proposer.search_map.pyramid, np.memmap
    )
    scans = _scans(m, _drive([(117, 30), (117.5, 58), (117.5, 75)]), seed=4)
    np.testing.assert_array_equal(again.localize(scans).poses, loc.localize(scans).poses)
