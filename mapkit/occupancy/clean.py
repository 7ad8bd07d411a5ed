"""`mapkit clean`: turn a SLAM occupancy map into a clean, axis-aligned map with a frame link.

Before the steps, the source image is read with thresholds chosen for cleaning
(:func:`mapkit.occupancy.steps.auto_thresholds`: a flat grey unknown background is never free and
clearly darker greys are walls, whatever the YAML thresholds say; ``thresholds="yaml"``
keeps map_server's reading). The pipeline then runs these steps in order, each on by default
and each switchable and tunable
through :class:`CleanOptions`; every step is a function of its own module that takes a
trinary :class:`~mapkit.occupancy.occmap.OccupancyMap` and returns the new map and a
:class:`~mapkit.occupancy.steps.StepReport`:

1. ``denoise`` (:func:`mapkit.occupancy.denoise.remove_noise`): specks, small holes, salt.
2. ``close_explicit`` (:func:`mapkit.occupancy.doors.close_segments`): segments the user names, in the
   **source** map frame.
3. ``deskew`` (:func:`mapkit.occupancy.deskew.deskew`): rotate so the dominant walls are axis-aligned;
   the cleaned frame is linked to the source frame by ``T_clean_source``.
4. ``close_doorways`` (:func:`mapkit.occupancy.doors.close_doorways`): wall gaps narrower than
   ``door_width_m`` that let scans out of the building.
5. ``leaks`` (:func:`mapkit.occupancy.denoise.remove_leaks`): free space outside the building becomes
   unknown; only the main free region(s) stay.
6. ``thicken`` (:func:`mapkit.occupancy.deskew.thicken_walls`): optional, off by default.
7. ``crop`` (:func:`mapkit.occupancy.deskew.crop_to_content`): crop to the content plus a margin.

The cleaned map's YAML keeps the provenance under a ``mapkit:`` key, which other
map_server readers ignore: the source file and its checksum, ``T_clean_source``
``[x_m, y_m, yaw_rad]`` (composed with the input's own link when the input was itself a
cleaned map, so it always refers to the original source frame) and the steps applied.
"""

from __future__ import annotations

import json
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

from mapkit import __version__
from mapkit.errors import MapFormatError, OutputExistsError, UsageError
from mapkit.fileio import atomic_write_bytes, atomic_write_text, check_writable, sha256_file
from mapkit.geometry import Pose2D
from mapkit.occupancy.denoise import remove_leaks, remove_noise
from mapkit.occupancy.deskew import crop_to_content, deskew, thicken_walls
from mapkit.occupancy.doors import Door, close_doorways, close_segments
from mapkit.occupancy.occmap import OccupancyMap, image_path_of, load_map, save_map
from mapkit.occupancy.steps import (
    StepReport,
    Thresholds,
    auto_thresholds,
    changed_pixels,
    reclassify,
    to_trinary,
)

__all__ = [
    "CleanOptions",
    "CleanOutputs",
    "CleanResult",
    "clean_map",
    "clean_map_file",
    "default_output_path",
    "source_link",
]

Segment = tuple[float, float, float, float]


@dataclass(frozen=True)
class CleanOptions:
    """Switches and parameters of the cleaning steps (lengths in m, areas in m², angles in deg)."""

    thresholds: str | tuple[float, float] = "auto"  # "auto", "yaml" or (occupied_thresh, free_thresh)
    denoise: bool = True
    speck_area_m2: float = 0.02  # occupied specks smaller than this are removed (see keep_free_specks)
    keep_free_specks: bool = True  # specks surrounded by free space are obstacles (legs, poles): kept
    hole_area_m2: float = 0.1  # unknown holes in free space / free islands in unknown smaller than this
    close_segments_m: tuple[Segment, ...] = ()  # x1, y1, x2, y2 in the source map frame
    deskew: bool = True
    deskew_deg: float | None = None  # force this wall angle instead of estimating it
    close_doorways: bool = True
    door_width_m: float = 1.0  # wall gaps narrower than this are doorways
    close_interior_doorways: bool = False  # also close doorways between rooms
    remove_leaks: bool = True
    leak_width_m: float = 0.6  # free passages narrower than this that lead outside are leaks
    min_region_area_m2: float = 4.0  # free regions smaller than this (and not the largest) are dropped
    thicken_m: float = 0.0  # grow walls by this much (0 = off)
    crop: bool = True
    crop_margin_m: float = 0.5

    def __post_init__(self) -> None:
        for name in (
            "speck_area_m2",
            "hole_area_m2",
            "door_width_m",
            "leak_width_m",
            "min_region_area_m2",
            "thicken_m",
            "crop_margin_m",
        ):
            value = getattr(self, name)
            if not value >= 0:
                raise UsageError(f"{name} must be >= 0, got {value}")
        if isinstance(self.thresholds, tuple):
            occ, free = self.thresholds
            if not (0.0 <= free < occ <= 1.0):
                raise UsageError(f"thresholds must satisfy 0 <= free < occupied <= 1, got {self.thresholds}")
        elif self.thresholds not in ("auto", "yaml"):
            raise UsageError(f"thresholds must be 'auto', 'yaml' or OCC,FREE, got {self.thresholds!r}")
        if self.deskew_deg is not None and not abs(self.deskew_deg) <= 45.0:
            raise UsageError(f"the forced deskew angle must lie in [-45, 45] degrees, got {self.deskew_deg}")


@dataclass(frozen=True)
class CleanResult:
    """The cleaned map and everything needed to trust it."""

    cleaned: OccupancyMap
    T_clean_source: Pose2D  # carries poses from the source map frame into the cleaned frame
    deskew_deg: float  # wall angle removed (map frame, degrees); 0 when deskew is off
    secondary_wall_deg: float | None  # a second wall direction that deskew could not align
    steps: tuple[StepReport, ...]
    doors: tuple[Door, ...]
    seconds: float
    options: CleanOptions = field(default_factory=CleanOptions)
    source_as_read: OccupancyMap | None = None  # the source with the thresholds cleaning read it with

    def report(self) -> dict[str, Any]:
        """The JSON report of ``mapkit clean``."""
        t = self.T_clean_source
        return {
            "tool": f"mapkit {__version__}",
            "source": str(self.cleaned.mapkit_meta.get("source", "")),
            "deskew_deg": self.deskew_deg,
            "secondary_wall_deg": self.secondary_wall_deg,
            "T_clean_source": [t.x_m, t.y_m, t.yaw_rad],
            "size_px": [self.cleaned.width_px, self.cleaned.height_px],
            "origin": [self.cleaned.origin.x_m, self.cleaned.origin.y_m, self.cleaned.origin.yaw_rad],
            "steps": [s.as_dict() for s in self.steps],
            "doors": [d.as_dict() for d in self.doors],
            "seconds": self.seconds,
            "options": asdict(self.options),
        }


def source_link(m: OccupancyMap) -> tuple[Pose2D, str | None]:
    """``(T_m_source, source)`` of a map: identity and ``None`` unless it was made by ``mapkit clean``."""
    meta = m.mapkit_meta
    if "T_clean_source" not in meta:
        return Pose2D(), None
    try:
        T = Pose2D.from_array([float(v) for v in meta["T_clean_source"]])
    except (TypeError, ValueError) as err:
        where = m.source_path or "map"
        raise MapFormatError(f"{where}: mapkit.T_clean_source must be 3 numbers [x, y, yaw]") from err
    source = meta.get("source")
    return T, str(source) if source is not None else None


def clean_map(source: OccupancyMap, options: CleanOptions | None = None) -> CleanResult:
    """Run the cleaning pipeline on ``source`` (any mode); see the module docstring."""
    opts = options or CleanOptions()
    t0 = time.perf_counter()
    steps: list[StepReport] = []
    m = to_trinary(source)
    chosen = _choose_thresholds(source, opts)
    if chosen is not None:
        read = reclassify(source, chosen)
        steps.append(StepReport("thresholds", changed_pixels(m, read), chosen.as_dict()))
        m = read
    as_read = m
    doors: list[Door] = []
    if opts.denoise:
        m, rep = remove_noise(
            m,
            speck_area_m2=opts.speck_area_m2,
            hole_area_m2=opts.hole_area_m2,
            keep_free_specks=opts.keep_free_specks,
        )
        steps.append(rep)
    if opts.close_segments_m:
        m, rep, closed = close_segments(m, opts.close_segments_m)
        steps.append(rep)
        doors.extend(closed)
    T_clean_input = Pose2D()
    deskew_deg = 0.0
    secondary: float | None = None
    if opts.deskew:
        m, T_clean_input, rep = deskew(m, opts.deskew_deg)
        steps.append(rep)
        deskew_deg = float(rep.details.get("deskew_deg", 0.0))
        sec = rep.details.get("secondary_wall_deg")
        secondary = None if sec is None else float(sec)
        # explicit segments were given (and reported) in the source frame; report them in the clean frame
        doors = [_door_to_frame(d, T_clean_input) for d in doors]
    if opts.close_doorways:
        m, rep, closed = close_doorways(
            m, door_width_m=opts.door_width_m, interior=opts.close_interior_doorways
        )
        steps.append(rep)
        doors.extend(closed)
    if opts.remove_leaks:
        m, rep = remove_leaks(m, leak_width_m=opts.leak_width_m, min_region_area_m2=opts.min_region_area_m2)
        steps.append(rep)
    if opts.thicken_m > 0:
        m, rep = thicken_walls(m, opts.thicken_m)
        steps.append(rep)
    if opts.crop:
        m, rep = crop_to_content(m, opts.crop_margin_m)
        steps.append(rep)
    if not m.free_mask.any():
        raise MapFormatError(f"{source.source_path or 'map'}: no free space left after cleaning")

    # Chain the frame link to the original source when the input was itself cleaned.
    T_input_source, original = source_link(source)
    T_clean_source = T_clean_input.compose(T_input_source)
    src_path = original or (str(source.source_path.resolve()) if source.source_path else None)
    meta: dict[str, Any] = {
        "source": src_path,
        "T_clean_source": [T_clean_source.x_m, T_clean_source.y_m, T_clean_source.yaw_rad],
        "deskew_deg": deskew_deg,
        "secondary_wall_deg": secondary,
        "steps": [s.name for s in steps],
        "doors_closed": len(doors),
        "tool": f"mapkit {__version__}",
    }
    if original is not None and source.source_path is not None:
        meta["parent"] = str(source.source_path.resolve())
    m = replace(m, mapkit_meta=meta, source_path=None)
    return CleanResult(
        cleaned=m,
        T_clean_source=T_clean_source,
        deskew_deg=deskew_deg,
        secondary_wall_deg=secondary,
        steps=tuple(steps),
        doors=tuple(doors),
        seconds=time.perf_counter() - t0,
        options=opts,
        source_as_read=as_read,
    )


def _choose_thresholds(source: OccupancyMap, opts: CleanOptions) -> Thresholds | None:
    if source.occupancy_p is None or opts.thresholds == "yaml":
        return None
    if isinstance(opts.thresholds, tuple):
        occ, free = opts.thresholds
        return Thresholds(float(occ), float(free), "given on the command line")
    return auto_thresholds(source)


def _door_to_frame(d: Door, T_new_old: Pose2D) -> Door:
    p = T_new_old.transform_points([[d.x1_m, d.y1_m], [d.x2_m, d.y2_m]])
    return replace(d, x1_m=float(p[0, 0]), y1_m=float(p[0, 1]), x2_m=float(p[1, 0]), y2_m=float(p[1, 1]))


def default_output_path(input_yaml: Path) -> Path:
    """``map.yaml -> map_clean.yaml`` beside the input."""
    return input_yaml.with_name(f"{input_yaml.stem}_clean.yaml")


@dataclass(frozen=True)
class CleanOutputs:
    """Files written by :func:`clean_map_file`."""

    yaml_path: Path
    image_path: Path
    report_path: Path
    picture_path: Path
    result: CleanResult


def clean_map_file(
    input_yaml: str | Path,
    output_yaml: str | Path | None = None,
    *,
    options: CleanOptions | None = None,
    report_path: str | Path | None = None,
    picture_path: str | Path | None = None,
    force: bool = False,
) -> CleanOutputs:
    """Load, clean and write a map: the map (YAML + PGM), a JSON report and a before/after PNG.

    Defaults: output ``<input>_clean.yaml`` beside the input, report ``<output>.json`` and
    picture ``<output>_before_after.png`` beside the output. Never writes over the input;
    refuses existing outputs unless ``force``. Nothing is written when cleaning fails.
    """
    from mapkit.occupancy.render import before_after_png

    src_yaml = Path(input_yaml)
    out_yaml = Path(output_yaml) if output_yaml is not None else default_output_path(src_yaml)
    if out_yaml.suffix not in (".yaml", ".yml"):
        raise UsageError(f"{out_yaml}: the output map needs a .yaml suffix")
    rep_path = Path(report_path) if report_path is not None else out_yaml.with_suffix(".json")
    pic_path = (
        Path(picture_path)
        if picture_path is not None
        else out_yaml.with_name(f"{out_yaml.stem}_before_after.png")
    )
    source = load_map(src_yaml)
    out_image = out_yaml.with_suffix(".pgm")
    inputs = {src_yaml.resolve()}
    if source.source_path is not None:
        inputs.add(image_path_of(src_yaml))
    for p in (out_yaml, out_image, rep_path, pic_path):
        if p.resolve() in inputs:
            raise OutputExistsError(f"{p}: refusing to write over the input map")
        check_writable(p, force=force)  # missing parent directories are made as it is written
    result = clean_map(source, options)
    meta = dict(result.cleaned.mapkit_meta)
    meta["source_sha256"] = sha256_file(image_path_of(src_yaml))
    cleaned = replace(result.cleaned, mapkit_meta=meta)
    result = replace(result, cleaned=cleaned)
    png = before_after_png(source, result)
    # Image first, YAML last: a complete YAML always points at a complete image.
    yaml_path, image_path = save_map(cleaned, out_yaml, force=force)
    atomic_write_text(rep_path, json.dumps(result.report(), indent=2) + "\n")
    atomic_write_bytes(pic_path, png)
    return CleanOutputs(yaml_path, image_path, rep_path, pic_path, result)


def parse_segment(text: str) -> Segment:
    """``"x1,y1,x2,y2"`` (metres) -> a segment; raises :class:`UsageError` otherwise."""
    parts = text.replace(" ", "").split(",")
    try:
        values = tuple(float(p) for p in parts)
    except ValueError:
        values = ()
    if len(values) != 4:
        raise UsageError(f"--close expects x1,y1,x2,y2 in metres, got {text!r}")
    return (values[0], values[1], values[2], values[3])


def load_segments(path: str | Path) -> list[Segment]:
    """Segments from a YAML file: a list of ``[x1, y1, x2, y2]`` or under a ``doors:`` key."""
    import yaml

    p = Path(path)
    try:
        doc = yaml.safe_load(p.read_text(encoding="utf-8"))
    except (OSError, yaml.YAMLError) as err:
        raise UsageError(f"{p}: cannot read door segments: {str(err).splitlines()[0]}") from err
    if isinstance(doc, dict):
        doc = doc.get("doors")
    if not isinstance(doc, list):
        raise UsageError(f"{p}: expected a list of [x1, y1, x2, y2] segments (optionally under 'doors:')")
    out: list[Segment] = []
    for item in doc:
        if (
            not isinstance(item, Sequence)
            or isinstance(item, str)
            or len(item) != 4
            or not all(isinstance(v, int | float) and not isinstance(v, bool) for v in item)
        ):
            raise UsageError(f"{p}: each door must be [x1, y1, x2, y2] in metres, got {item!r}")
        out.append((float(item[0]), float(item[1]), float(item[2]), float(item[3])))
    return out
