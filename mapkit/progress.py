"""Progress callbacks: library calls report ``progress(n_done)``; commands show a tqdm bar."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

__all__ = ["bar_to"]


def bar_to(bar: Any) -> Callable[[int], None]:
    """A ``progress(n_done)`` callback that moves the tqdm ``bar`` to ``n_done``."""

    def update(done: int) -> None:
        bar.update(done - bar.n)

    return update
