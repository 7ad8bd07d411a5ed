"""Errors raised by mapkit.

Every error a user can cause is a :class:`MapkitError`. The command-line entry points turn
it into one line on stderr and exit code 2; anything else is a bug and keeps its traceback.
"""

from __future__ import annotations

__all__ = [
    "DatasetError",
    "MapFormatError",
    "MapkitError",
    "OutputExistsError",
    "UsageError",
]


class MapkitError(Exception):
    """Root of every error that is the user's input, not mapkit's bug."""


class MapFormatError(MapkitError):
    """A map YAML or image that cannot be read as a map_server map."""


class UsageError(MapkitError):
    """Arguments that do not make sense together or are out of range."""


class OutputExistsError(MapkitError):
    """An output that already exists and would be overwritten without ``--force``."""


class DatasetError(MapkitError):
    """A dataset directory that is missing, incomplete or inconsistent."""
