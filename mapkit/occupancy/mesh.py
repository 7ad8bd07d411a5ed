"""``mapkit import-mesh``: a 3D model sliced at the scanner's height into an occupancy map.

The route from a building model to a trained localizer without driving a robot: the plane
``z = height`` cuts the model's triangles into 2D segments, the segments become walls, the
rooms they enclose become free space and everything connected to the map's edge stays
unknown (see ``docs/import_mesh.md`` for the choices and why).

Steps (all vectorized numpy/OpenCV; no per-pixel or per-triangle Python loops):

1. **Read** the file with ``open3d.io.read_triangle_mesh`` (OBJ, PLY, STL, OFF, glTF/GLB; open3d
   is imported inside :func:`read_mesh` only). Identical vertices are merged, so files that
   repeat a vertex per face (STL always does) have shared edges. ``scale`` turns model units
   into metres; ``up="y"`` turns a Y-up model (glTF, many OBJ exporters) into the map's Z-up
   frame: ``(x, y, z)_model -> (x, -z, y)``.
2. **Cut**: every triangle with vertices on both sides of the plane (a vertex counts as above
   when ``z >= height``) crosses it along exactly two edges; the two crossing points form a
   segment, oriented so that the triangle's front side (its normal, from the vertex order)
   lies to the segment's right.
3. **Solids**: the segments form outlines, linked through the mesh edges they cross. An
   outline in which every crossed edge has as many segments going in as out is closed and
   consistently oriented; the cells inside it with a positive winding number (inside a body
   whose faces point outwards: a wall, a pillar, a cupboard) are occupied. Open outlines
   (single-sided walls, broken furniture) and inconsistently oriented ones only draw their
   lines. Inward-facing shells (a scanned room) have winding -1 and stay empty.
4. **Lines**: every segment is drawn one cell thick (8-connected), so surfaces thinner than a
   cell still block the 4-connected flood fill of step 5.
5. **Floor**: upward-facing triangles (normal within 30 degrees of +z) lying wholly below the
   plane and at most ``floor_band_m`` under it are the walkable floor; their union is
   rasterized (cell centres inside, the same winding scanline as step 3) and kept inside the
   cut's extent (the walls' bounding box), so a ground plane or terrain around the building
   never counts.
6. **Free**: the 4-connected regions of non-occupied cells. A region with floor under it is
   free where the floor is, whether the walls enclose it or not (a building with an open
   outside door keeps its inside and nothing of the outside). A region without floor keeps
   the rule for models without floors: free when the walls enclose it (it touches no image
   border), unknown otherwise. With seeds, only the regions holding a seed are considered.

The grid covers the segments' XY bounding box plus ``margin_m`` and one cell, with cell edges
on multiples of ``resolution_m`` in the model frame, and the YAML origin is that corner
(yaw 0): the map frame is the model's XY frame.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Literal

import cv2
import numpy as np
from numpy.typing import NDArray

from mapkit.errors import MapkitError, OutputExistsError, UsageError
from mapkit.fileio import check_writable, sha256_file
from mapkit.geometry import Pose2D
from mapkit.occupancy.occmap import FREE, OCCUPIED, UNKNOWN, OccupancyMap, save_map

__all__ = [
    "DEFAULT_FLOOR_BAND_M",
    "DEFAULT_MAX_CELLS",
    "MESH_SUFFIXES",
    "MeshError",
    "MeshImport",
    "MeshSlice",
    "UpAxis",
    "cut_mesh",
    "default_output_path",
    "import_mesh_file",
    "read_mesh",
    "slice_mesh",
]

UpAxis = Literal["z", "y"]
HeightFrom = Literal["origin", "lowest"]

#: File name endings Open3D reads triangle meshes from.
MESH_SUFFIXES = (".obj", ".ply", ".stl", ".off", ".glb", ".gltf")

#: Default depth of the floor band: upward-facing surfaces at most this far below the plane
#: (and wholly below it) are floor; 0 ignores floors (every model is read by its walls alone).
DEFAULT_FLOOR_BAND_M = 2.0

#: A triangle is floor when its normal is within this angle of +z (ramps up to 30 degrees).
FLOOR_MAX_TILT_RAD = math.radians(30.0)

#: Grids larger than this are refused before any allocation (100 M cells: 100 MB as int8,
#: about 1 GB of working arrays while filling).
DEFAULT_MAX_CELLS = 100_000_000

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]

_SHIFT = 4  # cv2 fixed-point bits for sub-cell segment end points
_E0 = np.array([0, 1, 2])  # the triangle's edges: (0, 1), (1, 2), (2, 0)
_E1 = np.array([1, 2, 0])


class MeshError(MapkitError):
    """A mesh file that cannot be read, or that holds no triangles."""


@dataclass(frozen=True)
class MeshSlice:
    """The map a plane cut through a mesh gives, and what went into it.

    Attributes:
        map: the trinary occupancy map; its frame is the mesh's XY frame.
        plane_z_m: height of the cutting plane in the (scaled, Z-up) mesh frame.
        triangles: triangles in the mesh (after dropping degenerate ones).
        z_range_m: ``(lowest, highest)`` vertex z in the (scaled, Z-up) mesh frame.
        segments: triangles the plane crosses, one segment each.
        filled_segments: segments of closed, consistently oriented outlines (solid inside).
        open_segments: segments of open or inconsistently oriented outlines (line only).
        free_regions: 4-connected free regions in the map.
        floor_triangles: upward-facing triangles counted as floor (0: no floor, the walls'
            rule alone).
        floor_regions: free regions whose free space came from the floor under them.
    """

    map: OccupancyMap
    plane_z_m: float
    triangles: int
    z_range_m: tuple[float, float]
    segments: int
    filled_segments: int
    open_segments: int
    free_regions: int
    floor_triangles: int = 0
    floor_regions: int = 0


@dataclass(frozen=True)
class MeshImport:
    """What :func:`import_mesh_file` wrote."""

    yaml_path: Path
    image_path: Path
    result: MeshSlice = field(repr=False)


# ================================================================= reading


def read_mesh(path: str | Path) -> tuple[FloatArray, IntArray]:
    """Read a triangle mesh file with Open3D: ``(vertices (N, 3) float64, triangles (M, 3) int64)``.

    Raises :class:`MeshError` (one line) for a missing file, an unknown format, a file Open3D
    cannot read, or one without triangles (a point cloud, an empty scene).
    """
    p = Path(path)
    if not p.exists():
        raise MeshError(f"{p}: no such file")
    if p.is_dir():
        raise MeshError(f"{p}: is a directory, expected a mesh file")
    if p.suffix.lower() not in MESH_SUFFIXES:
        known = ", ".join(MESH_SUFFIXES)
        raise MeshError(f"{p}: unknown mesh format {p.suffix or '(no suffix)'!r}, expected one of {known}")
    try:
        import open3d as o3d
    except (ImportError, OSError) as err:  # the wheel needs libusb-1.0 and libGL
        raise MeshError(f"{p}: reading meshes needs open3d, which cannot be imported: {err}") from None
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        mesh = o3d.io.read_triangle_mesh(p)
    vertices = np.asarray(mesh.vertices, dtype=np.float64)
    triangles = np.asarray(mesh.triangles, dtype=np.int64)
    if triangles.shape[0] == 0:
        what = f"{vertices.shape[0]} vertices but no triangles" if vertices.shape[0] else "nothing"
        raise MeshError(f"{p}: not a readable triangle mesh (Open3D read {what})")
    return vertices, triangles


def _mesh_arrays(source: str | Path | Any) -> tuple[FloatArray, IntArray, str]:
    """``(vertices, triangles, description)`` of a path, an Open3D ``TriangleMesh`` or a
    ``(vertices (N, 3), triangles (M, 3))`` pair."""
    if isinstance(source, str | Path):
        v_any, f_any = read_mesh(source)
        desc = str(source)
    elif isinstance(source, tuple) and len(source) == 2:
        v_any, f_any = source
        desc = "mesh arrays"
    elif hasattr(source, "vertices") and hasattr(source, "triangles"):
        v_any, f_any = source.vertices, source.triangles
        desc = "mesh"
    else:
        raise TypeError(
            f"expected a mesh path, an open3d TriangleMesh or (vertices, triangles), got {source!r}"
        )
    v = np.asarray(v_any, dtype=np.float64)
    f = np.asarray(f_any)
    if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3:
        raise MeshError(f"{desc}: expected vertices (N, 3) and triangles (M, 3), got {v.shape} and {f.shape}")
    if f.shape[0] == 0:
        raise MeshError(f"{desc}: no triangles")
    if not np.issubdtype(f.dtype, np.integer) or f.min() < 0 or f.max() >= v.shape[0]:
        raise MeshError(f"{desc}: triangle indices must be whole numbers in 0..{v.shape[0] - 1}")
    if not np.isfinite(v).all():
        raise MeshError(f"{desc}: vertices must be finite")
    return v, f.astype(np.int64), desc


def _to_map_frame(vertices: FloatArray, up: UpAxis, scale: float) -> FloatArray:
    """``(N, 3)`` model vertices -> metres in a Z-up frame (``up="y"``: ``(x, y, z) -> (x, -z, y)``,
    a right-handed quarter turn about x)."""
    v = vertices * scale
    if up == "y":
        v = np.stack([v[:, 0], -v[:, 2], v[:, 1]], axis=1)
    return v


def _weld(vertices: FloatArray, triangles: IntArray) -> tuple[FloatArray, IntArray]:
    """Merge identical vertices and drop triangles that repeat a vertex."""
    unique, inverse = np.unique(vertices, axis=0, return_inverse=True)
    f = inverse.reshape(-1)[triangles]
    keep = (f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 2] != f[:, 0])
    return unique, f[keep]


# ===================================================================== cut


def cut_mesh(vertices: FloatArray, triangles: IntArray, plane_z_m: float) -> tuple[FloatArray, IntArray]:
    """Intersect triangles with the plane ``z = plane_z_m``.

    Args:
        vertices: ``(N, 3)`` Z-up vertices in metres, identical vertices merged.
        triangles: ``(M, 3)`` vertex indices.

    Returns:
        ``points_m`` ``(K, 2, 2)``: each crossing triangle's segment ``[[x0, y0], [x1, y1]]``,
        oriented so that the triangle's front side (normal by the right-hand rule over its
        vertex order) lies to the right of start -> end; and ``nodes`` ``(K, 2)``: an id of
        the mesh edge each end point lies on (the same id where two triangles share the edge).
    """
    d = vertices[:, 2] - plane_z_m  # (N,)
    above = d >= 0.0
    tri_above = above[triangles]  # (M, 3)
    crosses = tri_above[:, _E0] != tri_above[:, _E1]  # (M, 3): 0 or 2 per triangle
    hit = crosses.any(axis=1)
    f = triangles[hit]
    crosses = crosses[hit]
    k = f.shape[0]
    if k == 0:
        return np.zeros((0, 2, 2)), np.zeros((0, 2), dtype=np.int64)
    # every edge from its lower vertex index to its higher one, so that two triangles sharing
    # an edge compute the same crossing point, bit for bit
    a = np.minimum(f[:, _E0], f[:, _E1])  # (K, 3)
    b = np.maximum(f[:, _E0], f[:, _E1])
    da, db = d[a], d[b]
    denom = np.where(crosses, da - db, 1.0)
    t = np.where(crosses, da / denom, 0.0)
    pa, pb = vertices[a, :2], vertices[b, :2]  # (K, 3, 2)
    pts = pa + t[..., None] * (pb - pa)
    key = a * np.int64(vertices.shape[0]) + b  # (K, 3)
    # orient by topology, not geometry (a segment through a vertex on the plane has no length):
    # the lone vertex i (on its own side) joins the crossing edges i (i -> i+1) and i-1 (i-1 -> i);
    # with the vertex order counter-clockwise about the normal, the segment runs from edge i to
    # edge i-1 when the lone vertex is above the plane and back when it is below
    rows = np.arange(k)
    lone = (np.argmin(crosses, axis=1) + 2) % 3  # the edge that does not cross is i+1
    first, second = lone, (lone + 2) % 3
    up = tri_above[hit][rows, lone]
    start = np.where(up, first, second)
    end = np.where(up, second, first)
    seg = np.stack([pts[rows, start], pts[rows, end]], axis=1)  # (K, 2, 2)
    ends = np.stack([key[rows, start], key[rows, end]], axis=1)  # (K, 2)
    _, node = np.unique(ends, return_inverse=True)
    return seg, node.reshape(k, 2).astype(np.int64)


def _component_labels(start: IntArray, end: IntArray, n_nodes: int) -> IntArray:
    """``(n_nodes,)`` connected-component label (its smallest node id) of every node of the
    graph with edges ``start[i] - end[i]``: min-label propagation with pointer jumping."""
    lab = np.arange(n_nodes, dtype=np.int64)
    while True:
        m = np.minimum(lab[start], lab[end])
        new = lab.copy()
        np.minimum.at(new, start, m)
        np.minimum.at(new, end, m)
        np.minimum.at(new, lab, new.copy())  # an old label takes the smallest one now pointing at it
        while True:  # labels are nodes of the same component with a smaller id: jump to the root
            jumped = new[new]
            if np.array_equal(jumped, new):
                break
            new = jumped
        if np.array_equal(new, lab):
            return lab
        lab = new


def _closed_segments(nodes: IntArray) -> BoolArray:
    """``(K,)`` segments whose outline is closed and consistently oriented: every node of the
    component has as many segments starting as ending there."""
    start, end = nodes[:, 0], nodes[:, 1]
    n = int(nodes.max()) + 1
    lab = _component_labels(start, end, n)
    unbalanced = np.bincount(start, minlength=n) != np.bincount(end, minlength=n)
    bad_component = np.bincount(lab[unbalanced], minlength=n) > 0
    return np.asarray(~bad_component[lab[start]])


# ============================================================== rasterizing


def _solid_cells(seg_g: FloatArray, height_px: int, width_px: int) -> BoolArray:
    """``(H, W)`` cells (image order) whose centre has a positive winding number with respect
    to the closed oriented segments ``seg_g`` ``(K, 2, 2)`` given in grid cells (``x`` right,
    ``y`` up from the lower-left corner): one scanline pass, crossings summed with bincount."""
    p, q = seg_g[:, 0], seg_g[:, 1]
    lo = np.minimum(p[:, 1], q[:, 1])
    hi = np.maximum(p[:, 1], q[:, 1])
    # rows j (from the bottom) whose centre j + 0.5 lies in [lo, hi): half-open, so a shared
    # end point is counted once
    j0 = np.clip(np.ceil(lo - 0.5), 0, height_px).astype(np.int64)
    j1 = np.clip(np.ceil(hi - 0.5), 0, height_px).astype(np.int64)
    count = np.maximum(j1 - j0, 0)
    total = int(count.sum())
    if total == 0:
        return np.zeros((height_px, width_px), dtype=bool)
    owner = np.repeat(np.arange(seg_g.shape[0]), count)
    j = np.arange(total) - np.repeat(np.cumsum(count) - count, count) + j0[owner]
    yc = j + 0.5
    pw, qw = p[owner], q[owner]
    x = pw[:, 0] + (yc - pw[:, 1]) * (qw[:, 0] - pw[:, 0]) / (qw[:, 1] - pw[:, 1])
    sign = np.where(qw[:, 1] > pw[:, 1], 1, -1)
    c0 = np.clip(np.floor(x + 0.5), 0, width_px).astype(np.int64)  # first cell centre right of x
    row = height_px - 1 - j
    acc = np.bincount(row * (width_px + 1) + c0, weights=sign, minlength=height_px * (width_px + 1))
    acc = acc.reshape(height_px, width_px + 1)
    left = np.cumsum(acc, axis=1)[:, :width_px]  # signed crossings left of each centre
    winding = acc.sum(axis=1, keepdims=True) - left  # ... right of it (the ray to +x)
    return np.asarray(winding > 0.5)


def _line_cells(seg_g: FloatArray, height_px: int, width_px: int) -> BoolArray:
    """``(H, W)`` cells the segments ``(K, 2, 2)`` (grid cells, y up) pass through, one cell thick."""
    img = np.zeros((height_px, width_px), dtype=np.uint8)
    # cv2 puts pixel centres on integers: u - 0.5, and rows count down: (H - y) - 0.5
    pix = np.stack([seg_g[..., 0] - 0.5, height_px - seg_g[..., 1] - 0.5], axis=-1)
    fixed = np.round(pix * (1 << _SHIFT)).astype(np.int32)  # (K, 2, 2)
    cv2.polylines(img, list(fixed), False, 255, thickness=1, lineType=cv2.LINE_8, shift=_SHIFT)
    return np.asarray(img > 0)


def floor_triangles(vertices: FloatArray, triangles: IntArray, plane_z_m: float, band_m: float) -> IntArray:
    """``(F,)`` indices of the triangles that are walkable floor under the plane ``z = plane_z_m``.

    Floor: the normal (right-hand rule over the vertex order) within :data:`FLOOR_MAX_TILT_RAD`
    of +z, every vertex below the plane and none more than ``band_m`` under it. ``band_m = 0``
    finds none.
    """
    if band_m <= 0.0:
        return np.zeros(0, dtype=np.int64)
    p = vertices[triangles]  # (M, 3, 3)
    n = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    norm = np.linalg.norm(n, axis=1)
    z = p[:, :, 2]
    up = n[:, 2] >= math.cos(FLOOR_MAX_TILT_RAD) * np.maximum(norm, 1e-300)
    below = (z.max(axis=1) < plane_z_m) & (z.min(axis=1) >= plane_z_m - band_m)
    return np.flatnonzero(up & below & (norm > 0.0))


def _floor_cells(
    vertices: FloatArray,
    tri: IntArray,
    lo_g: FloatArray,
    hi_g: FloatArray,
    resolution_m: float,
    origin_g: FloatArray,
    height_px: int,
    width_px: int,
) -> BoolArray:
    """``(H, W)`` cells whose centre lies on one of the floor triangles ``tri`` (upward, so
    counter-clockwise seen from above: winding +1 inside) and inside the box ``lo_g .. hi_g``
    (grid cells, the walls' extent)."""
    xy = vertices[tri][:, :, :2] / resolution_m - origin_g  # (F, 3, 2) grid cells, y up
    edges = np.stack([xy[:, _E0], xy[:, _E1]], axis=2).reshape(-1, 2, 2)  # (3F, 2, 2)
    cells = _solid_cells(edges, height_px, width_px)
    cols = np.arange(width_px) + 0.5
    rows_up = height_px - 1 - np.arange(height_px) + 0.5  # cell-centre y of each image row
    in_x = (cols >= lo_g[0]) & (cols <= hi_g[0])
    in_y = (rows_up >= lo_g[1]) & (rows_up <= hi_g[1])
    return np.asarray(cells & in_y[:, None] & in_x[None, :])


# ================================================================= slicing


def _check_number(value: float, name: str, *, positive: bool = False, minimum: float | None = None) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise UsageError(f"{name} must be a finite number, got {value!r}")
    if positive and not value > 0:
        raise UsageError(f"{name} must be > 0, got {value!r}")
    if minimum is not None and value < minimum:
        raise UsageError(f"{name} must be >= {minimum:g}, got {value!r}")
    return float(value)


def slice_mesh(
    source: str | Path | Any,
    height_m: float,
    resolution_m: float = 0.05,
    *,
    up: UpAxis = "z",
    scale: float = 1.0,
    height_from: HeightFrom = "origin",
    margin_m: float = 0.5,
    seeds_xy: Sequence[tuple[float, float]] = (),
    fill_solids: bool = True,
    floor_band_m: float = DEFAULT_FLOOR_BAND_M,
    max_cells: int = DEFAULT_MAX_CELLS,
) -> MeshSlice:
    """Slice a mesh at ``height_m`` into a trinary occupancy map (see the module docstring).

    Args:
        source: a mesh file (:data:`MESH_SUFFIXES`), an Open3D ``TriangleMesh``, or a pair
            ``(vertices (N, 3), triangles (M, 3))``.
        height_m: the scanner's height: the plane ``z = height_m`` in the scaled, Z-up model
            frame (``height_from="origin"``), or that far above the model's lowest vertex
            (``"lowest"``).
        resolution_m: edge of one map cell.
        up: the model's up axis, ``"z"`` or ``"y"`` (glTF and many OBJ exporters).
        scale: metres per model unit (0.001 for a model in millimetres).
        margin_m: unknown border around the cut's extent.
        seeds_xy: map-frame points (m); when given, only the regions holding them are free.
        fill_solids: fill the inside of closed outward-facing outlines (walls, pillars);
            ``False`` draws only the lines.
        floor_band_m: upward-facing surfaces wholly below the plane and at most this far under
            it are floor; a region with floor is free where the floor is (0: ignore floors).
        max_cells: refuse (with :class:`UsageError`) a grid with more cells than this.

    Returns:
        a :class:`MeshSlice`; its map's frame is the model's (scaled, Z-up) XY frame.

    Raises:
        MeshError: an unreadable mesh. UsageError: a plane that cuts nothing, a grid over
        ``max_cells``, a seed outside the map or on a wall, no enclosed region and no seed.
    """
    height_m = _check_number(height_m, "height_m")
    resolution_m = _check_number(resolution_m, "resolution_m", positive=True)
    scale = _check_number(scale, "scale", positive=True)
    margin_m = _check_number(margin_m, "margin_m", minimum=0.0)
    floor_band_m = _check_number(floor_band_m, "floor_band_m", minimum=0.0)
    if up not in ("z", "y"):
        raise UsageError(f"up must be 'z' or 'y', got {up!r}")
    if height_from not in ("origin", "lowest"):
        raise UsageError(f"height_from must be 'origin' or 'lowest', got {height_from!r}")
    if isinstance(max_cells, bool) or not isinstance(max_cells, int) or max_cells < 1:
        raise UsageError(f"max_cells must be a whole number >= 1, got {max_cells!r}")

    raw_v, raw_f, desc = _mesh_arrays(source)
    vertices, triangles = _weld(_to_map_frame(raw_v, up, scale), raw_f)
    if triangles.shape[0] == 0:
        raise MeshError(f"{desc}: every triangle is degenerate (repeats a vertex)")
    used = vertices[np.unique(triangles)]
    z_lo, z_hi = float(used[:, 2].min()), float(used[:, 2].max())
    plane_z = height_m + (z_lo if height_from == "lowest" else 0.0)
    seg, nodes = cut_mesh(vertices, triangles, plane_z)
    if seg.shape[0] == 0:
        frame = f"up {up}, scale {scale:g}"
        raise UsageError(
            f"{desc}: the plane z = {plane_z:.3f} m cuts no triangle; the model spans z "
            f"{z_lo:.3f} .. {z_hi:.3f} m ({frame}): check --height, --up and --scale"
        )

    # the extent: the cut's bounding box plus the margin and one cell, on multiples of the resolution
    xy = seg.reshape(-1, 2)
    lo = np.floor((xy.min(axis=0) - margin_m) / resolution_m) - 1
    hi = np.ceil((xy.max(axis=0) + margin_m) / resolution_m) + 1
    width_px, height_px = int(hi[0] - lo[0]), int(hi[1] - lo[1])
    cells = width_px * height_px
    if cells > max_cells:
        raise UsageError(
            f"{desc}: a {resolution_m:g} m grid over the {width_px * resolution_m:.1f} x "
            f"{height_px * resolution_m:.1f} m cut is {width_px} x {height_px} = {cells:.3g} cells, "
            f"over the limit of {max_cells:.3g}: use a coarser --resolution"
        )
    origin = Pose2D(float(lo[0] * resolution_m), float(lo[1] * resolution_m), 0.0)
    seg_g = seg / resolution_m - lo  # grid cells, y up from the lower-left corner

    closed = _closed_segments(nodes) if fill_solids else np.zeros(seg.shape[0], dtype=bool)
    occupied = _line_cells(seg_g, height_px, width_px)
    if closed.any():
        occupied |= _solid_cells(seg_g[closed], height_px, width_px)

    n_labels, labels_cv = cv2.connectedComponents((~occupied).astype(np.uint8), connectivity=4)
    labels = np.asarray(labels_cv, dtype=np.intp)
    outside = np.zeros(n_labels, dtype=bool)
    for edge in (labels[0], labels[-1], labels[:, 0], labels[:, -1]):
        outside[edge] = True
    outside[0] = True  # cv2's label of the zero pixels: the occupied cells
    floor_tri = floor_triangles(vertices, triangles, plane_z, floor_band_m)
    if floor_tri.size:
        floor = (
            _floor_cells(
                vertices,
                triangles[floor_tri],
                xy.min(axis=0) / resolution_m - lo,
                xy.max(axis=0) / resolution_m - lo,
                resolution_m,
                lo,
                height_px,
                width_px,
            )
            & ~occupied
        )
    else:
        floor = np.zeros_like(occupied)
    has_floor = np.bincount(labels[floor], minlength=n_labels) > 0
    has_floor[0] = False
    if seeds_xy:
        chosen = np.zeros(n_labels, dtype=bool)
        for x, y in seeds_xy:
            r, c = _seed_cell(x, y, origin, resolution_m, height_px, width_px)
            if occupied[r, c]:
                raise UsageError(f"seed ({x:g}, {y:g}) m lies on a wall at z = {plane_z:.3f} m")
            chosen[labels[r, c]] = True
    else:
        chosen = ~outside | has_floor
        if not chosen.any():
            raise UsageError(
                f"{desc}: the cut at z = {plane_z:.3f} m encloses no region and the model has no "
                f"floor under it (every cell that is not a wall connects to the map's edge: an open "
                f"outside door?): give --seed X,Y inside"
            )
    # a region with floor: free where the floor is; one without: free when enclosed (or seeded)
    free = chosen[labels] & ~occupied & np.where(has_floor[labels], floor, True)
    if not free.any():
        raise UsageError(
            f"{desc}: the cut at z = {plane_z:.3f} m leaves no free cell (the seeded regions have "
            f"no floor under the plane): check --seed and --floor-band"
        )
    grid = np.full((height_px, width_px), UNKNOWN, dtype=np.int8)
    grid[free] = FREE
    grid[occupied] = OCCUPIED
    meta = {
        "import_mesh": {
            "source": desc,
            "plane_z_m": plane_z,
            "up": up,
            "scale": scale,
            "fill_solids": fill_solids,
            "floor_band_m": floor_band_m,
            "floor_triangles": int(floor_tri.size),
        }
    }
    m = OccupancyMap(grid=grid, resolution_m=resolution_m, origin=origin, mapkit_meta=meta)
    return MeshSlice(
        map=m,
        plane_z_m=plane_z,
        triangles=int(triangles.shape[0]),
        z_range_m=(z_lo, z_hi),
        segments=int(seg.shape[0]),
        filled_segments=int(closed.sum()),
        open_segments=int((~closed).sum()),
        free_regions=int(np.unique(labels[free]).size),
        floor_triangles=int(floor_tri.size),
        floor_regions=int(np.unique(labels[free & has_floor[labels]]).size),
    )


def _seed_cell(
    x: float, y: float, origin: Pose2D, resolution_m: float, height_px: int, width_px: int
) -> tuple[int, int]:
    c = math.floor((x - origin.x_m) / resolution_m)
    j = math.floor((y - origin.y_m) / resolution_m)
    if not (0 <= c < width_px and 0 <= j < height_px):
        x1 = origin.x_m + width_px * resolution_m
        y1 = origin.y_m + height_px * resolution_m
        raise UsageError(
            f"seed ({x:g}, {y:g}) m lies outside the sliced extent "
            f"[{origin.x_m:g}, {x1:g}] x [{origin.y_m:g}, {y1:g}] m"
        )
    return height_px - 1 - j, c


# ================================================================== files


def default_output_path(mesh_path: str | Path) -> Path:
    """``building.obj`` -> ``building.yaml`` beside it."""
    return Path(mesh_path).with_suffix(".yaml")


def import_mesh_file(
    mesh_path: str | Path,
    output_yaml: str | Path | None = None,
    *,
    height_m: float,
    resolution_m: float = 0.05,
    up: UpAxis = "z",
    scale: float = 1.0,
    height_from: HeightFrom = "origin",
    margin_m: float = 0.5,
    seeds_xy: Sequence[tuple[float, float]] = (),
    fill_solids: bool = True,
    floor_band_m: float = DEFAULT_FLOOR_BAND_M,
    max_cells: int = DEFAULT_MAX_CELLS,
    force: bool = False,
) -> MeshImport:
    """Slice a mesh file (:func:`slice_mesh`) and write the map as map_server YAML + PGM.

    The output (default ``<mesh>.yaml`` beside the mesh, image ``.pgm`` beside the YAML) is
    checked before the mesh is read: existing files are refused unless ``force``, the mesh
    itself never. Both files are written atomically; nothing is written when slicing fails.
    The YAML's ``mapkit: import_mesh:`` key records the source, its SHA-256 and the slicing.
    """
    src = Path(mesh_path)
    out = Path(output_yaml) if output_yaml is not None else default_output_path(src)
    if out.suffix not in (".yaml", ".yml"):
        raise UsageError(f"{out}: the output map needs a .yaml suffix")
    image = out.with_suffix(".pgm")
    for p in (out, image):
        if src.exists() and p.resolve() == src.resolve():
            raise OutputExistsError(f"{p}: refusing to write over the input mesh")
        check_writable(p, force=force)
    res = slice_mesh(
        src,
        height_m,
        resolution_m,
        up=up,
        scale=scale,
        height_from=height_from,
        margin_m=margin_m,
        seeds_xy=seeds_xy,
        fill_solids=fill_solids,
        floor_band_m=floor_band_m,
        max_cells=max_cells,
    )
    meta = {"import_mesh": {**res.map.mapkit_meta["import_mesh"], "source_sha256": sha256_file(src)}}
    res = replace(res, map=replace(res.map, mapkit_meta=meta))
    yaml_path, image_path = save_map(res.map, out, force=force)
    return MeshImport(yaml_path, image_path, res)
