"""choose_threads: an explicit count wins; otherwise the free cores, never fewer than one."""

from __future__ import annotations

import pytest

import mapkit.threads as threads
from mapkit.threads import available_cores, choose_threads


def test_an_explicit_count_is_used_as_given() -> None:
    assert choose_threads(1) == 1
    assert choose_threads(7) == 7  # even above the core count: the caller asked for it
    for bad in (0, -2, 1.5, True, "2"):
        with pytest.raises(ValueError, match="threads"):
            choose_threads(bad)  # type: ignore[arg-type]


def test_the_free_cores_are_counted(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(threads, "available_cores", lambda: 8)
    monkeypatch.setattr(threads, "own_load", lambda: 0.0)
    for load, expected in ((0.0, 8), (0.4, 8), (2.6, 5), (7.9, 1), (30.0, 1)):
        monkeypatch.setattr(threads, "_load_average", lambda load=load: load)
        assert choose_threads() == expected
    # this process's own share of the load average is not "another process"
    monkeypatch.setattr(threads, "_load_average", lambda: 3.0)
    monkeypatch.setattr(threads, "own_load", lambda: 2.0)
    assert choose_threads() == 7


def test_own_load_follows_cpu_time() -> None:
    est0 = threads.own_load()
    x = 0
    for i in range(2_000_000):  # keep a core busy for a moment
        x += i
    est1 = threads.own_load()
    assert est0 >= 0.0
    assert 0.0 <= est1 <= available_cores()
    assert est1 > 0.0
    assert 1 <= choose_threads() <= available_cores()
