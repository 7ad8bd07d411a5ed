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
run on and subtracts the cores other processes are using now.

"Other processes" matters: the load average counts this process too, so a long run
(``mapkit synth`` casting chunk after chunk) would otherwise see its own load and drop
to one thread after a minute. :func:`own_load` estimates this process's share of the
1-minute load average from its CPU time, with the same one-minute exponential decay the
kernel uses, and :func:`choose_threads` subtracts only the rest.
"""

from __future__ import annotations

import math
import os
import time

__all__ = ["available_cores", "choose_threads", "other_load", "own_load"]

#: Time constant of the kernel's 1-minute load average, seconds.
_LOAD_TAU_S = 60.0


def available_cores() -> int:
    """The number of CPU cores this process may run on (its affinity mask), at least 1."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):  # macOS and Windows have no sched_getaffinity
        return max(1, os.cpu_count() or 1)


def _load_average() -> float:
    try:
        return float(os.getloadavg()[0])
    except (AttributeError, OSError):  # Windows has no load average
        return 0.0


def _process_age_s() -> float:
    """Seconds since this process started (Linux ``/proc``), else since this module loaded."""
    try:
        with open("/proc/self/stat", encoding="ascii") as f:
            stat = f.read()
        start_ticks = int(stat.rsplit(")", 1)[1].split()[19])  # field 22, starttime
        with open("/proc/uptime", encoding="ascii") as f:
            uptime_s = float(f.read().split()[0])
        return max(1e-3, uptime_s - start_ticks / os.sysconf("SC_CLK_TCK"))
    except (OSError, ValueError, IndexError):
        return max(1e-3, time.monotonic() - _IMPORTED_AT)


_IMPORTED_AT = time.monotonic()
# (monotonic time, process CPU seconds, estimated own share of the load average)
_own_state: tuple[float, float, float] | None = None


def own_load() -> float:
    """This process's estimated contribution to the 1-minute load average, in cores.

    The first call assumes the process used its CPU time evenly since it started; later
    calls decay the previous estimate and add the CPU time used since, as the kernel's
    exponentially damped load average does.
    """
    global _own_state
    now = time.monotonic()
    cpu = time.process_time()
    if _own_state is None:
        age = _process_age_s()
        est = (cpu / age) * (1.0 - math.exp(-age / _LOAD_TAU_S))
    else:
        t0, cpu0, est0 = _own_state
        dt = max(now - t0, 1e-6)
        usage = max(cpu - cpu0, 0.0) / dt
        decay = math.exp(-dt / _LOAD_TAU_S)
        est = est0 * decay + usage * (1.0 - decay)
    _own_state = (now, cpu, est)
    return est


def other_load() -> float:
    """The 1-minute load average minus this process's own share (:func:`own_load`), >= 0."""
    return max(0.0, _load_average() - own_load())


def choose_threads(requested: int | None = None) -> int:
    """The thread count for a parallel kernel.

    Args:
        requested: an explicit count (at least 1), used as given; ``None`` chooses one.

    Returns:
        ``requested`` if given, else the cores available to this process
        (:func:`available_cores`) minus the cores other processes keep busy now
        (:func:`other_load`, the 1-minute load average less this process's share,
        rounded to whole cores), and at least 1.

    Raises:
        ValueError: ``requested`` is not an integer >= 1.
    """
    if requested is not None:
        if isinstance(requested, bool) or not isinstance(requested, int) or requested < 1:
            raise ValueError(f"threads must be an integer >= 1, got {requested!r}")
        return requested
    busy = round(other_load())
    return max(1, available_cores() - busy)
