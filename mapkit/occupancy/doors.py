"""Closing doorways: wall segments the user names, and wall gaps found automatically.

Both functions take a trinary map (after :func:`mapkit.occupancy.steps.to_trinary`) and return
``(new_map, StepReport, doors)``: the map with the doorways drawn as occupied cells (same
shape, resolution and origin), the report, and one :class:`Door` per segment drawn, with its
end points in the map frame of the map passed in.

:func:`close_segments`
    draws segments given in metres in the map frame (``cv2.line``).
:func:`close_doorways`
    finds gaps narrower than a door in axis-aligned walls (it runs after deskew) and closes
    them: by default only those that lead from the building's interior to the outside
    (unknown space or a leak fan), with ``interior=True`` also those between rooms. A gap
    between the ends of two corridor walls (a passage that stays narrow beyond the wall) is
    a corridor, not a door, and stays open.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from mapkit.errors import UsageError
from mapkit.occupancy.denoise import (
    _C_FREE,
    _C_HOLE,
    _C_UNK,
    _border_classes,
    _check_trinary,
    _components,
    _ring_counts,
    _wall_fraction,
)
from mapkit.occupancy.occmap import FREE, OCCUPIED, OccupancyMap
from mapkit.occupancy.steps import StepReport, changed_pixels

__all__ = ["Door", "close_doorways", "close_segments"]

BoolMask = NDArray[np.bool_]


@dataclass(frozen=True)
class Door:
    """A closed doorway: the segment drawn as wall, in the map frame of the map it was found in.

    Attributes:
        x1_m, y1_m, x2_m, y2_m: end points (m).
        width_m: length of the gap (m).
        kind: ``"explicit"`` (named by the user) or ``"auto"`` (found by :func:`close_doorways`).
    """

    x1_m: float
    y1_m: float
    x2_m: float
    y2_m: float
    width_m: float
    kind: str

    def as_dict(self) -> dict[str, Any]:
        """Plain JSON-able values, lengths rounded to 0.1 mm."""
        return {
            "x1_m": round(float(self.x1_m), 4),
            "y1_m": round(float(self.y1_m), 4),
            "x2_m": round(float(self.x2_m), 4),
            "y2_m": round(float(self.y2_m), 4),
            "width_m": round(float(self.width_m), 4),
            "kind": self.kind,
        }


# ============================================================ close_segments


def close_segments(
    m: OccupancyMap,
    segments_m: Sequence[tuple[float, float, float, float]],
    *,
    thickness_m: float | None = None,
) -> tuple[OccupancyMap, StepReport, list[Door]]:
    """Draw wall segments given in metres.

    Args:
        m: trinary map.
        segments_m: ``(x1, y1, x2, y2)`` end points in ``m``'s map frame (m).
        thickness_m: line thickness (m), at least one cell; ``None``: one cell. Every cell
            the segment passes through is drawn (so the line is 4-connected and no ray slips
            through it diagonally); thicker lines add ``cv2.line`` of that thickness.

    Returns:
        ``(new_map, report, doors)``; ``report.name == "close_explicit"``,
        ``report.details`` holds ``segments`` and ``thickness_px``; one ``"explicit"``
        :class:`Door` per segment.

    Raises:
        UsageError: for a non-trinary map, a segment that is not 4 finite numbers, a segment
            that lies entirely outside the map, or a non-positive thickness.
    """
    where = "close_segments"
    _check_trinary(m, where)
    res = m.resolution_m
    if thickness_m is None:
        thick_px = 1
    else:
        t = float(thickness_m)
        if not math.isfinite(t) or t <= 0:
            raise UsageError(f"{where}: thickness_m must be a finite number > 0, got {thickness_m!r}")
        thick_px = max(1, round(t / res))
    mask = np.zeros(m.grid.shape, dtype=np.uint8)
    doors: list[Door] = []
    shift = 4
    for i, seg in enumerate(segments_m):
        bad = f"{where}: segment {i} must be 4 finite numbers x1, y1, x2, y2 (m), got {seg!r}"
        try:
            vals = [float(v) for v in seg]
        except (TypeError, ValueError) as err:
            raise UsageError(bad) from err
        if len(vals) != 4 or not all(math.isfinite(v) for v in vals):
            raise UsageError(bad)
        x1, y1, x2, y2 = vals
        uv = m.world_to_grid(np.array([[x1, y1], [x2, y2]]))
        lo = uv.min(axis=0)
        hi = uv.max(axis=0)
        if hi[0] < 0 or hi[1] < 0 or lo[0] > m.width_px or lo[1] > m.height_px:
            raise UsageError(
                f"{where}: segment {i} ({x1:g}, {y1:g}) - ({x2:g}, {y2:g}) m lies outside the map "
                f"(it is in the map frame of the map being cleaned)"
            )
        _supercover(mask, uv)
        if thick_px > 1:
            # cv2 puts integer coordinates at cell centres; ours are at cell corners
            p = np.round((uv - 0.5) * (1 << shift)).astype(np.int64)
            cv2.line(
                mask,
                (int(p[0, 0]), int(p[0, 1])),
                (int(p[1, 0]), int(p[1, 1])),
                1,
                thickness=thick_px,
                lineType=cv2.LINE_8,
                shift=shift,
            )
        doors.append(Door(x1, y1, x2, y2, math.hypot(x2 - x1, y2 - y1), "explicit"))
    grid = m.grid.copy()
    grid[mask > 0] = OCCUPIED
    out = m.with_grid(grid)
    details = {"segments": len(doors), "thickness_px": thick_px}
    rep = StepReport("close_explicit", changed_pixels(m, out), details)
    return out, rep, doors


def _supercover(mask: NDArray[np.uint8], uv: NDArray[np.float64]) -> None:
    """Set every cell of ``mask`` that the segment ``uv[0] -> uv[1]`` (continuous image
    coordinates, px) passes through or touches; such a line is 4-connected."""
    h, w = mask.shape
    lo = np.floor(uv.min(axis=0)).astype(int)
    hi = np.floor(uv.max(axis=0)).astype(int)
    c0, r0 = max(lo[0], 0), max(lo[1], 0)
    c1, r1 = min(hi[0], w - 1), min(hi[1], h - 1)
    if c0 > c1 or r0 > r1:
        return
    cols = np.arange(c0, c1 + 1, dtype=np.float64)[None, :]
    rows = np.arange(r0, r1 + 1, dtype=np.float64)[:, None]
    (u0, v0), (u1, v1) = uv
    du, dv = u1 - u0, v1 - v0
    # signed side of the segment's line at the four corners of each cell
    corners = [(cols + a - u0) * dv - (rows + b - v0) * du for a in (0.0, 1.0) for b in (0.0, 1.0)]
    lo_f = np.minimum.reduce(corners)
    hi_f = np.maximum.reduce(corners)
    eps = 1e-9 * max(1.0, abs(du) + abs(dv))
    hit = (lo_f <= eps) & (hi_f >= -eps)
    mask[r0 : r1 + 1, c0 : c1 + 1][hit] = 1


# ============================================================ close_doorways

#: Wall pieces along a gap's line are at least this long (m) ...
_MIN_WALL_M = 0.25
#: ... a gap's closing is at most this many wall thicknesses thick ...
_MAX_FILL_WALLS = 3.0
#: ... and a passage whose two sides stay walled for this far (m, and at least 3 wall
#: thicknesses) beyond the gap is a corridor, not a door.
_CORRIDOR_M = 0.5
#: A free region other than the largest is a room (inside) when at least this much of its
#: border is wall.
_ROOM_WALL_FRAC = 0.5
#: Gaps narrower than this (m) are cracks: closed like doorways but not listed as doors.
_MIN_DOOR_M = 0.25
#: Unknown blobs smaller than this (m²) inside free space are shadows, neither wall nor outside.
_HOLE_M2 = 4.0


def _runs_1d(mask: BoolMask) -> NDArray[np.int64]:
    """Lengths of the runs of True along the last axis of ``mask``, all rows together."""
    padded = np.zeros((mask.shape[0], mask.shape[1] + 2), dtype=np.int8)
    padded[:, 1:-1] = mask
    d = np.diff(padded, axis=1)
    starts = np.flatnonzero(d == 1)
    ends = np.flatnonzero(d == -1)
    return np.asarray(ends - starts, dtype=np.int64)


def _wall_masks(occ: BoolMask, min_wall_px: int) -> tuple[BoolMask, BoolMask]:
    """Occupied cells on horizontal and on vertical wall pieces at least ``min_wall_px`` long.

    One-cell holes in a wall are bridged first, so dotted walls count.
    """
    u8 = occ.astype(np.uint8)
    horiz = cv2.morphologyEx(
        cv2.morphologyEx(u8, cv2.MORPH_CLOSE, np.ones((1, 3), np.uint8)),
        cv2.MORPH_OPEN,
        np.ones((1, min_wall_px), np.uint8),
    )
    vert = cv2.morphologyEx(
        cv2.morphologyEx(u8, cv2.MORPH_CLOSE, np.ones((3, 1), np.uint8)),
        cv2.MORPH_OPEN,
        np.ones((min_wall_px, 1), np.uint8),
    )
    return (horiz > 0) & occ, (vert > 0) & occ


def _wall_thickness_px(horiz: BoolMask, vert: BoolMask) -> float:
    """Median thickness of the walls in cells (1 when there are none)."""
    runs = np.concatenate([_runs_1d(horiz.T), _runs_1d(vert)])
    return float(np.median(runs)) if runs.size else 1.0


@dataclass(frozen=True)
class _Gap:
    """A candidate doorway in grid terms, in the orientation it was found in."""

    rows: tuple[int, int]  # first, last row of the fill (along the wall's thickness)
    cols: tuple[int, int]  # first, last column of the fill (along the gap)
    u1: float  # continuous column of the gap's start (px)
    u2: float  # continuous column of the gap's end (px)
    v: float  # continuous row of the wall's centre line (px)
    fill: NDArray[np.intp]  # flat indices (in this orientation) of the cells to close


def _find_gaps(
    occ: BoolMask, along: BoolMask, max_gap_px: int, max_thick_px: int, corridor_px: int
) -> list[_Gap]:
    """Gaps along rows between occupied cells, at least one end on a wall running along the row.

    Args:
        occ: ``(H, W)`` occupied cells.
        along: ``(H, W)`` occupied cells on walls that run along the rows.
        max_gap_px: longest gap (cells between the two wall ends).
        max_thick_px: thickest fill (rows) accepted.
        corridor_px: a gap whose two ends both stay occupied this far beyond the fill on one
            side is the mouth of a corridor and is rejected.
    """
    h, w = occ.shape
    rr, cc = np.nonzero(occ)
    if rr.size < 2:
        return []
    same = rr[1:] == rr[:-1]
    glen = cc[1:] - cc[:-1] - 1
    sel = same & (glen >= 1) & (glen <= max_gap_px)
    sel &= along[rr[:-1], cc[:-1]] | along[rr[1:], cc[1:]]
    idx = np.flatnonzero(sel)
    if idx.size == 0:
        return []
    r = rr[idx]
    c0 = cc[idx] + 1
    c1 = cc[idx + 1] - 1
    diff = np.zeros((h, w + 1), dtype=np.int32)
    np.add.at(diff, (r, c0), 1)
    np.add.at(diff, (r, c1 + 1), -1)
    fill = np.cumsum(diff[:, :w], axis=1) > 0
    n, lab, stats = _components(fill, 8)
    run_label = lab[r, c0]
    order = np.argsort(run_label, kind="stable")
    bounds = np.searchsorted(run_label[order], np.arange(n + 1))
    gaps: list[_Gap] = []
    occ_pad = np.pad(occ, ((corridor_px + 1, corridor_px + 1), (2, 2)), constant_values=False)
    for k in range(1, n):
        x, y, bw, bh, _ = (int(v) for v in stats[k])
        if bh > max_thick_px:
            continue
        runs = order[bounds[k] : bounds[k + 1]]
        # corridor mouth: both jambs stay walled on one side of the fill
        left = np.asarray(occ_pad[:, x : x + 2].any(axis=1))  # columns x-2, x-1 of the grid
        right = np.asarray(occ_pad[:, x + bw + 2 : x + bw + 4].any(axis=1))
        top = slice(y + 1, y + 1 + corridor_px)  # rows y-corridor_px .. y-1 in the padded frame
        bottom = slice(y + bh + corridor_px + 1, y + bh + 2 * corridor_px + 1)
        corridor = False
        for side in (top, bottom):
            if left[side].mean() >= 0.8 and right[side].mean() >= 0.8:
                corridor = True
        if corridor:
            continue
        rows_k = r[runs]
        u1 = float(np.median(c0[runs]))
        u2 = float(np.median(c1[runs])) + 1.0
        v = (y + y + bh) / 2.0
        fill_idx = np.flatnonzero((lab[y : y + bh, x : x + bw] == k).ravel())
        fy, fx = np.divmod(fill_idx, bw)
        flat = (fy + y) * w + (fx + x)
        gaps.append(_Gap((int(rows_k.min()), int(rows_k.max())), (x, x + bw - 1), u1, u2, v, flat))
    return gaps


_SIDE_WALL = -1
_SIDE_SHADOW = -2


def _side_label(comp: NDArray[np.int32], cls: NDArray[np.int8], rows: slice, cols: slice) -> int:
    """What lies in a strip beside a gap.

    Returns the label (> 0) of the free region that fills most of the strip's open cells,
    0 for unknown space, ``_SIDE_SHADOW`` for a small unknown hole inside free space, or
    ``_SIDE_WALL`` when the strip is all wall (or outside the image).
    """
    c = comp[rows, cols]
    k = cls[rows, cols]
    n_free = int(np.count_nonzero(k == _C_FREE))
    n_unk = int(np.count_nonzero(k == _C_UNK))
    n_hole = int(np.count_nonzero(k == _C_HOLE))
    n_open = n_free + n_unk + n_hole
    if n_open == 0:
        return _SIDE_WALL
    if n_free * 2 >= n_open:
        labels = c[(k == _C_FREE) & (c > 0)]
        if labels.size == 0:
            return _SIDE_SHADOW
        vals, counts = np.unique(labels, return_counts=True)
        return int(vals[np.argmax(counts)])
    return 0 if n_unk >= n_hole else _SIDE_SHADOW


def close_doorways(
    m: OccupancyMap, *, door_width_m: float = 1.0, interior: bool = False
) -> tuple[OccupancyMap, StepReport, list[Door]]:
    """Close the gaps narrower than a door in axis-aligned walls.

    A gap is a run of non-occupied cells, along a row or a column, between two occupied
    cells at most ``door_width_m`` apart of which at least one lies on a wall running along
    that line (a wall piece of at least 0.25 m, one-cell holes bridged). The runs of one gap
    form its fill, which is drawn as wall. A gap is rejected when its fill is thicker than
    three wall thicknesses (the space between two blocks, not a hole in a wall), when both of
    its ends stay walled for 0.5 m (and three wall thicknesses) on one side of the wall (the
    mouth of a corridor narrower than a door), or when a side of it is wall.

    Which gaps are closed is decided on the map with every candidate closed: its 4-connected
    free regions are *inside* when they are the largest one or at least half of their border
    is wall (rooms), else *outside* (leak fans). A gap with an inside region on one side and
    unknown space or an outside region on the other leads out and is closed; one with inside
    regions on both sides is a doorway between rooms, closed only with ``interior=True``.

    Args:
        m: trinary map, walls along the image axes.
        door_width_m: widest gap that is closed (m).
        interior: also close doorways between rooms.

    Returns:
        ``(new_map, report, doors)``; ``report.name == "close_doorways"``, ``report.details``
        holds ``doors`` (doorways closed and listed), ``cracks`` (gaps under 0.25 m, closed
        but not listed), ``exterior`` and ``interior`` (gaps of each kind closed, cracks
        included), ``candidates`` (gaps found) and ``wall_thickness_m`` (the median wall
        thickness); one ``"auto"`` :class:`Door` per doorway closed, its end points on the
        wall's centre line at the two wall ends.

    Raises:
        UsageError: for a non-trinary map or a non-positive ``door_width_m``.
    """
    where = "close_doorways"
    _check_trinary(m, where)
    dw = float(door_width_m)
    if not math.isfinite(dw) or dw <= 0:
        raise UsageError(f"{where}: door_width_m must be a finite number > 0, got {door_width_m!r}")
    res = m.resolution_m
    g = m.grid
    occ = np.asarray(g == OCCUPIED)
    free = np.asarray(g == FREE)
    max_gap = math.floor(dw / res + 1e-9)
    min_wall = max(3, round(_MIN_WALL_M / res))
    horiz, vert = _wall_masks(occ, min_wall)
    t_px = _wall_thickness_px(horiz, vert)
    max_thick = max(2, math.ceil(_MAX_FILL_WALLS * t_px))
    corridor = max(3, math.ceil(3 * t_px), round(_CORRIDOR_M / res))

    h, w = occ.shape
    found: list[tuple[_Gap, bool]] = []  # (gap, transposed)
    if max_gap >= 1:
        for gap in _find_gaps(occ, horiz, max_gap, max_thick, corridor):
            found.append((gap, False))
        for gap in _find_gaps(occ.T, vert.T, max_gap, max_thick, corridor):
            found.append((gap, True))

    # every candidate closed: which free regions are rooms, which are fans
    closed_all = occ.copy()
    for gap, tr in found:
        closed_all.reshape(-1)[_to_flat(gap.fill, tr, w, h)] = True
    free_c = free & ~closed_all
    n_r, comp, stats = _components(free_c, 4)
    inside = np.zeros(n_r, dtype=bool)
    cls = _border_classes(free_c, closed_all, _HOLE_M2 / m.cell_area_m2)
    if n_r > 1:
        ring = _ring_counts(comp, n_r, cls, 4)
        inside = _wall_fraction(ring) >= _ROOM_WALL_FRAC
        area = stats[:, 4].copy()
        area[0] = -1
        inside[int(np.argmax(area))] = True
        inside[0] = False

    grid = g.copy()
    doors: list[Door] = []
    n_ext = n_int = n_cracks = 0
    flat_grid = grid.reshape(-1)
    min_door = _MIN_DOOR_M / res
    for gap, tr in found:
        cmp_o, cls_o = (comp.T, cls.T) if tr else (comp, cls)
        depth = max(2, math.ceil(t_px))
        r0, r1 = gap.rows
        c0, c1 = gap.cols
        cs = slice(c0, c1 + 1)
        above = _side_label(cmp_o, cls_o, slice(max(0, r0 - depth), r0), cs)
        below = _side_label(cmp_o, cls_o, slice(r1 + 1, r1 + 1 + depth), cs)
        if above < 0 or below < 0:
            continue
        in_a = above > 0 and bool(inside[above])
        in_b = below > 0 and bool(inside[below])
        if in_a and in_b:
            if not interior:
                continue
            n_int += 1
        elif in_a or in_b:
            n_ext += 1
        else:
            continue
        flat_grid[_to_flat(gap.fill, tr, w, h)] = OCCUPIED
        if gap.u2 - gap.u1 < min_door:
            n_cracks += 1
            continue
        uv = np.array([[gap.u1, gap.v], [gap.u2, gap.v]])
        if tr:
            uv = uv[:, ::-1]
        p = m.grid_to_world(uv)
        width_m = (gap.u2 - gap.u1) * res
        doors.append(Door(float(p[0, 0]), float(p[0, 1]), float(p[1, 0]), float(p[1, 1]), width_m, "auto"))
    out = m.with_grid(grid)
    details = {
        "doors": len(doors),
        "cracks": n_cracks,
        "exterior": n_ext,
        "interior": n_int,
        "candidates": len(found),
        "wall_thickness_m": round(t_px * res, 4),
    }
    return out, StepReport("close_doorways", changed_pixels(m, out), details), doors


def _to_flat(idx: NDArray[np.intp], transposed: bool, w: int, h: int) -> NDArray[np.intp]:
    """Flat indices found in the transposed ``(W, H)`` grid -> flat indices of the ``(H, W)`` grid."""
    if not transposed:
        return idx
    rows_t, cols_t = np.divmod(idx, h)  # row of the transposed grid = column of the grid
    return np.asarray(cols_t * w + rows_t, dtype=np.intp)
