"""How many worker threads a parallel kernel should use on this machine right now.

Why not simply "all cores"? The compiled kernels (numba ``prange``) split their work into
equal shares, one per thread, and wait for the slowest share. On a small shared machine
that is a trap: on the 2-core development machine, a raycast with two threads ran about
25 times *slower* than with one while another process kept one core busy, because one
thread's share then waits for time slices on the contended core. The loss is worst for
short parallel runs: with a busy-looping process beside it, casting one 360-beam scan per
call ran at 0.75 M rays/s with two threads against 3.5 M with one, 256 scans per call at
10.6 against 13.8 M (big batches of 50,000 scans lose less, but the caller cannot know
the competitor's habits). So :func:`choose_threads` counts the cores this process may
run on and subtracts the cores other processes keep busy *now* (:func:`other_load`),
rounded to whole cores (half a core busy counts as one).

"Now" matters. The 1-minute load average, used before, still counts processes that ended
up to a minute ago: on the idle 2-core machine, ``mapkit train --time-budget-min 15``
started right after ``mapkit synth`` chose one thread and trained on half the machine for
the whole 15 minutes, and ``mapkit synth --n 50000`` run a few seconds after another
command took 2.3 s where two threads take 1.5 s. So on Linux :func:`other_load` reads the
cumulative CPU counters of ``/proc/stat`` twice and takes the busy time (user, nice,
system, irq, softirq) of the cores in this process's affinity mask between the two reads,
in cores, less this process's own CPU time over the same interval
(:func:`time.process_time`, all its threads): this process's own threads, a long run
casting chunk after chunk or a Python thread busy beside the caller, are not "other
processes". Idle and iowait are free time; steal (the hypervisor running other guests)
is not counted, it slows every thread alike.

The first measurement in a process samples for :data:`_SAMPLE_S` (0.1 s: short enough
for a command line tool, long enough that the counters' 10 ms ticks do not decide it),
unless :func:`start_sampling` took a first reading earlier: every ``mapkit`` command does
so before it parses its arguments, so its first choice measures over its own start-up
(imports, reading inputs: 0.1 s or more) instead of sleeping 0.1 s; where less than
0.1 s has passed it waits only for the rest.
The result is kept for :data:`_CACHE_S`, so a caller asking once per batch does not pay
the sampling each time; after that the next call measures over the interval since the
previous measurement if that is at most :data:`_WINDOW_MAX_S` old (no waiting), else it
samples afresh. A long run therefore adapts within seconds to a competitor that starts
or ends.

Where ``/proc/stat`` cannot be read (macOS), :func:`other_load` falls back to the 1-minute
load average less an estimate of this process's share of it (its CPU time, decayed with
the kernel's one-minute time constant), with the load average's lag.
"""

from __future__ import annotations

import math
import os
import threading
import time

__all__ = ["available_cores", "choose_threads", "other_load", "start_sampling"]

#: Length of a fresh sample of the CPU counters, seconds.
_SAMPLE_S = 0.1
#: How long a measurement is reused, seconds.
_CACHE_S = 1.0
#: The longest interval since the previous reading that is measured over without a fresh
#: sample (the shortest is :data:`_SAMPLE_S`).
_WINDOW_MAX_S = 5.0
#: Time constant of the kernel's 1-minute load average, seconds (fallback only).
_LOAD_TAU_S = 60.0


def available_cores() -> int:
    """The number of CPU cores this process may run on (its affinity mask), at least 1."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):  # macOS and Windows have no sched_getaffinity
        return max(1, os.cpu_count() or 1)


def _affinity() -> set[int] | None:
    try:
        return set(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return None


def _busy_ticks() -> int | None:
    """Busy clock ticks so far of the cores in this process's affinity mask, from ``/proc/stat``.

    ``None`` where ``/proc/stat`` cannot be read or parsed.
    """
    try:
        with open("/proc/stat", encoding="ascii") as f:
            lines = f.read().splitlines()
        per_cpu: dict[int, int] = {}
        for line in lines:
            if line.startswith("cpu") and line[3:4].isdigit():
                name, *fields = line.split()
                # user nice system idle iowait irq softirq steal ...
                v = [int(x) for x in fields[:7]]
                per_cpu[int(name[3:])] = v[0] + v[1] + v[2] + v[5] + v[6]
    except (OSError, ValueError, IndexError):
        return None
    if not per_cpu:
        return None
    mine = _affinity()
    cpus = [c for c in per_cpu if mine is None or c in mine] or list(per_cpu)
    return sum(per_cpu[c] for c in cpus)


def _tick_s() -> float:
    try:
        return 1.0 / os.sysconf("SC_CLK_TCK")
    except (AttributeError, ValueError, OSError, ZeroDivisionError):
        return 0.01


#: Seconds per clock tick of the ``/proc/stat`` counters (``USER_HZ``, 100 per second).
_TICK_S = _tick_s()

# (monotonic time, busy ticks, process CPU seconds) of the latest /proc/stat reading
_Reading = tuple[float, int, float]


def _read() -> _Reading | None:
    busy = _busy_ticks()
    if busy is None:
        return None
    return time.monotonic(), busy, time.process_time()


def _other_busy(a: _Reading, b: _Reading) -> float:
    """Cores other processes kept busy between two readings, >= 0."""
    dt = max(b[0] - a[0], 1e-6)
    busy = (b[1] - a[1]) * _TICK_S / dt
    own = (b[2] - a[2]) / dt
    return max(0.0, busy - own)


def _load_average() -> float:
    try:
        return float(os.getloadavg()[0])
    except (AttributeError, OSError):  # Windows has no load average
        return 0.0


_IMPORTED_AT = time.monotonic()
# (monotonic time, process CPU seconds, estimated own share of the load average)
_own_state: tuple[float, float, float] | None = None


def _own_load_share() -> float:
    """This process's estimated share of the 1-minute load average, in cores (fallback only).

    The first call assumes the CPU time so far was used evenly since this module loaded;
    later calls decay the previous estimate and add the CPU time used since, as the
    kernel's exponentially damped load average does.
    """
    global _own_state
    now = time.monotonic()
    cpu = time.process_time()
    if _own_state is None:
        age = max(now - _IMPORTED_AT, 1e-3)
        est = min(cpu / age, float(available_cores())) * (1.0 - math.exp(-age / _LOAD_TAU_S))
    else:
        t0, cpu0, est0 = _own_state
        dt = max(now - t0, 1e-6)
        usage = max(cpu - cpu0, 0.0) / dt
        decay = math.exp(-dt / _LOAD_TAU_S)
        est = est0 * decay + usage * (1.0 - decay)
    _own_state = (now, cpu, est)
    return est


def _measure() -> float:
    """Cores other processes keep busy now, measured afresh or since the previous reading."""
    global _last_reading
    prev = _last_reading
    now = _read()
    if now is None:
        return max(0.0, _load_average() - _own_load_share())
    if prev is not None and now[0] - prev[0] < _SAMPLE_S:  # a reading just taken: wait the rest
        time.sleep(_SAMPLE_S - (now[0] - prev[0]))
        now = _read()
    elif prev is None or now[0] - prev[0] > _WINDOW_MAX_S:
        time.sleep(_SAMPLE_S)
        prev, now = now, _read()
    if now is None:  # /proc/stat vanished between the reads
        return max(0.0, _load_average() - _own_load_share())
    _last_reading = now
    return _other_busy(prev, now)


_lock = threading.Lock()
_last_reading: _Reading | None = None
# (monotonic time, value) of the latest measurement
_cached: tuple[float, float] | None = None


def start_sampling() -> None:
    """Take a first reading of the CPU counters now, without waiting, if there is none.

    The next :func:`other_load` (at least :data:`_SAMPLE_S` later, or it waits for the
    rest) then measures over the time since, so a command that calls this first pays no
    0.1 s sample for its first thread choice. Does nothing without ``/proc/stat``.
    """
    global _last_reading
    with _lock:
        if _last_reading is None:
            _last_reading = _read()


def other_load() -> float:
    """The number of cores other processes keep busy now (fractional, >= 0).

    The CPU busy time of the cores this process may run on, less this process's own CPU
    time, over the last 0.1 to 5 seconds (see the module docstring); reused for up to
    :data:`_CACHE_S`. Without ``/proc/stat``, the 1-minute load average less this
    process's estimated share.
    """
    global _cached
    with _lock:
        if _cached is not None and 0.0 <= time.monotonic() - _cached[0] < _CACHE_S:
            return _cached[1]
        value = _measure()
        _cached = (time.monotonic(), value)
        return value


def choose_threads(requested: int | None = None) -> int:
    """The thread count for a parallel kernel.

    Args:
        requested: an explicit count (at least 1), used as given; ``None`` chooses one.

    Returns:
        ``requested`` if given, else the cores available to this process
        (:func:`available_cores`) minus the cores other processes keep busy now
        (:func:`other_load`, rounded to whole cores, half a core counting as one),
        and at least 1.

    Raises:
        ValueError: ``requested`` is not an integer >= 1.
    """
    if requested is not None:
        if isinstance(requested, bool) or not isinstance(requested, int) or requested < 1:
            raise ValueError(f"threads must be an integer >= 1, got {requested!r}")
        return requested
    busy = math.floor(other_load() + 0.5)
    return max(1, available_cores() - busy)
