"""``--from`` / ``--until`` / ``--limit`` on ``mapkit localize`` and ``evaluate``: the same scans
picked by both, disjoint halves, the limit counted from ``--from``, bad values refused in one line.

One small apartment and a 20-scan simulated drive; one calibration (20 synthetic scans) made
once and loaded by every run, and the report's pictures not drawn (they are not what is tested
here, and matplotlib takes most of an evaluation of 10 scans), so each run is a second or two.
"""

from __future__ import annotations

import contextlib
import csv
import io
import json
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from mapkit.cli import main
from mapkit.errors import UsageError
from mapkit.evaluate.cli import main as evaluate_main
from mapkit.localize.calibrate import CalibrationOptions
from mapkit.localize.run import LocalizeOptions, localize_recording
from mapkit.localize.setup import prepare_localizer
from mapkit.occupancy.generate import generate_apartment
from mapkit.occupancy.occmap import load_map, save_map
from mapkit.recordings.laserscans import read_scans
from mapkit.recordings.simulate import SimulateOptions, simulate
from mapkit.recordings.window import ScanWindow, parse_window_bound
from mapkit.scans.scanner import scanner_preset

N_SCANS = 20
_PICTURES = (
    "error_cdf_png", "error_heatmap_png", "error_over_time_png", "map_trajectory_png",
    "precision_coverage_png", "worst_estimates_png", "worst_hypotheses_png",
)  # fmt: skip


@pytest.fixture(scope="module", autouse=True)
def no_pictures() -> Iterator[None]:
    """``evaluate`` writes every file of its report, with placeholder bytes for the pictures."""
    import mapkit.evaluate.report as report

    with pytest.MonkeyPatch.context() as mp:
        for name in _PICTURES:
            assert callable(getattr(report, name))
            mp.setattr(report, name, lambda *_a, **_k: b"\x89PNG placeholder")
        yield


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory) -> dict[str, object]:
    d = tmp_path_factory.mktemp("window")
    map_yaml = save_map(generate_apartment(2, size_m=(8.0, 6.0), seed=0), d / "apt.yaml")[0]
    bag = d / "run.mcap"
    simulate(
        load_map(map_yaml), scanner_preset("lds-01"), bag, SimulateOptions(n_scans=N_SCANS, seed=1), threads=1
    )
    scans = read_scans(bag)
    _, cal = prepare_localizer(
        load_map(map_yaml), scans.scanner, calibration_options=CalibrationOptions(n_scans=20), workers=1
    )
    return {
        "dir": d,
        "map": map_yaml,
        "bag": bag,
        "stamps": scans.stamp_ns,
        "calibration": cal.save(d / "calibration.json"),
    }


def _args(world: dict[str, object], out: Path, *opts: str) -> list[str]:
    """The bag, the map, the shared calibration, one thread, ``-o out``, then ``opts``."""
    calibration = ["--calibration", str(world["calibration"]), "--threads", "1", "--quiet"]
    return [str(world["bag"]), "--map", str(world["map"]), *calibration, "-o", str(out), *opts]


def _localize(world: dict[str, object], name: str, *opts: str) -> tuple[Path, str]:
    out = Path(str(world["dir"])) / "loc" / name
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        rc = main(["localize", *_args(world, out, *opts)])
    assert rc == 0
    return out, buf.getvalue()


def _evaluate(world: dict[str, object], name: str, *opts: str) -> tuple[Path, str]:
    out = Path(str(world["dir"])) / "eval" / name
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        rc = evaluate_main(_args(world, out, *opts))
    assert rc == 0
    return out, buf.getvalue()


def _rows(path: Path) -> list[dict[str, str]]:
    with path.open(newline="") as f:
        return list(csv.DictReader(f))


def _stamps(path: Path) -> list[int]:
    return [int(r["stamp_ns"]) for r in _rows(path)]


def _expected(
    world: dict[str, object], start: str | None, stop: str | None, limit: int | None = None
) -> list[int]:
    """The stamps the window should keep, worked out here from the bag's stamps."""
    t = np.asarray(world["stamps"], dtype=np.int64)
    t0, t1 = int(t.min()), int(t.max())

    def at(text: str) -> float:
        b = parse_window_bound(text)
        return t0 + (b.value * (t1 - t0) if b.unit == "fraction" else b.value * 1e9)

    keep = [int(s) for s in t if (start is None or s >= at(start)) and (stop is None or s < at(stop))]
    return keep[:limit] if limit is not None else keep


@pytest.fixture(scope="module")
def halves(world: dict[str, object]) -> dict[str, tuple[Path, str]]:
    return {
        "localize until": _localize(world, "until", "--until", "0.5"),
        "localize from": _localize(world, "from", "--from", "0.5"),
        "evaluate until": _evaluate(world, "until", "--until", "0.5"),
        "evaluate from": _evaluate(world, "from", "--from", "0.5"),
    }


def test_the_simulated_drive_is_evenly_stamped(world: dict[str, object]) -> None:
    t = np.asarray(world["stamps"])
    assert t.size == N_SCANS and np.all(np.diff(t) > 0)


def test_localize_until_and_from_half_way_split_the_scans(
    world: dict[str, object], halves: dict[str, tuple[Path, str]]
) -> None:
    (a, said_a), (b, said_b) = halves["localize until"], halves["localize from"]
    first, second = _stamps(a / "poses.csv"), _stamps(b / "poses.csv")
    every = np.asarray(world["stamps"]).tolist()
    assert first and second and not set(first) & set(second)
    assert first + second == every  # in the recording's order: the first half, then the second
    assert first == _expected(world, None, "0.5") and second == _expected(world, "0.5", None)
    for out, said, rows, opt in ((a, said_a, first, "--until 0.5"), (b, said_b, second, "--from 0.5")):
        s = json.loads((out / "summary.json").read_text())
        w = s["window"]
        assert (w["first_stamp_ns"], w["last_stamp_ns"], w["scans"]) == (rows[0], rows[-1], len(rows))
        assert w["scans_in_topic"] == N_SCANS and w["limit"] is None
        assert s["counts"]["scans"] == len(rows) and s["counts"]["scans_in_topic"] == N_SCANS
        assert s["options"]["window"] == {k: w[k] for k in ("from", "until", "limit")}
        assert f"{len(rows)} of {N_SCANS} scans ({opt}: " in said, said
        tum = [line for line in (out / "poses.tum").read_text().splitlines() if not line.startswith("#")]
        assert len(tum) <= len(rows)
    assert json.loads((a / "summary.json").read_text())["window"]["until"] == "0.5"
    assert json.loads((b / "summary.json").read_text())["window"]["from"] == "0.5"


def test_evaluate_scores_exactly_the_scans_localize_localizes(
    world: dict[str, object], halves: dict[str, tuple[Path, str]]
) -> None:
    every = np.asarray(world["stamps"]).tolist()
    for half in ("until", "from"):
        loc_dir, _ = halves[f"localize {half}"]
        ev_dir, said = halves[f"evaluate {half}"]
        rows = _rows(ev_dir / "errors.csv")
        ev = [int(r["stamp_ns"]) for r in rows]
        assert ev == _stamps(loc_dir / "poses.csv")
        # the same scans, so the same answers (the same map, calibration and pipeline)
        loc = {int(r["stamp_ns"]): r for r in _rows(loc_dir / "poses.csv")}
        for r in rows:
            if r["est_x_m"]:
                assert float(r["est_x_m"]) == pytest.approx(float(loc[int(r["stamp_ns"])]["x_m"]), abs=1e-5)
        s = json.loads((ev_dir / "summary.json").read_text())
        assert s["scans"]["read"] == len(ev)
        w = s["options"]["window"]
        assert w[half] == "0.5" and w["scans"] == len(ev) and w["scans_in_topic"] == N_SCANS
        assert (w["first_stamp_ns"], w["last_stamp_ns"]) == (ev[0], ev[-1])
        assert f"scans   /scan: {len(ev)} of {N_SCANS} scans (--{half} 0.5: " in said, said
    first = _stamps(halves["evaluate until"][0] / "errors.csv")
    second = _stamps(halves["evaluate from"][0] / "errors.csv")
    assert not set(first) & set(second) and first + second == every


def test_limit_counts_from_from(world: dict[str, object]) -> None:
    want = _expected(world, "0.5", None, 3)
    assert len(want) == 3 and want[0] == _expected(world, "0.5", None)[0]
    loc, said = _localize(world, "from_limit", "--from", "0.5", "--limit", "3")
    assert _stamps(loc / "poses.csv") == want
    assert f"3 of {N_SCANS} scans (--from 0.5 --limit 3: " in said
    assert json.loads((loc / "summary.json").read_text())["window"]["limit"] == 3
    ev, _ = _evaluate(world, "from_limit", "--from", "0.5", "--limit", "3")
    assert _stamps(ev / "errors.csv") == want
    # --limit alone: the first scans, as before
    loc5, said5 = _localize(world, "limit", "--limit", "5")
    assert _stamps(loc5 / "poses.csv") == np.asarray(world["stamps"])[:5].tolist()
    assert f"5 of {N_SCANS} scans (--limit 5: " in said5
    # seconds from the first scan
    loc_s, _ = _localize(world, "seconds", "--from", "0.5s", "--until", "1.2s")
    assert _stamps(loc_s / "poses.csv") == _expected(world, "0.5s", "1.2s")


def test_library_limit_is_the_windows_limit(world: dict[str, object], tmp_path: Path) -> None:
    opts = LocalizeOptions(limit=4)
    assert opts.window == ScanWindow(limit=4) and opts.limit == 4
    opts = LocalizeOptions(window=ScanWindow.parse("0.5", None, 2))
    assert opts.limit == 2 and opts.as_dict()["window"] == {"from": "0.5", "until": None, "limit": 2}
    with pytest.raises(UsageError, match="two limits"):
        LocalizeOptions(limit=4, window=ScanWindow(limit=3))
    with pytest.raises(UsageError, match="limit must be a whole number of scans >= 1"):
        LocalizeOptions(limit=0)
    res = localize_recording(
        Path(str(world["bag"])),
        Path(str(world["map"])),
        tmp_path / "lib",
        options=LocalizeOptions(calibration=Path(str(world["calibration"])), threads=1, limit=2,
                                window=ScanWindow.parse("0.5")),
    )  # fmt: skip
    assert res.stamp_ns.tolist() == _expected(world, "0.5", None, 2)
    assert res.summary["window"]["scans"] == 2


BAD = [
    (["--from", "abc"], "argument --from: expected a fraction of the recording such as 0.5 or seconds"),
    (["--until", "1.5"], "argument --until: a window bound without 's' is a fraction of the recording"),
    (["--from", "0.5", "--until", "0.2"], "--until 0.2 must come after --from 0.5"),
    (["--limit", "0"], "argument --limit: must be a whole number >= 1"),
    (["--from", "0.96", "--until", "0.99"], f"no scan of the recording's {N_SCANS} lies in the window"),
    (["--from", "60s"], "lies in the window --from 60s"),
]


@pytest.mark.parametrize("command", ["localize", "evaluate"])
@pytest.mark.parametrize("argv, needle", BAD, ids=[" ".join(a) for a, _ in BAD])
def test_bad_windows_are_one_line_exit_2_and_write_nothing(
    command: str,
    argv: list[str],
    needle: str,
    world: dict[str, object],
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    out = tmp_path / "out"
    common = _args(world, out, *argv)
    capsys.readouterr()
    try:
        rc = main(["localize", *common]) if command == "localize" else evaluate_main(common)
    except SystemExit as e:  # argparse's own errors (a bad value of an option)
        rc = int(e.code or 0)
    err = capsys.readouterr().err
    assert rc == 2, err
    lines = err.splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    assert lines[0].startswith("mapkit" if command == "localize" else "evaluate") and ": error: " in lines[0]
    assert needle in lines[0], lines[0]
    assert list(tmp_path.iterdir()) == []  # no output, no partial directory


def test_help_shows_the_options_and_examples(capsys: pytest.CaptureFixture[str]) -> None:
    for run in (lambda: main(["localize", "--help"]), lambda: evaluate_main(["--help"])):
        with pytest.raises(SystemExit) as e:
            run()
        assert e.value.code == 0
        text = capsys.readouterr().out
        for needle in (
            "--from F",
            "--until F",
            "--limit N",
            "--from 0.5 -o",
            "--until 120s",
            "--from 0.5 --limit",
        ):
            assert needle in text, needle
