"""choose_threads: an explicit count wins; otherwise the free cores now, never fewer than one.

The tests marked ``real`` measure the machine (a busy subprocess beside this one, one that
just ended, a busy thread of this process). Other jobs may share the machine, so they take
a baseline first and compare with it; where the baseline alone is a busy core they skip.
"""

from __future__ import annotations

import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager

import pytest

import mapkit.threads as threads
from mapkit.threads import available_cores, choose_threads

needs_proc_stat = pytest.mark.skipif(
    threads._busy_ticks() is None, reason="needs a readable /proc/stat (Linux)"
)


def _fresh(monkeypatch: pytest.MonkeyPatch) -> None:
    """Forget earlier measurements, so the next other_load() samples afresh."""
    monkeypatch.setattr(threads, "_cached", None)
    monkeypatch.setattr(threads, "_last_reading", None)


def _fresh_measure(monkeypatch: pytest.MonkeyPatch) -> float:
    _fresh(monkeypatch)
    return threads.other_load()


def _baseline(monkeypatch: pytest.MonkeyPatch) -> float:
    base = _fresh_measure(monkeypatch)
    if base >= 1.0:
        pytest.skip(f"the machine is already busy with other work ({base:.2f} cores)")
    return base


def _limit(base: float) -> float:
    """The most a measurement may read once nothing of the test's is busy beside it."""
    return 0.5 if base < 0.25 else base + 0.5  # on an idle machine: not one core


def _settled_measure(monkeypatch: pytest.MonkeyPatch, limit: float, tries: int = 5) -> float:
    """A fresh measurement, retried a few times while it reads ``limit`` or more.

    Other jobs on a shared machine come and go; a process of the test's that ended stays
    ended, so one reading below the limit shows that it no longer counts.
    """
    least = float("inf")
    for _ in range(tries):
        least = min(least, _fresh_measure(monkeypatch))
        if least < limit:
            break
    return least


@contextmanager
def _busy_process() -> Iterator[subprocess.Popen[str]]:
    """A subprocess busy-looping on one core, already in its loop."""
    code = "print('go', flush=True)\nwhile True: pass"
    proc = subprocess.Popen([sys.executable, "-I", "-c", code], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None
        assert proc.stdout.readline().strip() == "go"
        time.sleep(0.05)
        yield proc
    finally:
        proc.kill()
        proc.wait()


def test_an_explicit_count_is_used_as_given() -> None:
    assert choose_threads(1) == 1
    assert choose_threads(7) == 7  # even above the core count: the caller asked for it
    for bad in (0, -2, 1.5, True, "2"):
        with pytest.raises(ValueError, match="threads"):
            choose_threads(bad)  # type: ignore[arg-type]


def test_the_free_cores_are_counted(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(threads, "available_cores", lambda: 8)
    monkeypatch.setattr(threads, "_CACHE_S", 0.0)  # measure on every call
    cases = ((0.0, 8), (0.4, 8), (0.5, 7), (1.49, 7), (1.5, 6), (2.6, 5), (7.9, 1), (30.0, 1))
    for busy, expected in cases:
        monkeypatch.setattr(threads, "_measure", lambda busy=busy: busy)
        assert choose_threads() == expected, busy


def test_a_measurement_is_reused_for_a_moment(monkeypatch: pytest.MonkeyPatch) -> None:
    calls: list[float] = []

    def measure() -> float:
        calls.append(time.monotonic())
        return 1.0

    monkeypatch.setattr(threads, "_measure", measure)
    _fresh(monkeypatch)
    assert threads.other_load() == 1.0
    assert threads.other_load() == 1.0
    assert len(calls) == 1  # a caller asking per batch does not pay the sampling each time
    monkeypatch.setattr(threads, "_cached", (time.monotonic() - threads._CACHE_S - 0.01, 1.0))
    threads.other_load()
    assert len(calls) == 2  # but a long run adapts


@needs_proc_stat
def test_a_reading_taken_at_start_up_saves_the_first_sample(monkeypatch: pytest.MonkeyPatch) -> None:
    slept: list[float] = []
    monkeypatch.setattr(threads.time, "sleep", lambda s: slept.append(s))
    _fresh(monkeypatch)
    threads.start_sampling()
    first = threads._last_reading
    assert first is not None
    threads.start_sampling()  # a second call keeps the first reading
    assert threads._last_reading is first
    # 0.3 s later (a command's imports): measured over the interval, no sleep at all
    monkeypatch.setattr(threads, "_last_reading", (first[0] - 0.3, first[1], first[2]))
    assert threads.other_load() >= 0.0 and slept == []
    # only 0.02 s later: it waits for the rest of the sample, not a whole one
    _fresh(monkeypatch)
    threads.start_sampling()
    r = threads._last_reading
    assert r is not None
    monkeypatch.setattr(threads, "_last_reading", (r[0] - 0.02, r[1], r[2]))
    threads.other_load()
    assert len(slept) == 1 and threads._SAMPLE_S - 0.03 < slept[0] < threads._SAMPLE_S - 0.01


def test_without_proc_stat_the_load_average_less_this_process_is_used(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    _fresh(monkeypatch)
    monkeypatch.setattr(threads, "_busy_ticks", lambda: None)
    monkeypatch.setattr(threads, "available_cores", lambda: 8)
    monkeypatch.setattr(threads, "_load_average", lambda: 3.0)
    monkeypatch.setattr(threads, "_own_load_share", lambda: 2.0)
    assert threads.other_load() == 1.0
    assert choose_threads() == 7


def test_the_fallback_own_share_follows_cpu_time(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(threads, "_own_state", None)
    est0 = threads._own_load_share()
    x = 0
    for i in range(2_000_000):  # keep a core busy for a moment
        x += i
    est1 = threads._own_load_share()
    assert 0.0 <= est0 <= available_cores()
    assert 0.0 < est1 <= available_cores()


@needs_proc_stat
def test_a_busy_process_beside_it_takes_a_core(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(threads, "available_cores", lambda: 2)
    with _busy_process():
        busy = _fresh_measure(monkeypatch)
        assert busy >= 0.5
        assert choose_threads() == 1
        # later measurements span the time since the previous one, without sampling again
        time.sleep(0.3)
        monkeypatch.setattr(threads, "_cached", None)

        def no_sleep(s: float) -> None:
            raise AssertionError(f"sampled again (slept {s} s)")

        with monkeypatch.context() as m:
            m.setattr(time, "sleep", no_sleep)
            again = threads.other_load()
        assert again >= 0.5
        assert choose_threads() == 1


@needs_proc_stat
def test_a_busy_process_that_just_ended_no_longer_counts(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(threads, "available_cores", lambda: 2)
    base = _baseline(monkeypatch)
    with _busy_process():
        time.sleep(1.4)
        during = _fresh_measure(monkeypatch)
        assert during >= 0.5
    time.sleep(0.2)
    # the 1-minute load average would still count it
    after = _settled_measure(monkeypatch, _limit(base))
    assert after < _limit(base)
    assert choose_threads() == (2 if after < 0.5 else 1)  # 2 on an otherwise idle machine


@needs_proc_stat
def test_this_process_own_threads_do_not_count(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(threads, "available_cores", lambda: 2)
    base = _baseline(monkeypatch)
    stop = threading.Event()

    def spin() -> None:
        while not stop.is_set():
            pass

    worker = threading.Thread(target=spin, daemon=True)
    worker.start()
    try:
        time.sleep(0.05)
        cpu0 = time.process_time()
        busy = _settled_measure(monkeypatch, _limit(base))
        assert time.process_time() - cpu0 >= 0.05  # the thread did keep a core busy
        assert busy < _limit(base)
        assert choose_threads() == (2 if busy < 0.5 else 1)  # 2 on an otherwise idle machine
    finally:
        stop.set()
        worker.join()
