"""The picture of docs/import_mesh.md: a building made of Open3D primitives, cut at the scanner's
height, and the map ``mapkit import-mesh`` makes of it.

    .venv/bin/python tools/import_mesh_picture.py            # writes docs/img/import_mesh/building.png

The model is written as a PLY file to a temporary directory and sliced through the command
itself; the 3D views are drawn with OpenCV (flat-shaded triangles, painter's order).
"""

from __future__ import annotations

import os
import sys
import tempfile
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from mapkit.cli import main
from mapkit.occupancy.occmap import load_map
from mapkit.occupancy.render import map_image

OUT = Path(__file__).resolve().parents[1] / "docs" / "img" / "import_mesh" / "building.png"
HEIGHT_M = 0.3
WALL_M = 2.6
T = 0.15  # wall thickness

# (kind, x0, y0, x1, y1, z0, z1): boxes; ("cyl", x, y, radius, _, z0, z1): cylinders
Part = tuple[str, float, float, float, float, float, float]


def _scene() -> list[Part]:
    parts: list[Part] = [("box", -0.3, -0.3, 10.3, 7.3, -0.1, 0.0)]  # floor slab
    walls = [
        (0, 0, 10, T),
        (0, 7 - T, 10, 7),
        (10 - T, 0, 10, 7),
        (0, 0, T, 2.5),  # the west wall has a window between 2.5 and 4.0 m (sill 0.9 m)
        (0, 4.0, T, 7),
        (6, 0, 6 + T, 2.0),  # interior walls with doors
        (6, 2.9, 6 + T, 7),
        (0, 4, 1.0, 4 + T),
        (1.9, 4, 6, 4 + T),
    ]
    parts += [("box", *w, 0.0, WALL_M) for w in walls]
    parts += [("box", 0, 2.5, T, 4.0, 0.0, 0.9), ("box", 0, 2.5, T, 4.0, 2.1, WALL_M)]
    parts += [("cyl", 3.0, 2.6, 0.15, 0.0, 0.0, WALL_M), ("cyl", 8.2, 5.2, 0.15, 0.0, 0.0, WALL_M)]
    # a table with four legs and four chairs in the living room
    tx0, ty0, tx1, ty1 = 3.4, 0.9, 4.8, 1.8
    for x in (tx0, tx1 - 0.06):
        for y in (ty0, ty1 - 0.06):
            parts.append(("box", x, y, x + 0.06, y + 0.06, 0.0, 0.72))
    parts.append(("box", tx0 - 0.05, ty0 - 0.05, tx1 + 0.05, ty1 + 0.05, 0.72, 0.76))
    for cx, cy in ((3.75, 0.45), (4.45, 0.45), (3.75, 2.25), (4.45, 2.25)):
        x0, y0 = cx - 0.2, cy - 0.2
        for x in (x0, x0 + 0.36):
            for y in (y0, y0 + 0.36):
                parts.append(("box", x, y, x + 0.04, y + 0.04, 0.0, 0.45))
        parts.append(("box", x0, y0, x0 + 0.4, y0 + 0.4, 0.45, 0.5))
    # a sofa in the east room, a kitchen counter in the north-west room
    parts.append(("box", 7.0, 0.4, 9.4, 1.3, 0.0, 0.8))
    parts.append(("box", T, 7 - T - 0.6, 3.2, 7 - T, 0.0, 0.9))
    return parts


def _mesh(parts: list[Part], z_cut: float | None = None) -> tuple[Any, list[bool]]:
    """The scene as one Open3D mesh (cut off at ``z_cut`` if given) and, per part, whether it was cut."""
    import open3d as o3d

    mesh = o3d.geometry.TriangleMesh()
    cut = []
    for kind, a, b, c, d, z0, z1 in parts:
        top = z1 if z_cut is None else min(z1, z_cut)
        cut.append(z_cut is not None and z0 < z_cut < z1)
        if top <= z0:
            continue
        if kind == "box":
            m = o3d.geometry.TriangleMesh.create_box(c - a, d - b, top - z0)
            m.translate((a, b, z0))
        else:
            m = o3d.geometry.TriangleMesh.create_cylinder(radius=c, height=top - z0, resolution=24)
            m.translate((a, b, (z0 + top) / 2))
        mesh += m
    return mesh, cut


def _view(v: np.ndarray) -> np.ndarray:
    """``(N, 3)`` points seen from the south-west and above: x right, y into the screen, z up."""
    az, el = np.radians(-25.0), np.radians(48.0)
    rz = np.array([[np.cos(az), -np.sin(az), 0], [np.sin(az), np.cos(az), 0], [0, 0, 1]])
    rx = np.array([[1, 0, 0], [0, np.cos(el), -np.sin(el)], [0, np.sin(el), np.cos(el)]])
    return np.asarray(v @ (rx @ rz).T)


def _render(mesh: Any, frame: Any, size: tuple[int, int], z_cut: float | None) -> np.ndarray:
    """Flat-shaded axonometric view ``(H, W, 3)`` BGR, scaled to fit ``frame`` (a mesh);
    faces lying on the cut plane in red. Triangles are subdivided so that painter's order
    (far to near by centroid) holds."""
    mesh = mesh.subdivide_midpoint(number_of_iterations=3)
    v = np.asarray(mesh.vertices)
    f = np.asarray(mesh.triangles)
    p = _view(v)
    q = _view(np.asarray(frame.vertices))
    w, h = size
    lo, hi = q[:, [0, 2]].min(0), q[:, [0, 2]].max(0)
    s = 0.94 * min(w / (hi[0] - lo[0]), h / (hi[1] - lo[1]))
    uv = np.stack([(p[:, 0] - lo[0]) * s, (hi[1] - p[:, 2]) * s], axis=1)
    uv += (np.array([w, h]) - (hi - lo) * s) / 2
    tri = v[f]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n /= np.linalg.norm(n, axis=1, keepdims=True) + 1e-12
    light = np.array([0.4, -0.6, 0.7]) / np.linalg.norm([0.4, -0.6, 0.7])
    shade = 0.45 + 0.55 * np.abs(n @ light)
    on_cut = np.zeros(len(f), dtype=bool)
    if z_cut is not None:
        on_cut = np.all(np.abs(tri[:, :, 2] - z_cut) < 1e-9, axis=1)
    colour = np.where(on_cut[:, None], [[40, 40, 220]], shade[:, None] * [[215, 205, 190]])
    floor = np.all(tri[:, :, 2] <= 0.0, axis=1)
    colour[floor] = shade[floor, None] * [[150, 170, 160]]
    img = np.full((h, w, 3), 255, dtype=np.uint8)
    depth = p[f].mean(axis=1)[:, 1] + np.where(floor, 1e3, 0.0)  # the floor first, then far to near
    order = np.argsort(-depth, kind="stable")
    pts = np.round(uv[f] * 16).astype(np.int32)
    for i in order:  # one fill per triangle (a picture script, not library code)
        cv2.fillConvexPoly(img, pts[i], tuple(int(c) for c in colour[i]), cv2.LINE_AA, 4)
    return img


def _titled(img: np.ndarray, title: str) -> np.ndarray:
    bar = np.full((44, img.shape[1], 3), 255, dtype=np.uint8)
    cv2.putText(bar, title, (12, 30), cv2.FONT_HERSHEY_SIMPLEX, 0.72, (30, 30, 30), 2, cv2.LINE_AA)
    return np.vstack([bar, img])


def make_picture(out: Path = OUT) -> Path:
    parts = _scene()
    full, _ = _mesh(parts)
    cut, _ = _mesh(parts, HEIGHT_M)
    size = (760, 560)
    views = [_render(full, full, size, None), _render(cut, full, size, HEIGHT_M)]
    here = Path.cwd()
    with tempfile.TemporaryDirectory() as tmp:
        import open3d as o3d

        src = Path(tmp) / "building.ply"
        assert o3d.io.write_triangle_mesh(str(src), full)
        os.chdir(tmp)  # the command records its map in ./mapkit.yaml: keep that out of the caller's
        try:
            rc = main(["import-mesh", "building.ply", "--height", str(HEIGHT_M)])
        finally:
            os.chdir(here)
        if rc != 0:
            raise SystemExit(rc)
        m = load_map(Path(tmp) / "building.yaml")
    pic = map_image(m)
    scale = min(size[0] / pic.shape[1], size[1] / pic.shape[0])
    pic = cv2.resize(pic, None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST)
    panel = np.full((size[1], size[0], 3), 255, dtype=np.uint8)
    y0, x0 = (size[1] - pic.shape[0]) // 2, (size[0] - pic.shape[1]) // 2
    panel[y0 : y0 + pic.shape[0], x0 : x0 + pic.shape[1]] = pic
    img = np.hstack(
        [
            _titled(views[0], "the model (Open3D primitives)"),
            _titled(views[1], f"cut at z = {HEIGHT_M} m (cut faces red)"),
            _titled(panel, f"mapkit import-mesh --height {HEIGHT_M}"),
        ]
    )
    out.parent.mkdir(parents=True, exist_ok=True)
    ok, buf = cv2.imencode(".png", img)
    assert ok
    out.write_bytes(buf.tobytes())
    return out


if __name__ == "__main__":
    print(make_picture(Path(sys.argv[1]) if len(sys.argv) > 1 else OUT))
