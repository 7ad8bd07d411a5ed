"""Pixel-level cleaning of trinary occupancy maps: noise, and free space that leaked outside.

Both steps take a trinary map (after :func:`mapkit.occupancy.steps.to_trinary`: ``-1`` unknown,
``0`` free, ``100`` occupied) and return ``(new_map, StepReport)`` with the same shape,
resolution and origin. Every threshold is given in metres or square metres and converted
with the map's ``resolution_m``; nothing here is a pixel count.

:func:`remove_noise`
    isolated occupied specks, single-pixel salt, small unknown holes inside free space and
    small free islands inside unknown space.
:func:`remove_leaks`
    the free space that a LiDAR "sees" through windows and open doors (thin spikes and wide
    fans outside the walls, or a grey background that map_server read as free) becomes
    unknown, and so do the walls seen only through them; the building's free space stays.

All work is done on whole masks with OpenCV and numpy (distance transforms, morphology,
connected components); Python loops run over scales or a few iterations, never pixels.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
from numpy.typing import NDArray

from mapkit.errors import UsageError
from mapkit.occupancy.occmap import FREE, OCCUPIED, UNKNOWN, OccupancyMap
from mapkit.occupancy.steps import StepReport, changed_pixels

__all__ = ["remove_leaks", "remove_noise"]

BoolMask = NDArray[np.bool_]
Labels = NDArray[np.int32]

#: Ring classes used by :func:`_ring_counts`.
_C_FREE, _C_OCC, _C_UNK, _C_HOLE = 0, 1, 2, 3

_N4 = ((-1, 0), (1, 0), (0, -1), (0, 1))
_N8 = (*_N4, (-1, -1), (-1, 1), (1, -1), (1, 1))


# ================================================================ helpers


def _check_trinary(m: OccupancyMap, where: str) -> None:
    g = m.grid
    if m.mode != "trinary" or not np.isin(g, (UNKNOWN, FREE, OCCUPIED)).all():
        raise UsageError(f"{where}: needs a trinary map (-1/0/100); convert it with to_trinary() first")


def _positive(value: float, name: str, where: str, *, allow_zero: bool = False) -> float:
    v = float(value)
    if not math.isfinite(v) or v < 0 or (v == 0 and not allow_zero):
        bound = ">=" if allow_zero else ">"
        raise UsageError(f"{where}: {name} must be a finite number {bound} 0, got {value!r}")
    return v


def _area_px(area_m2: float, m: OccupancyMap) -> float:
    """An area in m² as a (fractional) number of cells."""
    return area_m2 / m.cell_area_m2


def _u8(mask: BoolMask) -> NDArray[np.uint8]:
    return mask.astype(np.uint8)


def _components(mask: BoolMask, connectivity: int) -> tuple[int, Labels, NDArray[np.int32]]:
    """``(n_labels, labels (H, W) int32, stats (n, 5))``; label 0 is the background."""
    n, labels, stats, _ = cv2.connectedComponentsWithStats(
        _u8(mask), connectivity=connectivity, ltype=cv2.CV_32S
    )
    return int(n), np.asarray(labels, dtype=np.int32), np.asarray(stats, dtype=np.int32)


def _dist_to(mask: BoolMask, *, border_is_target: bool) -> NDArray[np.float32]:
    """Euclidean distance in cells from every cell to the nearest cell of ``mask``.

    With ``border_is_target`` the outside of the image counts as part of ``mask`` (a disc
    cannot stick out of the map). Cells of ``mask`` are at distance 0; with an empty mask the
    distances are huge (> 1e18).
    """
    src = np.pad(~mask, 1, constant_values=not border_is_target)
    d = cv2.distanceTransform(_u8(src), cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    return np.asarray(d[1:-1, 1:-1], dtype=np.float32)


def _opening_disc(mask: BoolMask, radius_px: float) -> BoolMask:
    """Morphological opening of ``mask`` with a disc of ``radius_px``: the union of all discs
    of that radius that fit inside ``mask`` (the image border counts as outside)."""
    if radius_px <= 0:
        return mask.copy()
    centres = _dist_to(~mask, border_is_target=True) > radius_px
    if not centres.any():
        return np.zeros_like(mask)
    return np.asarray((_dist_to(centres, border_is_target=False) <= radius_px) & mask)


def _ring_counts(
    labels: Labels, n_labels: int, classes: NDArray[np.int8], n_classes: int, *, eight: bool = False
) -> NDArray[np.int64]:
    """How many cells of each class border each labelled region.

    Args:
        labels: ``(H, W)`` region labels, ``0`` = no region.
        n_labels: labels run ``1 .. n_labels - 1``.
        classes: ``(H, W)`` class of every cell, ``0 .. n_classes - 1``.
        n_classes: number of classes; the outside of the image counts as class ``_C_UNK``.
        eight: count 8-neighbours instead of 4-neighbours.

    Returns:
        ``(n_labels, n_classes)`` counts; row ``i`` counts the distinct cells outside region
        ``i`` that touch it (each cell once per region it touches).
    """
    h, w = labels.shape
    lab = np.pad(labels, 1, constant_values=0)
    cls = np.pad(classes, 1, constant_values=_C_UNK)
    keys: list[NDArray[np.int64]] = []
    for dr, dc in _N8 if eight else _N4:
        nb = lab[1 + dr : 1 + dr + h, 1 + dc : 1 + dc + w]
        here = lab[1 : 1 + h, 1 : 1 + w]
        sel = (nb > 0) & (nb != here)
        if not sel.any():
            continue
        rows, cols = np.nonzero(sel)
        pix = (rows + 1).astype(np.int64) * (w + 2) + (cols + 1)
        keys.append(pix * n_labels + nb[rows, cols])
    # cells just outside the image, next to a region on the image edge
    edge = np.zeros((h, w), dtype=np.int64)
    edge[0, :] += 1
    edge[-1, :] += 1
    edge[:, 0] += 1
    edge[:, -1] += 1
    out = np.zeros((n_labels, n_classes), dtype=np.int64)
    if keys:
        uniq = np.unique(np.concatenate(keys))
        pix, lbl = np.divmod(uniq, n_labels)
        c = cls.reshape(-1)[pix].astype(np.int64)
        out += np.bincount(lbl * n_classes + c, minlength=n_labels * n_classes).reshape(n_labels, n_classes)
    on_edge = (labels > 0) & (edge > 0)
    if on_edge.any():
        per_label = np.bincount(labels[on_edge], weights=edge[on_edge], minlength=n_labels)
        out[:, _C_UNK] += per_label.astype(np.int64)
    return out


def _classes(free: BoolMask, occ: BoolMask) -> NDArray[np.int8]:
    cls = np.full(free.shape, _C_UNK, dtype=np.int8)
    cls[free] = _C_FREE
    cls[occ] = _C_OCC
    return cls


# ============================================================== remove_noise


def remove_noise(
    m: OccupancyMap,
    *,
    speck_area_m2: float = 0.02,
    hole_area_m2: float = 0.1,
    salt: bool = True,
    keep_free_specks: bool = True,
) -> tuple[OccupancyMap, StepReport]:
    """Remove speckle from a trinary map.

    Four kinds of noise, removed in this order:

    * ``salt``: a single unknown cell whose 8 neighbours are all free becomes free (only with
      ``salt=True``); so does a single occupied cell there, but only with
      ``keep_free_specks=False``.
    * ``specks``: clusters of occupied cells whose total area is below ``speck_area_m2``
      and that lie more than about 0.1 m from any other occupied cell (so the dots of a
      dotted wall are not specks). A speck surrounded mostly by unknown space becomes
      unknown. A speck surrounded mostly by free space is, in a map made by a mapper that
      clears cells its rays pass through, something the scanner kept hitting from free
      space: a chair or table leg, a pole, a bin. Localization needs those (the Intel lab
      has 141 of them; removing them cost 2 % of its scans), so by default
      (``keep_free_specks=True``) they stay; with ``False`` they become free, for maps where
      moving people or objects left residue in free space.
    * ``holes``: 8-connected unknown blobs smaller than ``hole_area_m2``, not touching the
      image edge, whose neighbours are free (at least half) or occupied, become free. Blobs
      enclosed by occupied cells only (the inside of a pillar) stay unknown.
    * ``islands``: 8-connected free blobs smaller than ``hole_area_m2`` whose neighbours are
      at least half unknown become unknown.

    Args:
        m: trinary map.
        speck_area_m2: largest area of an occupied cluster that is removed (m²).
        hole_area_m2: largest area of an unknown hole or free island that is removed (m²).
        salt: also remove single-cell salt.
        keep_free_specks: keep occupied specks and single occupied cells in free space
            (obstacles); ``False`` turns them into free space.

    Returns:
        ``(new_map, report)``; ``report.name == "denoise"``, ``report.details`` holds the
        number of cells changed per kind (``salt_px``, ``speck_px``, ``hole_px``,
        ``island_px``) and the number of blobs (``specks``, ``holes``, ``islands``).

    Raises:
        UsageError: for a non-trinary map or a negative area.
    """
    where = "remove_noise"
    _check_trinary(m, where)
    speck_px = _area_px(_positive(speck_area_m2, "speck_area_m2", where, allow_zero=True), m)
    hole_px = _area_px(_positive(hole_area_m2, "hole_area_m2", where, allow_zero=True), m)
    grid = m.grid.copy()
    details: dict[str, int] = {}

    # --- salt: a lone non-free cell in free space
    n_salt = 0
    if salt:
        free = grid == FREE
        pad = np.pad(_u8(free), 1, constant_values=0)
        n_free_nb = cv2.boxFilter(pad, cv2.CV_16U, (3, 3), normalize=False, borderType=cv2.BORDER_CONSTANT)[
            1:-1, 1:-1
        ]
        lone = ~free & (n_free_nb == 8)
        if keep_free_specks:
            lone &= grid == UNKNOWN
        n_salt = int(lone.sum())
        grid[lone] = FREE
    details["salt_px"] = n_salt

    # --- specks: small, isolated clusters of occupied cells
    occ = grid == OCCUPIED
    n_specks = n_speck_px = 0
    if occ.any() and speck_px > 0:
        k = max(1, round(0.05 / m.resolution_m))
        near = cv2.dilate(_u8(occ), np.ones((2 * k + 1, 2 * k + 1), np.uint8)) > 0
        n, lab, _ = _components(near, 8)
        cluster = np.where(occ, lab, 0)
        size = np.bincount(cluster[occ], minlength=n)
        small = size < speck_px
        small[0] = False
        speck = small[cluster] & occ
        if speck.any():
            # what surrounds each speck: free or unknown (8-neighbours outside the cluster)
            cls = _classes(grid == FREE, occ)
            ring = _ring_counts(np.where(speck, cluster, 0).astype(np.int32), n, cls, 4, eight=True)
            in_free = ring[:, _C_FREE] >= ring[:, _C_UNK]
            if keep_free_specks:
                small &= ~in_free
                speck = small[cluster] & occ
            ids = cluster[speck]
            grid[speck] = np.where(in_free[ids], FREE, UNKNOWN).astype(np.int8)
            n_specks = int(np.count_nonzero(small & (size > 0)))
            n_speck_px = int(speck.sum())
    details["specks"] = n_specks
    details["speck_px"] = n_speck_px

    # --- holes: small unknown blobs enclosed by free (and occupied) cells
    unk = grid == UNKNOWN
    n_holes = n_hole_px = 0
    if unk.any() and hole_px > 0:
        n, lab, stats = _components(unk, 8)
        cls = _classes(grid == FREE, grid == OCCUPIED)
        ring = _ring_counts(lab, n, cls, 4, eight=True)
        x, y, w, h, area = (stats[:, i] for i in range(5))
        inside = (x > 0) & (y > 0) & (x + w < grid.shape[1]) & (y + h < grid.shape[0])
        fill = (area < hole_px) & inside & (ring[:, _C_FREE] * 2 >= ring[:, _C_FREE] + ring[:, _C_OCC])
        fill &= ring[:, _C_FREE] > 0
        fill[0] = False
        sel = fill[lab] & unk
        grid[sel] = FREE
        n_holes = int(fill.sum())
        n_hole_px = int(sel.sum())
    details["holes"] = n_holes
    details["hole_px"] = n_hole_px

    # --- islands: small free blobs inside unknown space
    free = grid == FREE
    n_isl = n_isl_px = 0
    if free.any() and hole_px > 0:
        n, lab, stats = _components(free, 8)
        cls = _classes(free, grid == OCCUPIED)
        ring = _ring_counts(lab, n, cls, 4, eight=True)
        drop = (stats[:, 4] < hole_px) & (ring[:, _C_UNK] * 2 >= ring.sum(axis=1))
        drop[0] = False
        sel = drop[lab] & free
        grid[sel] = UNKNOWN
        n_isl = int(drop.sum())
        n_isl_px = int(sel.sum())
    details["islands"] = n_isl
    details["island_px"] = n_isl_px

    out = m.with_grid(grid)
    return out, StepReport("denoise", changed_pixels(m, out), dict(details))


# ============================================================== remove_leaks


def _propagate_labels(seeds: Labels, allowed: BoolMask, max_iter: int) -> Labels:
    """Grow labelled seeds into ``allowed`` cells (geodesic, 4-neighbour steps).

    Each step gives every still unlabelled allowed cell the largest label among its
    neighbours; after ``max_iter`` steps (or when nothing changes) cells not reached keep 0.
    """
    lab = seeds.astype(np.float32)
    kernel = cv2.getStructuringElement(cv2.MORPH_CROSS, (3, 3))
    todo = allowed & (seeds == 0)
    for _ in range(max_iter):
        grown = cv2.dilate(lab, kernel)
        new = todo & (grown > 0)
        if not new.any():
            break
        lab[new] = grown[new]
        todo &= ~new
    return lab.astype(np.int32)


def _exterior_unknown(free: BoolMask, occ: BoolMask) -> BoolMask:
    """Unknown cells 8-connected to the image edge."""
    unk = ~free & ~occ
    if not unk.any():
        return unk
    n, lab, _ = _components(unk, 8)
    on_edge = np.zeros(n, dtype=bool)
    on_edge[np.unique(np.concatenate([lab[0, :], lab[-1, :], lab[:, 0], lab[:, -1]]))] = True
    on_edge[0] = False
    return np.asarray(on_edge[lab])


def _background_as_free(free: BoolMask, occ: BoolMask, radius_px: float) -> BoolMask:
    """Free cells that are really the map's unknown background (read as free by map_server).

    Such a map has no unknown space except, possibly, the blank canvas a rotation (deskew)
    left around the source image: the cells that are not exterior unknown fill their convex
    hull, and at least half of that region's rim is free. The background is then the union
    of the discs of ``radius_px`` that fit in free space (the canvas and the outside of the
    image counting as free) and whose centres connect to the image edge through other such
    centres. Centres, not discs, must connect, so the background does not pass through a
    door or window narrower than the disc even where the wall is thin. Returns an empty mask
    for an ordinary map.
    """
    ext = _exterior_unknown(free, occ)
    inner = ~ext
    if ext.any():
        if not inner.any():
            return np.zeros_like(free)
        pts = cv2.findNonZero(_u8(inner))
        hull = np.zeros(free.shape, dtype=np.uint8)
        cv2.fillConvexPoly(hull, cv2.convexHull(pts), 1)
        if inner.sum() < 0.97 * np.count_nonzero(hull):
            return np.zeros_like(free)
        rim = inner & (cv2.dilate(_u8(ext), np.ones((3, 3), np.uint8)) > 0)
        rim[0, :] |= inner[0, :]
        rim[-1, :] |= inner[-1, :]
        rim[:, 0] |= inner[:, 0]
        rim[:, -1] |= inner[:, -1]
        if free[rim].mean() < 0.5:
            return np.zeros_like(free)
    else:
        edge = np.concatenate([free[0, :], free[-1, :], free[1:-1, 0], free[1:-1, -1]])
        if edge.mean() < 0.5:
            return np.zeros_like(free)
    centres = _dist_to(~(free | ext), border_is_target=False) > radius_px
    n, lab, _ = _components(centres, 8)
    on_edge = np.unique(np.concatenate([lab[0, :], lab[-1, :], lab[:, 0], lab[:, -1]]))
    is_bg = np.zeros(n, dtype=bool)
    is_bg[on_edge] = True
    is_bg[0] = False
    seeds = is_bg[lab]
    if not seeds.any():
        return np.zeros_like(free)
    return np.asarray((_dist_to(seeds, border_is_target=False) <= radius_px) & free)


def _enclosure(
    occ: BoolMask, resolution_m: float, n_dir: int = 16, step_m: float = 0.1
) -> NDArray[np.float32]:
    """``(H, W)`` fraction of ``n_dir`` directions in which a ray from the cell meets an
    occupied cell before it leaves the image (1 = enclosed by walls all around).

    Computed on a copy of the map coarsened to about ``step_m`` per cell (an occupied
    cell makes its coarse cell occupied, which also closes one-cell gaps in dotted walls).
    """
    h, w = occ.shape
    f = max(1, round(step_m / resolution_m))
    hc, wc = -(-h // f), -(-w // f)
    padded = np.zeros((hc * f, wc * f), dtype=np.uint8)
    padded[:h, :w] = occ
    coarse = padded.reshape(hc, f, wc, f).max(axis=(1, 3))
    coarse = cv2.dilate(coarse, np.ones((3, 3), np.uint8))
    diag = math.ceil(math.hypot(hc, wc)) + 2
    centre = (diag / 2.0, diag / 2.0)
    count = np.zeros((hc, wc), dtype=np.float32)
    n_rot = max(1, n_dir // 4)
    for k in range(n_rot):
        angle = 90.0 * k / n_rot
        fwd = cv2.getRotationMatrix2D((wc / 2.0, hc / 2.0), angle, 1.0)
        fwd[:, 2] += (centre[0] - wc / 2.0, centre[1] - hc / 2.0)
        rot = cv2.warpAffine(coarse, fwd, (diag, diag), flags=cv2.INTER_NEAREST, borderValue=0)
        rb = rot > 0
        hits = (
            np.maximum.accumulate(rb, axis=1).astype(np.uint8)
            + np.maximum.accumulate(rb[:, ::-1], axis=1)[:, ::-1]
            + np.maximum.accumulate(rb, axis=0)
            + np.maximum.accumulate(rb[::-1], axis=0)[::-1]
        )
        back = cv2.warpAffine(
            hits, fwd, (wc, hc), flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP, borderValue=0
        )
        count += back
    full = np.repeat(np.repeat(count, f, axis=0), f, axis=1)[:h, :w]
    return np.asarray(full / (4 * n_rot), dtype=np.float32)


#: A territory (the free space around one wide part of the map) is a leak fan when its
#: border is mostly unknown (at least ``_FAN_UNKNOWN``) and less than ``_FAN_WALL_FRAC`` of
#: its non-free border is occupied ("unbounded"), or when it lies outside the walls: at least
#: ``_FAN_OUTSIDE_UNKNOWN`` of its border is unknown and rays from its cells hit a wall in
#: fewer than ``_FAN_OUTSIDE`` of the directions on average, or in fewer than
#: ``_FAN_ENCLOSURE`` while its mouth to the rest of the free space is under ``_FAN_MOUTH`` of
#: its border.
_FAN_UNKNOWN = 0.4
_FAN_WALL_FRAC = 0.15
_FAN_OUTSIDE_UNKNOWN = 0.3
_FAN_OUTSIDE = 0.65
_FAN_ENCLOSURE = 0.8
_FAN_MOUTH = 0.15
#: Cells of an "outside" fan whose own enclosure reaches this stay free (the part of a wide
#: door opening that lies inside the walls).
_PIXEL_ENCLOSURE = 0.85
#: A separate region (not the largest) stays when at least this fraction of its border is wall.
_ROOM_WALL_FRAC = 0.5
#: Below this fraction of occupied cells on the border of all free space the map has no
#: usable walls (e.g. a map whose walls read as unknown); fans are then not looked for.
_MIN_WALL_EVIDENCE = 0.1
#: Fans are territories around cells farther than this many leak widths from any wall.
_CELL_CLEARANCE = 1.25


def _border_classes(free: BoolMask, occ: BoolMask, hole_px: float) -> NDArray[np.int8]:
    """``(H, W)`` class per cell for judging borders: free, occupied, unknown, or hole.

    A hole is an 8-connected unknown blob smaller than ``hole_px`` cells that does not touch
    the image edge (a shadow behind furniture): it says nothing about inside or outside.
    """
    unk = ~free & ~occ
    cls = _classes(free, occ)
    if unk.any():
        _, lab, stats = _components(unk, 8)
        x, y, w, h, a = (stats[:, i] for i in range(5))
        hole = (a < hole_px) & (x > 0) & (y > 0) & (x + w < free.shape[1]) & (y + h < free.shape[0])
        hole[0] = False
        cls[hole[lab] & unk] = _C_HOLE
    return cls


def _wall_fraction(ring: NDArray[np.int64]) -> NDArray[np.float64]:
    """Occupied share of the non-free, non-hole border, per row of :func:`_ring_counts`."""
    occ = ring[..., _C_OCC]
    return np.asarray(occ / np.maximum(1, occ + ring[..., _C_UNK]), dtype=np.float64)


def _largest_per_group(group: NDArray[np.int64], size: NDArray[np.float64]) -> NDArray[np.bool_]:
    """``(n,)`` True for the largest member of each group (ties: the lowest index)."""
    order = np.lexsort((np.arange(len(size)), -size, group))
    first = np.ones(len(order), dtype=bool)
    first[1:] = group[order][1:] != group[order][:-1]
    out = np.zeros(len(size), dtype=bool)
    out[order[first]] = True
    return out


def _fan_mask(
    free: BoolMask, core: BoolMask, occ: BoolMask, cls: NDArray[np.int8], resolution_m: float, width_m: float
) -> tuple[BoolMask, int]:
    """Free cells of the leak fans (step 3 of :func:`remove_leaks`) and the number of fans."""
    s = _CELL_CLEARANCE * width_m / resolution_m
    dwall = _dist_to(occ, border_is_target=False)
    n_c, cells, _ = _components(core & free & (dwall > s), 4)
    if n_c <= 2:
        return np.zeros_like(free), 0
    terr = _propagate_labels(cells, free, math.ceil(2 * s) + 2)
    ring = _ring_counts(terr, n_c, cls, 4)
    total = np.maximum(1, ring.sum(axis=1))
    wall_frac = _wall_fraction(ring)
    unk_frac = ring[:, _C_UNK] / total
    mouth = ring[:, _C_FREE] / total
    enclosure = _enclosure(occ, resolution_m)
    t_area = np.bincount(terr.ravel(), minlength=n_c).astype(np.float64)
    t_enc = np.bincount(terr.ravel(), weights=enclosure.ravel(), minlength=n_c) / np.maximum(1.0, t_area)
    unbounded = (unk_frac >= _FAN_UNKNOWN) & (wall_frac < _FAN_WALL_FRAC)
    outside = (unk_frac >= _FAN_OUTSIDE_UNKNOWN) & (
        (t_enc < _FAN_OUTSIDE) | ((t_enc < _FAN_ENCLOSURE) & (mouth < _FAN_MOUTH))
    )
    is_fan = unbounded | outside
    is_fan[0] = False
    # never empty a connected region: keep its largest territory when all of them are fans
    _, rlab, _ = _components(free, 4)
    t_region = np.zeros(n_c, dtype=np.int64)
    t_region[terr.ravel()] = rlab.ravel()
    has_room = np.zeros(int(rlab.max()) + 1, dtype=bool)
    np.logical_or.at(has_room, t_region[1:], ~is_fan[1:])
    is_fan &= ~(_largest_per_group(t_region, t_area) & ~has_room[t_region])
    whole = is_fan & ~outside
    fans = free & (whole[terr] | (is_fan[terr] & (enclosure < _PIXEL_ENCLOSURE)))
    return fans, int(is_fan.sum())


def remove_leaks(
    m: OccupancyMap,
    *,
    leak_width_m: float = 0.6,
    min_region_area_m2: float = 4.0,
    keep_regions: int | None = None,
) -> tuple[OccupancyMap, StepReport]:
    """Turn the free space that leaked outside the building into unknown.

    A LiDAR sees through windows and open doors; the map then shows free space outside the
    walls as thin spikes and wide fans bounded by unknown space. The building's free space
    stays; the rest of the free space becomes unknown, and so do the occupied cells that
    were only seen through the leaks (step 5). No cell becomes free or occupied.

    The steps, all on whole masks:

    1. *Background read as free.* In a map whose grey background map_server reads as free
       (no unknown space but, maybe, the blank canvas around a rotated image, and a mostly
       free rim), the discs of radius ``max(2 m, 3 * leak_width_m)`` that fit in free space
       and connect to the image edge are background.
    2. *Spikes.* The free mask is opened with a disc of diameter ``leak_width_m``; free cells
       farther than the disc radius from the opened mask (the tips of protrusions narrower
       than ``leak_width_m``) go. Corners and short narrow passages (a doorway through a
       wall) lie within that radius and stay.
    3. *Fans.* The wide free space farther than ``1.25 * leak_width_m`` from any wall falls
       apart into cells (door openings narrower than about ``2.5 * leak_width_m`` separate
       them); every free cell joins its geodesically nearest cell, giving territories. A
       territory is a fan when its border is mostly unknown and under 15 % occupied (unknown
       holes smaller than ``min_region_area_m2`` do not count), or when it lies outside the
       walls: rays from its cells hit a wall in under 65 % of 16 directions on average (under
       80 % if it meets the rest of the free space only through a narrow mouth); of such a
       fan, cells enclosed in at least 85 % of the directions stay. A connected free region
       whose territories are all fans keeps its largest one. Maps whose free space is
       bounded by almost no occupied cells (under 10 %) skip this step.
    4. *Regions.* Of the 4-connected free regions left, the largest stays, and so does any
       other region of at least ``min_region_area_m2`` whose border is at least half
       occupied. With ``keep_regions=n`` the ``n`` largest regions stay instead.
    5. *Stray walls.* Clusters of occupied cells (cells closer than about 0.1 m belong to one
       cluster) none of whose cells lies within ``leak_width_m`` of the free space kept (the
       hits at the far end of a fan) become unknown. Skipped when no free space is kept.

    Args:
        m: trinary map.
        leak_width_m: protrusions narrower than this are spikes (m).
        min_region_area_m2: smallest separate region kept besides the largest one (m²).
        keep_regions: keep exactly this many regions, the largest (``None``: decide as above).

    Returns:
        ``(new_map, report)``; ``report.name == "leaks"``; ``report.details`` holds
        ``regions_kept``, ``regions_removed``, ``area_removed_m2``, the area removed per step
        (``background_m2``, ``spikes_m2``, ``fans_m2``, ``regions_m2``), ``fans`` (number of
        fan territories), ``wall_evidence`` (occupied share of the border of free space) and
        ``stray_occupied_m2`` (occupied area turned unknown; not in ``area_removed_m2``).

    Raises:
        UsageError: for a non-trinary map, a non-positive width, a negative area or a
            ``keep_regions`` below 1.
    """
    where = "remove_leaks"
    _check_trinary(m, where)
    width = _positive(leak_width_m, "leak_width_m", where)
    hole_px = _area_px(_positive(min_region_area_m2, "min_region_area_m2", where, allow_zero=True), m)
    if keep_regions is not None and (
        isinstance(keep_regions, bool) or not isinstance(keep_regions, int) or keep_regions < 1
    ):
        raise UsageError(f"{where}: keep_regions must be a whole number >= 1 or None, got {keep_regions!r}")
    res = m.resolution_m
    g = m.grid
    free0 = np.asarray(g == FREE)
    occ = np.asarray(g == OCCUPIED)
    cell_m2 = m.cell_area_m2

    # 1. background read as free
    bg = _background_as_free(free0, occ, max(2.0, 3.0 * width) / res)
    free1 = free0 & ~bg

    # 2. spikes
    r = 0.5 * width / res
    core = _opening_disc(free1, r)
    if core.any():
        free2 = free1 & (_dist_to(core, border_is_target=False) <= r + 1.0)
    else:  # nothing is wider than a spike: leave it to the region step
        core, free2 = free1, free1
    spikes = free1 & ~free2

    # 3. fans
    cls = _border_classes(free2, occ, hole_px)
    ring_all = _ring_counts(free2.astype(np.int32), 2, cls, 4)[1]
    wall_evidence = float(_wall_fraction(ring_all))
    fans = np.zeros_like(free2)
    n_fans = 0
    if wall_evidence >= _MIN_WALL_EVIDENCE and free2.any():
        fans, n_fans = _fan_mask(free2, core, occ, cls, res, width)
    free3 = free2 & ~fans

    # 4. regions
    n_r, rlab, rstats = _components(free3, 4)
    keep = np.zeros(n_r, dtype=bool)
    if n_r > 1:
        area = rstats[:, 4].astype(np.int64)
        area[0] = -1
        ranked = np.argsort(-area, kind="stable")
        if keep_regions is not None:
            keep[ranked[:keep_regions]] = True
        else:
            ring = _ring_counts(rlab, n_r, _border_classes(free3, occ, hole_px), 4)
            keep = (area >= hole_px) & (_wall_fraction(ring) >= _ROOM_WALL_FRAC)
            keep[ranked[0]] = True
        keep[0] = False
    free4 = keep[rlab] & free3
    n_kept = int(keep.sum())

    # 5. stray walls
    stray = np.zeros_like(occ)
    if free4.any() and occ.any():
        k = max(1, round(0.05 / res))
        near = cv2.dilate(_u8(occ), np.ones((2 * k + 1, 2 * k + 1), np.uint8)) > 0
        n_o, olab, _ = _components(near, 8)
        reach = np.full(n_o, np.inf)
        np.minimum.at(reach, olab[occ], _dist_to(free4, border_is_target=False)[occ])
        far = reach > width / res
        far[0] = False
        stray = far[olab] & occ

    grid = g.copy()
    grid[free0 & ~free4] = UNKNOWN
    grid[stray] = UNKNOWN
    out = m.with_grid(grid)
    details = {
        "regions_kept": n_kept,
        "regions_removed": max(0, n_r - 1 - n_kept),
        "area_removed_m2": float(np.count_nonzero(free0 & ~free4) * cell_m2),
        "background_m2": float(np.count_nonzero(bg) * cell_m2),
        "spikes_m2": float(np.count_nonzero(spikes) * cell_m2),
        "fans_m2": float(np.count_nonzero(fans) * cell_m2),
        "regions_m2": float(np.count_nonzero(free3 & ~free4) * cell_m2),
        "fans": n_fans,
        "wall_evidence": round(wall_evidence, 3),
        "stray_occupied_m2": float(np.count_nonzero(stray) * cell_m2),
    }
    return out, StepReport("leaks", changed_pixels(m, out), details)
