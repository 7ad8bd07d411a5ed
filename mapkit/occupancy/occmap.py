"""Occupancy maps in the ROS map_server format (YAML + image), as nav2_map_server defines it.

The grid
--------
:class:`OccupancyMap` holds the cells as ``nav_msgs/OccupancyGrid`` values in an
``int8`` array of shape ``(H, W)``: ``-1`` unknown, ``0`` free, ``100`` occupied, and
``1..99`` in-between values (``scale`` mode) or occupancy percentages (``raw`` mode).

The array is stored **in image order: row 0 is the top row of the image file**, which is
what OpenCV and the picture on screen use. ROS's OccupancyGrid stores row 0 at the bottom;
:meth:`OccupancyMap.to_ros_rows` flips it.

Pixels and metres
-----------------
One conversion, used everywhere (:meth:`OccupancyMap.grid_to_world` /
:meth:`OccupancyMap.world_to_grid`):

* Continuous image coordinates ``(u, v)`` in pixels: ``u`` grows to the right along a row
  (column index), ``v`` grows downwards (row index). Cell ``(row r, col c)`` covers
  ``c <= u < c + 1`` and ``r <= v < r + 1``; its centre is ``(c + 0.5, r + 0.5)``.
* The YAML ``origin [x, y, yaw]`` is ``T_map_grid``: the pose, in the map frame, of the
  **lower-left corner of the lower-left pixel** (image row ``H - 1``, column 0). In the
  grid frame a point is at ``x_grid = u * resolution_m`` and
  ``y_grid = (H - v) * resolution_m``; the map frame point is ``T_map_grid * p_grid``.
  A non-zero origin yaw rotates the whole image about that corner.

Reading follows ``nav2_map_server/src/map_io.cpp`` exactly: a pixel's shade is the mean of
its colour channels (plus alpha in trinary mode) on a 0..1 scale, occupancy is
``p = 1 - shade`` (``shade`` when ``negate``); occupied if ``p > occupied_thresh``, free if
``p < free_thresh``, else unknown (trinary) or ``rint(100 * (p - free) / (occ - free))``
(scale, where any transparency means unknown); raw mode stores ``round(255 * shade)`` when
it is in ``0..100`` and unknown otherwise.
"""

from __future__ import annotations

import io
import math
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Literal, cast

import numpy as np
import yaml
from numpy.typing import ArrayLike, NDArray

from mapkit.errors import MapFormatError, UsageError
from mapkit.fileio import atomic_write_bytes, atomic_write_text, check_writable
from mapkit.geometry import Pose2D, se2_inverse, se2_transform_points

__all__ = [
    "FREE",
    "MODES",
    "OCCUPIED",
    "UNKNOWN",
    "MapMode",
    "OccupancyMap",
    "classify_occupancy",
    "decode_pixels",
    "image_path_of",
    "imread_unchanged",
    "load_map",
    "save_map",
]

MapMode = Literal["trinary", "scale", "raw"]
MODES: tuple[MapMode, ...] = ("trinary", "scale", "raw")

UNKNOWN = -1
FREE = 0
OCCUPIED = 100

#: Thresholds ROS's map_saver writes; with them the saver's grey 205 reads back as unknown.
DEFAULT_OCCUPIED_THRESH = 0.65
DEFAULT_FREE_THRESH = 0.196

#: Pixel values map_saver writes in trinary mode.
TRINARY_PIXEL = {FREE: 254, OCCUPIED: 0, UNKNOWN: 205}

_QUANTUM_MAX = 65535.0  # GraphicsMagick Q16, which nav2's map_server reads images with


@dataclass(frozen=True, eq=False)
class OccupancyMap:
    """An occupancy grid with its map_server metadata.

    Attributes:
        grid: ``(H, W)`` int8 OccupancyGrid values, row 0 = top of the image.
        resolution_m: edge length of one cell in metres.
        origin: ``T_map_grid``, the map-frame pose of the lower-left corner of the image.
        occupied_thresh: map_server's occupied threshold in ``[0, 1]``.
        free_thresh: map_server's free threshold in ``[0, 1]``, below ``occupied_thresh``.
        mode: how the image encodes the grid: ``trinary``, ``scale`` or ``raw``.
        source_path: the YAML file the map was read from, if any.
        mapkit_meta: the ``mapkit:`` key of the YAML (provenance of cleaned maps).
        occupancy_p: ``(H, W)`` float32 occupancy probability ``p`` the image encodes before
            thresholding (map_server's ``occ``), NaN where transparency forces unknown; set by
            :func:`load_map` for trinary and scale maps, ``None`` otherwise. It lets cleaning
            re-threshold a map whose YAML thresholds misread it (:func:`mapkit.occupancy.steps.reclassify`).
            Any change of the grid (:meth:`with_grid`) drops it.
    """

    grid: NDArray[np.int8]
    resolution_m: float
    origin: Pose2D = field(default_factory=Pose2D)
    occupied_thresh: float = DEFAULT_OCCUPIED_THRESH
    free_thresh: float = DEFAULT_FREE_THRESH
    mode: MapMode = "trinary"
    source_path: Path | None = None
    mapkit_meta: Mapping[str, Any] = field(default_factory=dict)
    occupancy_p: NDArray[np.float32] | None = None

    def __post_init__(self) -> None:
        grid = np.asarray(self.grid)
        if grid.ndim != 2 or grid.shape[0] == 0 or grid.shape[1] == 0:
            raise ValueError(f"grid must be a non-empty 2-D array, got shape {grid.shape}")
        if grid.dtype != np.int8:
            if grid.size and (grid.min() < -1 or grid.max() > 100):
                raise ValueError("grid values must lie in -1..100")
            grid = grid.astype(np.int8)
        grid = np.ascontiguousarray(grid)
        grid.setflags(write=False)
        object.__setattr__(self, "grid", grid)
        _check_resolution(self.resolution_m, "resolution_m")
        _check_thresholds(self.occupied_thresh, self.free_thresh, "map")
        if self.mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {self.mode!r}")
        if self.occupancy_p is not None and np.shape(self.occupancy_p) != grid.shape:
            raise ValueError(f"occupancy_p must have the grid's shape {grid.shape}")

    # ------------------------------------------------------------------ shape
    @property
    def height_px(self) -> int:
        return int(self.grid.shape[0])

    @property
    def width_px(self) -> int:
        return int(self.grid.shape[1])

    @property
    def width_m(self) -> float:
        return self.width_px * self.resolution_m

    @property
    def height_m(self) -> float:
        return self.height_px * self.resolution_m

    @property
    def cell_area_m2(self) -> float:
        return self.resolution_m * self.resolution_m

    # ---------------------------------------------------------------- classes
    @property
    def free_mask(self) -> NDArray[np.bool_]:
        """``(H, W)`` cells that are free (raw mode: percentage below ``free_thresh``)."""
        if self.mode == "raw":
            g = self.grid.astype(np.int16)
            return (g >= 0) & (g < self.free_thresh * 100.0)
        return np.asarray(self.grid == FREE)

    @property
    def occupied_mask(self) -> NDArray[np.bool_]:
        """``(H, W)`` cells that are occupied (raw mode: above ``occupied_thresh``)."""
        if self.mode == "raw":
            return np.asarray(self.grid.astype(np.int16) > self.occupied_thresh * 100.0)
        return np.asarray(self.grid == OCCUPIED)

    @property
    def unknown_mask(self) -> NDArray[np.bool_]:
        """``(H, W)`` cells that are neither free nor occupied."""
        return ~(self.free_mask | self.occupied_mask)

    # ------------------------------------------------------- pixels <-> metres
    def grid_to_world(self, uv: ArrayLike) -> NDArray[np.float64]:
        """Continuous image coordinates ``(..., 2)`` ``[u, v]`` (px) -> map frame ``(..., 2)`` (m)."""
        uv_a = np.asarray(uv, dtype=np.float64)
        p_grid = np.stack(
            [uv_a[..., 0] * self.resolution_m, (self.height_px - uv_a[..., 1]) * self.resolution_m],
            axis=-1,
        )
        return se2_transform_points(self.origin.as_array(), p_grid)

    def world_to_grid(self, points_xy: ArrayLike) -> NDArray[np.float64]:
        """Map frame points ``(..., 2)`` (m) -> continuous image coordinates ``(..., 2)`` ``[u, v]``."""
        p_grid = se2_transform_points(se2_inverse(self.origin.as_array()), points_xy)
        u = p_grid[..., 0] / self.resolution_m
        v = self.height_px - p_grid[..., 1] / self.resolution_m
        return np.stack([u, v], axis=-1)

    def world_to_cell(self, points_xy: ArrayLike) -> tuple[NDArray[np.intp], NDArray[np.intp]]:
        """Map frame points ``(..., 2)`` -> integer ``(rows, cols)`` of the cells holding them.

        Indices may lie outside the grid; check with :meth:`in_bounds`.
        """
        uv = np.floor(self.world_to_grid(points_xy)).astype(np.intp)
        return uv[..., 1], uv[..., 0]

    def cell_centers_world(self, rows: ArrayLike, cols: ArrayLike) -> NDArray[np.float64]:
        """Map frame ``(..., 2)`` centres of cells ``(rows, cols)``."""
        r = np.asarray(rows, dtype=np.float64)
        c = np.asarray(cols, dtype=np.float64)
        return self.grid_to_world(np.stack(np.broadcast_arrays(c + 0.5, r + 0.5), axis=-1))

    def in_bounds(self, rows: ArrayLike, cols: ArrayLike) -> NDArray[np.bool_]:
        r = np.asarray(rows)
        c = np.asarray(cols)
        return np.asarray((r >= 0) & (r < self.height_px) & (c >= 0) & (c < self.width_px))

    # ---------------------------------------------------------------- helpers
    def with_grid(self, grid: ArrayLike, **changes: Any) -> OccupancyMap:
        """A copy with a new grid (and any other fields changed); drops ``occupancy_p``."""
        changes.setdefault("occupancy_p", None)
        return replace(self, grid=np.asarray(grid), **changes)

    def to_ros_rows(self) -> NDArray[np.int8]:
        """The grid with row 0 at the bottom, as ``nav_msgs/OccupancyGrid.data`` orders it."""
        return np.ascontiguousarray(self.grid[::-1])

    @classmethod
    def from_masks(
        cls,
        free: NDArray[np.bool_],
        occupied: NDArray[np.bool_],
        resolution_m: float,
        origin: Pose2D | None = None,
        **kwargs: Any,
    ) -> OccupancyMap:
        """A trinary map from ``(H, W)`` masks; cells in neither are unknown, occupied wins."""
        grid = np.full(free.shape, UNKNOWN, dtype=np.int8)
        grid[free] = FREE
        grid[occupied] = OCCUPIED
        return cls(grid=grid, resolution_m=resolution_m, origin=origin or Pose2D(), **kwargs)


# ============================================================== validation


def _is_number(value: object) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool)


def _check_resolution(value: object, where: str) -> None:
    if not _is_number(value) or not math.isfinite(cast(float, value)) or cast(float, value) <= 0:
        raise ValueError(f"{where}: resolution must be a number > 0, got {value!r}")


def _check_thresholds(occupied: object, free: object, where: str) -> None:
    for name, v in (("occupied_thresh", occupied), ("free_thresh", free)):
        if not _is_number(v) or not 0.0 <= cast(float, v) <= 1.0:
            raise ValueError(f"{where}: {name} must be a number in [0, 1], got {v!r}")
    if cast(float, free) >= cast(float, occupied):
        raise ValueError(f"{where}: free_thresh ({free}) must be smaller than occupied_thresh ({occupied})")


# ================================================================= reading


@dataclass(frozen=True)
class _MapYaml:
    image_path: Path
    resolution_m: float
    origin: Pose2D
    occupied_thresh: float
    free_thresh: float
    mode: MapMode
    negate: bool
    mapkit_meta: Mapping[str, Any]


def _read_yaml(yaml_path: Path) -> _MapYaml:
    where = str(yaml_path)
    if not yaml_path.exists():
        raise MapFormatError(f"{where}: no such file")
    if yaml_path.is_dir():
        raise MapFormatError(f"{where}: is a directory, expected a map YAML file")
    try:
        doc = yaml.safe_load(yaml_path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError) as err:
        raise MapFormatError(f"{where}: cannot read: {err}") from err
    except yaml.YAMLError as err:
        msg = str(err).replace("\n", " ")
        raise MapFormatError(f"{where}: not valid YAML: {msg}") from err
    if not isinstance(doc, dict):
        raise MapFormatError(f"{where}: expected a YAML mapping of map_server keys, got {type(doc).__name__}")

    def need(key: str) -> Any:
        if key not in doc:
            raise MapFormatError(f"{where}: missing key '{key}'")
        return doc[key]

    image = need("image")
    if not isinstance(image, str) or not image.strip():
        raise MapFormatError(f"{where}: 'image' must be a non-empty file name, got {image!r}")
    resolution = need("resolution")
    if not _is_number(resolution) or not math.isfinite(resolution) or resolution <= 0:
        raise MapFormatError(f"{where}: 'resolution' must be a number > 0, got {resolution!r}")
    origin = need("origin")
    if (
        not isinstance(origin, list)
        or len(origin) != 3
        or not all(_is_number(v) and math.isfinite(v) for v in origin)
    ):
        raise MapFormatError(f"{where}: 'origin' must be a list of 3 numbers [x, y, yaw], got {origin!r}")
    occupied = need("occupied_thresh")
    free = need("free_thresh")
    try:
        _check_thresholds(occupied, free, where)
    except ValueError as err:
        raise MapFormatError(str(err)) from err
    mode = doc.get("mode", "trinary")
    if mode not in MODES:
        raise MapFormatError(f"{where}: 'mode' must be one of {', '.join(MODES)}, got {mode!r}")
    negate = doc.get("negate", 0)
    if isinstance(negate, bool):
        negate_b = negate
    elif isinstance(negate, int) and negate in (0, 1):
        negate_b = bool(negate)
    else:
        raise MapFormatError(f"{where}: 'negate' must be 0, 1, true or false, got {negate!r}")
    meta = doc.get("mapkit", {})
    if not isinstance(meta, dict):
        raise MapFormatError(f"{where}: 'mapkit' must be a mapping, got {type(meta).__name__}")
    image_path = Path(image)
    if not image_path.is_absolute():
        image_path = yaml_path.parent / image_path
    return _MapYaml(
        image_path=image_path,
        resolution_m=float(resolution),
        origin=Pose2D(float(origin[0]), float(origin[1]), float(origin[2])),
        occupied_thresh=float(occupied),
        free_thresh=float(free),
        mode=cast(MapMode, mode),
        negate=negate_b,
        mapkit_meta=meta,
    )


def _read_image_channels(
    image_path: Path, yaml_path: Path
) -> tuple[NDArray[np.float64], NDArray[np.float64] | None]:
    """Read an image as GraphicsMagick Q16 quantums.

    Returns ``(rgb, alpha)``: ``rgb`` of shape ``(H, W, 3)`` and ``alpha`` ``(H, W)`` or
    ``None``, both in ``0..65535`` (alpha 65535 = opaque), as float64.
    """
    where = f"{yaml_path}: image {image_path}"
    if not image_path.parent.is_dir():
        raise MapFormatError(f"{where}: directory {image_path.parent} does not exist")
    if not image_path.is_file():
        raise MapFormatError(f"{where}: no such file")
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(image_path) as im:
            im.load()
            pixels, alpha = _pil_channels(im)
    except UnidentifiedImageError:
        pixels, alpha = _cv2_channels(image_path, where)
    except (OSError, ValueError, SyntaxError, Image.DecompressionBombError) as err:
        raise MapFormatError(f"{where}: cannot decode ({err})") from err
    if pixels.shape[0] == 0 or pixels.shape[1] == 0:
        raise MapFormatError(f"{where}: image has zero size")
    return pixels, alpha


def _pil_channels(im: Any) -> tuple[NDArray[np.float64], NDArray[np.float64] | None]:
    mode = im.mode
    if mode == "1":
        im = im.convert("L")
        mode = "L"
    if mode == "P":
        im = im.convert("RGBA" if "transparency" in im.info else "RGB")
        mode = im.mode
    if mode in ("I;16", "I;16B", "I;16L", "I"):
        a = np.asarray(im, dtype=np.float64)
        a = np.clip(a, 0, _QUANTUM_MAX)
        return np.repeat(a[..., None], 3, axis=-1), None
    if mode == "PA":
        im = im.convert("RGBA")
        mode = "RGBA"
    if mode not in ("L", "LA", "RGB", "RGBA"):
        im = im.convert("RGB")
        mode = "RGB"
    a = np.asarray(im, dtype=np.float64) * 257.0  # 8-bit -> Q16 quantum
    if mode == "L":
        return np.repeat(a[..., None], 3, axis=-1), None
    if mode == "LA":
        return np.repeat(a[..., :1], 3, axis=-1), a[..., 1]
    if mode == "RGB":
        return a, None
    return a[..., :3], a[..., 3]


def imread_unchanged(path: str | Path) -> NDArray[Any] | None:
    """``cv2.imread(path, IMREAD_UNCHANGED)`` without OpenCV's log lines; ``None`` if unreadable."""
    import cv2

    previous = cv2.utils.logging.getLogLevel()
    cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_SILENT)
    try:
        img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    finally:
        cv2.utils.logging.setLogLevel(previous)
    return None if img is None else np.asarray(img)


def _cv2_channels(image_path: Path, where: str) -> tuple[NDArray[np.float64], NDArray[np.float64] | None]:
    raw = imread_unchanged(image_path)
    if raw is None:
        raise MapFormatError(f"{where}: not an image format mapkit can read")
    scale = 1.0 if raw.dtype == np.uint16 else 257.0
    a = np.asarray(raw, dtype=np.float64) * scale
    if a.ndim == 2:
        return np.repeat(a[..., None], 3, axis=-1), None
    if a.shape[2] == 4:
        return a[..., 2::-1], a[..., 3]  # BGRA -> RGB, A
    return a[..., 2::-1], None


def pixel_shade(
    rgb_quantum: NDArray[np.float64], alpha_quantum: NDArray[np.float64] | None, *, mode: MapMode
) -> NDArray[np.float64]:
    """map_server's brightness of each pixel in 0..1: the mean of R, G, B (and alpha in trinary mode)."""
    channels = [rgb_quantum[..., 0], rgb_quantum[..., 1], rgb_quantum[..., 2]]
    if mode == "trinary" and alpha_quantum is not None:
        channels.append(alpha_quantum)
    total = np.zeros(rgb_quantum.shape[:2], dtype=np.float64)
    for c in channels:
        total = total + c
    return np.asarray((total / len(channels)) / _QUANTUM_MAX, dtype=np.float64)


def classify_occupancy(
    occ: NDArray[np.float64],
    alpha_quantum: NDArray[np.float64] | None,
    *,
    mode: MapMode,
    occupied_thresh: float,
    free_thresh: float,
) -> NDArray[np.int8]:
    """map_server's thresholds on occupancy probabilities ``(H, W)`` -> ``(H, W)`` int8 (trinary/scale)."""
    out = np.full(occ.shape, UNKNOWN, dtype=np.int8)
    occupied = occupied_thresh < occ
    free = occ < free_thresh
    out[occupied] = OCCUPIED
    out[free & ~occupied] = FREE
    if mode == "scale":
        between = ~occupied & ~free & np.isfinite(occ)
        scaled = np.rint((occ - free_thresh) / (occupied_thresh - free_thresh) * 100.0)
        out[between] = scaled[between].astype(np.int8)
        if alpha_quantum is not None:
            out[alpha_quantum != _QUANTUM_MAX] = UNKNOWN
    return out


def decode_pixels(
    rgb_quantum: NDArray[np.float64],
    alpha_quantum: NDArray[np.float64] | None,
    *,
    mode: MapMode,
    negate: bool,
    occupied_thresh: float,
    free_thresh: float,
) -> NDArray[np.int8]:
    """map_server's pixel rule: Q16 quantums ``(H, W, 3)`` (+ alpha ``(H, W)``) -> ``(H, W)`` int8."""
    shade = pixel_shade(rgb_quantum, alpha_quantum, mode=mode)
    if mode == "raw":
        out = np.full(shade.shape, UNKNOWN, dtype=np.int8)
        percent = np.floor(shade * 255.0 + 0.5)  # std::round for non-negative values
        ok = (percent >= 0) & (percent <= 100)
        out[ok] = percent[ok].astype(np.int8)
        return out
    occ = shade if negate else 1.0 - shade
    return classify_occupancy(
        occ, alpha_quantum, mode=mode, occupied_thresh=occupied_thresh, free_thresh=free_thresh
    )


def image_path_of(yaml_path: str | Path) -> Path:
    """The resolved image file a map YAML names (the YAML is validated as by :func:`load_map`)."""
    return _read_yaml(Path(yaml_path)).image_path.resolve()


def load_map(yaml_path: str | Path) -> OccupancyMap:
    """Read a map_server map (YAML + image). Raises :class:`MapFormatError` on bad input."""
    yaml_path = Path(yaml_path)
    meta = _read_yaml(yaml_path)
    rgb, alpha = _read_image_channels(meta.image_path, yaml_path)
    grid = decode_pixels(
        rgb,
        alpha,
        mode=meta.mode,
        negate=meta.negate,
        occupied_thresh=meta.occupied_thresh,
        free_thresh=meta.free_thresh,
    )
    occupancy_p: NDArray[np.float32] | None = None
    if meta.mode != "raw":
        shade = pixel_shade(rgb, alpha, mode=meta.mode)
        p = (shade if meta.negate else 1.0 - shade).astype(np.float32)
        if meta.mode == "scale" and alpha is not None:
            p[alpha != _QUANTUM_MAX] = np.nan
        occupancy_p = p
    return OccupancyMap(
        grid=grid,
        resolution_m=meta.resolution_m,
        origin=meta.origin,
        occupied_thresh=meta.occupied_thresh,
        free_thresh=meta.free_thresh,
        mode=meta.mode,
        source_path=yaml_path,
        mapkit_meta=meta.mapkit_meta,
        occupancy_p=occupancy_p,
    )


# ================================================================= writing


def _grey_lut(mode: MapMode, occupied_thresh: float, free_thresh: float) -> NDArray[np.int8]:
    """What map_server reads for each opaque 8-bit grey level 0..255 (negate 0)."""
    levels = np.arange(256, dtype=np.float64)[None, :, None] * 257.0
    rgb = np.repeat(levels, 3, axis=-1)
    decoded = decode_pixels(
        rgb, None, mode=mode, negate=False, occupied_thresh=occupied_thresh, free_thresh=free_thresh
    )
    return np.asarray(decoded[0], dtype=np.int8)


def _pixel_for_values(m: OccupancyMap, preferred: dict[int, int]) -> NDArray[np.int16]:
    """For each grid value -1..100 (index value + 1), an opaque grey level that reads back as it.

    Prefers the level map_saver would write (``preferred``), else the nearest level that
    decodes to the value; ``-2`` where no grey level does.
    """
    lut = _grey_lut(m.mode, m.occupied_thresh, m.free_thresh).astype(np.int16)
    table = np.full(102, -2, dtype=np.int16)
    levels = np.arange(256)
    for value in range(-1, 101):
        pref = preferred.get(value)
        if pref is None:
            continue
        hits = levels[lut == value]
        if hits.size:
            table[value + 1] = hits[np.argmin(np.abs(hits - pref))]
    return table


def encode_image(m: OccupancyMap) -> tuple[NDArray[np.uint8], str]:
    """The image map_saver would write for ``m`` in its mode, chosen to read back identically.

    Returns ``(pixels, pil_mode)``: ``(H, W)`` grey (``L``) for trinary and raw, ``(H, W, 2)``
    grey + alpha (``LA``) for scale, where unknown cells are transparent.
    """
    grid = m.grid.astype(np.int16)
    if m.mode == "raw":
        pixels = np.where((grid >= 0) & (grid <= 100), grid, 255).astype(np.uint8)
        return pixels, "L"
    if m.mode == "trinary":
        preferred = {
            FREE: TRINARY_PIXEL[FREE],
            OCCUPIED: TRINARY_PIXEL[OCCUPIED],
            UNKNOWN: TRINARY_PIXEL[UNKNOWN],
        }
    else:
        preferred = {v: round((100 - v) / 100 * 255) for v in range(0, 101)}
    table = _pixel_for_values(m, preferred)
    if m.mode == "scale":
        table[0] = 128  # unknown: transparent mid grey, as map_saver writes it
    present = np.unique(grid)
    missing = [int(v) for v in present if table[v + 1] < 0]
    if missing:
        raise MapFormatError(
            f"cannot write a {m.mode} map with occupied_thresh={m.occupied_thresh} and "
            f"free_thresh={m.free_thresh}: no grey level reads back as value(s) {missing}"
        )
    grey = table[grid + 1].astype(np.uint8)
    if m.mode == "trinary":
        return grey, "L"
    alpha = np.where(grid == UNKNOWN, 0, 255).astype(np.uint8)
    return np.stack([grey, alpha], axis=-1), "LA"


def _yaml_text(m: OccupancyMap, image_name: str) -> str:
    doc: dict[str, Any] = {
        "image": image_name,
        "mode": m.mode,
        "resolution": float(m.resolution_m),
        "origin": [float(m.origin.x_m), float(m.origin.y_m), float(m.origin.yaw_rad)],
        "negate": 0,
        "occupied_thresh": float(m.occupied_thresh),
        "free_thresh": float(m.free_thresh),
    }
    if m.mapkit_meta:
        doc["mapkit"] = _plain(m.mapkit_meta)
    return yaml.safe_dump(doc, sort_keys=False, default_flow_style=None)


def _plain(value: Any) -> Any:
    """Convert numpy scalars/arrays and tuples inside metadata to plain YAML types."""
    if isinstance(value, Mapping):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_plain(v) for v in value]
    if isinstance(value, np.ndarray):
        return _plain(value.tolist())
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, Path):
        return str(value)
    return value


def save_map(
    m: OccupancyMap,
    yaml_path: str | Path,
    *,
    image_format: str | None = None,
    force: bool = False,
) -> tuple[Path, Path]:
    """Write ``m`` as ``yaml_path`` + an image beside it; returns ``(yaml_path, image_path)``.

    The image is PGM for trinary and raw maps and PNG (grey + alpha) for scale maps, unless
    ``image_format`` (``pgm``, ``png`` or ``bmp``) says otherwise. Both files are written
    atomically, the image first, so a complete YAML always points at a complete image.
    Refuses to overwrite existing files unless ``force``.
    """
    yaml_path = Path(yaml_path)
    fmt = (image_format or ("png" if m.mode == "scale" else "pgm")).lower()
    if fmt not in ("pgm", "png", "bmp"):
        raise UsageError(f"image format must be pgm, png or bmp, got {fmt!r}")
    pixels, pil_mode = encode_image(m)
    if pil_mode == "LA" and fmt != "png":
        raise UsageError(f"a scale-mode map needs transparency: save it as png, not {fmt}")
    image_path = yaml_path.with_suffix(f".{fmt}")
    if image_path == yaml_path:
        raise UsageError(f"{yaml_path}: the map YAML needs a .yaml suffix")
    for p in (yaml_path, image_path):
        check_writable(p, force=force)
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(pixels).save(buf, format={"pgm": "PPM", "png": "PNG", "bmp": "BMP"}[fmt])
    atomic_write_bytes(image_path, buf.getvalue())
    atomic_write_text(yaml_path, _yaml_text(m, image_path.name))
    return yaml_path, image_path
