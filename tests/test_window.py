"""``--from F`` / ``--until F`` / ``--limit N`` (mapkit.recordings.window): parsing, the half-open
split, the limit, refusals, and the argparse options (one line, exit 2)."""

from __future__ import annotations

import argparse

import numpy as np
import pytest

from mapkit.cli.common import Parser
from mapkit.errors import UsageError
from mapkit.recordings.window import (
    ScanWindow,
    WindowBound,
    add_window_options,
    parse_window_bound,
    window_from_args,
)

# 10 Hz for 10 s; a first stamp that is no multiple of float64's 256 ns step at this magnitude
T0 = 1_700_000_000_123_456_789
STAMPS = T0 + np.arange(101, dtype=np.int64) * 100_000_000


def _window(start: str | None = None, stop: str | None = None, limit: int | None = None) -> ScanWindow:
    return ScanWindow.parse(start, stop, limit)


# ------------------------------------------------------------------ parsing


@pytest.mark.parametrize(
    "text, value, unit, shown",
    [
        ("0.5", 0.5, "fraction", "0.5"),
        ("1", 1.0, "fraction", "1"),
        ("0", 0.0, "fraction", "0"),
        (" 0.25 ", 0.25, "fraction", "0.25"),
        ("120s", 120.0, "s", "120s"),
        ("0.5s", 0.5, "s", "0.5s"),
        ("120 s", 120.0, "s", "120s"),
        ("1e3s", 1000.0, "s", "1000s"),
        ("0.123456789", 0.123456789, "fraction", "0.123456789"),  # every digit recorded
    ],
)
def test_bounds_parse(text: str, value: float, unit: str, shown: str) -> None:
    b = parse_window_bound(text)
    assert (b.value, b.unit) == (value, unit)
    assert b.text() == shown
    assert parse_window_bound(b.text()) == b  # what a summary records reads back the same


@pytest.mark.parametrize(
    "text, needle",
    [
        ("abc", "expected a fraction of the recording such as 0.5 or seconds such as 120s, got 'abc'"),
        ("", "got ''"),
        ("1.5", "fraction of the recording in [0, 1], got 1.5 (write 1.5s for seconds)"),
        ("-0.5", "finite number >= 0"),
        ("-5s", "got '-5s'"),
        ("nan", "finite number >= 0"),
        ("inf", "finite number >= 0"),
        ("12m", "got '12m'"),
    ],
)
def test_bad_bounds_are_one_line(text: str, needle: str) -> None:
    with pytest.raises(UsageError) as e:
        parse_window_bound(text)
    assert needle in str(e.value) and "\n" not in str(e.value)


def test_bound_and_window_refuse_bad_values() -> None:
    with pytest.raises(UsageError, match="fraction or seconds"):
        WindowBound(0.5, "minutes")
    for limit in (0, -3, True, 2.0):
        with pytest.raises(UsageError, match="limit must be a whole number"):
            ScanWindow(limit=limit)  # type: ignore[arg-type]
    # windows that can hold no scan, whatever the recording: refused before reading it
    for start, stop, needle in [
        ("0.5", "0.5", "--until 0.5 must come after --from 0.5"),
        ("0.6", "0.4", "--until 0.4 must come after --from 0.6"),
        ("60s", "30s", "--until 30s must come after --from 60s"),
        (None, "0", "--until 0 is the first scan"),
        (None, "0s", "--until 0s is the first scan"),
        ("1", None, "--from 1 is the end of the recording"),
    ]:
        with pytest.raises(UsageError, match="the window holds no scan") as e:
            _window(start, stop)
        assert needle in str(e.value)


# ------------------------------------------------------------------ selecting


def test_everything_by_default() -> None:
    w = ScanWindow()
    assert w.is_everything and w.describe() == "the whole recording"
    assert w.select(STAMPS).tolist() == list(range(101))
    assert w.as_dict() == {"from": None, "until": None, "limit": None}
    assert not _window("0").is_everything and not _window(limit=1).is_everything


SPLITS = ["0.5", "0.25", "0.3", "0.999", "0", "1", "0.37s", "5s", "5.05s", "9.99s", "10s", "11s"]


@pytest.mark.parametrize("f", SPLITS)
def test_until_and_from_split_every_scan_exactly_once(f: str) -> None:
    try:
        before = set(_window(stop=f).select(STAMPS).tolist())
    except UsageError:  # --until 0: empty, refused
        before = set()
    try:
        after = set(_window(start=f).select(STAMPS).tolist())
    except UsageError:  # --from 1 or past the last scan: empty, refused
        after = set()
    assert not before & after
    assert before | after == set(range(STAMPS.size))


def test_split_at_half_way_and_at_the_ends() -> None:
    assert _window(stop="0.5").select(STAMPS).tolist() == list(range(50))  # 0.0 .. 4.9 s
    assert _window(start="0.5").select(STAMPS).tolist() == list(range(50, 101))  # 5.0 .. 10.0 s
    assert _window(stop="1").select(STAMPS).tolist() == list(range(101))  # --until 1 keeps the last scan
    assert _window(start="0").select(STAMPS).tolist() == list(range(101))


def test_seconds_are_exact_to_the_nanosecond() -> None:
    # a scan exactly at the bound is in the --from part, whatever float64 does to 1.7e18
    assert _window(start="0.3s").select(STAMPS)[0] == 3
    assert _window(stop="0.3s").select(STAMPS).tolist() == [0, 1, 2]
    assert _window(start="5.7s").select(STAMPS)[0] == 57
    t = STAMPS.copy()
    t[1] = T0 + 1  # one nanosecond after the first scan
    assert _window(start="0.000000001s").select(t)[0] == 1


def test_fraction_is_of_the_recordings_duration_from_the_first_scan() -> None:
    late = STAMPS + 10**12  # another start: the same scans
    assert _window(start="0.5").select(late).tolist() == list(range(50, 101))
    shuffled = STAMPS[::-1].copy()  # the window is on stamps, indices stay in the recording's order
    assert _window(start="0.5").select(shuffled).tolist() == list(range(51))
    assert ScanWindow().select(np.zeros(0, np.int64)).tolist() == []  # no scans: the caller says so


def test_limit_counts_from_from() -> None:
    assert _window(start="0.5", limit=3).select(STAMPS).tolist() == [50, 51, 52]
    assert _window(limit=3).select(STAMPS).tolist() == [0, 1, 2]
    assert _window(start="9.95s", limit=3).select(STAMPS).tolist() == [100]  # fewer in the window
    assert _window(start="2s", stop="3s", limit=500).select(STAMPS).tolist() == list(range(20, 30))


def test_an_empty_window_is_refused_in_one_line() -> None:
    for start, stop in [("0.951", "0.959"), ("10.01s", None), ("30s", "0.5"), ("2.01s", "2.09s")]:
        with pytest.raises(UsageError) as e:
            _window(start, stop).select(STAMPS)
        msg = str(e.value)
        assert "\n" not in msg and "no scan of the recording's 101 lies in the window --from" in msg, msg


def test_describe_record_and_used() -> None:
    w = _window("0.5", "120s", 7)
    assert w.describe() == "--from 0.5 --until 120s --limit 7"
    assert w.as_dict() == {"from": "0.5", "until": "120s", "limit": 7}
    idx = w.select(STAMPS)
    assert w.record(STAMPS, idx) == {
        "from": "0.5",
        "until": "120s",
        "limit": 7,
        "first_stamp_ns": int(STAMPS[50]),
        "last_stamp_ns": int(STAMPS[56]),
        "scans": 7,
        "scans_in_topic": 101,
    }
    said = "7 of 101 scans (--from 0.5 --until 120s --limit 7: 5.0-5.6 s after the first scan)"
    assert w.used(STAMPS, idx) == said
    assert ScanWindow().used(STAMPS, ScanWindow().select(STAMPS)) == "101 scans"


# ------------------------------------------------------------------ the options


def _parser() -> argparse.ArgumentParser:
    p = Parser(prog="cmd")
    add_window_options(p.add_argument_group("recording"))
    return p


def test_options_parse_into_a_window() -> None:
    args = _parser().parse_args(["--from", "0.5", "--until", "90s", "--limit", "3"])
    assert window_from_args(args) == ScanWindow(WindowBound(0.5, "fraction"), WindowBound(90.0, "s"), 3)
    assert window_from_args(_parser().parse_args([])).is_everything
    p = Parser(prog="cmd")
    add_window_options(p, limit=False)
    assert "--limit" not in p.format_help() and "--from" in p.format_help()
    assert window_from_args(p.parse_args(["--until", "0.5"])) == _window(stop="0.5")


@pytest.mark.parametrize(
    "argv, needle",
    [
        (["--from", "abc"], "argument --from: expected a fraction of the recording"),
        (["--until", "1.5"], "argument --until: a window bound without 's' is a fraction"),
        (["--limit", "0"], "argument --limit: must be a whole number >= 1, got '0'"),
        (["--limit", "x"], "argument --limit: expected a whole number, got 'x'"),
    ],
)
def test_bad_options_are_one_line_exit_2(
    argv: list[str], needle: str, capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(SystemExit) as e:
        _parser().parse_args(argv)
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and needle in err, err


def test_until_before_from_is_refused_by_window_from_args() -> None:
    args = _parser().parse_args(["--from", "0.5", "--until", "0.2"])
    msg = r"^--until 0.2 must come after --from 0.5: the window holds no scan$"
    with pytest.raises(UsageError, match=msg):
        window_from_args(args)
