"""`mapkit label BAG`: a recording's confident fixes as a dataset, and the scans' identities.

A simulated drive (ground truth known) through a small apartment; the calibration is kept
small (40 synthetic scans) so the file runs in seconds.
"""

from __future__ import annotations

import contextlib
import io
import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest

from mapkit.cli import main
from mapkit.errors import UsageError
from mapkit.geometry import Pose2D, wrap_angle
from mapkit.localize.label import LABEL_FILES, LabelOptions, label_recording
from mapkit.occupancy.generate import generate_apartment
from mapkit.occupancy.occmap import FREE, OCCUPIED, OccupancyMap, load_map, save_map
from mapkit.recordings.laserscans import read_scans
from mapkit.recordings.simulate import SimulateOptions, simulate
from mapkit.recordings.window import ScanWindow
from mapkit.recordings.writer import write_recording
from mapkit.scans.dataset import open_dataset
from mapkit.scans.scanids import scan_ids, trained_scan_overlap
from mapkit.scans.scanner import ScannerModel
from mapkit.scans.synth import SynthOptions, grid_sha256, synthesize

# a 270 degree scanner mounted ahead of the base and turned: the labels must be the base's poses
MOUNTED = ScannerModel.from_increment(
    "mounted", -math.radians(135), math.radians(1.5), 181, 0.05, 12.0, T_base_laser=Pose2D(0.15, 0.05, 0.2)
)
N_SCANS = 30
BLANKED = (4, 17)  # scans with every beam a miss: not localized, not labelled
FAST = ["--calibration-scans", "40", "--threads", "1", "--quiet"]


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory) -> dict[str, object]:
    """A 3-room apartment and a simulated drive through it (ground truth in the bag), every
    ninth beam without return and two scans without any."""
    d = tmp_path_factory.mktemp("label")
    m = generate_apartment(rooms=3, seed=3, size_m=(8.0, 10.0))
    map_yaml = save_map(m, d / "apt.yaml")[0]
    sim = simulate(m, MOUNTED, d / "sim.mcap", SimulateOptions(n_scans=N_SCANS, seed=2), threads=1)
    scans = read_scans(sim.path)
    ranges = scans.ranges_m.copy()
    ranges[:, ::9] = np.inf
    ranges[list(BLANKED)] = np.inf
    bag = write_recording(
        d / "drive.mcap",
        stamp_ns=scans.stamp_ns,
        ranges_m=ranges,
        T_map_base=sim.trajectory.T_map_base,
        scanner=scans.scanner,
        ground_truth_map=m,
    )
    return {
        "dir": d,
        "map": load_map(map_yaml),
        "map_yaml": map_yaml,
        "bag": bag,
        "gt": sim.trajectory.T_map_base,
    }


def _label(world: dict[str, object], out: Path, *extra: str) -> tuple[int, str]:
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        rc = main(
            ["label", str(world["bag"]), "--map", str(world["map_yaml"]), "-o", str(out), *FAST, *extra]
        )
    return rc, buf.getvalue()


@pytest.fixture(scope="module")
def labelled(world: dict[str, object]) -> tuple[Path, str]:
    out = Path(str(world["dir"])) / "data" / "drive_label"  # a missing parent is made
    rc, stdout = _label(world, out)
    assert rc == 0
    return out, stdout


def one_line_error(capsys: pytest.CaptureFixture[str], rc: int, *needles: str) -> str:
    err = capsys.readouterr().err
    assert rc == 2, err
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1, err
    assert "Traceback" not in err
    for n in needles:
        assert n in lines[0], lines[0]
    return lines[0]


# ------------------------------------------------------------------ scan identities


def test_scan_ids_are_a_digest_of_stamp_and_ranges() -> None:
    rng = np.random.default_rng(0)
    stamps = np.array([10, 20, 30], dtype=np.int64)
    ranges = rng.uniform(0.5, 5.0, (3, 50)).astype(np.float32)
    ranges[0, 3] = np.inf
    ids = scan_ids(stamps, ranges)
    assert ids.dtype == np.uint64 and ids.shape == (3,) and len(set(ids.tolist())) == 3
    # what a reader writes for a no return does not matter; float64 of the same float32 neither
    other = ranges.astype(np.float64)
    other[0, 3] = np.nan
    assert np.array_equal(scan_ids(stamps, other), ids)
    other[0, 3] = -np.inf
    assert np.array_equal(scan_ids(stamps, other), ids)
    # another stamp or one reading changed: another id (and only that scan's)
    moved = scan_ids(stamps + np.array([0, 1, 0]), ranges)
    assert moved[0] == ids[0] and moved[1] != ids[1] and moved[2] == ids[2]
    changed = ranges.copy()
    changed[2, 7] = np.nextafter(changed[2, 7], np.float32(10.0))
    assert scan_ids(stamps, changed)[2] != ids[2]
    # the definition, spelled out: blake2b-8 of int64 LE stamp + float32 LE ranges, read as LE uint64
    import hashlib

    h = hashlib.blake2b(np.int64(20).tobytes(), digest_size=8)
    h.update(ranges[1].astype("<f4").tobytes())
    assert int(ids[1]) == int.from_bytes(h.digest(), "little")
    assert scan_ids(stamps[:0], ranges[:0]).shape == (0,)
    with pytest.raises(UsageError):
        scan_ids(stamps, ranges[:2])
    with pytest.raises(UsageError):
        scan_ids(stamps.astype(np.float64), ranges)


def test_trained_scan_overlap_names_the_bags() -> None:
    ids = np.array([5, 6, 7, 2**63 + 1], dtype=np.uint64)
    real = [
        {"bag": "/a.mcap", "scan_ids": [7, 100]},
        {"bag": "/b.mcap", "scan_ids": [2**63 + 1]},
        {"bag": "/c.mcap", "scan_ids": [999]},
    ]
    ov = trained_scan_overlap(real, ids)
    assert ov.trained.tolist() == [False, False, True, True] and ov.count == 2
    assert ov.bags == ("/a.mcap", "/b.mcap")
    msg = ov.message("m.pt")
    assert msg.startswith("--model m.pt was trained on 2 of these scans (labelled from /a.mcap, /b.mcap)")
    assert "--allow-trained-scans" in msg and "--from/--until" in msg and "\n" not in msg
    assert trained_scan_overlap(None, ids).count == 0 and trained_scan_overlap([], ids).bags == ()


def test_the_same_scans_read_again_from_a_renamed_copy_have_the_same_ids(
    world: dict[str, object], tmp_path: Path
) -> None:
    bag = Path(str(world["bag"]))
    copy = tmp_path / "renamed.mcap"
    shutil.copy(bag, copy)
    a, b = read_scans(bag), read_scans(copy)
    assert np.array_equal(scan_ids(a.stamp_ns, a.ranges_m), scan_ids(b.stamp_ns, b.ranges_m))


# ------------------------------------------------------------------ the labelled dataset


def test_label_writes_a_dataset_of_confident_fixes_near_the_ground_truth(
    world: dict[str, object], labelled: tuple[Path, str], tmp_path: Path
) -> None:
    out, stdout = labelled
    assert sorted(p.name for p in out.iterdir()) == sorted(LABEL_FILES)
    assert not [p for p in out.parent.iterdir() if p.name.endswith(".partial")]
    ds = open_dataset(out)
    assert ds.is_real and ds.stamps_ns is not None and ds.scores is not None and ds.scan_ids is not None
    scans = read_scans(Path(str(world["bag"])))
    real = ds.meta["real"]
    c = real["counts"]
    assert c["scans_read"] == c["in_window"] == N_SCANS and c["kept"] == ds.n
    assert c["confident"] == ds.n and ds.n >= 0.8 * N_SCANS  # noise-free scans: nearly all confident
    assert c["localized"] == c["confident"] + c["ambiguous"] + c["not_confident"]
    assert c["not_localized"] == len(BLANKED) and c["localized"] == N_SCANS - len(BLANKED)
    # the rows are scans of the bag, in its order, with their recorded ranges and their ids
    row = np.searchsorted(scans.stamp_ns, ds.stamps_ns)
    assert np.array_equal(scans.stamp_ns[row], ds.stamps_ns) and np.all(np.diff(row) > 0)
    assert not np.isin(row, BLANKED).any()
    assert ds.ranges_m.dtype == np.float32 and ds.ranges_m.shape == (ds.n, MOUNTED.beam_count)
    assert np.array_equal(np.asarray(ds.ranges_m), scans.ranges_m[row])  # no return as +inf
    assert np.isinf(ds.ranges_m).any() and not np.isnan(ds.ranges_m).any()
    assert np.array_equal(ds.scan_ids, scan_ids(scans.stamp_ns, scans.ranges_m)[row])
    assert ds.scores.dtype == np.float32 and np.all((ds.scores > 0.5) & (ds.scores <= 1.0))
    # the labels are the base's poses (not the laser's) and agree with the ground truth
    gt = np.asarray(world["gt"])[row]
    err_m = np.hypot(ds.poses[:, 0] - gt[:, 0], ds.poses[:, 1] - gt[:, 1])
    err_yaw = np.abs(wrap_angle(ds.poses[:, 2] - gt[:, 2]))
    assert float(np.median(err_m)) < 0.05 and float(err_m.max()) < 0.25
    assert float(np.median(err_yaw)) < math.radians(1.0)
    # synth's meta keys, its scanner and map records, plus the real record
    synth = synthesize(load_map(Path(str(world["map_yaml"]))), MOUNTED, tmp_path / "syn",
                       SynthOptions(n=20, heading="uniform"), threads=1)  # fmt: skip
    assert set(synth.meta) - {"timing"} <= set(ds.meta) and "real" in ds.meta
    assert ds.meta["scanner"] == scans.scanner.as_dict()
    assert ds.meta["map"]["grid_sha256"] == grid_sha256(world["map"]) == synth.meta["map"]["grid_sha256"]  # type: ignore[arg-type]
    assert ds.meta["options"]["heading_resolved"] == "uniform" and ds.meta["seed"] == 0
    assert ds.meta["n"] == ds.n and ds.meta["beams"] == MOUNTED.beam_count
    assert real["bag"] == str(Path(str(world["bag"])).resolve()) and real["topic"] == scans.topic
    assert real["window"] == {"from": None, "until": None, "limit": None}
    assert real["first_stamp_ns"] == int(ds.stamps_ns.min()) and real["last_stamp_ns"] == int(
        ds.stamps_ns.max()
    )
    assert real["calibration"]["n_scans"] == 40 and real["surface"] == "boundary"  # auto: simulated
    sp = ds.meta["splits"]
    assert sp["split.npy"]["train"] + sp["split.npy"]["val"] == ds.n
    assert int((np.asarray(ds.split) == 1).sum()) == round(0.2 * ds.n)
    assert set(np.unique(ds.split_spatial).tolist()) <= {0, 1}
    for needle in ("181 beams over 271.5 deg", "surface boundary", "synthetic scans",
                   f"labelled {ds.n} of {N_SCANS} scans", "wrote"):  # fmt: skip
        assert needle in stdout, stdout


def test_label_is_deterministic_and_respects_the_window(
    world: dict[str, object], labelled: tuple[Path, str], tmp_path: Path
) -> None:
    full = open_dataset(labelled[0])
    rc, stdout = _label(world, tmp_path / "first_half", "--until", "0.5")
    assert rc == 0
    half = open_dataset(tmp_path / "first_half")
    stamps = read_scans(Path(str(world["bag"]))).stamp_ns
    t_half = stamps.min() + 0.5 * (stamps.max() - stamps.min())
    assert half.stamps_ns is not None and full.stamps_ns is not None
    assert np.all(half.stamps_ns < t_half) and half.n > 0
    assert half.meta["real"]["counts"]["in_window"] == int((stamps < t_half).sum())
    assert half.meta["real"]["window"] == {"from": None, "until": "0.5", "limit": None}
    assert "--until 0.5" in stdout
    # the same scans get the same fixes and ids as in the run over the whole recording
    keep = np.isin(full.stamps_ns, half.stamps_ns)
    assert np.array_equal(np.asarray(full.scan_ids)[keep], half.scan_ids)
    np.testing.assert_allclose(np.asarray(full.poses)[keep], half.poses, atol=1e-9)
    # --from 0.5 shares no scan with --until 0.5; --limit keeps the first N of the window
    res = label_recording(
        Path(str(world["bag"])), Path(str(world["map_yaml"])), tmp_path / "second",
        options=LabelOptions(window=ScanWindow.parse("0.5", None, 4), calibration_scans=40, threads=1),
    )  # fmt: skip
    second = open_dataset(res.out_dir)
    assert second.stamps_ns is not None
    assert res.meta["real"]["counts"]["in_window"] == 4 and second.n <= 4
    assert not np.isin(second.stamps_ns, half.stamps_ns).any() and np.all(second.stamps_ns >= t_half)
    # deterministic for a seed: the same run gives the same arrays
    again = label_recording(
        Path(str(world["bag"])), Path(str(world["map_yaml"])), tmp_path / "again",
        options=LabelOptions(calibration_scans=40, threads=1),
    )  # fmt: skip
    for name in ("ranges.npy", "poses.npy", "split.npy", "split_spatial.npy", "scan_ids.npy", "scores.npy"):
        assert np.array_equal(np.load(again.out_dir / name), np.load(labelled[0] / name)), name


def test_help_has_examples_and_options(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exit_:
        main(["label", "--help"])
    assert exit_.value.code == 0
    text = capsys.readouterr().out
    for needle in ("examples:", "mapkit label", "--map", "--from", "--until", "--limit", "--scan-topic",
                   "--base-frame", "--calibration", "--calibration-scans", "--threads", "--seed", "--force",
                   "--quiet", "--real"):  # fmt: skip
        assert needle in text, needle
    main_help = io.StringIO()
    with contextlib.redirect_stdout(main_help), pytest.raises(SystemExit):
        main(["--help"])
    assert "label" in main_help.getvalue()


# ------------------------------------------------------------------ refusals: one line, exit 2, no output


def _elsewhere(d: Path) -> Path:
    """A plain 9 x 9 m hall: no scan of the apartment fits it."""
    g = np.full((200, 200), OCCUPIED, np.int8)
    g[10:190, 10:190] = FREE
    m = OccupancyMap(grid=g, resolution_m=0.05, origin=Pose2D())
    return save_map(m, d / "hall.yaml")[0]


def test_a_recording_with_no_confident_fix_is_refused(
    world: dict[str, object], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    hall = _elsewhere(tmp_path)
    before = sorted(p.name for p in tmp_path.iterdir())
    capsys.readouterr()
    rc = main(["label", str(world["bag"]), "--map", str(hall), "-o", str(tmp_path / "out"), *FAST])
    one_line_error(
        capsys, rc, f"no confident fix in {N_SCANS} scans: the recording cannot be labelled in this map"
    )
    assert sorted(p.name for p in tmp_path.iterdir()) == before


BAD = {
    "existing output": (lambda d, w, lab: [str(w["bag"]), "-o", str(lab)], "already exists"),
    # refused before anything is read: the bag does not even exist
    "existing output first": (lambda d, w, lab: [str(d / "none.mcap"), "-o", str(lab)], "already exists"),
    "missing bag": (lambda d, w, lab: [str(d / "none.mcap")], "none.mcap"),
    "output over the bag": (
        lambda d, w, lab: [str(w["bag"]), "-o", str(w["bag"]), "--force"],
        "would replace",
    ),
    "empty window": (lambda d, w, lab: [str(w["bag"]), "--from", "0.5", "--until", "0.2"], "must come after"),
    "bad bound": (lambda d, w, lab: [str(w["bag"]), "--until", "soon"], "--until"),
    "calibration too small": (lambda d, w, lab: [str(w["bag"]), "--calibration-scans", "5"], "at least 20"),
    "no such calibration": (lambda d, w, lab: [str(w["bag"]), "--calibration", str(d / "c.json")], "c.json"),
}


@pytest.mark.parametrize("case", list(BAD))
def test_bad_input_is_one_line_exit_2_and_writes_nothing(
    case: str,
    world: dict[str, object],
    labelled: tuple[Path, str],
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    monkeypatch.chdir(tmp_path)
    make, needle = BAD[case]
    args = make(tmp_path, world, labelled[0])  # type: ignore[operator]
    before = sorted(p.name for p in tmp_path.iterdir())
    existing = sorted(p.name for p in labelled[0].iterdir())
    meta = (labelled[0] / "meta.json").read_text()
    capsys.readouterr()
    try:  # the case's own options come last and win
        rc = main(["label", "--map", str(world["map_yaml"]), "-o", "out", *FAST, *args])
    except SystemExit as exit_:  # argparse's own refusals
        rc = int(exit_.code or 0)
    one_line_error(capsys, rc, needle)
    assert sorted(p.name for p in tmp_path.iterdir()) == before
    assert sorted(p.name for p in labelled[0].iterdir()) == existing
    assert (labelled[0] / "meta.json").read_text() == meta
    assert json.loads(meta)["real"]["counts"]["kept"] > 0
