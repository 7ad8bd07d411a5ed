"""Many recordings at once: ``mapkit localize A B ... -o OUT``, here or on a local Dask cluster."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from tests.test_track import _recording

FAST = ["--calibration-scans", "40", "--quiet"]


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, Path]:
    """A folder with two recordings of the twin-room drive, the map, and one-recording outputs."""
    from mapkit.cli import main

    tmp = tmp_path_factory.mktemp("fleet")
    bag_a, map_yaml, _ = _recording(tmp, tf_parent=None)
    bag_b, _, _ = _recording(tmp, tf_parent="odom")
    folder = tmp / "runs"
    folder.mkdir()
    for b in (bag_a, bag_b):
        shutil.move(str(b), folder / b.name)
    single = tmp / "single"
    for b in sorted(folder.iterdir()):  # what mapkit localize writes for each alone, one thread
        assert (
            main(
                [
                    "localize",
                    str(b),
                    "--map",
                    str(map_yaml),
                    "--threads",
                    "1",
                    "-o",
                    str(single / b.stem),
                    *FAST,
                ]
            )
            == 0
        )
    return folder, map_yaml, single


def test_a_folder_of_recordings_gives_each_its_own_outputs_and_one_summary(
    runs: tuple[Path, Path, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from mapkit.cli import main

    folder, map_yaml, single = runs
    out = tmp_path / "all"
    assert main(["localize", str(folder), "--map", str(map_yaml), "-o", str(out), *FAST]) == 0
    assert "2 recordings, one after another on this machine" in capsys.readouterr().out
    names = sorted(p.name for p in folder.iterdir())
    assert sorted(p.name for p in out.iterdir()) == sorted(
        [n.removesuffix(".mcap") for n in names] + ["summary.json"]
    )
    for n in names:
        stem = n.removesuffix(".mcap")
        assert (out / stem / "poses.csv").read_bytes() == (single / stem / "poses.csv").read_bytes()
        assert (out / stem / "initialpose.mcap").exists()
    s = json.loads((out / "summary.json").read_text())
    assert s["recordings"] == 2 and s["cluster"] == "this machine"
    per = s["per_recording"]
    assert s["totals"]["scans"] == sum(v["counts"]["scans"] for v in per.values()) > 0


def test_a_local_dask_cluster_gives_the_same_poses(
    runs: tuple[Path, Path, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    pytest.importorskip("distributed")
    from mapkit.cli import main

    folder, map_yaml, single = runs
    out = tmp_path / "cluster"
    bags = [str(p) for p in sorted(folder.iterdir())]
    assert (
        main(["localize", *bags, "--map", str(map_yaml), "--cluster", "local:2", "-o", str(out), *FAST]) == 0
    )
    assert "on the Dask cluster local:2 (2 workers)" in capsys.readouterr().out
    for b in sorted(folder.iterdir()):
        assert (out / b.stem / "poses.csv").read_bytes() == (single / b.stem / "poses.csv").read_bytes()
    assert json.loads((out / "summary.json").read_text())["cluster"] == "local:2"


def test_fleet_refusals_are_one_line_and_write_nothing(
    runs: tuple[Path, Path, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    pytest.importorskip("distributed")
    from mapkit.cli import main

    folder, map_yaml, _ = runs
    out = tmp_path / "never"
    base = ["localize", str(folder), "--map", str(map_yaml), *FAST]
    cases = [
        ([*base, "--cluster", "tcp://127.0.0.1:9", "-o", str(out)], "no Dask scheduler answers there"),
        ([*base, "--cluster", "local:0", "-o", str(out)], "local:N wants a whole number"),
        (base, "need -o OUT"),
        (
            ["localize", str(tmp_path), "--map", str(map_yaml), "-o", str(out), *FAST],
            "a folder with no recordings",
        ),
        (
            ["localize", str(folder), str(folder), "--map", str(map_yaml), "-o", str(out), *FAST],
            "two recordings named",
        ),
    ]
    for args, words in cases:
        assert main(args) == 2, args
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and words in err, (args, err)
        assert not out.exists()


def test_evaluate_over_a_folder_here_and_on_a_local_cluster(
    runs: tuple[Path, Path, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    pytest.importorskip("distributed")
    from mapkit.evaluate.cli import main as evaluate_main

    folder, map_yaml, _ = runs
    opts = ["--map", str(map_yaml), "--calibration-scans", "40", "--quiet"]
    single = tmp_path / "single"
    for b in sorted(folder.iterdir()):
        assert evaluate_main([str(b), *opts, "--threads", "1", "-o", str(single / b.stem)]) == 0
    for extra, name in (([], "here"), (["--cluster", "local:2"], "cluster")):
        out = tmp_path / name
        assert evaluate_main([str(folder), *opts, *extra, "-o", str(out)]) == 0
        text = capsys.readouterr().out
        assert "2 reports and summary.json" in text and "within 0.25 m and 5°" in text, text
        for b in sorted(folder.iterdir()):
            assert (out / b.stem / "errors.csv").read_bytes() == (single / b.stem / "errors.csv").read_bytes()
            assert (out / b.stem / "index.html").exists()
        s = json.loads((out / "summary.json").read_text())
        n = sum(v["scans"]["evaluated"] for v in s["per_recording"].values())
        assert s["pooled"]["scans_evaluated"] == n > 0 and s["recordings"] == 2
        for key in ("within_0.25_m", "within_0.25_m_and_5_deg"):  # as evaluate counts each recording
            hits = sum(v["success_rate"][key] * v["scans"]["evaluated"] for v in s["per_recording"].values())
            assert s["pooled"][key] == pytest.approx(hits / n), key
    assert (
        evaluate_main([str(folder), *opts, "--method", "correlative,retrieval", "-o", str(tmp_path / "x")])
        == 2
    )
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "one --method" in err and not (tmp_path / "x").exists()
