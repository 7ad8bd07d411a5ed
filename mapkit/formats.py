"""Plain-text and JSON forms that several outputs share: JSON-safe values and TUM trajectories.

Used by ``mapkit localize`` (the core) and ``evaluate``'s report alike, so both write the same
formats from one definition. numpy only.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from decimal import Decimal
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = ["json_safe", "read_tum", "stamp_ns_to_tum", "tum_text"]


def json_safe(value: Any) -> Any:
    """Non-finite floats -> None (JSON has no NaN), Paths -> str, tuples -> lists, recursively."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, Mapping):
        return {str(k): json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [json_safe(v) for v in value]
    if isinstance(value, Path):
        return str(value)
    if isinstance(value, np.generic):
        return json_safe(value.item())
    return value


def stamp_ns_to_tum(stamp_ns: int) -> str:
    """Integer nanoseconds -> seconds with all nine decimals: ``1234567890123`` -> ``"1234.567890123"``."""
    sign = "-" if stamp_ns < 0 else ""
    s, ns = divmod(abs(int(stamp_ns)), 1_000_000_000)
    return f"{sign}{s}.{ns:09d}"


def tum_text(stamps_ns: ArrayLike, poses: ArrayLike) -> str:
    """TUM trajectory text: ``(K,)`` int64 stamps and ``(K, 3)`` ``[x_m, y_m, yaw_rad]`` poses.

    One line ``timestamp tx ty tz qx qy qz qw`` per pose (z = 0, quaternion about z), after
    one ``#`` header line, which evo skips. Rows are written in the order given.
    """
    t = np.asarray(stamps_ns, dtype=np.int64).reshape(-1)
    p = np.asarray(poses, dtype=np.float64).reshape(-1, 3)
    if p.shape[0] != t.shape[0]:
        raise ValueError(f"{t.shape[0]} stamps for {p.shape[0]} poses")
    if not np.isfinite(p).all():
        raise ValueError("TUM poses must be finite")
    half = 0.5 * p[:, 2]
    qz, qw = np.sin(half), np.cos(half)
    lines = ["# timestamp tx ty tz qx qy qz qw"]
    lines += [
        f"{stamp_ns_to_tum(int(s))} {x:.9f} {y:.9f} 0 0 0 {z:.12f} {w:.12f}"
        for s, x, y, z, w in zip(
            t.tolist(), p[:, 0].tolist(), p[:, 1].tolist(), qz.tolist(), qw.tolist(), strict=True
        )
    ]
    return "\n".join(lines) + "\n"


def read_tum(path: str | Path) -> tuple[NDArray[np.int64], NDArray[np.float64]]:
    """A TUM trajectory file -> ``(K,)`` int64 stamps (ns) and ``(K, 3)`` ``[x_m, y_m, yaw_rad]``.

    Reads what :func:`tum_text` writes and what evo and other tools write: ``timestamp tx ty
    tz qx qy qz qw`` per line, ``#`` comments and blank lines skipped; the yaw is the
    quaternion's rotation about z (roll and pitch are dropped).

    Raises:
        UsageError: no such file, a line that is not eight numbers, or no pose at all.
    """
    from mapkit.errors import UsageError

    p = Path(path)
    try:
        text = p.read_text()
    except (OSError, UnicodeDecodeError) as e:
        raise UsageError(f"{p}: cannot read a TUM trajectory ({e.__class__.__name__}: {e})") from None
    stamps: list[int] = []
    rows: list[tuple[float, float, float]] = []
    for k, line in enumerate(text.splitlines(), start=1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        try:
            v = [float(x) for x in line.split()]
        except ValueError:
            v = []
        if len(v) != 8 or not all(math.isfinite(x) for x in v):
            raise UsageError(f"{p}:{k}: not a TUM pose (timestamp tx ty tz qx qy qz qw): {line[:60]!r}")
        _, x, y, _, qx, qy, qz, qw = v
        stamps.append(int(Decimal(line.split()[0]) * 1_000_000_000))  # exact, as tum_text wrote it
        rows.append((x, y, math.atan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))))
    if not rows:
        raise UsageError(
            f"{p}: no poses (a TUM trajectory has one 'timestamp tx ty tz qx qy qz qw' per line)"
        )
    return np.asarray(stamps, dtype=np.int64), np.asarray(rows, dtype=np.float64)
