"""Atomic file output and checksums.

Every file mapkit writes goes through here: data is written to a temporary file in the
destination directory and renamed over the target only once it is complete, so a killed
run never leaves a file that looks finished.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import shutil
import tempfile
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import BinaryIO

from mapkit.errors import OutputExistsError

__all__ = [
    "atomic_directory",
    "atomic_write_bytes",
    "atomic_write_text",
    "check_writable",
    "make_parent_dirs",
    "sha256_file",
]


def check_writable(path: Path, *, force: bool) -> None:
    """Raise :class:`OutputExistsError` if ``path`` exists and ``force`` is not set, or if a
    file stands where one of its missing parent directories would be made."""
    if path.exists() and not force:
        raise OutputExistsError(f"{path}: already exists (use --force to overwrite)")
    _check_parents(Path(path))


def _check_parents(path: Path) -> None:
    """The nearest existing ancestor of ``path`` must be a directory (the rest can be made)."""
    for ancestor in path.parents:
        if ancestor.exists():
            if not ancestor.is_dir():
                raise OutputExistsError(f"{path}: cannot make its directory, {ancestor} is a file")
            return


def make_parent_dirs(path: Path) -> None:
    """Create the missing parent directories of the output ``path`` (as ``mkdir -p`` would).

    Raises :class:`OutputExistsError` (one line) when something in the way is not a directory.
    """
    path = Path(path)
    _check_parents(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise OutputExistsError(f"{path}: cannot make directory {path.parent} ({err.strerror})") from None


def _default_mode(*, directory: bool = False) -> int:
    """The permission bits a plain ``open(path, "w")`` (0o666) or ``mkdir`` (0o777) would give,
    minus the umask."""
    mask = os.umask(0)
    os.umask(mask)
    return (0o777 if directory else 0o666) & ~mask


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` through a temporary file and a rename.

    Missing parent directories are created (:func:`make_parent_dirs`). The file gets the
    usual permissions (0o666 minus the umask), not mkstemp's 0o600.
    """
    atomic_write_with(path, lambda f: f.write(data))


def atomic_write_with(path: Path, write: Callable[[BinaryIO], object]) -> None:
    """:func:`atomic_write_bytes` for a writer that streams into the open file ``write(f)``
    (a large array file, without holding it in memory twice)."""
    path = Path(path)
    make_parent_dirs(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, _default_mode())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def atomic_write_text(path: Path, text: str) -> None:
    """Write UTF-8 ``text`` to ``path`` atomically."""
    atomic_write_bytes(path, text.encode("utf-8"))


@contextlib.contextmanager
def atomic_directory(path: Path, *, force: bool) -> Iterator[Path]:
    """Build a directory under a temporary name and rename it to ``path`` when the block ends.

    Yields the temporary directory to fill (missing parents of ``path`` are created first).
    If the block raises (or the process is killed), ``path`` is left as it was and the
    temporary directory, whose name starts with a dot and ends in ``.partial``, is removed
    (or, after a kill, stays clearly unfinished).
    """
    path = Path(path)
    check_writable(path, force=force)
    make_parent_dirs(path)
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".partial", dir=path.parent))
    try:
        os.chmod(tmp, _default_mode(directory=True))  # mkdtemp makes it 0o700
        yield tmp
        if path.exists():
            old = path.with_name(f".{path.name}.old")
            shutil.rmtree(old, ignore_errors=True)
            os.replace(path, old)
            os.replace(tmp, path)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, path)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def sha256_file(path: Path) -> str:
    """Hex SHA-256 of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()
