"""Sensor effects on synthetic scans: noise, dropouts, spurious returns, quantization, and
unmapped obstacles (people and boxes that are not in the map).

Ranges are ``(N, B)`` metres, ``+inf`` meaning no return, for ``N`` sensor poses ``(N, 3)``
``[x_m, y_m, yaw_rad]`` in the map frame and ``B`` beam angles ``(B,)`` in radians relative
to the sensor heading (a beam's direction in the map frame is ``yaw_rad + angle``).

:func:`apply_effects` applies, in this order:

0. **Vanished map structure** (``vanished_fraction`` of the scans, chosen per scan): the map
   holds things that are gone (a door open now, a chair moved, people who stood there while
   it was mapped, glass seen at an angle). In ``1..vanished_max`` angular sectors per chosen
   scan, each as wide as ``VANISHED_WIDTH_RANGE_M`` at the range of its centre beam, the beams
   pass through their first surface (``VANISHED_DEPTH_RANGE_M`` deep) and read the next one
   (or nothing). Real recordings show it: at their ground truth 8 % (Intel) and 15 % (CSAIL)
   of the beams read more than 0.3 m longer than the map allows, where unmapped obstacles
   only ever shorten them.
1. **Unmapped obstacles** (``obstacle_fraction`` of the scans, chosen per scan): circles
   ("people") and rectangles ("boxes") placed by :func:`place_obstacles`; a beam's range
   becomes ``min(map range, distance to the first obstacle it hits)``, with analytic
   ray-circle and ray-rectangle (slab) intersections (:func:`obstacle_ranges`).
2. **Gaussian noise** on every finite range: ``r + range_bias_m + N(0, s)`` with
   ``s = sqrt(noise_sigma_m**2 + (noise_sigma_rel * r)**2)`` (an absolute and a
   range-proportional part, independent; the bias is a fitted sensor profile's systematic
   offset, 0 by default).
3. **Spurious returns**: with probability ``spurious_prob`` a beam reads uniform in
   ``[range_min_m, min(measured, range_max_m))``; a beam with no return reads uniform in
   ``[range_min_m, range_max_m)``.
4. **Quantization** of finite ranges to the nearest multiple of ``quantization_m``.
5. **Dropouts**: with probability ``dropout_prob`` a beam returns nothing (``+inf``); with a
   ``dropout_table`` (a fitted sensor profile, :mod:`mapkit.scans.profile`) also with the
   table's probability for the beam's range (before noise) and its angle of incidence on the
   map's wall (:mod:`mapkit.scans.incidence`): dark, far and grazing surfaces return less.
6. **Range limits**: readings below ``range_min_m`` or beyond ``range_max_m`` become ``+inf``.

Randomness comes only from the generator passed in, drawn in that order with shapes that
depend only on ``N``, ``B`` and the options, so a generator state gives the same result.
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Mapping
from dataclasses import asdict, dataclass, fields
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from mapkit.errors import UsageError
from mapkit.geometry import wrap_angle
from mapkit.occupancy.occmap import OccupancyMap
from mapkit.scans.sampling import clearance_ok

if TYPE_CHECKING:
    from mapkit.scans.incidence import IncidenceField
    from mapkit.scans.raycast import Raycaster

__all__ = [
    "BOX_SIDE_RANGE_M",
    "PERSON_RADIUS_RANGE_M",
    "VANISHED_DEPTH_RANGE_M",
    "VANISHED_WIDTH_RANGE_M",
    "SensorEffects",
    "UnmappedObstacles",
    "apply_effects",
    "deployment_effects",
    "obstacle_ranges",
    "place_obstacles",
    "training_effects",
]

#: Radius of a person, metres: drawn uniformly from this range.
PERSON_RADIUS_RANGE_M = (0.15, 0.3)
#: Side lengths of a box, metres: each drawn uniformly from this range.
BOX_SIDE_RANGE_M = (0.3, 1.0)
#: Width of a vanished thing at the range of its sector's centre beam, metres (uniform).
VANISHED_WIDTH_RANGE_M = (0.3, 1.5)
#: How deep the beams of a vanished sector pass into what the map holds, metres (uniform).
VANISHED_DEPTH_RANGE_M = (0.15, 0.6)
#: Most vanished sectors per scan.
MAX_VANISHED = 8
#: Most obstacle slots of each kind per scan (the intersection loops run over slots).
MAX_SLOTS = 16
#: Attempts to place one obstacle before its slot is left empty.
PLACE_ATTEMPTS = 32
#: Most (rays) handled at once when intersecting obstacles.
_RAY_CHUNK = 1 << 20


@dataclass(frozen=True)
class SensorEffects:
    """What happens to a perfect scan on its way out of a real sensor. Every effect is off by default.

    Attributes:
        noise_sigma_m: Gaussian range noise, constant part (metres, >= 0).
        noise_sigma_rel: Gaussian range noise, part proportional to the range (>= 0; 0.01 =
            1 % of the range).
        dropout_prob: probability that a beam returns nothing (``+inf``), in [0, 1].
        spurious_prob: probability that a beam returns a spurious short reading, uniform in
            ``[range_min, measured range)``, in [0, 1].
        quantization_m: ranges are rounded to multiples of this (metres, >= 0; 0 = off).
        obstacle_fraction: fraction of the scans that get unmapped obstacles, in [0, 1].
        people_max: each affected scan has ``1..people_max`` people (circles of radius
            U[0.15, 0.3] m); 0 = no people.
        boxes_max: each affected scan has ``0..boxes_max`` boxes (rectangles with sides
            U[0.3, 1.0] m at a uniform random yaw).
        obstacle_radius_m: obstacle centres lie within this distance of the sensor (metres).
        robot_radius_m: obstacles keep clear of a disc of this radius around the sensor:
            the distance between centres exceeds the obstacle's bounding radius plus this.
        vanished_fraction: fraction of the scans in which mapped things are gone, in [0, 1]
            (module docstring, step 0).
        vanished_max: each such scan has ``1..vanished_max`` sectors that see through.
        range_bias_m: added to every finite range (metres, any sign; 0 = off).
        dropout_range_edges_m: bin edges of the beam's range for ``dropout_table`` (ascending,
            metres; beams outside take the nearest bin).
        dropout_incidence_edges_deg: bin edges of the angle of incidence (0 = head-on, 90 =
            grazing) for ``dropout_table``.
        dropout_table: ``(R, I)`` probabilities that a beam returns nothing, by range bin and
            incidence bin (``R = len(range edges) - 1``, ``I = len(incidence edges) - 1``);
            empty = off.
        person_radius_m: radius range of a person, metres (uniform).
        box_side_m: side length range of a box, metres (uniform, each side).
        vanished_width_m: width of a vanished thing at its sector's centre range, metres.
        vanished_depth_m: how deep a vanished sector's beams pass into what the map holds.
    """

    noise_sigma_m: float = 0.0
    noise_sigma_rel: float = 0.0
    dropout_prob: float = 0.0
    spurious_prob: float = 0.0
    quantization_m: float = 0.0
    obstacle_fraction: float = 0.0
    people_max: int = 3
    boxes_max: int = 2
    obstacle_radius_m: float = 3.0
    robot_radius_m: float = 0.3
    vanished_fraction: float = 0.0
    vanished_max: int = 2
    range_bias_m: float = 0.0
    dropout_range_edges_m: tuple[float, ...] = ()
    dropout_incidence_edges_deg: tuple[float, ...] = ()
    dropout_table: tuple[tuple[float, ...], ...] = ()
    person_radius_m: tuple[float, float] = PERSON_RADIUS_RANGE_M
    box_side_m: tuple[float, float] = BOX_SIDE_RANGE_M
    vanished_width_m: tuple[float, float] = VANISHED_WIDTH_RANGE_M
    vanished_depth_m: tuple[float, float] = VANISHED_DEPTH_RANGE_M

    def __post_init__(self) -> None:
        self._check_tables()
        for name in ("noise_sigma_m", "noise_sigma_rel", "quantization_m", "robot_radius_m"):
            _real(name, getattr(self, name), minimum=0.0)
        for name in ("dropout_prob", "spurious_prob", "obstacle_fraction", "vanished_fraction"):
            v = _real(name, getattr(self, name), minimum=0.0)
            if v > 1.0:
                raise UsageError(f"{name} must be a probability in [0, 1], got {v!r}")
        radius = _real("obstacle_radius_m", self.obstacle_radius_m, minimum=0.0)
        if radius <= 0:
            raise UsageError(f"obstacle_radius_m must be > 0, got {radius!r}")
        for name, most in (
            ("people_max", MAX_SLOTS),
            ("boxes_max", MAX_SLOTS),
            ("vanished_max", MAX_VANISHED),
        ):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, numbers.Integral) or not 0 <= int(v) <= most:
                raise UsageError(f"{name} must be a whole number in 0..{most}, got {v!r}")
        if self.vanished_fraction > 0 and self.vanished_max == 0:
            raise UsageError("vanished_fraction > 0 needs vanished_max > 0")
        if self.obstacle_fraction > 0:
            if self.people_max == 0 and self.boxes_max == 0:
                raise UsageError("obstacle_fraction > 0 needs people_max or boxes_max > 0")
            smallest = self.person_radius_m[0] if self.people_max else self.box_side_m[0] / math.sqrt(2)
            if radius <= self.robot_radius_m + smallest:
                raise UsageError(
                    f"obstacle_radius_m ({radius:g} m) leaves no room for obstacles: it must exceed "
                    f"robot_radius_m + {smallest:.2f} m = {self.robot_radius_m + smallest:.2f} m"
                )

    def _check_tables(self) -> None:
        """Coerce the tuple fields (lists from YAML/JSON) and check them (one-line errors)."""
        _real("range_bias_m", self.range_bias_m, minimum=-math.inf)
        for name in ("person_radius_m", "box_side_m", "vanished_width_m", "vanished_depth_m"):
            v = getattr(self, name)
            try:
                lo, hi = (float(x) for x in v)
            except (TypeError, ValueError):
                raise UsageError(f"{name} must be a range [low, high] in metres, got {v!r}") from None
            if not (math.isfinite(lo) and math.isfinite(hi) and 0 < lo <= hi):
                raise UsageError(f"{name} must be a range 0 < low <= high in metres, got {v!r}")
            object.__setattr__(self, name, (lo, hi))
        edges = {}
        for name in ("dropout_range_edges_m", "dropout_incidence_edges_deg"):
            v = getattr(self, name)
            try:
                e = tuple(float(x) for x in v)
            except (TypeError, ValueError):
                raise UsageError(f"{name} must be a list of numbers, got {v!r}") from None
            if e and (len(e) < 2 or not all(math.isfinite(x) for x in e) or any(np.diff(e) <= 0)):
                raise UsageError(f"{name} must hold at least 2 ascending finite numbers, got {v!r}")
            object.__setattr__(self, name, e)
            edges[name] = e
        try:
            table = tuple(tuple(float(x) for x in row) for row in self.dropout_table)
        except (TypeError, ValueError):
            raise UsageError(
                f"dropout_table must be rows of probabilities, got {self.dropout_table!r}"
            ) from None
        object.__setattr__(self, "dropout_table", table)
        if not table:
            return
        n_r, n_i = len(edges["dropout_range_edges_m"]) - 1, len(edges["dropout_incidence_edges_deg"]) - 1
        if n_r < 1 or n_i < 1 or len(table) != n_r or any(len(row) != n_i for row in table):
            raise UsageError(
                f"dropout_table must have {max(n_r, 0)} rows (range bins) of {max(n_i, 0)} probabilities "
                "(incidence bins)"
            )
        if any(not 0.0 <= x <= 1.0 for row in table for x in row):
            raise UsageError("dropout_table must hold probabilities in [0, 1]")

    def dropout_probability(
        self, range_m: NDArray[np.float64], incidence_rad: NDArray[np.float64]
    ) -> NDArray[np.float64]:
        """The table's no-return probability for beams of ``range_m`` and ``incidence_rad``
        (same shape; 0 without a table)."""
        if not self.dropout_table:
            return np.zeros(np.shape(range_m))
        table = np.asarray(self.dropout_table, dtype=np.float64)
        re = np.asarray(self.dropout_range_edges_m)
        ie = np.radians(np.asarray(self.dropout_incidence_edges_deg))
        r = np.nan_to_num(range_m, posinf=re[-1])
        ri = np.clip(np.searchsorted(re, r, side="right") - 1, 0, len(re) - 2)
        ii = np.clip(np.searchsorted(ie, np.nan_to_num(incidence_rad), side="right") - 1, 0, len(ie) - 2)
        out: NDArray[np.float64] = table[ri, ii]
        return out

    def is_noop(self) -> bool:
        """True when every effect is off (the ranges only get the range limits)."""
        return (
            not self.dropout_table
            and self.range_bias_m == 0
            and self.noise_sigma_m == 0
            and self.noise_sigma_rel == 0
            and self.dropout_prob == 0
            and self.spurious_prob == 0
            and self.quantization_m == 0
            and self.obstacle_fraction == 0
            and self.vanished_fraction == 0
        )

    def as_dict(self) -> dict[str, Any]:
        """Every field as a plain ``float`` / ``int`` / list (JSON- and YAML-ready)."""
        out: dict[str, Any] = {}
        for k, v in asdict(self).items():
            if k in ("people_max", "boxes_max", "vanished_max"):
                out[k] = int(v)
            elif k == "dropout_table":
                out[k] = [[float(x) for x in row] for row in v]
            elif isinstance(v, tuple):
                out[k] = [float(x) for x in v]
            else:
                out[k] = float(v)
        return out

    @classmethod
    def from_dict(cls, d: Mapping[str, object]) -> SensorEffects:
        """The inverse of :meth:`as_dict`; missing keys take their defaults.

        Raises:
            UsageError: an unknown key or a bad value.
        """
        if not isinstance(d, Mapping):
            raise UsageError(f"sensor effects must be a mapping, got {type(d).__name__}")
        known = {f.name for f in fields(cls)}
        unknown = sorted(str(k) for k in d if k not in known)
        if unknown:
            raise UsageError(
                f"unknown sensor effect(s) {', '.join(unknown)}; known: {', '.join(sorted(known))}"
            )
        return cls(**d)  # type: ignore[arg-type]


def _real(name: str, v: object, *, minimum: float) -> float:
    if isinstance(v, bool) or not isinstance(v, numbers.Real) or not math.isfinite(v) or v < minimum:
        raise UsageError(f"{name} must be a finite number >= {minimum:g}, got {v!r}")
    return float(v)


# ============================================================ obstacles


@dataclass(frozen=True, eq=False)
class UnmappedObstacles:
    """Unmapped obstacles of ``N`` scans, ``P`` person slots and ``Q`` box slots each (map frame).

    A slot holds an obstacle where its ``*_valid`` flag is set; other slots' values are
    meaningless. Scans that are not ``affected`` have no valid slot.

    Attributes:
        affected: ``(N,)`` scans chosen to get obstacles.
        circle_xy_m: ``(N, P, 2)`` person centres, metres.
        circle_radius_m: ``(N, P)`` person radii, metres.
        circle_valid: ``(N, P)`` slots that hold a person.
        box_pose: ``(N, Q, 3)`` box centre and yaw ``[x_m, y_m, yaw_rad]``.
        box_half_m: ``(N, Q, 2)`` half side lengths along the box's own x and y axes, metres.
        box_valid: ``(N, Q)`` slots that hold a box.
        unplaced: obstacles that were wanted but found no free spot in
            :data:`PLACE_ATTEMPTS` tries (their slots are left empty).
    """

    affected: NDArray[np.bool_]
    circle_xy_m: NDArray[np.float64]
    circle_radius_m: NDArray[np.float64]
    circle_valid: NDArray[np.bool_]
    box_pose: NDArray[np.float64]
    box_half_m: NDArray[np.float64]
    box_valid: NDArray[np.bool_]
    unplaced: int = 0

    @property
    def bounding_radius_m(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """``((N, P), (N, Q))`` radius of the disc around each obstacle's centre that holds it."""
        return self.circle_radius_m, np.hypot(self.box_half_m[..., 0], self.box_half_m[..., 1])


def _check_poses(poses: ArrayLike, name: str = "poses") -> NDArray[np.float64]:
    p = np.asarray(poses, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise UsageError(f"{name} must be an (N, 3) array of [x_m, y_m, yaw_rad], got shape {p.shape}")
    if not np.all(np.isfinite(p)):
        raise UsageError(f"{name} must be finite")
    return p


def place_obstacles(
    poses: ArrayLike, m: OccupancyMap, effects: SensorEffects, rng: np.random.Generator
) -> UnmappedObstacles:
    """Draw unmapped obstacles around each sensor pose.

    Each scan is affected with probability ``effects.obstacle_fraction``; an affected scan
    gets ``1..people_max`` people and ``0..boxes_max`` boxes (uniform counts). Each obstacle's
    centre is uniform (by area) in the annulus ``bounding + robot_radius_m < distance <=
    obstacle_radius_m`` around the sensor, so it never overlaps the robot, and it must lie
    in free space with its whole bounding disc clear of occupied and unknown cells (exact
    test, :func:`mapkit.scans.sampling.clearance_ok`; boxes use their circumscribed disc, which is
    conservative). Centres that fail are redrawn, all pending ones at once, up to
    :data:`PLACE_ATTEMPTS` times; an obstacle that never fits is dropped (counted in
    ``unplaced``). Obstacles may overlap each other, and may stand behind a wall from the
    sensor (then the wall hides them).

    Args:
        poses: ``(N, 3)`` sensor poses in the map frame.
        m: the map whose free space the obstacles stand in.
        effects: the counts, sizes and radii.
        rng: the only source of randomness.
    """
    p = _check_poses(poses)
    n = p.shape[0]
    n_p, n_q = int(effects.people_max), int(effects.boxes_max)
    affected = np.zeros(n, dtype=np.bool_)
    circ_xy = np.zeros((n, n_p, 2))
    circ_r = np.zeros((n, n_p))
    circ_ok = np.zeros((n, n_p), dtype=np.bool_)
    box = np.zeros((n, n_q, 3))
    half = np.zeros((n, n_q, 2))
    box_ok = np.zeros((n, n_q), dtype=np.bool_)
    if effects.obstacle_fraction <= 0 or n == 0 or n_p + n_q == 0:
        return UnmappedObstacles(affected, circ_xy, circ_r, circ_ok, box, half, box_ok)
    affected = np.asarray(rng.random(n) < effects.obstacle_fraction, dtype=np.bool_)
    k_people = np.asarray(rng.integers(1, n_p + 1, size=n) if n_p else np.zeros(n, dtype=np.int64))
    k_boxes = np.asarray(rng.integers(0, n_q + 1, size=n))
    circ_r = rng.uniform(*effects.person_radius_m, size=(n, n_p))
    half = 0.5 * rng.uniform(*effects.box_side_m, size=(n, n_q, 2))
    box[..., 2] = rng.uniform(-np.pi, np.pi, size=(n, n_q))
    want_c = affected[:, None] & (np.arange(n_p)[None, :] < k_people[:, None])
    want_b = affected[:, None] & (np.arange(n_q)[None, :] < k_boxes[:, None])
    # every slot in one flat list: people first, then boxes
    bound = np.concatenate([circ_r.ravel(), np.hypot(half[..., 0], half[..., 1]).ravel()])
    scan = np.concatenate([np.repeat(np.arange(n), n_p), np.repeat(np.arange(n), n_q)])
    want = np.concatenate([want_c.ravel(), want_b.ravel()])
    r_min = bound + effects.robot_radius_m
    r_max = effects.obstacle_radius_m
    centre = np.zeros((want.size, 2))
    placed = np.zeros(want.size, dtype=np.bool_)
    pending = np.flatnonzero(want & (r_min < r_max))
    for _ in range(PLACE_ATTEMPTS):
        if pending.size == 0:
            break
        theta = rng.uniform(0.0, 2.0 * np.pi, size=pending.size)
        u = rng.random(pending.size)
        lo = r_min[pending]
        dist = np.sqrt(lo**2 + u * (r_max**2 - lo**2))
        xy = p[scan[pending], :2] + dist[:, None] * np.column_stack([np.cos(theta), np.sin(theta)])
        ok = (dist > lo) & clearance_ok(m, xy, bound[pending])
        centre[pending[ok]] = xy[ok]
        placed[pending[ok]] = True
        pending = pending[~ok]
    split = n * n_p
    circ_xy = centre[:split].reshape(n, n_p, 2)
    circ_ok = placed[:split].reshape(n, n_p)
    box[..., :2] = centre[split:].reshape(n, n_q, 2)
    box_ok = placed[split:].reshape(n, n_q)
    return UnmappedObstacles(
        affected=affected,
        circle_xy_m=circ_xy,
        circle_radius_m=circ_r,
        circle_valid=circ_ok,
        box_pose=box,
        box_half_m=half,
        box_valid=box_ok,
        unplaced=int(want.sum() - placed.sum()),
    )


def obstacle_ranges(
    obstacles: UnmappedObstacles, poses: ArrayLike, angles_rad: ArrayLike
) -> NDArray[np.float64]:
    """``(N, B)`` distance along each beam to the first obstacle it hits, ``+inf`` for none.

    Rays start at the sensor position (outside every obstacle, by placement) and point at
    ``yaw + angle``. Circles use the ray-circle quadratic; rectangles the slab test in the
    box's own frame. Vectorized over scans and beams, looping over the (few) slots.
    """
    p = _check_poses(poses)
    angles = np.asarray(angles_rad, dtype=np.float64).reshape(-1)
    n, b = p.shape[0], angles.size
    out = np.full((n, b), np.inf)
    rows = np.flatnonzero(obstacles.circle_valid.any(axis=1) | obstacles.box_valid.any(axis=1))
    step = max(1, _RAY_CHUNK // max(1, b))
    for s in range(0, rows.size, step):
        idx = rows[s : s + step]
        out[idx] = _chunk_hits(obstacles, p[idx], idx, angles)
    return out


def _chunk_hits(
    obs: UnmappedObstacles, p: NDArray[np.float64], idx: NDArray[np.intp], angles: NDArray[np.float64]
) -> NDArray[np.float64]:
    ox, oy = p[:, 0:1], p[:, 1:2]  # (S, 1)
    beam = p[:, 2:3] + angles[None, :]  # (S, B) beam direction in the map frame
    dx, dy = np.cos(beam), np.sin(beam)
    best = np.full(beam.shape, np.inf)
    for j in range(obs.circle_valid.shape[1]):
        valid = obs.circle_valid[idx, j]
        if not valid.any():
            continue
        wx = ox - obs.circle_xy_m[idx, j, 0:1]
        wy = oy - obs.circle_xy_m[idx, j, 1:2]
        rad = obs.circle_radius_m[idx, j][:, None]
        bb = wx * dx + wy * dy
        cc = wx**2 + wy**2 - rad**2  # > 0: the sensor is outside
        disc = bb**2 - cc
        hit = valid[:, None] & (disc >= 0) & (bb < 0)
        t = -bb - np.sqrt(np.maximum(disc, 0.0))
        best = np.where(hit & (t < best), t, best)
    with np.errstate(divide="ignore", invalid="ignore"):
        for j in range(obs.box_valid.shape[1]):
            valid = obs.box_valid[idx, j]
            if not valid.any():
                continue
            cx = obs.box_pose[idx, j, 0:1]
            cy = obs.box_pose[idx, j, 1:2]
            yaw = obs.box_pose[idx, j, 2:3]
            hx = obs.box_half_m[idx, j, 0:1]
            hy = obs.box_half_m[idx, j, 1:2]
            c, s = np.cos(yaw), np.sin(yaw)
            # sensor and beam directions in the box frame
            lx = c * (ox - cx) + s * (oy - cy)
            ly = -s * (ox - cx) + c * (oy - cy)
            ldx = c * dx + s * dy
            ldy = -s * dx + c * dy
            tx1 = (-hx - lx) / ldx
            tx2 = (hx - lx) / ldx
            ty1 = (-hy - ly) / ldy
            ty2 = (hy - ly) / ldy
            t_near = np.maximum(np.minimum(tx1, tx2), np.minimum(ty1, ty2))
            t_far = np.minimum(np.maximum(tx1, tx2), np.maximum(ty1, ty2))
            hit = valid[:, None] & (t_near <= t_far) & (t_near >= 0)
            best = np.where(hit & (t_near < best), t_near, best)
    return best


# ============================================================ applying


def apply_effects(
    ranges_m: NDArray[np.float32],
    poses: NDArray[np.float64],
    angles_rad: NDArray[np.float64],
    m: OccupancyMap,
    effects: SensorEffects,
    rng: np.random.Generator,
    *,
    range_min_m: float,
    range_max_m: float,
    caster: Raycaster | None = None,
    incidence: IncidenceField | None = None,
) -> NDArray[np.float32]:
    """New ``(N, B)`` float32 ranges with ``effects`` applied (order in the module docstring).

    Args:
        ranges_m: ``(N, B)`` raw ranges, metres, ``+inf`` = no return; not modified.
        poses: ``(N, 3)`` sensor poses ``[x_m, y_m, yaw_rad]`` in the map frame.
        angles_rad: ``(B,)`` beam angles relative to the sensor heading, radians.
        m: the map (unmapped obstacles stand in its free space).
        effects: what to apply; with every effect off only the range limits apply, so ranges
            that already honour them come back equal.
        rng: the only source of randomness; the same state gives the same output.
        range_min_m, range_max_m: the sensor's limits; readings outside become ``+inf``.
        caster: a raycaster of ``m`` for the vanished structure (built here when needed and
            not given).
        incidence: ``m``'s wall normals for a ``dropout_table`` (built here when needed and
            not given).

    Raises:
        UsageError: inconsistent shapes, NaN ranges, or bad range limits.
    """
    r = np.array(ranges_m, dtype=np.float64)
    if r.ndim != 2:
        raise UsageError(f"ranges must be an (N, B) array, got shape {r.shape}")
    n, b = r.shape
    p = _check_poses(poses)
    angles = np.asarray(angles_rad, dtype=np.float64).reshape(-1)
    if p.shape[0] != n or angles.size != b:
        raise UsageError(
            f"ranges {r.shape} need {n} poses and {b} beam angles, "
            f"got {p.shape[0]} poses and {angles.size} angles"
        )
    if np.isnan(r).any():
        raise UsageError("ranges contain NaN; write 'no return' as +inf")
    lo = _real("range_min_m", range_min_m, minimum=0.0)
    hi = _real("range_max_m", range_max_m, minimum=0.0)
    if hi <= lo:
        raise UsageError(f"range_max_m ({hi:g}) must be greater than range_min_m ({lo:g})")
    if not isinstance(effects, SensorEffects):
        raise UsageError(f"effects must be a SensorEffects, got {type(effects).__name__}")
    if not isinstance(rng, np.random.Generator):
        raise UsageError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
    if effects.dropout_table:  # by the beam's range and incidence before noise and objects
        from mapkit.scans.incidence import IncidenceField

        field = incidence if incidence is not None else IncidenceField(m)
        p_table = effects.dropout_probability(r, field.incidence_rad(p, angles, r))
    if effects.vanished_fraction > 0:
        r = _vanish(r, p, angles, m, effects, rng, hi, caster)
    if effects.obstacle_fraction > 0:
        obstacles = place_obstacles(p, m, effects, rng)
        r = np.minimum(r, obstacle_ranges(obstacles, p, angles))
    if effects.noise_sigma_m > 0 or effects.noise_sigma_rel > 0:
        z = rng.standard_normal((n, b))
        finite = np.isfinite(r)
        sigma = np.hypot(effects.noise_sigma_m, effects.noise_sigma_rel * np.where(finite, r, 0.0))
        r = np.where(finite, r + effects.range_bias_m + sigma * z, r)
    elif effects.range_bias_m != 0:
        r = r + effects.range_bias_m
    if effects.spurious_prob > 0:
        chosen = rng.random((n, b)) < effects.spurious_prob
        u = rng.random((n, b))
        top = np.minimum(r, hi)
        chosen &= top > lo
        r = np.where(chosen, lo + u * (top - lo), r)
    if effects.quantization_m > 0:
        q = effects.quantization_m
        r = np.where(np.isfinite(r), np.round(r / q) * q, r)
    if effects.dropout_prob > 0:
        r = np.where(rng.random((n, b)) < effects.dropout_prob, np.inf, r)
    if effects.dropout_table:
        r = np.where(rng.random((n, b)) < p_table, np.inf, r)
    r = np.where((r < lo) | (r > hi), np.inf, r)
    return r.astype(np.float32)


def _vanish(
    r: NDArray[np.float64],
    p: NDArray[np.float64],
    angles: NDArray[np.float64],
    m: OccupancyMap,
    effects: SensorEffects,
    rng: np.random.Generator,
    range_max_m: float,
    caster: Raycaster | None,
) -> NDArray[np.float64]:
    """Step 0 of :func:`apply_effects`: sectors whose beams see through their first surface."""
    n, b = r.shape
    k = effects.vanished_max
    # every draw has a shape fixed by (N, B, options): the same generator state, the same scans
    chosen = np.asarray(rng.random(n) < effects.vanished_fraction)
    count = np.asarray(rng.integers(1, k + 1, n))
    centre = np.asarray(rng.integers(0, b, (n, k)))
    width = rng.uniform(*effects.vanished_width_m, (n, k))
    depth = rng.uniform(*effects.vanished_depth_m, (n, k))
    through = np.zeros((n, b), dtype=bool)
    extra = np.zeros((n, b))
    slot = np.arange(k)[None, :] < count[:, None]
    rows = np.arange(n)[:, None]
    r_c = r[rows, centre]  # (n, k) range of each sector's centre beam
    active = chosen[:, None] & slot & np.isfinite(r_c) & (r_c > 0)
    half = np.arctan2(0.5 * width, np.where(active, r_c, 1.0))  # angular half-width
    for s in range(k):  # a few sectors per scan: a loop over slots, vectorized over scans and beams
        d = np.abs(wrap_angle(angles[None, :] - angles[centre[:, s]][:, None]))
        hit = active[:, s : s + 1] & (d <= half[:, s : s + 1]) & np.isfinite(r)
        through |= hit
        extra = np.where(hit, np.maximum(extra, depth[:, s : s + 1]), extra)
    if not through.any():
        return r
    if caster is None:
        from mapkit.scans.raycast import Raycaster

        caster = Raycaster(m)
    i, j = np.nonzero(through)
    start = r[i, j] + extra[i, j]
    heading = p[i, 2] + angles[j]
    origins = np.stack(
        [p[i, 0] + start * np.cos(heading), p[i, 1] + start * np.sin(heading), heading], axis=1
    )
    beyond = caster.cast(origins, np.zeros(1), max(range_max_m, 1e-3), threads=1)[:, 0].astype(np.float64)
    out = r.copy()
    out[i, j] = start + beyond  # +inf where nothing lies beyond within the range
    return out


def deployment_effects() -> SensorEffects:
    """The sensor effects a real recording is assumed to have where nothing else is known: 2 cm
    range noise, 2 % dropped beams, and unmapped people or a box in half of the scans. The
    localizer's confident rule is calibrated on scans with them
    (:class:`mapkit.localize.calibrate.CalibrationOptions`); the full-pose network trains with
    them and more (:func:`training_effects`)."""
    return SensorEffects(
        noise_sigma_m=0.02, dropout_prob=0.02, obstacle_fraction=0.5, people_max=3, boxes_max=1
    )


def training_effects() -> SensorEffects:
    """What the full-pose network trains with unless told otherwise: :func:`deployment_effects`
    and vanished map structure in half of the scans (a network that never saw a dropped beam
    fails on them, and one that never saw a beam pass where the map has a wall is misled by
    the real scans' open doors and moved furniture). Not used for calibration: harder
    synthetic scans make the confident rule stricter than the real scans need (Intel: 82 %
    confident instead of 91 %, at the same precision)."""
    import dataclasses

    return dataclasses.replace(deployment_effects(), vanished_fraction=0.5)
