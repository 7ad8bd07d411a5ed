"""``mapkit import-mesh``: a 3D building model sliced at the scanner's height into a map_server map."""

from __future__ import annotations

import argparse
from pathlib import Path

from mapkit.cli.common import (
    Parser,
    finite_float,
    help_formatter,
    non_negative_float,
    positive_float,
    positive_int,
    say,
)

__all__ = ["add_parser"]

_DEFAULT_MAX_CELLS = 100_000_000  # mapkit.occupancy.mesh.DEFAULT_MAX_CELLS (not imported: --help stays light)
_DEFAULT_FLOOR_BAND_M = 2.0  # mapkit.occupancy.mesh.DEFAULT_FLOOR_BAND_M


def _parse_seed(text: str) -> tuple[float, float]:
    parts = text.replace(" ", "").split(",")
    try:
        x, y = (finite_float(v) for v in parts)
    except (ValueError, argparse.ArgumentTypeError):
        raise argparse.ArgumentTypeError(f"expected X,Y in metres (map frame), got {text!r}") from None
    return x, y


def _cmd_import_mesh(args: argparse.Namespace) -> int:
    from mapkit.occupancy.mesh import import_mesh_file
    from mapkit.workspace import record

    say(f"input   {args.mesh}")
    out = import_mesh_file(
        args.mesh,
        args.output,
        height_m=args.height,
        resolution_m=args.resolution,
        up=args.up,
        scale=args.scale,
        height_from="lowest" if args.from_lowest else "origin",
        margin_m=args.margin,
        seeds_xy=args.seed,
        fill_solids=not args.no_fill,
        floor_band_m=args.floor_band,
        max_cells=args.max_cells,
        force=args.force,
    )
    res = out.result
    m = res.map
    z_lo, z_hi = res.z_range_m
    say(
        f"mesh    {res.triangles} triangles, z {z_lo:.3f} .. {z_hi:.3f} m "
        f"(up {args.up}, scale {args.scale:g})"
    )
    say(
        f"slice   z = {res.plane_z_m:.3f} m: {res.segments} segments "
        f"({res.filled_segments} in closed outlines, filled; {res.open_segments} open, lines only)"
    )
    if res.floor_triangles:
        say(
            f"floor   {res.floor_triangles} upward-facing triangles up to {args.floor_band:g} m under "
            f"the plane: free space from the floor in {res.floor_regions} of the free regions"
        )
    else:
        say("floor   none under the plane: the regions the walls enclose are free")
    area = m.cell_area_m2
    say(
        f"map     {m.width_px} x {m.height_px} px at {m.resolution_m:g} m/px, origin "
        f"({m.origin.x_m:g}, {m.origin.y_m:g}) m; free {m.free_mask.sum() * area:.1f} m² in "
        f"{res.free_regions} region{'s' if res.free_regions != 1 else ''}, "
        f"occupied {m.occupied_mask.sum() * area:.1f} m²"
    )
    say(f"wrote   {out.yaml_path}, {out.image_path.name}")
    ws = record(map=out.yaml_path, clean_map=out.yaml_path)
    say(f"recorded map and clean_map in {ws.path}")
    return 0


def add_parser(sub: argparse._SubParsersAction[Parser]) -> None:
    p = sub.add_parser(
        "import-mesh",
        help="slice a 3D building model (OBJ, PLY, STL, GLB) into an occupancy map",
        description="Slice a 3D model at the scanner's height into a map_server map (trinary PGM + "
        "YAML): every surface the plane z = HEIGHT crosses (walls, pillars, furniture legs) becomes "
        "occupied, and the inside of closed outward-facing bodies is filled. Free space is where "
        "the model has a floor under the plane (upward-facing surfaces within --floor-band), so an "
        "open outside door leaves the outside unknown; a region without floor is free when the walls "
        "enclose it. --seed keeps only the regions holding a seed. The map frame is the model's XY frame. Reads what Open3D reads: "
        "OBJ, PLY, STL, OFF, glTF/GLB. See docs/import_mesh.md.",
        epilog="examples:\n"
        "  mapkit import-mesh building.obj --height 0.3                # writes building.yaml + .pgm\n"
        "  mapkit import-mesh office.glb --height 0.25 --up y -o maps/office.yaml\n"
        "  mapkit import-mesh plant.stl --height 0.3 --scale 0.001 --resolution 0.025   # model in mm\n"
        "  mapkit import-mesh house.ply --height 0.3 --from-lowest --seed 2.5,1.0 --force\n"
        "  mapkit import-mesh shell.obj --height 0.3 --floor-band 0    # walls alone decide the free space",
        formatter_class=help_formatter(),
    )
    p.add_argument("mesh", type=Path, help="the model: .obj, .ply, .stl, .off, .glb or .gltf")
    p.add_argument(
        "--height",
        type=finite_float,
        required=True,
        metavar="M",
        help="the scanner's height: the cutting plane z = M in the model's frame after --up and "
        "--scale (m; with --from-lowest, above the model's lowest point)",
    )
    p.add_argument(
        "--resolution",
        type=positive_float,
        default=0.05,
        metavar="M",
        help="m per pixel (default %(default)s)",
    )
    p.add_argument(
        "--up",
        choices=("z", "y"),
        default="z",
        help="the model's up axis: z (default) or y (glTF/GLB and many OBJ exporters; the map's x "
        "is the model's x, its y the model's -z)",
    )
    p.add_argument(
        "--scale",
        type=positive_float,
        default=1.0,
        metavar="F",
        help="metres per model unit: 0.001 for mm, 0.01 for cm, 0.0254 for inches (default %(default)s); "
        "--height is in metres after scaling",
    )
    p.add_argument(
        "--from-lowest",
        action="store_true",
        help="measure --height from the model's lowest vertex instead of z = 0",
    )
    p.add_argument(
        "--seed",
        type=_parse_seed,
        action="append",
        default=[],
        metavar="X,Y",
        help="make only the region holding this map-frame point (m) free; repeatable "
        "(default: every region the walls enclose)",
    )
    p.add_argument(
        "--margin",
        type=non_negative_float,
        default=0.5,
        metavar="M",
        help="unknown border around the cut (m, default %(default)s)",
    )
    p.add_argument(
        "--floor-band",
        type=non_negative_float,
        default=_DEFAULT_FLOOR_BAND_M,
        metavar="M",
        help="upward-facing surfaces wholly below the plane and at most M under it are floor, and "
        "a region with floor is free only where the floor is (m, default %(default)s; 0 ignores floors)",
    )
    p.add_argument(
        "--no-fill",
        action="store_true",
        help="draw only the cut lines, without filling closed bodies (for a room modelled as one "
        "outward-facing box)",
    )
    p.add_argument(
        "--max-cells",
        type=positive_int,
        default=_DEFAULT_MAX_CELLS,
        metavar="N",
        help="refuse a larger grid (default %(default)s)",
    )
    p.add_argument(
        "-o",
        "--output",
        type=Path,
        help="output map YAML, made with its missing parent directories (default: <mesh>.yaml beside it)",
    )
    p.add_argument("--force", action="store_true", help="overwrite existing outputs (never the mesh)")
    p.set_defaults(func=_cmd_import_mesh)
