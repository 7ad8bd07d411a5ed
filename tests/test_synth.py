"""`mapkit synth`: the dataset directory, determinism, streaming, atomic output, bad input."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from mapkit.cli import main
from mapkit.errors import DatasetError, OutputExistsError, UsageError
from mapkit.occupancy.generate import bundled_map_path, generate_apartment
from mapkit.occupancy.occmap import OccupancyMap, load_map, save_map
from mapkit.scans import synth as synth_mod
from mapkit.scans.dataset import open_dataset
from mapkit.scans.raycast import reference_raycast
from mapkit.scans.scanner import scanner_preset
from mapkit.scans.synth import SynthOptions, synthesize


@pytest.fixture(scope="module")
def apartment(tmp_path_factory: pytest.TempPathFactory) -> OccupancyMap:
    d = tmp_path_factory.mktemp("map")
    return load_map(save_map(generate_apartment(4, size_m=(8.0, 6.0), seed=2), d / "apt.yaml")[0])


def test_dataset_layout_and_meta(tmp_path: Path, apartment: OccupancyMap) -> None:
    scanner = scanner_preset("paper")
    res = synthesize(apartment, scanner, tmp_path / "ds", SynthOptions(n=500, seed=3))
    ds = open_dataset(res.path)
    assert ds.ranges_m.shape == (500, 360) and ds.ranges_m.dtype == np.float32
    assert ds.poses.shape == (500, 3) and ds.poses.dtype == np.float64
    assert set(np.unique(ds.split)) == {0, 1} and set(np.unique(ds.split_spatial)) == {0, 1}
    assert (ds.split == 1).sum() == 100
    meta = json.loads((res.path / "meta.json").read_text())
    assert len(meta["scanner"]["angles_rad"]) == 360 and meta["scanner"]["range_max_m"] > 0
    assert meta["map"]["image_sha256"] and meta["map"]["yaml_sha256"] and meta["seed"] == 3
    assert meta["options"]["n"] == 500 and meta["options"]["heading_resolved"] == "fixed"
    assert meta["tool"].startswith("mapkit ")
    assert (res.path / "preview.png").read_bytes()[:4] == b"\x89PNG"
    # every file loads memory-mapped
    for name in ("ranges.npy", "poses.npy", "split.npy", "split_spatial.npy"):
        assert isinstance(np.load(res.path / name, mmap_mode="r"), np.memmap)


def test_ranges_are_the_exact_raycast(tmp_path: Path, apartment: OccupancyMap) -> None:
    scanner = scanner_preset("paper")
    res = synthesize(apartment, scanner, tmp_path / "ds", SynthOptions(n=40, seed=1))
    ds = open_dataset(res.path)
    ref = reference_raycast(apartment, ds.poses, ds.angles_rad, scanner.range_max_m)
    got = np.asarray(ds.ranges_m, dtype=np.float64)
    both = np.isfinite(ref)
    np.testing.assert_array_equal(np.isfinite(got), both)
    np.testing.assert_allclose(got[both], ref[both], atol=1e-4)
    assert np.all(got[both] > 0.2 - 1e-6)  # the clearance holds along every beam


def test_same_seed_same_bytes_other_seed_other_bytes(tmp_path: Path, apartment: OccupancyMap) -> None:
    scanner = scanner_preset("rplidar-a1")
    opts = SynthOptions(n=300, seed=7, heading="uniform")
    a = synthesize(apartment, scanner, tmp_path / "a", opts, threads=1)
    b = synthesize(apartment, scanner, tmp_path / "b", opts, threads=2)
    c = synthesize(apartment, scanner, tmp_path / "c", SynthOptions(n=300, seed=8, heading="uniform"))
    for name in ("ranges.npy", "poses.npy", "split.npy", "split_spatial.npy"):
        assert (a.path / name).read_bytes() == (b.path / name).read_bytes(), name
    assert (a.path / "ranges.npy").read_bytes() != (c.path / "ranges.npy").read_bytes()


def test_streams_in_chunks(tmp_path: Path, apartment: OccupancyMap, monkeypatch: pytest.MonkeyPatch) -> None:
    from mapkit.scans.effects import SensorEffects

    opts = SynthOptions(n=250, seed=2, effects=SensorEffects(noise_sigma_m=0.01, dropout_prob=0.05))
    scanner = scanner_preset("paper")
    whole = synthesize(apartment, scanner, tmp_path / "whole", opts)
    calls: list[int] = []
    original = synth_mod.Raycaster.cast

    def spy(self, poses, *a, **k):  # type: ignore[no-untyped-def]
        calls.append(len(poses))
        return original(self, poses, *a, **k)

    monkeypatch.setattr(synth_mod, "CHUNK_SCANS", 64)
    monkeypatch.setattr(synth_mod.Raycaster, "cast", spy)
    chunked = synthesize(apartment, scanner, tmp_path / "chunked", opts)
    assert calls == [64, 64, 64, 58]
    a, b = open_dataset(whole.path), open_dataset(chunked.path)
    np.testing.assert_array_equal(a.poses, b.poses)
    # noise-free beams agree; the effects' random streams are per chunk
    assert np.isclose(a.ranges_m, b.ranges_m, atol=0.2, equal_nan=True).mean() > 0.8


def test_scan_maker_is_the_one_way_scans_are_made(
    tmp_path: Path, apartment: OccupancyMap, monkeypatch: pytest.MonkeyPatch
) -> None:
    """synth, simulate (with its standing obstacles) and training's fresh epochs share ScanMaker."""
    from mapkit.recordings.simulate import SimulateOptions, simulate
    from mapkit.scans.effects import SensorEffects
    from mapkit.train.augment import Augmenter

    scanner = scanner_preset("lds-01")
    calls: list[tuple[int, bool, bool]] = []
    original = synth_mod.ScanMaker.scans_at

    def spy(self, T_map_laser, rng, **k):  # type: ignore[no-untyped-def]
        calls.append((len(T_map_laser), k.get("static_obstacles") is not None, k.get("encode", True)))
        return original(self, T_map_laser, rng, **k)

    monkeypatch.setattr(synth_mod.ScanMaker, "scans_at", spy)
    ds = synthesize(apartment, scanner, tmp_path / "ds", SynthOptions(n=30), threads=1)
    sim = simulate(apartment, scanner, tmp_path / "r.mcap", SimulateOptions(n_scans=10, people=2), threads=1)
    assert sim.obstacles_placed > 0
    aug = Augmenter.for_dataset(open_dataset(ds.path), SensorEffects(), fresh=True, split="random")
    aug.fresh_epoch(20, np.random.default_rng(0))
    assert calls == [(30, False, True), (10, True, True), (20, False, False)]
    # raw scans (+inf no returns) encode to exactly what a dataset stores
    maker = synth_mod.ScanMaker(apartment, scanner, threads=1)
    from mapkit.geometry import se2_compose

    laser = se2_compose(open_dataset(ds.path).poses, scanner.T_base_laser.as_array())
    raw = original(maker, laser, np.random.default_rng(0), encode=False)
    np.testing.assert_array_equal(scanner.encode_no_return(raw), open_dataset(ds.path).ranges_m)


def test_memory_does_not_grow_with_n(
    tmp_path: Path, apartment: OccupancyMap, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Only the poses (24 bytes a scan) and splits grow with N; ranges stream through one chunk."""
    import tracemalloc

    monkeypatch.setattr(synth_mod, "CHUNK_SCANS", 64)
    scanner = scanner_preset("paper")
    peaks = []
    for n in (1500, 3000):
        tracemalloc.start()
        synthesize(apartment, scanner, tmp_path / f"n{n}", SynthOptions(n=n, seed=1))
        peaks.append(tracemalloc.get_traced_memory()[1])
        tracemalloc.stop()
    per_scan_ranges = 360 * 4
    growth = peaks[1] - peaks[0]
    assert growth < 1500 * per_scan_ranges / 2, f"peak grew by {growth} bytes for 1500 more scans"


def test_refuses_existing_output_and_leaves_nothing_on_failure(
    tmp_path: Path, apartment: OccupancyMap
) -> None:
    scanner = scanner_preset("paper")
    out = tmp_path / "ds"
    synthesize(apartment, scanner, out, SynthOptions(n=20))
    with pytest.raises(OutputExistsError, match="already exists"):
        synthesize(apartment, scanner, out, SynthOptions(n=20))
    with pytest.raises(UsageError, match="clearance"):
        synthesize(apartment, scanner, tmp_path / "none", SynthOptions(n=20, clearance_m=50.0))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ds"]  # no partial directory left
    synthesize(apartment, scanner, out, SynthOptions(n=30), force=True)
    assert open_dataset(out).n == 30


def test_bad_options() -> None:
    for n in (0, -5):
        with pytest.raises(UsageError, match="--n"):
            SynthOptions(n=n)
    with pytest.raises(UsageError, match="validation fraction"):
        SynthOptions(val_fraction=1.0)


def test_open_dataset_errors(tmp_path: Path) -> None:
    with pytest.raises(DatasetError, match="no such dataset"):
        open_dataset(tmp_path / "missing")
    with pytest.raises(DatasetError, match=r"no meta\.json"):
        open_dataset(tmp_path)
    (tmp_path / "meta.json").write_text("{}")
    with pytest.raises(DatasetError, match="not a mapkit dataset"):
        open_dataset(tmp_path)


def one_line(capsys: pytest.CaptureFixture[str], rc: int, needle: str) -> None:
    err = capsys.readouterr().err
    assert rc == 2 and len(err.strip().splitlines()) == 1 and needle in err and "Traceback" not in err, err


def test_cli_short_form_uses_bundled_apartment(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.chdir(tmp_path)
    assert main(["synth", "--n", "200", "--quiet"]) == 0
    out = capsys.readouterr().out
    assert str(bundled_map_path("apartment")) in out and "paper" in out
    ds = open_dataset(tmp_path / "dataset")
    assert ds.n == 200 and ds.beams == 360
    assert (tmp_path / "mapkit.yaml").read_text().count("dataset: dataset") == 1


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["synth", "--n", "0"], "--n"),
        (["synth", "--n", "-3"], "--n"),
        (["synth", "--scanner", "lidar9000"], "lidar9000"),
        (["synth", "--beams", "0"], "beam"),
        (["synth", "--range-min", "5", "--range-max", "2"], "range"),
        (["synth", "--clearance", "40", "--n", "10"], "clearance"),
        (["synth", "--map", "missing.yaml"], "no such file"),
        (["synth", "--scanner-from", "missing.mcap"], "missing.mcap"),
    ],
)
def test_cli_bad_input(
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
    args: list[str],
    needle: str,
) -> None:
    monkeypatch.chdir(tmp_path)
    try:
        rc = main([*args, "--quiet"])
    except SystemExit as exit_:  # argparse refuses the value
        rc = int(exit_.code or 0)
    one_line(capsys, rc, needle)
    assert list(tmp_path.iterdir()) == []


def test_cli_refuses_existing_dataset_before_any_work(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.chdir(tmp_path)
    assert main(["synth", "--n", "20", "--quiet"]) == 0
    capsys.readouterr()
    before = (tmp_path / "dataset" / "ranges.npy").stat().st_mtime_ns

    def no_work(*a: object, **k: object) -> None:
        raise AssertionError("synth sampled poses for an output it refuses")

    monkeypatch.setattr(synth_mod, "sample_poses", no_work)
    # with the progress bar on: the refusal is the only thing on stderr (no "synth: 0%|")
    one_line(capsys, main(["synth", "--n", "2000000"]), "already exists")
    assert (tmp_path / "dataset" / "ranges.npy").stat().st_mtime_ns == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["dataset", "mapkit.yaml"]


def test_library_refuses_existing_output_before_any_work(
    tmp_path: Path, apartment: OccupancyMap, monkeypatch: pytest.MonkeyPatch
) -> None:
    (tmp_path / "ds").mkdir()
    calls: list[int] = []
    monkeypatch.setattr(synth_mod, "sample_poses", lambda *a, **k: calls.append(0))
    with pytest.raises(OutputExistsError, match="already exists"):
        synthesize(
            apartment, scanner_preset("paper"), tmp_path / "ds", SynthOptions(n=20), progress=calls.append
        )
    assert calls == []


def test_missing_parent_directories_are_made(tmp_path: Path, apartment: OccupancyMap) -> None:
    res = synthesize(apartment, scanner_preset("paper"), tmp_path / "data" / "run", SynthOptions(n=20))
    assert open_dataset(res.path).n == 20
    assert [p.name for p in (tmp_path / "data").iterdir()] == ["run"]  # no partial directory left


def test_a_beam_that_reaches_unknown_space_returns_nothing_with_no_return() -> None:
    """unknown="no_return": a ray stopped by an unknown cell before any occupied one is a no
    return (nothing was measured there while mapping); one that hits a wall first keeps it."""
    from mapkit.geometry import Pose2D
    from mapkit.occupancy.occmap import FREE, OCCUPIED, UNKNOWN
    from mapkit.scans.scanner import ScannerModel
    from mapkit.scans.synth import ScanMaker

    grid = np.full((40, 60), OCCUPIED, dtype=np.int8)
    grid[5:35, 5:55] = FREE
    grid[5:35, 45:55] = UNKNOWN  # the east end of the room was never seen
    m = OccupancyMap(grid=grid, resolution_m=0.1, origin=Pose2D())
    sc = ScannerModel("four", (0.0, math.pi / 2, math.pi, -math.pi / 2), 0.05, 20.0)
    pose = np.array([[2.0, 2.0, 0.0]])  # east: unknown at x 4.5 m; north, west, south: walls
    rng = np.random.default_rng(0)
    occ = ScanMaker(m, sc, unknown="occupied").scans_at(pose, rng, encode=False)[0]
    none = ScanMaker(m, sc, unknown="no_return").scans_at(pose, rng, encode=False)[0]
    assert occ[0] == pytest.approx(2.5, abs=0.01) and math.isinf(none[0])
    np.testing.assert_array_equal(occ[1:], none[1:])
    assert np.isfinite(none[1:]).all()
    with pytest.raises(UsageError, match="unknown must be"):
        SynthOptions(unknown="maybe")  # type: ignore[arg-type]
