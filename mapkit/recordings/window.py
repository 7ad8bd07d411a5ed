"""Which scans of a recording a command uses: ``--from F``, ``--until F`` and ``--limit N``.

``F`` is either a **fraction** of the recording's duration (``0.5``: half-way, in ``[0, 1]``)
or a **time in seconds** from the recording's first scan (``120s``, ``0.5s``). The recording's
duration runs from the first to the last stamp of the scans read (of the one LaserScan topic
used), so the same text selects the same scans whatever else the bag holds.

The window is half-open, ``from <= t < until`` (``until`` = 1 keeps the last scan too), so
``--until 0.5`` and ``--from 0.5`` split a recording into two parts that share no scan and
together hold every scan: training and testing scans kept apart in time. ``--limit N`` keeps
the first ``N`` scans of the window (in the recording's order), counted from ``--from``.

:class:`ScanWindow` is plain data (no rosbags): ``fit-sensor``, ``label``, ``localize`` and
``evaluate`` parse their options with :func:`parse_window_bound` and select with
:meth:`ScanWindow.select`; what was selected goes into each command's summary
(:meth:`ScanWindow.describe`, :meth:`ScanWindow.as_dict`).
"""

from __future__ import annotations

import argparse
import math
import re
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from mapkit.errors import UsageError

__all__ = ["ScanWindow", "WindowBound", "add_window_options", "parse_window_bound", "window_from_args"]

_SECONDS = re.compile(r"^\s*([0-9]*\.?[0-9]+(?:[eE][-+]?[0-9]+)?)\s*s\s*$")


@dataclass(frozen=True)
class WindowBound:
    """One end of a window: a fraction of the duration or seconds from the first scan."""

    value: float
    unit: str  # "fraction" or "s"

    def __post_init__(self) -> None:
        if self.unit not in ("fraction", "s"):
            raise UsageError(f"a window bound is a fraction or seconds, got unit {self.unit!r}")
        if not (math.isfinite(self.value) and self.value >= 0):
            raise UsageError(f"a window bound must be a finite number >= 0, got {self.value!r}")
        if self.unit == "fraction" and self.value > 1:
            raise UsageError(
                f"a window bound without 's' is a fraction of the recording in [0, 1], got {self.value:g} "
                f"(write {self.value:g}s for seconds)"
            )

    def offset_ns(self, duration_ns: int) -> float:
        """Nanoseconds after the first scan, rounded to the nanosecond (stamps are whole
        nanoseconds: ``0.3s`` is 300000000, not float64's 300000000.00000006)."""
        if self.unit == "fraction":
            return float(round(self.value * duration_ns))
        return float(round(self.value * 1e9))

    def text(self) -> str:
        """The option's text: ``0.5``, ``120s`` (every digit kept: what was used is recorded)."""
        g = f"{self.value:g}"
        v = g if float(g) == self.value else repr(self.value)
        return f"{v}s" if self.unit == "s" else v


def parse_window_bound(text: str) -> WindowBound:
    """``"0.5"`` (a fraction in [0, 1]) or ``"120s"`` (seconds from the first scan).

    Raises:
        UsageError: anything else (one line).
    """
    t = str(text).strip()
    m = _SECONDS.match(t)
    if m is not None:
        return WindowBound(float(m.group(1)), "s")
    try:
        v = float(t)
    except ValueError:
        raise UsageError(
            f"expected a fraction of the recording such as 0.5 or seconds such as 120s, got {text!r}"
        ) from None
    return WindowBound(v, "fraction")


@dataclass(frozen=True)
class ScanWindow:
    """The scans a command uses: ``start <= t < stop`` and at most ``limit`` of them.

    Attributes:
        start: ``--from`` (``None``: the first scan).
        stop: ``--until`` (``None``: through the last scan).
        limit: ``--limit`` (``None``: every scan of the window).
    """

    start: WindowBound | None = None
    stop: WindowBound | None = None
    limit: int | None = None

    def __post_init__(self) -> None:
        if self.limit is not None and (
            isinstance(self.limit, bool) or not isinstance(self.limit, int) or self.limit < 1
        ):
            raise UsageError(f"limit must be a whole number of scans >= 1, got {self.limit!r}")
        a, b = self.start, self.stop
        if b is not None and b.value == 0:
            raise UsageError(f"--until {b.text()} is the first scan: the window holds no scan")
        if a is not None and a.unit == "fraction" and a.value >= 1:
            raise UsageError(
                f"--from {a.text()} is the end of the recording: the window holds no scan "
                "(--until 1 keeps the last scan)"
            )
        if a is not None and b is not None and a.unit == b.unit and b.value <= a.value:
            raise UsageError(
                f"--until {b.text()} must come after --from {a.text()}: the window holds no scan"
            )

    @property
    def is_everything(self) -> bool:
        return self.start is None and self.stop is None and self.limit is None

    def _offsets_ns(self, duration_ns: int) -> tuple[float, float]:
        """``(from, until)`` in nanoseconds after the first scan (``-inf``/``inf``: open)."""
        lo = -math.inf if self.start is None else self.start.offset_ns(duration_ns)
        if self.stop is None or (self.stop.unit == "fraction" and self.stop.value >= 1.0):
            hi = math.inf
        else:
            hi = self.stop.offset_ns(duration_ns)
        return lo, hi

    def bounds_ns(self, stamps_ns: ArrayLike) -> tuple[float, float]:
        """``(t_from, t_until)`` absolute stamps (ns) of the window for these scans."""
        t = np.asarray(stamps_ns, dtype=np.int64).reshape(-1)
        if t.size == 0:
            return 0.0, 0.0
        t0, t1 = int(t.min()), int(t.max())
        lo, hi = self._offsets_ns(t1 - t0)
        return t0 + lo, t0 + hi

    def mask(self, stamps_ns: ArrayLike) -> NDArray[np.bool_]:
        """``(N,)`` the scans in the window (before the limit).

        Compared as offsets from the first scan, not as absolute stamps: a stamp since 1970 in
        float64 is only good to 256 ns, an offset (up to 104 days) to the nanosecond, so a scan
        exactly at ``--from 120s`` is in the window.
        """
        t = np.asarray(stamps_ns, dtype=np.int64).reshape(-1)
        if t.size == 0:
            return np.zeros(0, dtype=bool)
        t0 = int(t.min())
        lo, hi = self._offsets_ns(int(t.max()) - t0)
        rel = (t - t0).astype(np.float64)
        return np.asarray((rel >= lo) & (rel < hi), dtype=bool)

    def select(self, stamps_ns: ArrayLike) -> NDArray[np.int64]:
        """Indices (ascending, the recording's order) of the scans the command uses.

        Raises:
            UsageError: the window holds no scan (one line, before any work).
        """
        t = np.asarray(stamps_ns, dtype=np.int64).reshape(-1)
        idx = np.flatnonzero(self.mask(t)).astype(np.int64)
        if self.limit is not None:
            idx = idx[: self.limit]
        if idx.size == 0 and t.size > 0:
            raise UsageError(f"no scan of the recording's {t.size} lies in the window {self.describe()}")
        return idx

    def describe(self) -> str:
        parts = []
        if self.start is not None:
            parts.append(f"--from {self.start.text()}")
        if self.stop is not None:
            parts.append(f"--until {self.stop.text()}")
        if self.limit is not None:
            parts.append(f"--limit {self.limit}")
        return " ".join(parts) if parts else "the whole recording"

    def as_dict(self) -> dict[str, Any]:
        return {
            "from": None if self.start is None else self.start.text(),
            "until": None if self.stop is None else self.stop.text(),
            "limit": self.limit,
        }

    def record(self, stamps_ns: ArrayLike, selected: ArrayLike) -> dict[str, Any]:
        """What a summary says about the scans used: :meth:`as_dict`, the first and last stamp
        (ns; ``None`` when none) of the ``selected`` scans (indices into ``stamps_ns``, the
        scans read), how many they are and how many were read."""
        t = np.asarray(stamps_ns, dtype=np.int64).reshape(-1)
        sel = t[np.asarray(selected, dtype=np.int64).reshape(-1)]
        return {
            **self.as_dict(),
            "first_stamp_ns": int(sel.min()) if sel.size else None,
            "last_stamp_ns": int(sel.max()) if sel.size else None,
            "scans": int(sel.size),
            "scans_in_topic": int(t.size),
        }

    def used(self, stamps_ns: ArrayLike, selected: ArrayLike) -> str:
        """One line for the terminal: ``455 of 910 scans (--from 0.5: 45.5-90.9 s after the
        first scan)``, or ``910 scans`` for the whole recording."""
        t = np.asarray(stamps_ns, dtype=np.int64).reshape(-1)
        sel = t[np.asarray(selected, dtype=np.int64).reshape(-1)]
        if self.is_everything:
            return f"{sel.size} scans"
        span = ""
        if sel.size:
            t0 = int(t.min())
            a, b = (int(sel.min()) - t0) / 1e9, (int(sel.max()) - t0) / 1e9
            span = f": {a:.1f}-{b:.1f} s after the first scan"
        return f"{sel.size} of {t.size} scans ({self.describe()}{span})"

    @classmethod
    def parse(cls, start: str | None = None, stop: str | None = None, limit: int | None = None) -> ScanWindow:
        """From the options' text (``None``: not given)."""
        return cls(
            None if start is None else parse_window_bound(start),
            None if stop is None else parse_window_bound(stop),
            limit,
        )


def _bound_type(text: str) -> WindowBound:
    try:
        return parse_window_bound(text)
    except UsageError as err:
        raise argparse.ArgumentTypeError(str(err)) from None


def _limit_type(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"must be a whole number >= 1, got {text!r}")
    return v


def add_window_options(g: argparse._ArgumentGroup | argparse.ArgumentParser, *, limit: bool = True) -> None:
    """``--from F``, ``--until F`` (and ``--limit N``) in an argparse group."""
    g.add_argument(
        "--from",
        dest="window_from",
        type=_bound_type,
        metavar="F",
        help="use the scans from this point on: a fraction of the recording (0.5) or seconds from "
        "its first scan (120s)",
    )
    g.add_argument(
        "--until",
        dest="window_until",
        type=_bound_type,
        metavar="F",
        help="use the scans before this point (fraction or seconds, as --from; --until 0.5 and "
        "--from 0.5 share no scan)",
    )
    if limit:
        g.add_argument(
            "--limit", type=_limit_type, metavar="N", help="use at most N scans, counted from --from"
        )


def window_from_args(args: argparse.Namespace) -> ScanWindow:
    """The :class:`ScanWindow` of :func:`add_window_options`' options (one-line errors)."""
    return ScanWindow(
        getattr(args, "window_from", None), getattr(args, "window_until", None), getattr(args, "limit", None)
    )
