"""``mapkit import-mesh``: meshes built from Open3D primitives, sliced, and checked against the geometry."""

from __future__ import annotations

import json
import struct
import subprocess
import sys
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest

from mapkit.cli import main
from mapkit.errors import MapkitError, UsageError
from mapkit.occupancy.mesh import MeshError, import_mesh_file, slice_mesh
from mapkit.occupancy.occmap import FREE, OCCUPIED, UNKNOWN, OccupancyMap, load_map

RES = 0.05
Rect = tuple[float, float, float, float]  # x0, y0, x1, y1 (m)

# A 6 x 4 m room, walls 0.2 m thick (overlapping at the corners), split by a wall at x = 3
# with a 0.9 m door at y 1.5 .. 2.4; a 0.3 m pillar in the left room, a table with four
# 5 cm legs in the right one, a floor slab below z = 0.
OUTER: list[Rect] = [(0, 0, 6, 0.2), (0, 3.8, 6, 4), (0, 0, 0.2, 4), (5.8, 0, 6, 4)]
DIVIDER_WITH_DOOR: list[Rect] = [(2.9, 0.1, 3.1, 1.5), (2.9, 2.4, 3.1, 3.9)]
DIVIDER_CLOSED: list[Rect] = [(2.9, 0.1, 3.1, 3.9)]
PILLAR: Rect = (1.0, 2.5, 1.3, 2.8)
LEGS: list[Rect] = [(x, y, x + 0.05, y + 0.05) for x in (4.0, 4.95) for y in (1.0, 1.75)]
LEFT_ROOM_XY = (1.5, 1.0)
RIGHT_ROOM_XY = (4.5, 3.0)
DOOR_XY = (3.0, 1.95)


def _open3d() -> Any:
    try:
        import open3d
    except Exception as err:  # the wheel needs libusb-1.0: skip with the reason, do not fail
        pytest.skip(f"open3d cannot be imported: {err}")
    return open3d


def _box(o3d: Any, r: Rect, z0: float = 0.0, z1: float = 2.5) -> Any:
    x0, y0, x1, y1 = r
    b = o3d.geometry.TriangleMesh.create_box(x1 - x0, y1 - y0, z1 - z0)
    b.translate((x0, y0, z0))
    return b


def _mesh(o3d: Any, rects: list[Rect], offset: tuple[float, float] = (0.0, 0.0)) -> Any:
    """Boxes for the wall rectangles, a table (legs to 0.7 m, top 0.7 .. 0.75 m) and a floor slab."""
    mesh = o3d.geometry.TriangleMesh()
    for r in rects:
        mesh += _box(o3d, r)
    for r in LEGS:
        mesh += _box(o3d, r, 0.0, 0.7)
    mesh += _box(o3d, (3.9, 0.9, 5.1, 1.9), 0.7, 0.75)
    mesh += _box(o3d, (-0.5, -0.5, 6.5, 4.5), -0.1, 0.0)
    mesh.translate((offset[0], offset[1], 0.0))
    return mesh


def _room(o3d: Any, *, door: bool = True, offset: tuple[float, float] = (0.0, 0.0)) -> tuple[Any, list[Rect]]:
    rects = OUTER + (DIVIDER_WITH_DOOR if door else DIVIDER_CLOSED) + [PILLAR]
    return _mesh(o3d, rects, offset), rects + LEGS


def _shift(rects: list[Rect], offset: tuple[float, float]) -> list[Rect]:
    dx, dy = offset
    return [(x0 + dx, y0 + dy, x1 + dx, y1 + dy) for x0, y0, x1, y1 in rects]


def _centres(m: OccupancyMap) -> np.ndarray:
    rows, cols = np.mgrid[0 : m.height_px, 0 : m.width_px]
    return m.cell_centers_world(rows, cols)  # (H, W, 2)


def _distance_to(rects: list[Rect], xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Distance (m) of points ``(..., 2)`` to the union of rectangles; whether strictly inside one."""
    x, y = xy[..., 0], xy[..., 1]
    dist = np.full(x.shape, np.inf)
    inside = np.zeros(x.shape, dtype=bool)
    for x0, y0, x1, y1 in rects:
        dx = np.maximum(np.maximum(x0 - x, x - x1), 0.0)
        dy = np.maximum(np.maximum(y0 - y, y - y1), 0.0)
        dist = np.minimum(dist, np.hypot(dx, dy))
        inside |= (x > x0) & (x < x1) & (y > y0) & (y < y1)
    return dist, inside


def _value(m: OccupancyMap, xy: tuple[float, float]) -> int:
    r, c = m.world_to_cell(np.array(xy))
    return int(m.grid[int(r), int(c)])


def _free_label(m: OccupancyMap, xy: tuple[float, float]) -> int:
    _, labels = cv2.connectedComponents(m.free_mask.astype(np.uint8), connectivity=4)
    r, c = m.world_to_cell(np.array(xy))
    return int(labels[int(r), int(c)])


def _check_room(m: OccupancyMap, rects: list[Rect], offset: tuple[float, float] = (0.0, 0.0)) -> None:
    """Walls within one cell of the mesh, every cell inside a body occupied, rooms free, outside unknown."""
    rects = _shift(rects, offset)
    dist, inside = _distance_to(rects, _centres(m))
    occ = m.grid == OCCUPIED
    assert occ.any()
    assert dist[occ].max() <= m.resolution_m + 1e-9, "an occupied cell lies more than one cell from the mesh"
    assert occ[inside].all(), "a cell inside a wall, the pillar or a leg is not occupied"
    for x0, y0, x1, y1 in _shift(LEGS, offset):  # each 5 cm leg marks at least one cell
        r, c = m.world_to_cell(np.array([(x0 + x1) / 2, (y0 + y1) / 2]))
        assert m.grid[int(r), int(c)] == OCCUPIED
    xy = _centres(m) - np.array(offset)
    in_rooms = (xy[..., 0] > 0.2) & (xy[..., 0] < 5.8) & (xy[..., 1] > 0.2) & (xy[..., 1] < 3.8)
    far = dist > m.resolution_m
    assert (m.grid[in_rooms & far] == FREE).all(), "the inside is not free"
    outside = (xy[..., 0] < 0) | (xy[..., 0] > 6) | (xy[..., 1] < 0) | (xy[..., 1] > 4)
    assert (m.grid[outside & far] == UNKNOWN).all(), "the outside is not unknown"
    assert (m.grid[0] == UNKNOWN).all() and (m.grid[:, -1] == UNKNOWN).all()


# ------------------------------------------------------------------ slicing


@pytest.mark.parametrize("offset", [(0.0, 0.0), (0.013, -0.027)])
def test_room_walls_pillar_and_legs_land_where_the_mesh_is(offset: tuple[float, float]) -> None:
    o3d = _open3d()
    mesh, rects = _room(o3d, offset=offset)
    res = slice_mesh(mesh, 0.3, RES)
    _check_room(res.map, rects, offset)
    assert res.map.resolution_m == RES and res.map.origin.yaw_rad == 0.0
    # the map frame is the mesh's XY frame: the origin is on the resolution's grid, below the cut
    corner = np.array([res.map.origin.x_m, res.map.origin.y_m]) / RES
    assert np.allclose(corner, np.round(corner), atol=1e-6)
    assert res.map.origin.x_m < offset[0] - 0.5 and res.map.origin.y_m < offset[1] - 0.5
    # closed boxes: every segment belongs to a filled outline; the floor and table top are not cut
    assert res.filled_segments == res.segments and res.open_segments == 0
    assert res.segments == 4 * 2 * (len(rects))  # each box: 4 faces x 2 triangles
    assert res.plane_z_m == pytest.approx(0.3)
    assert res.z_range_m == pytest.approx((-0.1, 2.5))


def test_door_gap_joins_the_rooms_and_a_closed_wall_separates_them() -> None:
    o3d = _open3d()
    with_door = slice_mesh(_room(o3d, door=True)[0], 0.3, RES)
    assert _value(with_door.map, DOOR_XY) == FREE
    assert _free_label(with_door.map, LEFT_ROOM_XY) == _free_label(with_door.map, RIGHT_ROOM_XY) != 0
    assert with_door.free_regions == 1

    closed_mesh, closed_rects = _room(o3d, door=False)
    closed = slice_mesh(closed_mesh, 0.3, RES)
    _check_room(closed.map, closed_rects)
    assert _value(closed.map, DOOR_XY) == OCCUPIED
    left, right = _free_label(closed.map, LEFT_ROOM_XY), _free_label(closed.map, RIGHT_ROOM_XY)
    assert left != 0 and right != 0 and left != right
    assert closed.free_regions == 2


def test_slicing_above_the_legs_drops_them_and_above_the_walls_cuts_nothing() -> None:
    o3d = _open3d()
    mesh, _ = _room(o3d)
    high = slice_mesh(mesh, 1.0, RES).map  # above the table: its legs are gone, the room is free there
    for x0, y0, x1, y1 in LEGS:
        assert _value(high, ((x0 + x1) / 2, (y0 + y1) / 2)) == FREE
    with pytest.raises(UsageError, match=r"plane z = 3\.000 m cuts no triangle.*spans z -0\.100 \.\. 2\.500"):
        slice_mesh(mesh, 3.0, RES)
    with pytest.raises(UsageError, match="cuts no triangle"):
        slice_mesh(mesh, -0.5, RES)


def test_y_up_model_scale_and_height_from_lowest_give_the_same_map() -> None:
    o3d = _open3d()
    mesh, _ = _room(o3d)
    ref = slice_mesh(mesh, 0.3, RES).map
    v = np.asarray(mesh.vertices)
    f = np.asarray(mesh.triangles)
    y_up = np.stack([v[:, 0], v[:, 2], -v[:, 1]], axis=1)  # what a Y-up exporter writes
    same = slice_mesh((y_up, f), 0.3, RES, up="y").map
    assert np.array_equal(same.grid, ref.grid) and same.origin == ref.origin
    with pytest.raises(UsageError, match="encloses no region"):  # read as Z-up: a cut across the walls
        slice_mesh((y_up, f), 0.3, RES, up="z")
    in_mm = slice_mesh((v * 1000.0, f), 0.3, RES, scale=0.001).map
    assert np.array_equal(in_mm.grid, ref.grid) and in_mm.origin == ref.origin
    lifted = v + np.array([0.0, 0.0, 10.0])  # floor slab from 9.9 m: 0.4 m above the lowest point = 10.3 m
    from_lowest = slice_mesh((lifted, f), 0.4, RES, height_from="lowest")
    assert from_lowest.plane_z_m == pytest.approx(10.3)
    assert np.array_equal(from_lowest.map.grid, ref.grid)


def test_room_shell_facing_inwards_is_free_and_a_solid_block_needs_no_fill() -> None:
    o3d = _open3d()
    shell = _box(o3d, (0.0, 0.0, 4.0, 3.0))
    with pytest.raises(UsageError, match="encloses no region"):
        slice_mesh(shell, 0.3, RES)  # default fill: the solid block leaves no free region ...
    lines_only = slice_mesh(shell, 0.3, RES, fill_solids=False).map  # ... unless filling is off
    assert _value(lines_only, (2.0, 1.5)) == FREE
    inward = (
        np.asarray(shell.vertices),
        np.asarray(shell.triangles)[:, ::-1],
    )  # a scanned room: faces inwards
    m = slice_mesh(inward, 0.3, RES).map
    assert _value(m, (2.0, 1.5)) == FREE and _value(m, (-0.3, 1.5)) == UNKNOWN
    assert (m.grid == OCCUPIED).sum() < 400  # one line around 80 x 60 cells, not a filled block


@pytest.mark.parametrize("yaw_deg", [30.0, 45.0])
def test_slanted_one_cell_walls_still_enclose_the_room(yaw_deg: float) -> None:
    o3d = _open3d()
    shell = _box(o3d, (-2.0, -1.5, 2.0, 1.5))
    shell.rotate(shell.get_rotation_matrix_from_xyz((0.0, 0.0, np.radians(yaw_deg))), center=(0, 0, 0))
    inward = (np.asarray(shell.vertices), np.asarray(shell.triangles)[:, ::-1])  # lines only, no fill
    m = slice_mesh(inward, 0.3, RES).map
    assert _value(m, (0.0, 0.0)) == FREE and _value(m, (2.4, 2.4)) == UNKNOWN
    assert (m.grid == OCCUPIED).sum() < 400


def test_single_sided_walls_are_drawn_as_lines_and_a_flipped_triangle_is_not_filled() -> None:
    # four vertical quads (two triangles each, no thickness) around a 3 x 2 m room, each 0.1 m
    # longer than the room, so that they cross at the corners without sharing an edge
    ends = [((-0.1, 0), (3.1, 0)), ((3, -0.1), (3, 2.1)), ((3.1, 2), (-0.1, 2)), ((0, 2.1), (0, -0.1))]
    v = np.array([(*p, z) for a, b in ends for p, z in ((a, 0.0), (b, 0.0), (b, 2.5), (a, 2.5))])
    f = np.array([[4 * i + j for j in tri] for i in range(4) for tri in ((0, 1, 2), (0, 2, 3))])
    res = slice_mesh((v, f), 0.3, RES)
    assert res.segments == 8 and res.open_segments == 8  # both triangles of each quad cross z = 0.3 m
    m = res.map
    assert _value(m, (1.5, 1.0)) == FREE and _value(m, (-0.3, 1.0)) == UNKNOWN
    dist, _ = _distance_to(
        [(-0.1, 0, 3.1, 0), (3, -0.1, 3, 2.1), (-0.1, 2, 3.1, 2), (0, -0.1, 0, 2.1)], _centres(m)
    )
    assert dist[m.grid == OCCUPIED].max() <= RES
    # a box with one flipped triangle is closed but not consistently oriented: lines only
    o3d = _open3d()
    box = _box(o3d, (0.0, 0.0, 1.0, 1.0))
    fb = np.asarray(box.triangles).copy()
    side = int(np.flatnonzero(np.ptp(np.asarray(box.vertices)[fb][:, :, 2], axis=1) > 0)[0])
    fb[side] = fb[side, ::-1]
    flipped = slice_mesh((np.asarray(box.vertices), fb), 0.3, RES, fill_solids=True)
    assert flipped.filled_segments == 0 and flipped.open_segments == flipped.segments == 8
    assert _value(flipped.map, (0.5, 0.5)) == FREE


def test_a_plane_through_a_row_of_vertices_still_closes_the_outline() -> None:
    o3d = _open3d()
    block = _box(o3d, (1.0, 1.0, 2.0, 1.6), 0.0, 1.0).subdivide_midpoint(number_of_iterations=2)
    assert np.isclose(np.asarray(block.vertices)[:, 2], 0.25).any()  # vertices right on the plane
    mesh, rects = _room(o3d)
    mesh += block
    res = slice_mesh(mesh, 0.25, RES)
    assert res.open_segments == 0  # zero-length segments through those vertices keep their orientation
    _check_room(res.map, [*rects, (1.0, 1.0, 2.0, 1.6)])


def test_seeds_choose_the_free_regions() -> None:
    o3d = _open3d()
    mesh, _ = _room(o3d, door=False)
    left_only = slice_mesh(mesh, 0.3, RES, seeds_xy=[LEFT_ROOM_XY]).map
    assert _value(left_only, LEFT_ROOM_XY) == FREE and _value(left_only, RIGHT_ROOM_XY) == UNKNOWN
    with pytest.raises(UsageError, match="lies on a wall"):
        slice_mesh(mesh, 0.3, RES, seeds_xy=[(0.1, 2.0)])
    with pytest.raises(UsageError, match="outside the sliced extent"):
        slice_mesh(mesh, 0.3, RES, seeds_xy=[(50.0, 2.0)])
    # an open door to the outside, read by the walls alone (no floor): nothing is enclosed, and
    # a seed floods inside and out
    leaky = _mesh(o3d, [(0, 0, 2.5, 0.2), (3.5, 0, 6, 0.2), *OUTER[1:], PILLAR])
    with pytest.raises(UsageError, match=r"encloses no region.*--seed"):
        slice_mesh(leaky, 0.3, RES, floor_band_m=0.0)
    seeded = slice_mesh(leaky, 0.3, RES, seeds_xy=[LEFT_ROOM_XY], floor_band_m=0.0).map
    assert _value(seeded, RIGHT_ROOM_XY) == FREE and _value(seeded, (3.0, -0.3)) == FREE
    # with its floor slab, the same seed keeps the inside only
    floored = slice_mesh(leaky, 0.3, RES, seeds_xy=[LEFT_ROOM_XY]).map
    assert _value(floored, RIGHT_ROOM_XY) == FREE and _value(floored, (3.0, -0.3)) == UNKNOWN


# A 6 x 4 m room (outer faces), walls 0.2 m thick, a 1 m gap in the south wall at x 2.5 .. 3.5,
# and a floor under the inside and the walls only (what an architect's model has).
DOOR_ROOM: list[Rect] = [(0, 0, 2.5, 0.2), (3.5, 0, 6, 0.2), (0, 3.8, 6, 4), (0, 0, 0.2, 4), (5.8, 0, 6, 4)]
DOOR_ROOM_INSIDE_M2 = 5.6 * 3.6


def _open_door_room(o3d: Any, *, floor: bool = True) -> Any:
    mesh = o3d.geometry.TriangleMesh()
    for r in DOOR_ROOM:
        mesh += _box(o3d, r)
    if floor:
        mesh += _box(o3d, (0.0, 0.0, 6.0, 4.0), -0.1, 0.0)
    return mesh


@pytest.mark.parametrize("seeds", [(), ((3.0, 2.0),)])
def test_a_room_with_an_open_door_takes_its_free_space_from_the_floor(
    seeds: tuple[tuple[float, float], ...],
) -> None:
    o3d = _open3d()
    res = slice_mesh(_open_door_room(o3d), 0.3, RES, seeds_xy=seeds)
    m = res.map
    assert res.floor_triangles == 2 and res.floor_regions == 1 and res.free_regions == 1
    xy = _centres(m)
    dist, inside = _distance_to(DOOR_ROOM, xy)
    occ = m.grid == OCCUPIED
    assert dist[occ].max() <= RES + 1e-9 and occ[inside].all()  # walls within one cell of the mesh
    assert _value(m, (3.0, 0.1)) == FREE and _value(m, (2.6, 0.1)) == FREE  # the gap is open
    free_m2 = m.free_mask.sum() * m.cell_area_m2
    assert abs(free_m2 - DOOR_ROOM_INSIDE_M2) <= 0.05 * DOOR_ROOM_INSIDE_M2, free_m2
    outside = (xy[..., 0] < 0) | (xy[..., 0] > 6) | (xy[..., 1] < 0) | (xy[..., 1] > 4)
    assert not (m.grid[outside] == FREE).any(), "a cell outside the walls is free"
    in_room = (xy[..., 0] > 0.2 + RES) & (xy[..., 0] < 5.8 - RES) & (xy[..., 1] > 0.2 + RES)
    assert (m.grid[in_room & (xy[..., 1] < 3.8 - RES)] == FREE).all()


def test_floors_count_only_upward_below_the_plane_and_inside_the_walls() -> None:
    o3d = _open3d()
    room = _open_door_room(o3d, floor=False)
    # a ground plane around the building, a table top above the plane, a storey 3 m below
    ground = _box(o3d, (-5.0, -5.0, 11.0, 9.0), -0.2, -0.05)
    table = _box(o3d, (1.0, 1.0, 2.0, 2.0), 0.7, 0.75)
    basement = _box(o3d, (0.0, 0.0, 6.0, 4.0), -3.1, -3.0)
    res = slice_mesh(room + ground + table + basement, 0.3, RES)
    assert res.floor_triangles == 2  # the ground's top only
    m = res.map
    xy = _centres(m)
    outside = (xy[..., 0] < 0) | (xy[..., 0] > 6) | (xy[..., 1] < 0) | (xy[..., 1] > 4)
    assert not (m.grid[outside] == FREE).any() and _value(m, (3.0, 2.0)) == FREE
    # no floor within the band (a storey 3 m down): the walls' rule, and an open door is an error
    with pytest.raises(UsageError, match="encloses no region and the model has no floor"):
        slice_mesh(room + basement, 0.3, RES)
    assert slice_mesh(room + basement, 0.3, RES, floor_band_m=3.5).floor_triangles == 2
    # a single-sided floor whose face points down (wound the wrong way) is not walkable floor
    v_floor = np.array([(0.0, 0.0, 0.0), (6.0, 0.0, 0.0), (6.0, 4.0, 0.0), (0.0, 4.0, 0.0)])
    f_floor = np.array([(0, 2, 1), (0, 3, 2)])  # clockwise seen from above: normal -z
    v_room, f_room = np.asarray(room.vertices), np.asarray(room.triangles)
    both = (np.vstack([v_room, v_floor]), np.vstack([f_room, f_floor + len(v_room)]))
    upward = (both[0], np.vstack([f_room, f_floor[:, ::-1] + len(v_room)]))
    assert slice_mesh(upward, 0.3, RES).floor_regions == 1
    with pytest.raises(UsageError, match="encloses no region and the model has no floor"):
        slice_mesh(both, 0.3, RES)
    with pytest.raises(UsageError, match=r"floor_band_m must be >= 0"):
        slice_mesh(room, 0.3, RES, floor_band_m=-1.0)


def test_a_grid_too_fine_is_refused_before_allocating() -> None:
    o3d = _open3d()
    mesh, _ = _room(o3d)
    with pytest.raises(UsageError, match=r"cells, over the limit of 1e\+08: use a coarser --resolution"):
        slice_mesh(mesh, 0.3, 1e-4)  # 70,000 x 50,000 cells: refused long before 3.5 GB are touched
    with pytest.raises(UsageError, match="over the limit of 1e\\+04"):
        slice_mesh(mesh, 0.3, RES, max_cells=10_000)


def test_bad_arguments_are_one_line_errors() -> None:
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 0, 1]], dtype=float)
    f = np.array([[0, 1, 2]])
    for kwargs, match in [
        ({"resolution_m": 0.0}, "resolution_m must be > 0"),
        ({"scale": -1.0}, "scale must be > 0"),
        ({"up": "x"}, "up must be"),
        ({"margin_m": -1.0}, "margin_m must be >= 0"),
    ]:
        with pytest.raises(UsageError, match=match):
            slice_mesh((v, f), 0.3, **kwargs)
    with pytest.raises(MeshError, match="no triangles"):
        slice_mesh((v, np.zeros((0, 3), dtype=int)), 0.3)
    with pytest.raises(MeshError, match="indices"):
        slice_mesh((v, np.array([[0, 1, 3]])), 0.3)


# ------------------------------------------------------------------ files


def _write_glb(path: Path, vertices: np.ndarray, triangles: np.ndarray) -> None:
    """A minimal binary glTF 2.0 file (Open3D 0.20 writes GLB buffers its own reader rejects)."""
    idx = np.asarray(triangles, dtype=np.uint32).tobytes()
    pos = np.asarray(vertices, dtype=np.float32)
    idx_padded = idx + b"\0" * (-len(idx) % 4)
    binary = idx_padded + pos.tobytes()
    doc = {
        "asset": {"version": "2.0"},
        "scene": 0,
        "scenes": [{"nodes": [0]}],
        "nodes": [{"mesh": 0}],
        "meshes": [{"primitives": [{"attributes": {"POSITION": 1}, "indices": 0, "mode": 4}]}],
        "buffers": [{"byteLength": len(binary)}],
        "bufferViews": [
            {"buffer": 0, "byteOffset": 0, "byteLength": len(idx), "target": 34963},
            {"buffer": 0, "byteOffset": len(idx_padded), "byteLength": pos.nbytes, "target": 34962},
        ],
        "accessors": [
            {"bufferView": 0, "componentType": 5125, "count": int(np.size(triangles)), "type": "SCALAR"},
            {
                "bufferView": 1,
                "componentType": 5126,
                "count": len(pos),
                "type": "VEC3",
                "min": pos.min(0).tolist(),
                "max": pos.max(0).tolist(),
            },
        ],
    }
    js = json.dumps(doc).encode()
    js += b" " * (-len(js) % 4)
    binary += b"\0" * (-len(binary) % 4)
    header = struct.pack("<III", 0x46546C67, 2, 12 + 8 + len(js) + 8 + len(binary))
    chunks = (
        struct.pack("<II", len(js), 0x4E4F534A) + js + struct.pack("<II", len(binary), 0x004E4942) + binary
    )
    path.write_bytes(header + chunks)


@pytest.mark.parametrize("suffix", [".obj", ".ply", ".stl", ".glb"])
def test_mesh_files_are_read(tmp_path: Path, suffix: str) -> None:
    o3d = _open3d()
    mesh, rects = _room(o3d)
    path = tmp_path / f"room{suffix}"
    up = "z"
    if suffix == ".glb":  # glTF is Y-up
        v = np.asarray(mesh.vertices)
        _write_glb(path, np.stack([v[:, 0], v[:, 2], -v[:, 1]], axis=1), np.asarray(mesh.triangles))
        up = "y"
    else:
        mesh.compute_triangle_normals()  # STL stores them
        assert o3d.io.write_triangle_mesh(str(path), mesh)
    res = slice_mesh(path, 0.3, RES, up=up)
    _check_room(res.map, rects)
    assert res.open_segments == 0, "identical vertices (STL repeats them per face) were not merged"


def test_unreadable_meshes_are_one_line_errors(tmp_path: Path) -> None:
    _open3d()
    garbage = tmp_path / "garbage.obj"
    garbage.write_bytes(b"\x00\x01 not a mesh \xff")
    cloud = tmp_path / "cloud.ply"
    cloud.write_text(
        "ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\n"
        "property float z\nend_header\n0 0 0\n"
    )
    for path, match in [
        (garbage, "not a readable triangle mesh"),
        (cloud, "1 vertices but no triangles"),
        (tmp_path / "missing.obj", "no such file"),
        (tmp_path / "notes.txt", "unknown mesh format '.txt'"),
        (tmp_path, "is a directory"),
    ]:
        if path.suffix == ".txt":
            path.write_text("hello")
        with pytest.raises(MeshError, match=match):
            slice_mesh(path, 0.3)


def test_import_mesh_file_checks_outputs_first(tmp_path: Path) -> None:
    o3d = _open3d()
    mesh, _ = _room(o3d)
    src = tmp_path / "room.ply"
    assert o3d.io.write_triangle_mesh(str(src), mesh)
    out = import_mesh_file(src, height_m=0.3)
    assert out.yaml_path == tmp_path / "room.yaml" and out.image_path == tmp_path / "room.pgm"
    m = load_map(out.yaml_path)
    assert np.array_equal(m.grid, out.result.map.grid)
    meta = m.mapkit_meta["import_mesh"]
    assert meta["plane_z_m"] == pytest.approx(0.3) and len(meta["source_sha256"]) == 64
    with pytest.raises(MapkitError, match="already exists"):
        import_mesh_file(src, height_m=0.3)
    with pytest.raises(UsageError, match=r"\.yaml suffix"):
        import_mesh_file(src, tmp_path / "x.png", height_m=0.3)


# -------------------------------------------------------------------- CLI


def _files(d: Path) -> set[str]:
    return {p.name for p in d.iterdir()}


def _one_line_error(capsys: pytest.CaptureFixture[str], match: str) -> None:
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("mapkit") and ": error: " in err and match in err, err


def test_cli_writes_a_loadable_map(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    o3d = _open3d()
    mesh, rects = _room(o3d)
    src = tmp_path / "building.obj"
    assert o3d.io.write_triangle_mesh(str(src), mesh)
    before = src.read_bytes()
    monkeypatch.chdir(tmp_path)
    out = tmp_path / "maps" / "building.yaml"
    assert main(["import-mesh", str(src), "--height", "0.3", "-o", str(out)]) == 0
    text = capsys.readouterr().out
    assert "wrote" in text and "slice   z = 0.300 m" in text
    m = load_map(out)
    _check_room(m, rects)
    ref = slice_mesh(mesh, 0.3, RES).map
    assert np.array_equal(m.grid, ref.grid) and m.origin == ref.origin  # deterministic, through the files
    assert (tmp_path / "maps" / "building.pgm").is_file() and src.read_bytes() == before
    assert "clean_map: maps/building.yaml" in (tmp_path / "mapkit.yaml").read_text()


def test_cli_reads_an_open_door_room_from_its_floor(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    o3d = _open3d()
    src = tmp_path / "open_door.ply"
    assert o3d.io.write_triangle_mesh(str(src), _open_door_room(o3d))
    monkeypatch.chdir(tmp_path)
    assert main(["import-mesh", str(src), "--height", "0.3", "--seed", "3,2"]) == 0
    text = capsys.readouterr().out
    assert "floor   2 upward-facing triangles up to 2 m under the plane" in text, text
    m = load_map(tmp_path / "open_door.yaml")
    assert abs(m.free_mask.sum() * m.cell_area_m2 - DOOR_ROOM_INSIDE_M2) <= 0.05 * DOOR_ROOM_INSIDE_M2
    assert m.mapkit_meta["import_mesh"]["floor_triangles"] == 2
    # --floor-band 0: the walls' rule, which needs the seed and floods the margin
    assert main(["import-mesh", str(src), "--height", "0.3", "--floor-band", "0", "--force"]) == 2
    _one_line_error(capsys, "encloses no region")
    walls_only = ["import-mesh", str(src), "--height", "0.3", "--floor-band", "0", "--force"]
    assert main([*walls_only, "--seed", "3,2"]) == 0
    assert "floor   none under the plane" in capsys.readouterr().out
    flooded = load_map(tmp_path / "open_door.yaml")
    assert flooded.free_mask.sum() * flooded.cell_area_m2 > 1.3 * DOOR_ROOM_INSIDE_M2


def test_cli_refuses_existing_output_without_force(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    o3d = _open3d()
    src = tmp_path / "building.ply"
    assert o3d.io.write_triangle_mesh(str(src), _room(o3d)[0])
    monkeypatch.chdir(tmp_path)
    (tmp_path / "building.yaml").write_text("keep me\n")
    assert main(["import-mesh", str(src), "--height", "0.3"]) == 2
    _one_line_error(capsys, "already exists (use --force to overwrite)")
    assert (tmp_path / "building.yaml").read_text() == "keep me\n"
    assert not (tmp_path / "building.pgm").exists()
    assert main(["import-mesh", str(src), "--height", "0.3", "--force", "--up", "z", "--seed", "1.5,1"]) == 0
    assert load_map(tmp_path / "building.yaml").grid.shape == slice_mesh(src, 0.3).map.grid.shape


@pytest.mark.parametrize(
    ("args", "match"),
    [
        (["garbage.obj", "--height", "0.3"], "not a readable triangle mesh"),
        (["missing.stl", "--height", "0.3"], "no such file"),
        (["room.ply", "--height", "3.0"], "cuts no triangle"),
        (["room.ply", "--height", "0.3", "--resolution", "0.0001"], "use a coarser --resolution"),
        (["room.ply", "--height", "0.3", "--seed", "0.1,2"], "lies on a wall"),
        (["room.ply", "--height", "0.3", "--resolution", "0"], "must be a number > 0"),
        (["room.ply", "--height", "0.3", "--seed", "1;2"], "expected X,Y"),
        (["room.ply", "--height", "0.3", "--up", "x"], "invalid choice"),
        (["room.ply", "--height", "0.3", "--floor-band", "-1"], "--floor-band"),
    ],
)
def test_cli_bad_input_exit_2_and_nothing_written(
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
    args: list[str],
    match: str,
) -> None:
    o3d = _open3d()
    assert o3d.io.write_triangle_mesh(str(tmp_path / "room.ply"), _room(o3d)[0])
    (tmp_path / "garbage.obj").write_bytes(b"v 1 2\nf 9 9 9 9\n\x00\xff")
    monkeypatch.chdir(tmp_path)
    before = _files(tmp_path)
    try:
        rc = main(["import-mesh", *args])
    except SystemExit as exc:  # argparse errors
        rc = int(exc.code or 0)
    assert rc == 2
    _one_line_error(capsys, match)
    assert _files(tmp_path) == before


def test_cli_help_has_examples(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["import-mesh", "--help"])
    assert exc.value.code == 0
    text = capsys.readouterr().out
    assert "examples:" in text and "--up y" in text and "--scale 0.001" in text


def test_no_open3d_at_module_level() -> None:
    code = (
        "import sys, mapkit.occupancy.mesh, mapkit.cli.import_mesh\n"
        "print(','.join(sorted(m for m in sys.modules if m.split('.')[0] in "
        "('open3d', 'torch', 'rosbags', 'matplotlib'))))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == ""
