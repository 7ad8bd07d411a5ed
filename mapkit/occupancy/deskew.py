"""Wall directions, deskewing, wall thickening and cropping of occupancy maps.

Wall angles
-----------
A wall angle is the direction of a wall in the **map frame** (x right, y up, so it includes
the YAML origin's yaw), in degrees, taken modulo 90 (a floor plan's walls run along two
perpendicular directions) and reported in ``[-45, 45)``.

Two independent ways to measure it:

* :func:`estimate_wall_angles` (method A, used by :func:`deskew`) reads the orientation of
  the image gradient along the walls: a histogram of locally averaged gradient directions
  folded modulo 90 degrees finds the wall families; each family's direction is then
  polished to a hundredth of a degree by the angle along which the wall cells' projections
  are sharpest (gradients alone keep a bias of a few tenths of a degree on rasterised walls
  a few degrees off the axes).
* :func:`measure_tilt` (method B, used to verify) finds long straight walls one by one
  (Hough transform seeds, then a robust line fit to each wall's cells) and reports how far
  the long walls lie from the axes, as a length-weighted median.

What counts as wall evidence: the occupied cells. A few SLAM maps (Willow Garage) barely mark
walls as occupied, the wall is only the border between free and unknown space; when the
occupied cells do not form long runs (see :func:`walls_from_occupied`), both methods use the
border of the free space as well.

Deskew and frames
-----------------
:func:`deskew` rotates the map into a new frame ``clean`` whose walls are axis-aligned and
whose origin yaw is 0. ``T_clean_source`` (``p_clean = T_clean_source * p_source``) is a pure
rotation about the source map-frame origin by the smallest angle that aligns the walls modulo
90 degrees, so the two frames stay close. A source image whose origin yaw is 180 degrees (the
picture upside down in the map frame) is drawn the right way up in the cleaned map.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from mapkit.errors import UsageError
from mapkit.geometry import Pose2D
from mapkit.occupancy.occmap import (
    DEFAULT_FREE_THRESH,
    DEFAULT_OCCUPIED_THRESH,
    FREE,
    OCCUPIED,
    UNKNOWN,
    OccupancyMap,
)
from mapkit.occupancy.steps import StepReport

__all__ = [
    "FamilyTilt",
    "TiltMeasurement",
    "WallAngles",
    "crop_to_content",
    "deskew",
    "estimate_wall_angles",
    "measure_tilt",
    "thicken_walls",
    "tilt_after_deskew",
    "walls_from_occupied",
]

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

# ---------------------------------------------------------------- wall evidence
_WALL_PIECE_SPAN_M = 1.0  # occupied pieces spanning less are specks, furniture, people: not walls
_LONG_OCCUPIED_MIN_RATIO = 0.02  # walls are occupied when their long pieces have this many cells
# per free cell touching unknown space

# ------------------------------------------------------------ method A (gradients)
_GRAD_SIGMA_PX = 3.0  # smoothing before the gradient: damps the pixel staircase of tilted walls
_GRAD_MIN_REL = 0.01  # gradients weaker than this fraction of the strongest are ignored
_HIST_BIN_DEG = 0.25
_HIST_SMOOTH_DEG = 1.0
_FIELD_SIGMA_PX = 12.0  # local averaging of gradient directions (spans several staircase steps)
_MODE_BANDWIDTH_DEG = 1.0  # mean-shift kernel on the histogram's peak
_POLISH_RANGE_DEG = 1.0  # the projection polish searches this far from the peak
_PROFILE_BIN_PX = 0.25
_PROFILE_KERNEL_PX = 1.0
_SHARE_HALF_WIDTH_DEG = 2.5  # evidence this close to a direction supports it
_SECONDARY_MIN_SEPARATION_DEG = 5.0
_SECONDARY_MIN_SHARE = 0.08  # of all wall evidence
_SECONDARY_MIN_RATIO = 0.3  # of the dominant direction's share

# ---------------------------------------------------------------- method B (lines)
_HOUGH_THETA_DEG = 0.25
_LINE_BAND_PX = 1.5  # cells this close to a line belong to it
_LINE_GAP_M = 0.25  # a wall may have gaps up to this long
_LINE_FIT_ITERATIONS = 6
_LINE_CAPTURE_PX = 2.5  # the first fit takes cells this close to the Hough seed
_FAMILY_HALF_WIDTH_DEG = 4.0  # walls this close to the dominant family's direction belong to it
_FAMILY_BANDWIDTH_DEG = 1.0
_FAMILY_MIN_SUPPORT_RATIO = 0.5  # of the best-supported family, to be a candidate axis family

# ------------------------------------------------------------------ resampling
_OCCUPIED_LEVEL = 0.25  # interpolated occupied fraction above which a rotated cell is occupied
_FREE_LEVEL = 0.5  # interpolated free fraction from which a rotated cell is free
_SNAP_PX = 0.05  # a rotation moving no cell by more than this is done as an exact quarter turn


def _fold_deg(angle_deg: FloatArray | float) -> FloatArray:
    """Angles (deg) modulo 90 into ``[-45, 45)``; any shape."""
    return np.asarray((np.asarray(angle_deg, dtype=np.float64) + 45.0) % 90.0 - 45.0)


def _fold1(angle_deg: float) -> float:
    return float(_fold_deg(angle_deg))


# ==================================================================== evidence


def _free_border(m: OccupancyMap) -> BoolArray:
    """``(H, W)`` free cells with a non-free 4-neighbour (the outline of the free space)."""
    nonfree = (~m.free_mask).astype(np.uint8)
    cross = cv2.getStructuringElement(cv2.MORPH_CROSS, (3, 3))
    touched = cv2.dilate(nonfree, cross, borderType=cv2.BORDER_CONSTANT, borderValue=0).astype(bool)
    return np.asarray(m.free_mask & touched)


def walls_from_occupied(m: OccupancyMap) -> bool:
    """Whether the map's walls are its occupied cells (else the border of free space is used).

    True when the occupied cells in connected components that span at least 1 m number at
    least 2 % of the free cells that touch unknown space. Willow Garage's map (walls drawn
    only as the free/unknown border, 0.2 % of its cells occupied, in specks) is the case
    this catches.
    """
    long_cells = int(np.count_nonzero(_long_pieces(m, _WALL_PIECE_SPAN_M)))
    unknown = m.unknown_mask.astype(np.uint8)
    near_unknown = cv2.dilate(unknown, np.ones((3, 3), np.uint8)).astype(bool)
    border_cells = int(np.count_nonzero(m.free_mask & near_unknown))
    return long_cells > 0 and long_cells >= _LONG_OCCUPIED_MIN_RATIO * border_cells


def _long_pieces(m: OccupancyMap, min_span_m: float) -> BoolArray:
    """``(H, W)`` occupied cells in 8-connected pieces whose bounding box diagonal is >= ``min_span_m``."""
    occ = m.occupied_mask
    if min_span_m <= 0 or not occ.any():
        return occ
    _, labels_cv, stats, _ = cv2.connectedComponentsWithStats(occ.astype(np.uint8), connectivity=8)
    labels = np.asarray(labels_cv, dtype=np.intp)
    span_m = np.hypot(stats[:, cv2.CC_STAT_WIDTH], stats[:, cv2.CC_STAT_HEIGHT]) * m.resolution_m
    keep = span_m >= min_span_m
    keep[0] = False
    return np.asarray(keep[labels])


def _content_box(mask: BoolArray, pad: int) -> tuple[slice, slice] | None:
    """Row and column slices of the bounding box of ``mask`` grown by ``pad`` cells."""
    rows = np.flatnonzero(mask.any(axis=1))
    if rows.size == 0:
        return None
    cols = np.flatnonzero(mask.any(axis=0))
    h, w = mask.shape
    return (
        slice(max(0, int(rows[0]) - pad), min(h, int(rows[-1]) + 1 + pad)),
        slice(max(0, int(cols[0]) - pad), min(w, int(cols[-1]) + 1 + pad)),
    )


# ================================================================ method A


@dataclass(frozen=True)
class WallAngles:
    """Wall directions of a map (method A).

    Attributes:
        dominant_deg: dominant wall direction in the map frame, modulo 90, in ``[-45, 45)``.
        secondary_deg: a second wall family (map frame, modulo 90) with substantial support
            and at least 5 degrees from the dominant one, else ``None``.
        dominant_share: fraction of the wall evidence (coherence-weighted gradient
            magnitude) whose local direction lies within 2.5 degrees of the dominant one.
        secondary_share: the same for the secondary direction (0.0 when there is none).
    """

    dominant_deg: float
    secondary_deg: float | None
    dominant_share: float
    secondary_share: float


@dataclass(frozen=True)
class _Evidence:
    """A map's wall evidence for method A.

    ``phi_deg``, ``weight``, ``rows``, ``cols`` are ``(N,)`` over the cells of the (padded,
    cropped) evidence image ``shape`` with a gradient: its direction in the map frame (full
    circle, degrees) and magnitude. ``cells_px`` is ``(M, 2)``: the map-frame centres of the
    wall cells divided by the resolution (so in cells).
    """

    phi_deg: FloatArray
    weight: FloatArray
    rows: NDArray[np.intp]
    cols: NDArray[np.intp]
    shape: tuple[int, int]
    cells_px: FloatArray


def _wall_evidence(m: OccupancyMap) -> _Evidence | None:
    """Smoothed-gradient directions and cells of the walls of ``m``; ``None`` without walls.

    Occupied walls (:func:`walls_from_occupied`): the occupied cells in pieces spanning at
    least 1 m (specks, furniture and people are not walls). Otherwise the image occupied 1,
    unknown 0.5, free 0, whose free/unknown border is an edge of half contrast, and the
    cells of that border.
    """
    occupied_walls = walls_from_occupied(m)
    if occupied_walls:
        wall_cells = _long_pieces(m, _WALL_PIECE_SPAN_M)
        evidence = wall_cells.astype(np.float32)
    else:
        wall_cells = np.asarray(m.occupied_mask | _free_border(m))
        evidence = m.occupied_mask.astype(np.float32) + np.float32(0.5) * m.unknown_mask.astype(np.float32)
    pad = math.ceil(4 * _GRAD_SIGMA_PX + _FIELD_SIGMA_PX)
    box = _content_box(wall_cells, pad)
    if box is None:
        return None
    # pad so walls on the image edge get both of their edges: nothing is beyond the image
    # (occupied evidence), or more unknown space (free/unknown border evidence)
    img = np.pad(evidence[box], pad, mode="constant" if occupied_walls else "edge")
    smooth = cv2.GaussianBlur(img, (0, 0), _GRAD_SIGMA_PX, borderType=cv2.BORDER_REPLICATE)
    gx = cv2.Scharr(smooth, cv2.CV_32F, 1, 0, borderType=cv2.BORDER_REPLICATE)
    gy_down = cv2.Scharr(smooth, cv2.CV_32F, 0, 1, borderType=cv2.BORDER_REPLICATE)
    mag = np.hypot(gx, gy_down)
    top = float(mag.max())
    if top <= 0.0:
        return None
    rows, cols = np.nonzero(mag > _GRAD_MIN_REL * top)
    # image v grows downwards, grid/map y upwards: the y component changes sign
    phi = np.degrees(np.arctan2(-gy_down[rows, cols], gx[rows, cols]).astype(np.float64))
    wr, wc = np.nonzero(wall_cells)
    return _Evidence(
        phi_deg=phi + m.origin.yaw_deg,
        weight=mag[rows, cols].astype(np.float64),
        rows=rows,
        cols=cols,
        shape=(int(img.shape[0]), int(img.shape[1])),
        cells_px=m.cell_centers_world(wr, wc) / m.resolution_m,
    )


def _histogram_mod90(angle_deg: FloatArray, weight: FloatArray) -> FloatArray:
    """Circularly smoothed, normalised histogram ``(90 / bin,)`` of angles modulo 90 degrees."""
    n_bins = round(90.0 / _HIST_BIN_DEG)
    idx = np.minimum((np.mod(angle_deg, 90.0) / _HIST_BIN_DEG).astype(np.intp), n_bins - 1)
    hist = np.bincount(idx, weights=weight, minlength=n_bins)
    half = math.ceil(4 * _HIST_SMOOTH_DEG / _HIST_BIN_DEG)
    x = np.arange(-half, half + 1) * _HIST_BIN_DEG
    kernel = np.exp(-0.5 * (x / _HIST_SMOOTH_DEG) ** 2)
    wrapped = np.concatenate([hist[-half:], hist, hist[:half]])
    smooth = np.convolve(wrapped, kernel / kernel.sum(), mode="valid")
    total = float(smooth.sum())
    return np.asarray(smooth / total if total > 0 else smooth, dtype=np.float64)


def _local_directions(e: _Evidence) -> tuple[FloatArray, FloatArray]:
    """Locally averaged wall direction (deg, map frame) and its weight, both ``(N,)``.

    Each gradient becomes the vector at four times its angle (so directions 90 degrees
    apart coincide) scaled by its magnitude; the vectors are averaged with a Gaussian of
    ``_FIELD_SIGMA_PX``, which spans several steps of a rasterised tilted wall: the raw
    gradient histogram of a wall 2 degrees off the axes peaks at 0 (the flat runs of its
    pixel staircase), the averaged one near 2. The weight is the magnitude times the local
    coherence ``|mean vector| / mean magnitude`` in ``[0, 1]``: straight walls count fully,
    corners, clutter and speckle little.
    """
    quad = np.radians(e.phi_deg) * 4.0
    fields = []
    for values in (e.weight * np.cos(quad), e.weight * np.sin(quad), e.weight):
        f = np.zeros(e.shape, np.float32)
        f[e.rows, e.cols] = values
        blurred = cv2.GaussianBlur(f, (0, 0), _FIELD_SIGMA_PX, borderType=cv2.BORDER_CONSTANT)
        fields.append(blurred[e.rows, e.cols].astype(np.float64))
    sx, sy, sw = fields
    direction = np.degrees(np.arctan2(sy, sx)) / 4.0
    coherence = np.clip(np.hypot(sx, sy) / np.maximum(sw, 1e-12), 0.0, 1.0)
    return direction, e.weight * coherence


def _mean_shift(angle_deg: FloatArray, weight: FloatArray, start_deg: float) -> float:
    """Mode of weighted angles (modulo 90) nearest ``start_deg``: Gaussian-kernel mean shift."""
    est = start_deg
    for _ in range(100):
        d = _fold_deg(angle_deg - est)
        k = weight * np.exp(-0.5 * (d / _MODE_BANDWIDTH_DEG) ** 2)
        total = float(k.sum())
        if total <= 0:
            break
        step = float(np.sum(k * d)) / total
        est += step
        if abs(step) < 1e-6:
            break
    return _fold1(est)


def _projection_sharpness(cells_px: FloatArray, angles_deg: FloatArray) -> FloatArray:
    """``(K,)`` how sharply the wall cells line up along each angle and its perpendicular.

    For each angle the cells ``(M, 2)`` are projected on the two axes of a frame turned by
    it; each projection's density (0.25-cell bins, Gaussian kernel of 1 cell) is squared and
    summed. Walls along the frame's axes pile into narrow peaks, so the score is largest
    when the frame's axes run exactly along the walls.
    """
    r = math.ceil(4 * _PROFILE_KERNEL_PX / _PROFILE_BIN_PX)
    kernel = np.exp(-0.5 * ((np.arange(-r, r + 1) * _PROFILE_BIN_PX) / _PROFILE_KERNEL_PX) ** 2)
    scores = np.empty(angles_deg.size)
    for i, theta in enumerate(np.radians(angles_deg)):
        total = 0.0
        for ax, ay in ((-math.sin(theta), math.cos(theta)), (math.cos(theta), math.sin(theta))):
            proj = (cells_px[:, 0] * ax + cells_px[:, 1] * ay) / _PROFILE_BIN_PX
            proj -= proj.min()
            lo = np.floor(proj).astype(np.intp)
            frac = proj - lo
            n = int(lo.max()) + 2
            density = np.bincount(lo, weights=1.0 - frac, minlength=n) + np.bincount(
                lo + 1, weights=frac, minlength=n
            )
            total += float(density @ np.convolve(density, kernel, mode="same"))
        scores[i] = total
    return scores


def _sharpest_angle(cells_px: FloatArray, start_deg: float) -> float:
    """The angle within ``_POLISH_RANGE_DEG`` of ``start_deg`` of sharpest wall projections.

    Coarse (0.1 degree) then fine (0.01 degree) search, with a parabola through the best
    fine sample and its neighbours.
    """
    best = start_deg
    for half, step in ((_POLISH_RANGE_DEG, 0.1), (0.15, 0.01)):
        angles = best + np.arange(-half, half + step / 2, step)
        scores = _projection_sharpness(cells_px, angles)
        k = int(np.argmax(scores))
        best = float(angles[k])
    if 0 < k < scores.size - 1:
        y0, y1, y2 = scores[k - 1], scores[k], scores[k + 1]
        curvature = y0 - 2.0 * y1 + y2
        if curvature < 0:
            best += 0.5 * step * (y0 - y2) / curvature
    return _fold1(best)


def _share(angle_deg: FloatArray, weight: FloatArray, center_deg: float, half_width_deg: float) -> float:
    total = float(weight.sum())
    if total <= 0:
        return 0.0
    near = np.abs(_fold_deg(angle_deg - center_deg)) <= half_width_deg
    return float(weight[near].sum()) / total


def estimate_wall_angles(m: OccupancyMap) -> WallAngles:
    """Dominant (and secondary) wall directions of ``m`` from its gradient orientations.

    Method A:

    1. Wall evidence (occupied pieces spanning at least 1 m, or the free/unknown border
       for maps without occupied walls; see :func:`walls_from_occupied`) is smoothed
       (Gaussian, 3 px) and differentiated (Scharr).
    2. The gradients are averaged locally at four times their angle (12 px Gaussian) into a
       per-cell wall direction modulo 90 degrees, weighted by magnitude and coherence.
    3. These fill a histogram (0.25 degree bins, smoothed by 1 degree); its peak, refined
       by a 1 degree mean shift, is the dominant family.
    4. The family's direction is polished to a hundredth of a degree: within 1 degree of
       it, the angle along which the wall cells' projections are sharpest. Steps 1 to 3
       keep a bias of up to a few tenths of a degree for rasterised walls a few degrees off
       the axes (the pixel staircase); the projection of cell centres has none.
    5. The strongest other histogram peak at least 5 degrees away, refined the same way,
       is the secondary family when it holds at least 8 % of the evidence and 30 % as much
       as the dominant one.

    A map without wall evidence gives ``0.0`` and shares of 0.
    """
    e = _wall_evidence(m)
    if e is None or e.phi_deg.size == 0:
        return WallAngles(0.0, None, 0.0, 0.0)
    local, weight = _local_directions(e)
    hist = _histogram_mod90(local, weight)
    centers = _fold_deg((np.arange(hist.size, dtype=np.float64) + 0.5) * _HIST_BIN_DEG)
    peak = _mean_shift(local, weight, float(centers[int(np.argmax(hist))]))
    dominant = _sharpest_angle(e.cells_px, peak)
    dominant_share = _share(local, weight, dominant, _SHARE_HALF_WIDTH_DEG)

    secondary: float | None = None
    secondary_share = 0.0
    is_peak = (hist >= np.roll(hist, 1)) & (hist > np.roll(hist, -1))
    far = np.abs(_fold_deg(centers - dominant)) >= _SECONDARY_MIN_SEPARATION_DEG
    candidates = np.flatnonzero(is_peak & far)
    if candidates.size:
        start = float(centers[int(candidates[np.argmax(hist[candidates])])])
        cand = _sharpest_angle(e.cells_px, _mean_shift(local, weight, start))
        separation = abs(_fold1(cand - dominant))
        if separation >= _SECONDARY_MIN_SEPARATION_DEG:
            half = min(_SHARE_HALF_WIDTH_DEG, 0.5 * separation)
            share = _share(local, weight, cand, half)
            if share >= _SECONDARY_MIN_SHARE and share >= _SECONDARY_MIN_RATIO * _share(
                local, weight, dominant, half
            ):
                secondary, secondary_share = cand, share
    return WallAngles(
        dominant_deg=dominant,
        secondary_deg=secondary,
        dominant_share=dominant_share,
        secondary_share=secondary_share,
    )


# ================================================================ method B


@dataclass(frozen=True)
class TiltMeasurement:
    """How far a map's long walls lie from the axes (method B).

    The long walls are grouped into families of common direction (modulo 90 degrees); the
    *axis family* is, of the families with at least half the wall length of the largest,
    the one nearest the axes: the walls a deskew is meant to align. The other long walls
    run at other angles by design or by mapping error (a second wing, a diagonal corridor,
    ray fans in maps without occupied walls) and are listed in ``segments_deg`` but do not
    count in the residual.

    Attributes:
        residual_deg: length-weighted median of ``|deviation from the nearest axis|`` over
            the axis family, map frame (``nan`` when no long wall was found).
        max_long_wall_deg: the largest ``|deviation|`` within the axis family.
        n_segments: number of long wall segments found (all families).
        segments_deg: signed deviation from the nearest axis of every long segment, map
            frame, in ``[-45, 45)``, longest first.
        offset_deg: length-weighted median of the signed deviations of the axis family: the
            tilt a deskew should remove.
        family_share: fraction of the long-wall length in the axis family.
        segments_length_m: length of each segment, same order as ``segments_deg``.
    """

    residual_deg: float
    max_long_wall_deg: float
    n_segments: int
    segments_deg: list[float]
    offset_deg: float = math.nan
    family_share: float = 0.0
    segments_length_m: list[float] = field(default_factory=list)


def _weighted_median(values: FloatArray, weights: FloatArray) -> float:
    order = np.argsort(values)
    cum = np.cumsum(weights[order])
    return float(values[order][int(np.searchsorted(cum, 0.5 * cum[-1]))])


def _fit_segments(wall: BoolArray, min_length_px: float, gap_px: float) -> FloatArray:
    """Long straight runs of wall cells: ``(K, 4)`` ends ``[u0, v0, u1, v1]`` in px, longest first.

    Coordinates are image column/row with cell centres at integers (OpenCV's convention).

    Seeds come from a probabilistic Hough transform (0.25 degree steps). Each seed takes the
    cells within 2.5 px of it (a thick wall whole), then is grown along its line (cells
    within 1.5 px, gaps up to ``gap_px``) and refitted by a robust (Huber) line fit, six
    times in all; the cells of a found wall are not used again. Longest seeds go first.
    """
    hough_img = wall.astype(np.uint8) * 255
    lines = cv2.HoughLinesP(
        hough_img,
        1.0,
        math.radians(_HOUGH_THETA_DEG),
        int(max(5, round(0.5 * min_length_px))),
        minLineLength=min_length_px,
        maxLineGap=gap_px,
    )
    if lines is None:
        return np.zeros((0, 4))
    seeds = np.asarray(lines, dtype=np.float64).reshape(-1, 4)
    seed_len = np.hypot(seeds[:, 2] - seeds[:, 0], seeds[:, 3] - seeds[:, 1])
    v_px, u_px = np.nonzero(wall)
    u = u_px.astype(np.float64)
    v = v_px.astype(np.float64)
    available = np.ones(u.size, dtype=bool)
    found: list[tuple[float, float, float, float]] = []
    for i in np.argsort(-seed_len):
        if seed_len[i] <= 0:
            continue
        p0 = seeds[i, :2].copy()
        d = (seeds[i, 2:] - seeds[i, :2]) / seed_len[i]
        t_lo, t_hi = 0.0, float(seed_len[i])
        members: NDArray[np.intp] | None = None
        for it in range(_LINE_FIT_ITERATIONS):
            band = _LINE_CAPTURE_PX if it == 0 else _LINE_BAND_PX
            du = u - p0[0]
            dv = v - p0[1]
            t = du * d[0] + dv * d[1]
            dist = du * -d[1] + dv * d[0]
            reach = gap_px + min_length_px
            near = available & (np.abs(dist) <= band) & (t >= t_lo - reach) & (t <= t_hi + reach)
            idx = np.flatnonzero(near)
            if idx.size < 2:
                members = None
                break
            ts = np.sort(t[idx])
            breaks = np.flatnonzero(np.diff(ts) > gap_px)
            starts = np.concatenate([[0], breaks + 1])
            ends = np.concatenate([breaks, [ts.size - 1]])
            overlap = np.minimum(ts[ends], t_hi) - np.maximum(ts[starts], t_lo)
            k = int(np.argmax(overlap))
            lo, hi = ts[starts[k]], ts[ends[k]]
            members = idx[(t[idx] >= lo) & (t[idx] <= hi)]
            if members.size < 2:
                members = None
                break
            pts = np.stack([u[members], v[members]], axis=1).astype(np.float32)
            vx, vy, cx, cy = (float(x) for x in cv2.fitLine(pts, cv2.DIST_HUBER, 0, 0.01, 0.01).ravel())
            new_d = np.array([vx, vy])
            if float(new_d @ d) < 0:
                new_d = -new_d
            d = new_d
            p0 = np.array([cx, cy])
            along = (u[members] - cx) * d[0] + (v[members] - cy) * d[1]
            t_lo, t_hi = float(along.min()), float(along.max())
        if members is None or t_hi - t_lo < min_length_px:
            continue
        available[members] = False
        a = p0 + t_lo * d
        b = p0 + t_hi * d
        found.append((float(a[0]), float(a[1]), float(b[0]), float(b[1])))
    ends = np.asarray(found, dtype=np.float64).reshape(-1, 4)
    length = np.hypot(ends[:, 2] - ends[:, 0], ends[:, 3] - ends[:, 1])
    return ends[np.argsort(-length, kind="stable")]


def _axis_family(dev_deg: FloatArray, length: FloatArray) -> BoolArray:
    """``(K,)`` mask of the segments in the axis family (see :class:`TiltMeasurement`).

    Families are the modes of the length-weighted density of the deviations (Gaussian
    kernel of 1 degree, modulo 90); a family's support is the length within 4 degrees of
    its mode. Of the families with at least half the best support, the one nearest the axes
    is taken, and its members are the segments within 4 degrees of their weighted median.
    """
    grid = np.arange(-45.0, 45.0, 0.05)
    kernel = np.exp(-0.5 * (_fold_deg(grid[:, None] - dev_deg[None, :]) / _FAMILY_BANDWIDTH_DEG) ** 2)
    density = kernel @ length
    peaks = grid[(density >= np.roll(density, 1)) & (density > np.roll(density, -1))]
    if peaks.size == 0:
        peaks = grid[[int(np.argmax(density))]]
    near = np.abs(_fold_deg(dev_deg[None, :] - peaks[:, None])) <= _FAMILY_HALF_WIDTH_DEG
    support = near.astype(np.float64) @ length
    eligible = np.flatnonzero(support >= _FAMILY_MIN_SUPPORT_RATIO * support.max())
    mode = float(peaks[eligible[np.argmin(np.abs(peaks[eligible]))]])
    fam = np.abs(_fold_deg(dev_deg - mode)) <= _FAMILY_HALF_WIDTH_DEG
    center = _fold1(mode + _weighted_median(_fold_deg(dev_deg[fam] - mode), length[fam]))
    members = np.abs(_fold_deg(dev_deg - center)) <= _FAMILY_HALF_WIDTH_DEG
    return members if members.any() else fam


def measure_tilt(m: OccupancyMap, *, min_length_m: float = 1.5) -> TiltMeasurement:
    """Deviation of the long straight walls of ``m`` from the map-frame axes (method B).

    Independent of :func:`estimate_wall_angles`: wall cells (occupied cells, or the outline
    of free space for maps that do not mark walls, see :func:`walls_from_occupied`) are
    searched for straight runs at least ``min_length_m`` long by a Hough transform, each run
    is refitted by a robust line fit to its cells, and its direction is taken in the map
    frame (origin yaw included) modulo 90 degrees. See :class:`TiltMeasurement` for the
    grouping into the axis family and the statistics.
    """
    if not (min_length_m > 0 and math.isfinite(min_length_m)):
        raise UsageError(f"min_length_m must be a number > 0, got {min_length_m}")
    wall = m.occupied_mask if walls_from_occupied(m) else (m.occupied_mask | _free_border(m))
    min_px = min_length_m / m.resolution_m
    gap_px = max(2.0, _LINE_GAP_M / m.resolution_m)
    ends = _fit_segments(np.asarray(wall), min_px, gap_px)
    if ends.shape[0] == 0:
        return TiltMeasurement(math.nan, math.nan, 0, [], math.nan, 0.0, [])
    du = ends[:, 2] - ends[:, 0]
    dv = ends[:, 3] - ends[:, 1]
    lengths_px = np.hypot(du, dv)
    # direction (du, dv) in the image -> (du, -dv) in the grid frame -> + origin yaw
    dev = _fold_deg(np.degrees(np.arctan2(-dv, du)) + m.origin.yaw_deg)

    fam = _axis_family(dev, lengths_px)
    fam_dev = dev[fam]
    fam_len = lengths_px[fam]
    return TiltMeasurement(
        residual_deg=_weighted_median(np.abs(fam_dev), fam_len),
        max_long_wall_deg=float(np.abs(fam_dev).max()),
        n_segments=int(dev.size),
        segments_deg=[float(x) for x in dev],
        offset_deg=_weighted_median(fam_dev, fam_len),
        family_share=float(fam_len.sum() / lengths_px.sum()),
        segments_length_m=[float(x) for x in lengths_px * m.resolution_m],
    )


# ==================================================================== deskew


@dataclass(frozen=True)
class FamilyTilt:
    """How far the dominant wall family lies from the axes after removing ``deskew_deg`` (method B).

    Measured on the **source** raster, before any resampling: rotating a raster staircases its
    walls, and line fits on a freshly rotated map are drawn towards the pixel axes, so a check
    on the cleaned map would measure the resampling rather than the deskew. The long wall
    segments of the source whose direction lies within ``window_deg`` of the removed angle
    (the family the deskew aligned) are compared with the removed angle.

    Attributes:
        offset_deg: length-weighted median of their signed deviation from the axes after the
            deskew: the tilt the deskew left (``nan`` when no segment is in the window).
        spread_deg: length-weighted median of ``|deviation|``: how crooked the individual
            walls are about their family (a property of the map no rotation removes).
        n_segments: segments in the family.
        n_long_walls: long segments found in all.
    """

    offset_deg: float
    spread_deg: float
    n_segments: int
    n_long_walls: int


def tilt_after_deskew(
    source: OccupancyMap, deskew_deg: float, *, window_deg: float = 3.0, min_length_m: float = 1.5
) -> FamilyTilt:
    """Independent check of a deskew angle: see :class:`FamilyTilt`."""
    t = measure_tilt(source, min_length_m=min_length_m)
    seg = np.asarray(t.segments_deg, dtype=np.float64)
    length = np.asarray(t.segments_length_m, dtype=np.float64)
    dev = _fold_deg(seg - deskew_deg)
    near = np.abs(dev) < window_deg
    if not near.any():
        return FamilyTilt(math.nan, math.nan, 0, int(seg.size))
    return FamilyTilt(
        offset_deg=_weighted_median(dev[near], length[near]),
        spread_deg=_weighted_median(np.abs(dev[near]), length[near]),
        n_segments=int(near.sum()),
        n_long_walls=int(seg.size),
    )


def _clean_frame_grid(m: OccupancyMap, T_clean_source: Pose2D) -> tuple[Pose2D, int, int]:
    """Origin and ``(width_px, height_px)`` of a yaw-0 grid covering ``m``'s known cells.

    The box is that of the known cells' convex hull carried into the clean frame (the whole
    image when nothing is known), grown by one cell on every side.
    """
    known = (m.free_mask | m.occupied_mask).astype(np.uint8)
    if known.any():
        pts = cv2.findNonZero(known).reshape(-1, 2).astype(np.float32)
        hull = cv2.convexHull(pts).reshape(-1, 2).astype(np.float64)
        cell_corners = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0], [1.0, 1.0]])
        corners = (hull[:, None, :] + cell_corners).reshape(-1, 2)
    else:
        corners = np.array([[0.0, 0.0], [m.width_px, 0.0], [0.0, m.height_px], [m.width_px, m.height_px]])
    p_clean = T_clean_source.transform_points(m.grid_to_world(corners))
    res = m.resolution_m
    lo = p_clean.min(axis=0) - res
    hi = p_clean.max(axis=0) + res
    width = max(1, math.ceil((hi[0] - lo[0]) / res - 1e-9))
    height = max(1, math.ceil((hi[1] - lo[1]) / res - 1e-9))
    return Pose2D(float(lo[0]), float(lo[1]), 0.0), width, height


def _quarter_turns(turn_deg: float, extent_px: float) -> int | None:
    """``k`` in ``0..3`` when turning the image by ``turn_deg`` is a ``k * 90`` degree turn.

    That is when the difference would move no cell of an image ``extent_px`` across by more
    than ``_SNAP_PX`` cells; else ``None``.
    """
    k = round(turn_deg / 90.0)
    moved_px = abs(math.radians(turn_deg - 90.0 * k)) * extent_px
    return k % 4 if moved_px <= _SNAP_PX else None


def deskew(m: OccupancyMap, angle_deg: float | None = None) -> tuple[OccupancyMap, Pose2D, StepReport]:
    """Rotate ``m`` so its walls are axis-aligned; returns ``(cleaned, T_clean_source, report)``.

    Args:
        m: a trinary map (any origin yaw).
        angle_deg: the map-frame wall angle to remove, taken modulo 90 degrees; ``None``
            estimates it (:func:`estimate_wall_angles`).

    Returns:
        ``cleaned``: the map resampled into the frame ``clean`` with origin yaw exactly 0,
        covering the known cells of ``m`` (the full grid for exact quarter turns).
        ``T_clean_source``: ``Pose2D(0, 0, -radians(a))`` with ``a`` the angle folded into
        ``[-45, 45)``, so ``p_clean = T_clean_source * p_source``.
        ``report``: ``StepReport("deskew")`` whose ``pixels_changed`` counts cleaned cells
        whose class differs from that of the source cell under their centre (0 for exact
        quarter turns), with details ``deskew_deg`` (``a``), ``secondary_wall_deg`` (the
        second wall family's angle in the clean frame, or ``None``), ``dominant_share``
        (``None`` when ``angle_deg`` was given), ``image_rotation_deg`` (how far the image
        turned, counter-clockwise) and ``resampled_cells``.

    Resampling: when the image turns by a multiple of 90 degrees the cells are permuted
    exactly. Otherwise the occupied and free masks are warped with bilinear interpolation:
    a cell is occupied when the interpolated occupied fraction exceeds 0.25 (so a 1-px wall
    keeps a 4-connected band at least 1.5 px wide at any angle and no ray slips through),
    free when the free fraction is at least 0.5 and it is not occupied, unknown otherwise;
    outside the source image is unknown.
    """
    angles: WallAngles | None = None
    if angle_deg is None:
        angles = estimate_wall_angles(m)
        removed = angles.dominant_deg
    else:
        if not math.isfinite(angle_deg):
            raise UsageError(f"the deskew angle must be a finite number, got {angle_deg}")
        removed = _fold1(angle_deg)
    # how far the image turns in the clean frame (counter-clockwise, deg)
    quarter = _quarter_turns(m.origin.yaw_deg - removed, math.hypot(m.width_px, m.height_px))
    if quarter is not None:  # take the exact quarter turn (a lossless permutation of cells)
        removed = _fold1(m.origin.yaw_deg - 90.0 * quarter)
        quarter = _quarter_turns(m.origin.yaw_deg - removed, 1.0)
    turn_deg = m.origin.yaw_deg - removed
    T_clean_source = Pose2D(0.0, 0.0, 0.0 - math.radians(removed))
    secondary_clean = None
    if angles is not None and angles.secondary_deg is not None:
        secondary_clean = _fold1(angles.secondary_deg - removed)
    details: dict[str, object] = {
        "deskew_deg": removed,
        "secondary_wall_deg": secondary_clean,
        "dominant_share": None if angles is None else angles.dominant_share,
        "image_rotation_deg": float(turn_deg),
    }

    if quarter is not None:
        grid = np.rot90(m.grid, k=quarter)  # counter-clockwise, as the map frame turns
        corners = np.array([[0.0, 0.0], [m.width_px, 0.0], [0.0, m.height_px], [m.width_px, m.height_px]])
        lo = T_clean_source.transform_points(m.grid_to_world(corners)).min(axis=0)
        cleaned = m.with_grid(np.ascontiguousarray(grid), origin=Pose2D(float(lo[0]), float(lo[1]), 0.0))
        details["resampled_cells"] = 0
        return cleaned, T_clean_source, StepReport("deskew", 0, details)

    origin, width, height = _clean_frame_grid(m, T_clean_source)
    target = m.with_grid(
        np.full((height, width), UNKNOWN, np.int8),
        origin=origin,
        mode="trinary",
        occupied_thresh=DEFAULT_OCCUPIED_THRESH,
        free_thresh=DEFAULT_FREE_THRESH,
    )
    # Affine map from cleaned pixel indices to source pixel indices (centres at integers,
    # as OpenCV samples), through the one pixel<->metre conversion of each map.
    dst_idx = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]])
    p_source = T_clean_source.inverse().transform_points(target.grid_to_world(dst_idx + 0.5))
    src_idx = m.world_to_grid(p_source) - 0.5
    M = np.empty((2, 3), dtype=np.float64)
    M[:, 0] = src_idx[1] - src_idx[0]
    M[:, 1] = src_idx[2] - src_idx[0]
    M[:, 2] = src_idx[0]

    def warp(img: NDArray[Any], interp: int, border: float) -> NDArray[Any]:
        out = cv2.warpAffine(
            img,
            M,
            (width, height),
            flags=interp | cv2.WARP_INVERSE_MAP,
            borderMode=cv2.BORDER_CONSTANT,
            borderValue=border,
        )
        return np.asarray(out)

    occ = warp(m.occupied_mask.astype(np.float32), cv2.INTER_LINEAR, 0.0)
    free = warp(m.free_mask.astype(np.float32), cv2.INTER_LINEAR, 0.0)
    occupied = occ > _OCCUPIED_LEVEL
    is_free = (free >= _FREE_LEVEL) & ~occupied
    grid = np.full((height, width), UNKNOWN, np.int8)
    grid[is_free] = FREE
    grid[occupied] = OCCUPIED
    classes = np.full(m.grid.shape, UNKNOWN, np.int8)
    classes[m.free_mask] = FREE
    classes[m.occupied_mask] = OCCUPIED
    nearest = warp(classes, cv2.INTER_NEAREST, float(UNKNOWN))
    details["resampled_cells"] = int(width * height)
    cleaned = target.with_grid(grid)
    return cleaned, T_clean_source, StepReport("deskew", int(np.count_nonzero(grid != nearest)), details)


# ================================================================ thicken, crop


def thicken_walls(m: OccupancyMap, thickness_m: float) -> tuple[OccupancyMap, StepReport]:
    """Grow the occupied cells by ``thickness_m`` on every side (disc dilation).

    The radius in cells is ``round(thickness_m / resolution_m)``; 0 changes nothing. Free and
    unknown cells within the radius of an occupied cell become occupied. ``pixels_changed``
    counts them; details ``thickness_m`` and ``radius_px``.
    """
    if not (thickness_m >= 0 and math.isfinite(thickness_m)):
        raise UsageError(f"thickness_m must be a number >= 0, got {thickness_m}")
    radius = round(thickness_m / m.resolution_m)
    details: dict[str, object] = {"thickness_m": float(thickness_m), "radius_px": radius}
    occ = m.occupied_mask
    if radius == 0 or not occ.any():
        return m, StepReport("thicken", 0, details)
    disc = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1, 2 * radius + 1))
    grown = cv2.dilate(occ.astype(np.uint8), disc, borderType=cv2.BORDER_CONSTANT, borderValue=0).astype(bool)
    new = grown & ~occ
    grid = m.grid.copy()
    grid[new] = OCCUPIED
    return m.with_grid(grid), StepReport("thicken", int(np.count_nonzero(new)), details)


def crop_to_content(m: OccupancyMap, margin_m: float = 0.5) -> tuple[OccupancyMap, StepReport]:
    """Crop to the bounding box of the free and occupied cells plus ``margin_m`` (clamped).

    The origin moves so every kept cell keeps its map-frame position (the origin yaw is
    kept). ``pixels_changed`` counts the cells cut away; details ``cropped_px`` =
    ``[top, bottom, left, right]`` rows/columns removed. A map with no known cell is returned
    unchanged.
    """
    if not (margin_m >= 0 and math.isfinite(margin_m)):
        raise UsageError(f"margin_m must be a number >= 0, got {margin_m}")
    margin_px = math.ceil(margin_m / m.resolution_m - 1e-9)
    box = _content_box(m.free_mask | m.occupied_mask, margin_px)
    if box is None:
        return m, StepReport("crop", 0, {"cropped_px": [0, 0, 0, 0]})
    rows, cols = box
    top, bottom = int(rows.start), m.height_px - int(rows.stop)
    left, right = int(cols.start), m.width_px - int(cols.stop)
    if top == bottom == left == right == 0:
        return m, StepReport("crop", 0, {"cropped_px": [0, 0, 0, 0]})
    # the new lower-left image corner is the old continuous image point (left, H - bottom)
    corner = m.grid_to_world([float(left), float(m.height_px - bottom)])
    cropped = m.with_grid(
        np.ascontiguousarray(m.grid[rows, cols]),
        origin=Pose2D(float(corner[0]), float(corner[1]), m.origin.yaw_rad),
    )
    removed = m.height_px * m.width_px - cropped.height_px * cropped.width_px
    return cropped, StepReport("crop", int(removed), {"cropped_px": [top, bottom, left, right]})
