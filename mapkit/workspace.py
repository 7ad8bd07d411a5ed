"""The project file ``mapkit.yaml`` behind the short command forms.

``mapkit clean map.yaml``, ``mapkit synth --n 50000``, ``mapkit train`` and ``evaluate bag.mcap``
work without naming every file because each command records what it produced in
``mapkit.yaml`` in the working directory, and the next command reads it::

    # mapkit project file: the files the short command forms use
    map: maps/office.yaml          # the map last cleaned (the source)
    clean_map: maps/office_clean.yaml
    dataset: data/office
    model: models/office.pt

Paths are stored relative to the directory of ``mapkit.yaml`` when they lie below it.
Explicit command-line options always win over the file.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, fields, replace
from pathlib import Path

import yaml

from mapkit.errors import MapkitError
from mapkit.fileio import atomic_write_text

__all__ = ["WORKSPACE_FILE", "Workspace", "load_workspace", "record"]

WORKSPACE_FILE = "mapkit.yaml"
_HEADER = "# mapkit project file: the files the short command forms use (see docs/workspace.md)\n"


@dataclass(frozen=True)
class Workspace:
    """The entries of ``mapkit.yaml``; each is an absolute path or ``None``."""

    directory: Path
    map: Path | None = None
    clean_map: Path | None = None
    dataset: Path | None = None
    model: Path | None = None

    @property
    def path(self) -> Path:
        return self.directory / WORKSPACE_FILE


_ENTRIES = tuple(f.name for f in fields(Workspace) if f.name != "directory")


def load_workspace(directory: str | Path | None = None) -> Workspace:
    """Read ``mapkit.yaml`` from ``directory`` (default: the working directory).

    A missing file gives an empty workspace; a file that is not a mapping of known keys
    to strings raises :class:`MapkitError`.
    """
    d = Path(directory) if directory is not None else Path.cwd()
    path = d / WORKSPACE_FILE
    if not path.exists():
        return Workspace(directory=d)
    try:
        doc = yaml.safe_load(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, yaml.YAMLError) as err:
        raise MapkitError(f"{path}: cannot read the project file: {str(err).splitlines()[0]}") from err
    if doc is None:
        doc = {}
    if not isinstance(doc, dict):
        raise MapkitError(f"{path}: the project file must be a YAML mapping, got {type(doc).__name__}")
    values: dict[str, Path | None] = {}
    for key, value in doc.items():
        if key not in _ENTRIES:
            raise MapkitError(f"{path}: unknown key '{key}' (known: {', '.join(_ENTRIES)})")
        if value is None:
            continue
        if not isinstance(value, str):
            raise MapkitError(f"{path}: '{key}' must be a path, got {value!r}")
        p = Path(value)
        values[key] = p if p.is_absolute() else d / p
    return Workspace(directory=d, **values)


def record(directory: str | Path | None = None, **entries: str | Path) -> Workspace:
    """Set entries (``map``, ``clean_map``, ``dataset``, ``model``) in ``mapkit.yaml`` and write it.

    The file is created if needed and written atomically. Returns the updated workspace.
    """
    ws = load_workspace(directory)
    unknown = set(entries) - set(_ENTRIES)
    if unknown:
        raise ValueError(f"unknown workspace entries: {sorted(unknown)}")
    ws = replace(ws, **{k: Path(v).resolve() for k, v in entries.items()})
    doc: dict[str, str] = {}
    root = ws.directory.resolve()
    for key in _ENTRIES:
        value = getattr(ws, key)
        if value is None:
            continue
        value = Path(value).resolve()
        try:
            doc[key] = os.path.relpath(value, root) if value.is_relative_to(root) else str(value)
        except ValueError:
            doc[key] = str(value)
    atomic_write_text(ws.path, _HEADER + yaml.safe_dump(doc, sort_keys=False))
    return ws
