"""One call that builds a calibrated localizer for a map and a scanner (what commands use).

``mapkit localize`` and ``evaluate --method correlative`` both need the same three steps:
build the stages for the map (:class:`~mapkit.localize.pipeline.MapLocalizer`), get the
``confident`` rule (calibrated now on synthetic scans of the map, or loaded from an earlier
calibration of the same map and scanner), and apply it. :func:`prepare_localizer` does them.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

from mapkit.errors import MapkitError, UsageError
from mapkit.localize.calibrate import Calibration, CalibrationOptions, calibrate, scanner_sha256
from mapkit.localize.pipeline import LocalizerOptions, MapLocalizer
from mapkit.localize.refine import Surface
from mapkit.occupancy.occmap import OccupancyMap
from mapkit.scans.scanner import ScannerModel

if TYPE_CHECKING:
    from mapkit.localize.index import MapFields, MapIndex

__all__ = ["ALL_METHODS", "MAP_ONLY_METHODS", "build_localizer", "prepare_localizer", "surface_for"]

#: Every method of the shared stages: ``net`` (the full-pose network's proposals) and
#: ``hybrid`` (the network first, the correlative search for scans it leaves unconfident)
#: need a proposer model (``mapkit train`` on a ``--heading uniform`` dataset);
#: ``correlative`` (the global search) and ``retrieval`` (scans rendered from the map,
#: :mod:`mapkit.localize.retrieval`) need only the map.
ALL_METHODS = ("correlative", "net", "hybrid", "retrieval")
#: The methods that need nothing trained.
MAP_ONLY_METHODS = ("correlative", "retrieval")


def surface_for(choice: str, simulated: bool) -> Surface:
    """The refinement's wall surface for ``--surface auto|centre|boundary``.

    ``auto``: ``boundary`` for scans mapkit raycast itself (a recording of ``mapkit simulate``
    says so in its metadata), ``centre`` for real scans (their endpoints lie inside the
    occupied cells of a map made from scans).
    """
    if choice == "auto":
        return "boundary" if simulated else "centre"
    if choice not in ("centre", "boundary"):
        raise UsageError(f"--surface must be auto, centre or boundary, got {choice!r}")
    return "centre" if choice == "centre" else "boundary"


def build_localizer(
    m: OccupancyMap,
    scanner: ScannerModel,
    *,
    method: str = "correlative",
    model: str | Path | None = None,
    surface: Surface = "centre",
    fields: MapFields | None = None,
) -> MapLocalizer:
    """The stages for ``method`` (uncalibrated: the default decision rule).

    ``net`` and ``hybrid`` load the proposer ``model`` (torch is imported only then);
    ``retrieval`` renders the map on its lattice (a few seconds). ``fields``: the per-map
    fields from a map index (:mod:`mapkit.localize.index`) instead of building them.
    """
    if method not in ALL_METHODS:
        raise UsageError(f"method must be one of {', '.join(ALL_METHODS)}, got {method!r}")
    options = LocalizerOptions(surface=surface)
    if method in MAP_ONLY_METHODS and model is not None:
        raise UsageError(f"--model is for --method net or hybrid; {method} needs only the map")
    if method == "correlative":
        return MapLocalizer(m, scanner, options=options, fields=fields)
    if method == "retrieval":
        from mapkit.localize.retrieval import RetrievalProposer

        loc = MapLocalizer(m, scanner, RetrievalProposer(m, scanner), options, fields=fields)
        loc.method = "retrieval"
        return loc
    if model is None:
        raise UsageError(f"--method {method} needs --model (a full-pose model from mapkit train)")
    from mapkit.fileio import sha256_file
    from mapkit.train.infer import NetProposer

    proposer = NetProposer(model, scanner)
    fallback = None
    if method == "hybrid":
        from mapkit.localize.pipeline import CorrelativeProposer

        search, index = (None, None) if fields is None else (fields.search, fields.source)
        fallback = CorrelativeProposer(m, search_map=search, index=index)
    loc = MapLocalizer(m, scanner, proposer, options, fallback=fallback, fields=fields)
    loc.method, loc.model_sha256 = method, sha256_file(Path(model))
    return loc


def prepare_localizer(
    m: OccupancyMap,
    scanner: ScannerModel,
    *,
    surface: Surface = "centre",
    calibration: str | Path | None = None,
    calibration_options: CalibrationOptions | None = None,
    workers: int = 1,
    progress: Callable[[int], None] | None = None,
    method: str = "correlative",
    model: str | Path | None = None,
    index: MapIndex | None = None,
) -> tuple[MapLocalizer, Calibration]:
    """A localizer for ``m`` and ``scanner`` with its calibrated confident rule.

    Args:
        m: the map.
        scanner: the scans' beam geometry and mount.
        surface: the refinement's wall surface (:func:`surface_for`).
        calibration: a calibration file from an earlier run (its map and scanner must be
            these); ``None`` calibrates now (a few seconds).
        calibration_options: how to calibrate when calibrating now.
        workers: processes for the calibration.
        progress: called with the number of calibration scans done.
        method: ``correlative``, ``net``, ``hybrid`` or ``retrieval`` (:func:`build_localizer`).
        model: the proposer checkpoint for ``net`` and ``hybrid``.
        index: a map index already checked against this map, scanner, method and surface
            (:func:`~mapkit.localize.index.load_index`): its fields, and its calibration
            unless ``calibration`` is given.

    Raises:
        MapkitError: the calibration file does not belong to this map or scanner.
    """
    from mapkit.scans.synth import grid_sha256

    fields = None if index is None else index.fields
    loc = build_localizer(m, scanner, method=method, model=model, surface=surface, fields=fields)
    if calibration is None and index is not None:
        return loc.with_rule(index.calibration.rule, index.calibration.fallback_rule), index.calibration
    if calibration is not None:
        cal = Calibration.load(calibration)
        if cal.map_sha256 != grid_sha256(m):
            raise MapkitError(f"{calibration}: calibrated for another map (its grid checksum differs)")
        if cal.scanner_sha256 != scanner_sha256(scanner):
            raise MapkitError(
                f"{calibration}: calibrated for another scanner ({cal.scanner}: other beams, range or mount)"
            )
        if cal.method != loc.method:
            raise MapkitError(
                f"{calibration}: calibrated for --method {cal.method}, not --method {loc.method}"
            )
        if cal.model_sha256 != loc.model_sha256:
            raise MapkitError(f"{calibration}: calibrated with another model (its checksum differs)")
    else:
        cal = calibrate(loc, calibration_options, workers=workers, progress=progress)
    return loc.with_rule(cal.rule, cal.fallback_rule), cal
