"""A map index: the start-up a map needs, paid once (``mapkit index``).

Before a scan can be localized, the localizer builds per-map fields (the refinement's distance
fields, the correlative search's likelihood pyramid, the scorer's raycasting table and distance
field) and calibrates its ``confident`` rule on synthetic scans of the map (a few hundred
global searches: 7 s on Intel, minutes on a campus). :func:`build_index` does all of it once and
writes one file next to the map, ``<map>.mapkit-index.npz`` (:func:`index_path`): the fields as
raw arrays (an uncompressed ``.npz``) and the calibration, under a key (:class:`IndexKey`): the
map grid's checksum, the scanner's (:func:`~mapkit.localize.calibrate.scanner_sha256`), the
method, the refinement surface, the calibration's size and seed, and the file format.
:func:`load_index` reads it back and refuses, in one line, a file that is not an index, a
damaged one, or one built for another key (another map, another scanner: a stale or foreign
index is never used).

The fields are what the builders would compute, array for array, so a localizer made from an
index (``MapLocalizer(..., fields=...)``) gives the same answers as one built from the map.
"""

from __future__ import annotations

import json
import zipfile
from collections.abc import Callable
from dataclasses import asdict, dataclass, fields
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from mapkit.errors import MapkitError
from mapkit.localize.calibrate import Calibration
from mapkit.localize.correlative import SearchMap, SearchParams
from mapkit.localize.refine import LMField
from mapkit.occupancy.occmap import OccupancyMap

__all__ = ["INDEX_FORMAT", "INDEX_SUFFIX", "IndexKey", "MapFields", "MapIndex", "build_fields", "build_index",
           "find_index", "index_key", "index_path", "load_index", "mapped_fields", "save_index"]  # fmt: skip

#: The file's format; another is refused (rebuild it with ``mapkit index``).
INDEX_FORMAT = 1
#: ``intel_clean.yaml`` -> ``intel_clean.mapkit-index.npz`` beside it.
INDEX_SUFFIX = ".mapkit-index.npz"


def index_path(map_yaml: str | Path) -> Path:
    """Where the index of the map ``map_yaml`` lives: beside it, ``<stem>.mapkit-index.npz``."""
    p = Path(map_yaml)
    return p.with_name(p.stem + INDEX_SUFFIX)


@dataclass(frozen=True)
class IndexKey:
    """What an index was built for; an index is used only for exactly this key."""

    map_sha256: str
    scanner_sha256: str
    method: str
    surface: str
    calibration_scans: int
    seed: int
    sensor_profile_sha256: str | None = None
    model_sha256: str | None = None

    def differs(self, other: IndexKey) -> str | None:
        """What differs from ``other``, in words (``None``: the same key)."""
        words = {
            "map_sha256": "another map (its grid checksum differs)",
            "scanner_sha256": "another scanner (other beams, range or mount)",
            "method": "another method", "surface": "another refinement surface",
            "calibration_scans": "another number of calibration scans", "seed": "another seed",
            "sensor_profile_sha256": "another sensor profile", "model_sha256": "another model",
        }  # fmt: skip
        for f in fields(self):
            a, b = getattr(self, f.name), getattr(other, f.name)
            if a != b:
                return f"{words[f.name]}: {a} there, {b} here"
        return None


@dataclass(frozen=True, eq=False)
class MapFields:
    """The per-map fields of :class:`~mapkit.localize.pipeline.MapLocalizer`, built once.

    Attributes:
        lm: the refinement's distance fields (:func:`~mapkit.localize.refine.prepare_lm`).
        search: the correlative search's pyramid (:func:`~mapkit.localize.correlative.build_search_map`).
        raycast_table: ``(H + 2, W + 2)`` float32, the scorer's raycasting table.
        score_distance_m: ``(H, W)`` float32, the scorer's distance field (1 m clip).
    """

    lm: LMField
    search: SearchMap
    raycast_table: NDArray[np.float32]
    score_distance_m: NDArray[np.float32]
    source: Path | None = None
    """The index file the arrays are mapped from (``None``: built here, in memory)."""

    def __reduce__(self) -> Any:
        """Pickled as the index file's path when mapped from one: a worker process maps the same
        file (the pages shared through the page cache) instead of receiving a copy."""
        if self.source is not None:
            return (mapped_fields, (str(self.source),))
        return (MapFields, (self.lm, self.search, self.raycast_table, self.score_distance_m, None))

    def check(self, m: OccupancyMap, options: Any) -> None:
        """Refuse fields that are not of map ``m`` (its shape and resolution) or whose surface
        and clip differ from the localizer's ``options``."""
        if self.lm.field_m.shape != m.grid.shape or self.score_distance_m.shape != m.grid.shape:
            raise MapkitError(f"map fields of {self.lm.field_m.shape} cells for a map of {m.grid.shape}")
        if not np.isclose(self.lm.resolution_m, m.resolution_m):
            raise MapkitError(f"map fields at {self.lm.resolution_m:g} m for a map at {m.resolution_m:g} m")
        clip = self.lm.max_distance_m
        if self.lm.surface != options.surface or not np.isclose(clip, options.max_distance_m):
            raise MapkitError(
                f"map fields for surface {self.lm.surface} (clip {self.lm.max_distance_m:g} m), "
                f"the localizer uses {options.surface} ({options.max_distance_m:g} m)"
            )


def build_fields(m: OccupancyMap, options: Any, params: SearchParams | None = None) -> MapFields:
    """The fields a localizer with ``options`` (:class:`~mapkit.localize.pipeline.LocalizerOptions`)
    builds for ``m``, by the same builders."""
    from mapkit.localize.pipeline import lm_field_for, search_map_for
    from mapkit.localize.score import scorer_tables

    table, distance_m = scorer_tables(m)
    return MapFields(lm_field_for(m, options), search_map_for(m, params or SearchParams()), table, distance_m)


@dataclass(frozen=True, eq=False)
class MapIndex:
    """A loaded index: its key, the fields, the calibration, and what the file says of itself."""

    key: IndexKey
    fields: MapFields
    calibration: Calibration
    about: dict[str, Any]


def _split(obj: Any, prefix: str) -> tuple[dict[str, NDArray[Any]], dict[str, Any]]:
    """A dataclass's array fields (to store as arrays) and the rest (to store as JSON)."""
    arrays: dict[str, NDArray[Any]] = {}
    rest: dict[str, Any] = {}
    for f in fields(obj):
        v = getattr(obj, f.name)
        if isinstance(v, np.ndarray) and v.ndim >= 1 and v.size > 3:
            arrays[f"{prefix}{f.name}"] = v
        elif isinstance(v, np.ndarray):
            rest[f.name] = {"array": v.tolist(), "dtype": str(v.dtype)}
        elif isinstance(v, SearchParams):
            rest[f.name] = {"search_params": asdict(v)}
        else:
            rest[f.name] = v
    return arrays, rest


def _join(cls: type, prefix: str, arrays: Any, rest: dict[str, Any]) -> Any:
    kw: dict[str, Any] = {}
    for f in fields(cls):
        if f.name in rest:
            v = rest[f.name]
            if isinstance(v, dict) and "array" in v:
                v = np.asarray(v["array"], dtype=v["dtype"])
            elif isinstance(v, dict) and "search_params" in v:
                v = SearchParams(**v["search_params"])
            kw[f.name] = v
        else:
            kw[f.name] = np.ascontiguousarray(arrays[f"{prefix}{f.name}"])
    return cls(**kw)


def save_index(
    path: str | Path, key: IndexKey, f: MapFields, calibration: Calibration, about: dict[str, Any]
) -> Path:
    """Write the index (atomically: a temporary file renamed at the end); returns the path."""
    from mapkit.fileio import atomic_write_with

    out = Path(path)
    lm_arrays, lm_rest = _split(f.lm, "lm/")
    s_arrays, s_rest = _split(f.search, "search/")
    head = {
        "format": INDEX_FORMAT, "key": asdict(key), "about": about, "lm": lm_rest, "search": s_rest,
        "calibration": calibration.as_dict(),
    }  # fmt: skip
    arrays = {**lm_arrays, **s_arrays, "raycast_table": f.raycast_table}
    arrays["score_distance_m"] = f.score_distance_m
    arrays["head"] = np.frombuffer(json.dumps(head).encode(), dtype=np.uint8)
    atomic_write_with(out, lambda fh: np.savez(fh, **arrays))  # type: ignore[arg-type]
    return out


def _mapped(path: Path) -> dict[str, NDArray[Any]]:
    """Every array of an uncompressed ``.npz`` memory-mapped copy-on-write (``np.memmap`` mode
    ``"c"``: the pages are the page cache's, shared by every process that maps the file, until
    one writes). ``np.load`` maps ``.npy`` files but not the members of an ``.npz``; a member
    stored without compression is a ``.npy`` at a fixed offset in the file."""
    import struct

    out: dict[str, NDArray[Any]] = {}
    with zipfile.ZipFile(path) as zf, path.open("rb") as fh:
        for info in zf.infolist():
            if info.compress_type != zipfile.ZIP_STORED or not info.filename.endswith(".npy"):
                raise ValueError(f"member {info.filename} is not an uncompressed array")
            fh.seek(info.header_offset)
            local = fh.read(30)
            if local[:4] != b"PK\x03\x04":
                raise ValueError(f"member {info.filename}: no local header")
            name_len, extra_len = struct.unpack("<HH", local[26:30])
            fh.seek(info.header_offset + 30 + name_len + extra_len)
            version = np.lib.format.read_magic(fh)
            fmt = np.lib.format
            read = fmt.read_array_header_1_0 if version == (1, 0) else fmt.read_array_header_2_0
            shape, fortran, dtype = read(fh)
            if dtype.hasobject:
                raise ValueError(f"member {info.filename} holds Python objects")
            out[info.filename[:-4]] = np.memmap(
                path, dtype=dtype, mode="c", offset=fh.tell(), shape=shape, order="F" if fortran else "C"
            )
    return out


def mapped_fields(path: str) -> MapFields:
    """The fields of the index at ``path``, mapped (what a pickled :class:`MapFields` becomes).
    One mapping per file and version in a process: a worker unpickling a localizer and its
    search proposer maps the index once."""
    import os

    st = os.stat(path)
    return _fields_of(path, st.st_mtime_ns, st.st_size)


@lru_cache(maxsize=4)
def _fields_of(path: str, _mtime_ns: int, _size: int) -> MapFields:
    return load_index(path).fields


def load_index(path: str | Path, expect: IndexKey | None = None) -> MapIndex:
    """Read an index written by :func:`save_index`, its arrays memory-mapped (:func:`_mapped`);
    with ``expect``, refuse one built for another key. Every refusal is one line
    (:class:`~mapkit.errors.MapkitError`)."""
    p = Path(path)
    try:
        arrays = _mapped(p)
        head = json.loads(bytes(arrays.pop("head")).decode())
        if not isinstance(head, dict) or head.get("format") != INDEX_FORMAT:
            raise MapkitError(
                f"{p}: a map index of format {head.get('format') if isinstance(head, dict) else '?'}, "
                f"this mapkit reads format {INDEX_FORMAT}: rebuild it with mapkit index"
            )
        key = IndexKey(**head["key"])
        if expect is not None and (why := key.differs(expect)) is not None:
            raise MapkitError(f"{p}: a map index for {why}; rebuild it with mapkit index")
    except FileNotFoundError:
        raise MapkitError(f"{p}: no such map index") from None
    except (OSError, ValueError, KeyError, TypeError, zipfile.BadZipFile, UnicodeDecodeError) as err:
        raise MapkitError(f"{p}: not a mapkit map index ({type(err).__name__}: {err})") from None
    try:
        lm = _join(LMField, "lm/", arrays, head["lm"])
        search = _join(SearchMap, "search/", arrays, head["search"])
        f = MapFields(lm, search, arrays["raycast_table"], arrays["score_distance_m"], p.resolve())
        cal = Calibration.from_dict(head["calibration"], str(p))
    except (KeyError, TypeError, ValueError) as err:
        raise MapkitError(f"{p}: damaged map index ({type(err).__name__}: {err})") from None
    return MapIndex(key, f, cal, head.get("about", {}))


def index_key(
    m: OccupancyMap,
    scanner: Any,
    *,
    method: str,
    surface: str,
    calibration_scans: int,
    seed: int,
    sensor_profile: str | Path | None = None,
    model: str | Path | None = None,
) -> IndexKey:
    """The key of an index for this map, scanner and calibration (what ``localize`` expects)."""
    from mapkit.fileio import sha256_file
    from mapkit.localize.calibrate import scanner_sha256
    from mapkit.scans.synth import grid_sha256

    return IndexKey(
        map_sha256=grid_sha256(m), scanner_sha256=scanner_sha256(scanner), method=method, surface=surface,
        calibration_scans=int(calibration_scans), seed=int(seed),
        sensor_profile_sha256=None if sensor_profile is None else sha256_file(Path(sensor_profile)),
        model_sha256=None if model is None else sha256_file(Path(model)),
    )  # fmt: skip


def build_index(
    m: OccupancyMap,
    scanner: Any,
    out: str | Path,
    *,
    method: str = "correlative",
    surface: str = "centre",
    calibration_scans: int = 400,
    seed: int = 0,
    sensor_profile: str | Path | None = None,
    model: str | Path | None = None,
    workers: int = 1,
    progress: Any = None,
    about: dict[str, Any] | None = None,
) -> tuple[Path, MapIndex, dict[str, float]]:
    """Build the fields and calibrate (the same as ``localize`` does at start-up) and write the
    index to ``out``; returns the path, the index and the seconds each part took."""
    import time

    from mapkit import __version__
    from mapkit.localize.calibrate import calibrate, calibration_options
    from mapkit.localize.pipeline import LocalizerOptions
    from mapkit.localize.setup import build_localizer

    key = index_key(
        m, scanner, method=method, surface=surface, calibration_scans=calibration_scans, seed=seed,
        sensor_profile=sensor_profile, model=model,
    )  # fmt: skip
    cal_opts = calibration_options(calibration_scans, seed, sensor_profile, scanner)
    t0 = time.perf_counter()
    f = build_fields(m, LocalizerOptions(surface=surface))  # type: ignore[arg-type]
    t1 = time.perf_counter()
    loc = build_localizer(m, scanner, method=method, model=model, surface=surface, fields=f)  # type: ignore[arg-type]
    cal = calibrate(loc, cal_opts, workers=workers, progress=progress)
    t2 = time.perf_counter()
    info = {"tool": f"mapkit {__version__}", "scanner": getattr(scanner, "name", ""), **(about or {})}
    info["build_s"] = {"fields": t1 - t0, "calibration": t2 - t1}
    path = save_index(out, key, f, cal, info)
    return path, MapIndex(key, f, cal, info), {"fields": t1 - t0, "calibration": t2 - t1}


def find_index(
    m: OccupancyMap, choice: str, key: Callable[[], IndexKey], say: Any = None
) -> MapIndex | None:
    """The index a command's ``--index`` asks for, checked against the run's key (``key()``,
    :func:`index_key` with the run's arguments, computed only when there is a file to check):
    ``"none"``: none; ``"auto"``: the map's own (:func:`index_path`) when it is there and of
    this key (one that is not is said to ``say``, one line, and not used); a path: that file,
    refused (:class:`~mapkit.errors.MapkitError`, one line) unless it is of this key."""
    import time

    if choice == "none":
        return None
    tell = say or (lambda _msg: None)
    t0 = time.perf_counter()
    if choice != "auto":
        path = Path(choice)
        found = load_index(path, key())
    else:
        if m.source_path is None or not index_path(m.source_path).exists():
            return None
        path = index_path(m.source_path)
        try:
            found = load_index(path, key())
        except MapkitError as err:
            tell(f"index    not used: {err}")
            return None
    tell(f"index    {path}: the map's fields and calibration, loaded in {time.perf_counter() - t0:.2f} s")
    return found
