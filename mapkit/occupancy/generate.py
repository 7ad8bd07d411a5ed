"""Synthetic apartment maps, after section 4 of Lindt/Schuirmann/Schultze.

The paper trains its pose networks on occupancy maps of generated apartments: rectangular
rooms of slightly varying size, separated by thin walls and joined by doorways. This module
makes such maps deterministically from a seed:

1. :func:`apartment_layout` plans the floor in whole cells. With fewer than
   :data:`CORRIDOR_MIN_ROOMS` rooms the floor is cut recursively (guillotine cuts across
   the longer side) and every cut gets one door, so the rooms form a tree. With more rooms
   a corridor runs along the longer side of the floor, rooms line both sides of it, each
   with a door onto the corridor, and from five rooms on one room spans the whole width at
   one end of the corridor (a living room).
2. :func:`rasterize_layout` draws the plan: everything is wall except the rooms' floors and
   the door openings, so the outer walls run along the image border.
3. :func:`generate_apartment` does both and returns an :class:`OccupancyMap`.

Coordinates are metres in the map frame (x right, y up); the map origin is ``(0, 0, 0)``,
so the lower-left corner of the image is the map frame's origin. Internally the planner
works in whole cells, so every wall and door edge lies on a cell edge and the raster is
exact. Randomness comes only from ``random.Random(seed).random()``, whose sequence Python
keeps stable across versions, so a seed gives byte-identical grids everywhere.

The maps bundled in ``maps/`` (see :data:`BUNDLED` and :func:`bundled_map_path`) are made
by this module; ``docs/maps.md`` describes them.
"""

from __future__ import annotations

import itertools
import math
import numbers
import random
from collections.abc import Mapping
from dataclasses import dataclass
from importlib.resources import files
from pathlib import Path
from typing import Literal

import numpy as np

from mapkit.errors import UsageError
from mapkit.geometry import Pose2D
from mapkit.occupancy.occmap import FREE, OCCUPIED, OccupancyMap

__all__ = [
    "BUNDLED",
    "BUNDLED_SIZE_M",
    "CORRIDOR_MIN_ROOMS",
    "MAX_ROOMS",
    "ApartmentLayout",
    "Door",
    "Rect",
    "Space",
    "apartment_layout",
    "bundled_map_path",
    "generate_apartment",
    "rasterize_layout",
    "write_bundled_maps",
]

#: From this many rooms on, the rooms line a corridor.
CORRIDOR_MIN_ROOMS = 4
#: Largest room count accepted at all (the floor size usually limits it further).
MAX_ROOMS = 40
#: Smallest clear floor side of a room, metres (doors may ask for more, see below).
MIN_ROOM_SIDE_M = 2.0
#: Clear wall kept between a door opening and the corner of a room, metres.
DOOR_MARGIN_M = 0.2
#: Corridor clear width is drawn from this range (metres), widened for wide doors.
CORRIDOR_WIDTH_RANGE_M = (1.2, 1.6)
#: How much a room's share of its band or cut may vary (fraction of the mean share).
SIZE_JITTER = 0.2
#: Largest image the generator makes, in cells (keeps a typo in the resolution cheap).
MAX_CELLS = 25_000_000

#: Size of the bundled maps, ``(width_x_m, height_y_m)``.
BUNDLED_SIZE_M = (12.0, 16.0)
#: How each bundled map was made: ``name -> (rooms, seed)``, size :data:`BUNDLED_SIZE_M`
#: and the other arguments at their defaults. ``tests/test_generate.py`` regenerates each
#: one and checks it equals the file in ``maps/``.
BUNDLED: dict[str, tuple[int, int]] = {
    "apartment": (5, 3),
    "apartment_3rooms": (3, 0),
    "apartment_7rooms": (7, 8),
}


# ================================================================ data types


@dataclass(frozen=True)
class Rect:
    """An axis-aligned rectangle in the map frame, metres: ``x0_m <= x < x1_m``, ``y0_m <= y < y1_m``."""

    x0_m: float
    y0_m: float
    x1_m: float
    y1_m: float

    @property
    def width_m(self) -> float:
        """Extent along x, metres."""
        return self.x1_m - self.x0_m

    @property
    def height_m(self) -> float:
        """Extent along y, metres."""
        return self.y1_m - self.y0_m

    @property
    def area_m2(self) -> float:
        return self.width_m * self.height_m

    @property
    def center_m(self) -> tuple[float, float]:
        """``(x_m, y_m)`` of the centre."""
        return (0.5 * (self.x0_m + self.x1_m), 0.5 * (self.y0_m + self.y1_m))


@dataclass(frozen=True)
class Space:
    """A room or the corridor: ``floor`` is its clear floor inside the walls (metres)."""

    name: str
    kind: Literal["room", "corridor"]
    floor: Rect


@dataclass(frozen=True)
class Door:
    """A doorway: the free gap through one wall between two spaces.

    Attributes:
        spaces: indices into :attr:`ApartmentLayout.spaces` of the two spaces it joins.
        opening: the gap through the wall, metres; one side is the wall thickness, the other
            the clear door width.
        width_m: clear width of the doorway (at least the ``door_width_m`` asked for; the
            planner rounds up to whole cells).
    """

    spaces: tuple[int, int]
    opening: Rect
    width_m: float


@dataclass(frozen=True)
class ApartmentLayout:
    """The plan of a generated apartment, everything in metres in the map frame.

    The whole image covers ``[0, size_m[0]) x [0, size_m[1])``; everything that is neither a
    space's floor nor a door opening is wall.
    """

    size_m: tuple[float, float]
    resolution_m: float
    wall_thickness_m: float
    spaces: tuple[Space, ...]
    doors: tuple[Door, ...]

    @property
    def rooms(self) -> tuple[Space, ...]:
        """The spaces that are rooms (not the corridor)."""
        return tuple(s for s in self.spaces if s.kind == "room")

    @property
    def corridor(self) -> Space | None:
        return next((s for s in self.spaces if s.kind == "corridor"), None)

    @property
    def width_px(self) -> int:
        return round(self.size_m[0] / self.resolution_m)

    @property
    def height_px(self) -> int:
        return round(self.size_m[1] / self.resolution_m)


# ============================================================ public functions


def generate_apartment(
    rooms: int = 5,
    *,
    size_m: tuple[float, float] = (12.0, 16.0),
    seed: int = 0,
    resolution_m: float = 0.05,
    wall_thickness_m: float = 0.1,
    door_width_m: float = 0.9,
) -> OccupancyMap:
    """A trinary occupancy map of a generated apartment (free floor, walls, no unknown).

    Args:
        rooms: number of rooms, the corridor not counted (``1..MAX_ROOMS``, and as many as
            fit: each room's clear floor is at least :data:`MIN_ROOM_SIDE_M` on a side and
            big enough for its doors).
        size_m: ``(width_x_m, height_y_m)`` of the whole image, metres; rounded to whole
            cells. The defaults give a 240 x 320 px (W x H) image at 0.05 m.
        seed: any integer; the same arguments give a byte-identical grid.
        resolution_m: cell edge length, metres.
        wall_thickness_m: wall thickness, metres, rounded to whole cells (at least one).
        door_width_m: clear width of every doorway, metres, rounded up to whole cells.

    Returns:
        The map with origin ``(0, 0, 0)``; its ``mapkit_meta`` records the arguments under
        the key ``generate``.

    Raises:
        UsageError: an argument is out of range or the rooms do not fit the floor.
    """
    layout = apartment_layout(
        rooms,
        size_m=size_m,
        seed=seed,
        resolution_m=resolution_m,
        wall_thickness_m=wall_thickness_m,
        door_width_m=door_width_m,
    )
    meta = {
        "generate": {
            "rooms": len(layout.rooms),
            "seed": int(seed),  # checked by apartment_layout
            "size_m": [float(size_m[0]), float(size_m[1])],
            "resolution_m": float(resolution_m),
            "wall_thickness_m": float(wall_thickness_m),
            "door_width_m": float(door_width_m),
        }
    }
    return rasterize_layout(layout, mapkit_meta=meta)


def apartment_layout(
    rooms: int = 5,
    *,
    size_m: tuple[float, float] = (12.0, 16.0),
    seed: int = 0,
    resolution_m: float = 0.05,
    wall_thickness_m: float = 0.1,
    door_width_m: float = 0.9,
) -> ApartmentLayout:
    """Plan an apartment: rooms (and corridor) and doors in metres; see :func:`generate_apartment`."""
    p, n_rooms, seed_i = _check_args(rooms, size_m, seed, resolution_m, wall_thickness_m, door_width_m)
    plan = _plan_with_retries(p, n_rooms, seed_i)
    if plan is None:
        raise UsageError(_does_not_fit_message(p, n_rooms))
    return _to_layout(plan, p)


def rasterize_layout(
    layout: ApartmentLayout, *, mapkit_meta: Mapping[str, object] | None = None
) -> OccupancyMap:
    """Draw a layout: floors and door openings free, everything else occupied.

    The image has ``layout.width_px x layout.height_px`` cells; the origin is ``(0, 0, 0)``.
    """
    import cv2

    res = layout.resolution_m
    h = layout.height_px
    grid = np.full((h, layout.width_px), OCCUPIED, dtype=np.int8)
    rects = [s.floor for s in layout.spaces] + [d.opening for d in layout.doors]
    for r in rects:
        c0, c1 = round(r.x0_m / res), round(r.x1_m / res)
        row0, row1 = h - round(r.y1_m / res), h - round(r.y0_m / res)
        # cv2.rectangle takes inclusive corners (x = column, y = row)
        cv2.rectangle(grid, (c0, row0), (c1 - 1, row1 - 1), color=FREE, thickness=cv2.FILLED)
    return OccupancyMap(
        grid=grid, resolution_m=res, origin=Pose2D(0.0, 0.0, 0.0), mapkit_meta=mapkit_meta or {}
    )


def bundled_map_path(name: str = "apartment") -> Path:
    """The YAML file of a map bundled with mapkit (see :data:`BUNDLED` and docs/maps.md).

    Raises:
        UsageError: ``name`` is not one of :data:`BUNDLED`, or its file is missing.
    """
    if name not in BUNDLED:
        raise UsageError(f"no bundled map named {name!r}; available: {', '.join(sorted(BUNDLED))}")
    path = Path(str(files("mapkit.maps") / f"{name}.yaml"))
    if not path.is_file():
        raise UsageError(f"bundled map {name!r} is missing from this installation (expected {path})")
    return path


def write_bundled_maps(directory: str | Path, *, force: bool = False) -> list[Path]:
    """Generate every map of :data:`BUNDLED` into ``directory`` (YAML + PGM each).

    This is how ``maps/`` was made; returns the YAML paths. Refuses to overwrite files
    unless ``force`` (raises :class:`~mapkit.errors.OutputExistsError`).
    """
    from mapkit.occupancy.occmap import save_map

    out = []
    for name, (rooms, seed) in BUNDLED.items():
        m = generate_apartment(rooms, size_m=BUNDLED_SIZE_M, seed=seed)
        yaml_path, _ = save_map(m, Path(directory) / f"{name}.yaml", force=force)
        out.append(yaml_path)
    return out


# ================================================================ validation


@dataclass(frozen=True)
class _Params:
    """Arguments converted to whole cells."""

    width_px: int
    height_px: int
    resolution_m: float
    wall_px: int
    door_px: int
    margin_px: int
    min_side_px: int  # smallest clear floor side of a room along a corridor
    min_side_tree_px: int  # smallest clear floor side of a room without a corridor
    corridor_px: tuple[int, int]  # range of the corridor's clear width

    def m(self, px: int) -> float:
        """Cells -> metres (rounded to 1 nm so 91 * 0.05 reads 4.55)."""
        return round(px * self.resolution_m, 9)


def _whole(name: str, v: object, minimum: int | None = None) -> int:
    """``v`` as an int (Python or numpy integer, not bool), else a :class:`UsageError`."""
    at_least = "" if minimum is None else f" >= {minimum}"
    message = f"{name} must be a whole number{at_least}, got {v!r}"
    if isinstance(v, bool) or not isinstance(v, numbers.Integral):
        raise UsageError(message)
    n = int(v)
    if minimum is not None and n < minimum:
        raise UsageError(message)
    return n


def _positive(name: str, v: object) -> float:
    """``v`` as a finite float > 0, else a :class:`UsageError`."""
    if isinstance(v, bool) or not isinstance(v, numbers.Real) or not math.isfinite(v) or v <= 0:
        raise UsageError(f"{name} must be a number > 0, got {v!r}")
    return float(v)


def _check_args(
    rooms: object,
    size_m: object,
    seed: object,
    resolution_m: object,
    wall_thickness_m: object,
    door_width_m: object,
) -> tuple[_Params, int, int]:
    """Validate the arguments; returns them in cells, and ``rooms`` and ``seed`` as ints."""
    n_rooms = _whole("rooms", rooms, minimum=1)
    if n_rooms > MAX_ROOMS:
        raise UsageError(f"rooms must be at most {MAX_ROOMS}, got {n_rooms}")
    seed_i = _whole("seed", seed)
    bad_size = UsageError(f"size_m must be two numbers > 0 (width_x_m, height_y_m), got {size_m!r}")
    if not isinstance(size_m, tuple | list) or len(size_m) != 2:
        raise bad_size
    try:
        width_m, height_m = (_positive("size_m", v) for v in size_m)
    except UsageError:
        raise bad_size from None
    res = _positive("resolution_m", resolution_m)
    wall_m = _positive("wall_thickness_m", wall_thickness_m)
    door_m = _positive("door_width_m", door_width_m)
    width_px = round(width_m / res)
    height_px = round(height_m / res)
    if width_px * height_px > MAX_CELLS:
        raise UsageError(
            f"a {width_m:g} x {height_m:g} m map at {res:g} m resolution would be "
            f"{width_px} x {height_px} px; use a coarser resolution (at most {MAX_CELLS} cells)"
        )
    wall_px = max(1, round(wall_m / res))
    door_px = max(1, math.ceil(door_m / res - 1e-9))
    margin_px = max(1, round(DOOR_MARGIN_M / res))
    door_span = door_px + 2 * margin_px
    min_side_px = max(math.ceil(MIN_ROOM_SIDE_M / res - 1e-9), door_span)
    # Along a cut, the longest stretch of wall shared by one room on each side is at least
    # half of (smallest room side - wall); asking for twice a door there guarantees a door.
    min_side_tree_px = max(min_side_px, 2 * door_span + wall_px)
    lo_px = max(round(CORRIDOR_WIDTH_RANGE_M[0] / res), door_span)
    hi_px = max(round(CORRIDOR_WIDTH_RANGE_M[1] / res), lo_px)
    p = _Params(
        width_px=width_px,
        height_px=height_px,
        resolution_m=res,
        wall_px=wall_px,
        door_px=door_px,
        margin_px=margin_px,
        min_side_px=min_side_px,
        min_side_tree_px=min_side_tree_px,
        corridor_px=(lo_px, hi_px),
    )
    inner_short_px = min(width_px, height_px) - 2 * wall_px
    size = f"{p.m(width_px):g} x {p.m(height_px):g} m"
    if n_rooms >= 2 and inner_short_px < min_side_px:
        raise UsageError(
            f"door_width_m={door_m:g} m does not fit a {size} apartment: "
            f"a room with a door needs at least {p.m(min_side_px):g} m of clear wall"
        )
    if inner_short_px < math.ceil(MIN_ROOM_SIDE_M / res - 1e-9):
        raise UsageError(
            f"a {size} apartment with {p.m(wall_px):g} m walls is too small: "
            f"a room needs at least {MIN_ROOM_SIDE_M:g} m of clear floor on each side"
        )
    return p, n_rooms, seed_i


def _does_not_fit_message(p: _Params, rooms: int) -> str:
    fit = max(
        (n for n in range(1, rooms) if _plan_with_retries(p, n, 0, jitters=(0.0,)) is not None), default=1
    )
    size = f"{p.m(p.width_px):g} x {p.m(p.height_px):g} m"
    return (
        f"too many rooms: {rooms} do not fit a {size} apartment with {p.m(p.door_px):g} m doors, "
        f"at most {fit} {'does' if fit == 1 else 'do'} (a room needs at least {MIN_ROOM_SIDE_M:g} m "
        "of clear floor per side and room for its doors); use fewer rooms, a larger size or narrower doors"
    )


# ================================================================== planning
#
# The planner works in whole cells with y up: cell (i, j) is column i, counted from the
# left, and row j, counted from the bottom. A "cell box" (i0, j0, i1, j1) is the area
# between wall centre lines: a room's clear floor is its box minus half a wall on each
# inner side and minus the whole outer wall on the image border.

_Box = tuple[int, int, int, int]


@dataclass(frozen=True)
class _PlanSpace:
    kind: Literal["room", "corridor"]
    box: _Box


@dataclass(frozen=True)
class _PlanDoor:
    spaces: tuple[int, int]
    opening: _Box  # cells (i0, j0, i1, j1) of the gap, clear floor coordinates


@dataclass(frozen=True)
class _Plan:
    spaces: tuple[_PlanSpace, ...]
    doors: tuple[_PlanDoor, ...]


class _Rng:
    """Uniform draws from ``random.Random(seed).random()`` only (stable across Python versions)."""

    def __init__(self, seed: int) -> None:
        self._r = random.Random(seed)

    def uniform(self, lo: float, hi: float) -> float:
        return lo + (hi - lo) * self._r.random()

    def index(self, n: int) -> int:
        """A uniform integer in ``0..n-1``."""
        return min(int(self._r.random() * n), n - 1)

    def coin(self) -> bool:
        return self._r.random() < 0.5


def _plan_with_retries(
    p: _Params, rooms: int, seed: int, jitters: tuple[float, ...] = (1.0, 0.5, 0.25, 0.0)
) -> _Plan | None:
    """The first plan that fits, trying ever smaller size variation; ``None`` if none fits."""
    for attempt, jitter in enumerate(jitters):
        zigzag = 2 * seed if seed >= 0 else -2 * seed - 1  # random.Random ignores the sign
        rng = _Rng(zigzag * 16 + attempt)
        plan = _plan(p, rooms, rng, jitter)
        if plan is not None:
            return plan
    return None


def _plan(p: _Params, rooms: int, rng: _Rng, jitter: float) -> _Plan | None:
    whole: _Box = (0, 0, p.width_px, p.height_px)
    if rooms < CORRIDOR_MIN_ROOMS:
        return _plan_tree(p, whole, rooms, rng, jitter)
    return _plan_corridor(p, whole, rooms, rng, jitter)


def _floor(p: _Params, box: _Box) -> _Box:
    """Clear floor cells of a cell box: minus the outer wall on the border, half a wall inside."""
    i0, j0, i1, j1 = box
    half_lo = p.wall_px // 2  # the wall on a centre line k covers cells k - half_lo .. k - half_lo + wall - 1
    half_hi = p.wall_px - half_lo

    def lo(k: int) -> int:
        return p.wall_px if k == 0 else k + half_hi

    def hi(k: int, edge: int) -> int:
        return edge - p.wall_px if k == edge else k - half_lo

    return (lo(i0), lo(j0), hi(i1, p.width_px), hi(j1, p.height_px))


def _floor_ok(p: _Params, box: _Box, min_side_px: int) -> bool:
    i0, j0, i1, j1 = _floor(p, box)
    return i1 - i0 >= min_side_px and j1 - j0 >= min_side_px


def _split_positions(lo: int, hi: int, shares: list[int], rng: _Rng, jitter: float) -> list[int]:
    """Cut ``[lo, hi)`` into parts proportional to ``shares``, each varied by up to ``SIZE_JITTER``.

    Returns the inner cut positions (``len(shares) - 1`` of them), in cells.
    """
    weights = [s * (1.0 + jitter * rng.uniform(-SIZE_JITTER, SIZE_JITTER)) for s in shares]
    total = sum(weights)
    cuts = []
    acc = 0.0
    for w in weights[:-1]:
        acc += w
        cuts.append(lo + round((hi - lo) * acc / total))
    return cuts


def _door_on_cut(p: _Params, axis: int, k: int, a: _Box, b: _Box, rng: _Rng) -> _Box | None:
    """A door through the wall on centre line ``k`` between the floors of boxes ``a`` and ``b``.

    ``axis`` is 0 for a wall at ``x = k`` (vertical in the image) and 1 for ``y = k``. The door
    sits at a random place along the stretch both floors share, clear of the corners by the
    door margin; ``None`` when that stretch is too short.
    """
    fa, fb = _floor(p, a), _floor(p, b)
    along = 1 - axis
    lo = max(fa[along], fb[along]) + p.margin_px
    hi = min(fa[along + 2], fb[along + 2]) - p.margin_px - p.door_px
    if hi < lo:
        return None
    start = lo + rng.index(hi - lo + 1)
    through0 = k - p.wall_px // 2
    if axis == 0:
        return (through0, start, through0 + p.wall_px, start + p.door_px)
    return (start, through0, start + p.door_px, through0 + p.wall_px)


def _plan_tree(p: _Params, whole: _Box, rooms: int, rng: _Rng, jitter: float) -> _Plan | None:
    """Rooms by recursive guillotine cuts, one door per cut (the rooms form a tree)."""
    boxes: list[_Box] = []
    doors: list[tuple[int, int, _Box]] = []

    def split(box: _Box, n: int) -> list[int] | None:
        """Split ``box`` into ``n`` rooms; returns their indices in ``boxes``."""
        if n == 1:
            boxes.append(box)
            return [len(boxes) - 1]
        i0, j0, i1, j1 = box
        w, h = i1 - i0, j1 - j0
        axis = 0 if w > h or (w == h and rng.coin()) else 1  # cut across the longer side
        n_a = n // 2 if n % 2 == 0 or rng.coin() else n - n // 2
        lo, hi = (i0, i1) if axis == 0 else (j0, j1)
        (k,) = _split_positions(lo, hi, [n_a, n - n_a], rng, jitter)
        box_a: _Box = (i0, j0, k, j1) if axis == 0 else (i0, j0, i1, k)
        box_b: _Box = (k, j0, i1, j1) if axis == 0 else (i0, k, i1, j1)
        ids_a = split(box_a, n_a)
        ids_b = split(box_b, n - n_a)
        if ids_a is None or ids_b is None:
            return None
        door = _door_across(p, axis, k, ids_a, ids_b, boxes, rng)
        if door is None:
            return None
        doors.append(door)
        return ids_a + ids_b

    if split(whole, rooms) is None:
        return None
    min_side_px = p.min_side_tree_px if rooms > 1 else math.ceil(MIN_ROOM_SIDE_M / p.resolution_m - 1e-9)
    if not all(_floor_ok(p, b, min_side_px) for b in boxes):
        return None
    return _Plan(
        spaces=tuple(_PlanSpace("room", b) for b in boxes),
        doors=tuple(_PlanDoor((a, b), opening) for a, b, opening in doors),
    )


def _door_across(
    p: _Params, axis: int, k: int, ids_a: list[int], ids_b: list[int], boxes: list[_Box], rng: _Rng
) -> tuple[int, int, _Box] | None:
    """One door across cut line ``k`` between a room of ``ids_a`` and a room of ``ids_b``.

    Candidates are the pairs touching the line whose shared wall holds a door; one of them
    is drawn at random.
    """
    hi_side = 2 + axis  # index of the box edge on the cut for side a
    lo_side = axis
    touching_a = [i for i in ids_a if boxes[i][hi_side] == k]
    touching_b = [i for i in ids_b if boxes[i][lo_side] == k]
    candidates: list[tuple[int, int]] = []
    for a in touching_a:
        for b in touching_b:
            fa, fb = _floor(p, boxes[a]), _floor(p, boxes[b])
            along = 1 - axis
            shared = min(fa[along + 2], fb[along + 2]) - max(fa[along], fb[along])
            if shared >= p.door_px + 2 * p.margin_px:
                candidates.append((a, b))
    if not candidates:
        return None
    a, b = candidates[rng.index(len(candidates))]
    opening = _door_on_cut(p, axis, k, boxes[a], boxes[b], rng)
    if opening is None:  # pragma: no cover - candidates hold a door by construction
        return None
    return (a, b, opening)


def _plan_corridor(p: _Params, whole: _Box, rooms: int, rng: _Rng, jitter: float) -> _Plan | None:
    """Rooms on both sides of a corridor along the longer side, plus an end room from 5 rooms on.

    The plan is made with the corridor along y and transposed when the floor is wider than
    high.
    """
    transpose = p.width_px > p.height_px
    q = _transposed(p) if transpose else p
    u_len, v_len = q.width_px, q.height_px  # u across the corridor, v along it
    end_room = rooms >= 5
    n_band = rooms - 1 if end_room else rooms
    n_left = n_band // 2 if n_band % 2 == 0 or rng.coin() else n_band - n_band // 2
    n_right = n_band - n_left

    # the end room spans the width at the top or bottom, a fifth to a third of the length
    # deep (deeper when few rooms share the rest)
    v0, v1 = 0, v_len
    end_box: _Box | None = None
    if end_room:
        deeper = 1.3 if n_band <= 4 else 1.0
        depth = round(v_len * (0.22 + 0.08 * jitter * rng.uniform(-1.0, 1.0)) * deeper)
        if rng.coin():
            end_box, v1 = (0, v_len - depth, u_len, v_len), v_len - depth
        else:
            end_box, v0 = (0, 0, u_len, depth), depth

    corridor_w = q.corridor_px[0] + round(
        jitter * rng.uniform(0.0, 1.0) * (q.corridor_px[1] - q.corridor_px[0])
    )
    corridor_box_w = corridor_w + q.wall_px  # centre line to centre line
    left_w = round((u_len - corridor_box_w) * (0.5 + jitter * rng.uniform(-0.1, 0.1)))
    k1, k2 = left_w, left_w + corridor_box_w

    spaces: list[_PlanSpace] = [_PlanSpace("corridor", (k1, v0, k2, v1))]
    doors: list[_PlanDoor] = []
    for n, (u0, u1), axis_k in ((n_left, (0, k1), k1), (n_right, (k2, u_len), k2)):
        if n == 0:
            continue
        cuts = [v0, *_split_positions(v0, v1, [1] * n, rng, jitter), v1]
        for a, b in itertools.pairwise(cuts):
            box: _Box = (u0, a, u1, b)
            spaces.append(_PlanSpace("room", box))
            opening = _door_on_cut(q, 0, axis_k, box, spaces[0].box, rng)
            if opening is None:
                return None
            doors.append(_PlanDoor((0, len(spaces) - 1), opening))
    if end_box is not None:
        spaces.append(_PlanSpace("room", end_box))
        k = end_box[1] if end_box[1] > 0 else end_box[3]
        opening = _door_on_cut(q, 1, k, spaces[0].box, end_box, rng)
        if opening is None:
            return None
        doors.append(_PlanDoor((0, len(spaces) - 1), opening))

    rooms_ok = all(_floor_ok(q, s.box, q.min_side_px) for s in spaces[1:])
    if not rooms_ok or not _floor_ok(q, spaces[0].box, 1):
        return None
    # order: rooms first (left band, right band, end room), the corridor last
    order = [*range(1, len(spaces)), 0]
    renum = {old: new for new, old in enumerate(order)}
    plan_spaces = [spaces[i] for i in order]
    plan_doors = [_PlanDoor((renum[d.spaces[1]], renum[d.spaces[0]]), d.opening) for d in doors]
    plan = _Plan(tuple(plan_spaces), tuple(plan_doors))
    return _transpose_plan(plan) if transpose else plan


def _transposed(p: _Params) -> _Params:
    return _Params(
        width_px=p.height_px,
        height_px=p.width_px,
        resolution_m=p.resolution_m,
        wall_px=p.wall_px,
        door_px=p.door_px,
        margin_px=p.margin_px,
        min_side_px=p.min_side_px,
        min_side_tree_px=p.min_side_tree_px,
        corridor_px=p.corridor_px,
    )


def _transpose_plan(plan: _Plan) -> _Plan:
    """Swap x and y of a plan made in transposed coordinates.

    Boxes are transposed as they are; floors are recomputed from boxes with the transposed
    image size, which gives the same cells because :func:`_floor` treats both axes alike.
    Door openings are already cells and are swapped directly.
    """

    def t(b: _Box) -> _Box:
        return (b[1], b[0], b[3], b[2])

    return _Plan(
        spaces=tuple(_PlanSpace(s.kind, t(s.box)) for s in plan.spaces),
        doors=tuple(_PlanDoor(d.spaces, t(d.opening)) for d in plan.doors),
    )


def _to_layout(plan: _Plan, p: _Params) -> ApartmentLayout:
    def rect(b: _Box) -> Rect:
        return Rect(p.m(b[0]), p.m(b[1]), p.m(b[2]), p.m(b[3]))

    spaces: list[Space] = []
    n_room = 0
    for s in plan.spaces:
        if s.kind == "room":
            name = f"room {n_room}"
            n_room += 1
        else:
            name = "corridor"
        spaces.append(Space(name=name, kind=s.kind, floor=rect(_floor(p, s.box))))
    doors = tuple(Door(spaces=d.spaces, opening=rect(d.opening), width_m=p.m(p.door_px)) for d in plan.doors)
    return ApartmentLayout(
        size_m=(p.m(p.width_px), p.m(p.height_px)),
        resolution_m=p.resolution_m,
        wall_thickness_m=p.m(p.wall_px),
        spaces=tuple(spaces),
        doors=doors,
    )
