"""The command line: short forms through mapkit.yaml, one-line errors with exit 2, nothing half-written."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from mapkit.cli import main
from mapkit.evaluate.cli import main as evaluate_main
from mapkit.occupancy.degrade import slam_like
from mapkit.occupancy.generate import generate_apartment
from mapkit.occupancy.occmap import load_map, save_map
from mapkit.workspace import load_workspace
from tests.conftest import box_map


@pytest.fixture()
def messy_map(tmp_path: Path) -> Path:
    m = slam_like(generate_apartment(4, size_m=(8.0, 6.0), seed=2), tilt_deg=5.0, seed=3)
    return save_map(m, tmp_path / "messy.yaml")[0]


def one_line_error(capsys: pytest.CaptureFixture[str], rc: int, *needles: str) -> str:
    err = capsys.readouterr().err
    assert rc == 2
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1, err
    assert "Traceback" not in err
    for n in needles:
        assert n in lines[0], lines[0]
    return lines[0]


def test_clean_short_form_writes_beside_input_and_records(
    messy_map: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.chdir(messy_map.parent)
    before = messy_map.read_bytes()
    assert main(["clean", "messy.yaml"]) == 0
    out = capsys.readouterr().out
    assert "messy_clean.yaml" in out and "input" in out
    d = messy_map.parent
    for name in ("messy_clean.yaml", "messy_clean.pgm", "messy_clean.json", "messy_clean_before_after.png"):
        assert (d / name).exists(), name
    assert messy_map.read_bytes() == before  # input untouched
    doc = yaml.safe_load((d / "messy_clean.yaml").read_text())
    assert doc["origin"][2] == 0.0
    assert doc["mapkit"]["T_clean_source"][2] == pytest.approx(np.radians(-5.0), abs=np.radians(0.3))
    report = json.loads((d / "messy_clean.json").read_text())
    assert {"deskew_deg", "T_clean_source", "steps", "doors"} <= set(report)
    assert report["deskew_deg"] == pytest.approx(5.0, abs=0.3)
    ws = load_workspace(d)
    assert ws.map == messy_map.resolve() and ws.clean_map == (d / "messy_clean.yaml").resolve()
    # `mapkit info` with no argument uses the recorded cleaned map
    assert main(["info"]) == 0
    assert "messy_clean.yaml" in capsys.readouterr().out


def test_clean_refuses_existing_output_and_input(
    messy_map: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.chdir(messy_map.parent)
    assert main(["clean", "messy.yaml", "-o", "c.yaml"]) == 0
    capsys.readouterr()
    stamp = (messy_map.parent / "c.yaml").stat().st_mtime_ns
    one_line_error(capsys, main(["clean", "messy.yaml", "-o", "c.yaml"]), "already exists", "--force")
    assert (messy_map.parent / "c.yaml").stat().st_mtime_ns == stamp
    assert main(["clean", "messy.yaml", "-o", "c.yaml", "--force"]) == 0
    capsys.readouterr()
    one_line_error(capsys, main(["clean", "messy.yaml", "-o", "messy.yaml", "--force"]), "input")


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["clean", "missing.yaml"], "no such file"),
        (["clean", "messy.yaml", "--close", "1,2,3"], "x1,y1,x2,y2"),
        (["clean", "messy.yaml", "--door-width", "-1"], "argument --door-width: must be a number >= 0"),
        (["clean", "messy.yaml", "-o", "messy.yaml/out.yaml"], "messy.yaml is a file"),
        (["clean", "messy.yaml", "-o", "out.png"], ".yaml suffix"),
        (["clean", "messy.yaml", "--doors-file", "missing_doors.yaml"], "cannot read door segments"),
        (["clean", "messy.yaml", "--bogus"], "unrecognized arguments"),
        (["info", "missing.yaml"], "no such file"),
        (["generate", "--rooms", "0", "-o", "g.yaml"], "room"),
        (["generate", "--size", "12by16", "-o", "g.yaml"], "WIDTHxHEIGHT"),
    ],
)
def test_bad_input_is_one_line_exit_2_and_writes_nothing(
    messy_map: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
    args: list[str],
    needle: str,
) -> None:
    monkeypatch.chdir(messy_map.parent)
    before = sorted(p.name for p in messy_map.parent.iterdir())
    try:
        rc = main(args)
    except SystemExit as exit_:  # argparse usage errors
        rc = int(exit_.code or 0)
    one_line_error(capsys, rc, needle)
    assert sorted(p.name for p in messy_map.parent.iterdir()) == before


# Every numeric option of every command goes through one of mapkit.cli.common's argparse
# types: a bad value is one line and exit 2 before any work, never a traceback.
BAD_NUMBERS = [
    *(
        ["synth", *a]
        for a in (
            ["--n", "0"],
            ["--n", "1.5"],
            ["--seed", "-1"],
            ["--threads", "0"],
            ["--beams", "0"],
            ["--fov-deg", "400"],
            ["--range-min", "-1"],
            ["--range-max", "0"],
            ["--clearance", "-0.1"],
            ["--grid-step", "0"],
            ["--val-fraction", "1"],
            ["--split-block", "0"],
            ["--noise-sigma", "-1"],
            ["--noise-rel", "nan"],
            ["--dropout", "1.5"],
            ["--spurious", "-0.1"],
            ["--quantization", "-1"],
            ["--obstacles", "2"],
        )
    ),
    *(
        ["simulate", *a]
        for a in (
            ["--threads", "0"],
            ["--seed", "-2"],
            ["--duration", "0"],
            ["--scans", "0"],
            ["--rate", "inf"],
            ["--speed", "-1"],
            ["--clearance", "0"],
            ["--people", "-1"],
            ["--boxes", "x"],
            ["--dropout", "2"],
            ["--beams", "-3"],
            ["--range-max", "nan"],
        )
    ),
    *(
        ["train", *a]
        for a in (
            ["--epochs", "0"],
            ["--time-budget-min", "0"],
            ["--seed", "-1"],
            ["--threads", "0"],
            ["--batch-size", "0"],
            ["--lr", "-1"],
            ["--aug-noise-sigma", "-1"],
            ["--aug-dropout", "2"],
            ["--aug-spurious", "-1"],
            ["--aug-obstacles", "1.1"],
            ["--blocks-per-stage", "0"],
            ["--filters", "8,0"],
        )
    ),
    *(
        ["generate", *a]
        for a in (
            ["--rooms", "0"],
            ["--seed", "-1"],
            ["--resolution", "0"],
            ["--wall-thickness", "-1"],
            ["--door-width", "nan"],
            ["--size", "0x5"],
        )
    ),
    *(
        ["clean", "messy.yaml", *a]
        for a in (
            ["--speck-area", "-1"],
            ["--hole-area", "x"],
            ["--leak-width", "-1"],
            ["--min-region-area", "-1"],
            ["--thicken", "-1"],
            ["--crop-margin", "-1"],
            ["--deskew-deg", "inf"],
        )
    ),
]


@pytest.mark.parametrize("args", BAD_NUMBERS, ids=lambda a: " ".join(a))
def test_bad_numbers_are_one_line_exit_2_in_every_command(
    messy_map: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str], args: list[str]
) -> None:
    monkeypatch.chdir(messy_map.parent)
    before = sorted(p.name for p in messy_map.parent.iterdir())
    try:
        rc = main([*args, "-o", "out.yaml"] if args[0] in ("generate", "clean") else args)
    except SystemExit as exit_:  # argparse refuses the value
        rc = int(exit_.code or 0)
    option = next(a for a in args if a.startswith("--"))
    one_line_error(capsys, rc, f"argument {option}:", repr(args[args.index(option) + 1]))
    assert sorted(p.name for p in messy_map.parent.iterdir()) == before


def test_outputs_get_their_missing_parent_directories(
    messy_map: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    """``-o a/b`` works on a fresh tree, as the README's ``mapkit synth ... -o data/run`` does."""
    monkeypatch.chdir(messy_map.parent)
    assert main(["synth", "--n", "20", "--threads", "1", "--quiet", "-o", "data/run"]) == 0
    assert (messy_map.parent / "data" / "run" / "meta.json").is_file()
    assert main(["generate", "--rooms", "2", "--size", "8x6", "-o", "maps/new/g.yaml"]) == 0
    assert (messy_map.parent / "maps" / "new" / "g.pgm").is_file()
    assert main(["clean", "messy.yaml", "-o", "cleaned/a/c.yaml"]) == 0
    names = sorted(p.name for p in (messy_map.parent / "cleaned" / "a").iterdir())
    assert names == ["c.json", "c.pgm", "c.yaml", "c_before_after.png"]
    capsys.readouterr()


def test_map_without_free_space_writes_nothing(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    room = box_map()
    y = save_map(room.with_grid(np.full(room.grid.shape, 100, np.int8)), tmp_path / "solid.yaml")[0]
    monkeypatch.chdir(tmp_path)
    one_line_error(capsys, main(["clean", str(y)]), "no free space")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["solid.pgm", "solid.yaml"]


def test_generate_and_info(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.chdir(tmp_path)
    assert main(["generate", "--rooms", "3", "--seed", "1", "--size", "12x10", "-o", "g.yaml"]) == 0
    assert load_map(tmp_path / "g.yaml").grid.shape == (200, 240)
    capsys.readouterr()
    assert main(["info", "g.yaml"]) == 0
    out = capsys.readouterr().out
    assert "240 x 200 px" in out and "free regions" in out


def test_help_has_examples(capsys: pytest.CaptureFixture[str]) -> None:
    for cmd in (["--help"], ["clean", "--help"], ["info", "--help"], ["generate", "--help"]):
        with pytest.raises(SystemExit) as info:
            main(cmd)
        assert info.value.code == 0
        assert "examples:" in capsys.readouterr().out


def test_no_command_prints_help_and_exits_2(capsys: pytest.CaptureFixture[str]) -> None:
    assert main([]) == 2
    assert "commands" in capsys.readouterr().err


def test_evaluate_without_a_model_is_one_line(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.chdir(tmp_path)  # no mapkit.yaml here: no model to fall back on
    one_line_error(capsys, evaluate_main(["run.mcap"]), "model")


def test_console_script_runs() -> None:
    exe = Path(sys.executable).parent / "mapkit"
    out = subprocess.run([str(exe), "--version"], capture_output=True, text=True, check=True)
    assert out.stdout.startswith("mapkit ")
    bad = subprocess.run([str(exe), "clean", "/nonexistent/map.yaml"], capture_output=True, text=True)
    assert bad.returncode == 2 and bad.stderr.count("\n") == 1 and "Traceback" not in bad.stderr


@pytest.mark.parametrize(
    "args",
    [
        ["--max-dt", "-1"],
        ["--max-dt", "nan"],
        ["--batch-size", "0"],
        ["--threads", "0"],
        ["--calibration-scans", "0"],
    ],
    ids=lambda a: " ".join(a),
)
def test_evaluate_checks_its_numbers_like_every_command(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], args: list[str]
) -> None:
    from mapkit.evaluate.cli import main as evaluate_main

    try:
        rc = evaluate_main(["run.mcap", *args, "-o", str(tmp_path / "rep")])
    except SystemExit as exit_:
        rc = int(exit_.code or 0)
    one_line_error(capsys, rc, f"argument {args[0]}:", repr(args[1]))
    assert not (tmp_path / "rep").exists()
