"""Scoring: how well the map explains a scan at a pose, as one number in ``[0, 1]``.

At a candidate pose the project's exact raycaster (:class:`mapkit.scans.raycast.Raycaster`)
gives the range every beam *should* measure, ``r*``. Each measured beam ``z`` is then
explained by the four-part beam model of Probabilistic Robotics (Thrun, Burgard, Fox,
ch. 6.3), with fixed, documented weights:

* **hit**: ``z`` is ``r*`` plus Gaussian noise of ``sigma_hit_m``;
* **short**: something unmapped (a person, a chair) stood in front of the wall:
  exponential density ``lambda_short * exp(-lambda_short * z)`` for ``z < r*``;
* **max**: the beam came back empty although the map has a wall in range (glass, black
  surfaces, grazing angles);
* **random**: anything else, uniform over ``[0, random_range_m]``.

The **score** is the mean over beams of the hit component's share of the beam's likelihood
(its *responsibility*, ``z_hit p_hit / sum_k z_k p_k``): the share of beams that the map
explains at this pose. A beam counts fully up to about ``3 sigma_hit`` off, half at about
``3.8 sigma_hit`` (19 cm with the defaults), nothing past ``5 sigma_hit`` or when it hit an
unmapped thing; a noise-free scan at the true pose scores ~1. Because it is a
share of beams in metres of the same noise model, it means the same for any scan, scanner
and map; it does not grow with the beam count or the range.

No-return beams: a beam that returned nothing where the map also predicts nothing within
the scanner's range agrees with the map (responsibility 1); one that returned nothing where
the map predicts a wall, or a return where the map predicts nothing, is explained by the
max or the short/random parts (responsibility 0). Beams at a pose inside a wall (``r* = 0``)
never agree.

The parameters do not adapt per scan on purpose (no EM): a fixed model is what makes the
number comparable. ``sigma_hit_m`` defaults to 5 cm, the noise of typical 2D LiDARs and
one cell of a 5 cm map.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Final

import numpy as np
from numpy.typing import ArrayLike, NDArray

from mapkit.errors import UsageError
from mapkit.occupancy.occmap import OccupancyMap
from mapkit.scans.raycast import Raycaster
from mapkit.scans.scanner import ScannerModel

__all__ = ["BeamModel", "ScanScorer", "beam_responsibilities", "no_return_mask"]


@dataclass(frozen=True)
class BeamModel:
    """The fixed beam model behind the score (see the module docstring).

    Attributes:
        sigma_hit_m: standard deviation of a hit, metres.
        lambda_short_per_m: rate of the exponential "short" part, 1/m.
        z_hit, z_short, z_max, z_rand: mixture weights (normalized when used).
        random_range_m: span of the uniform "random" part, metres (fixed, so the score does
            not depend on the scanner's range limit).
    """

    sigma_hit_m: float = 0.05
    lambda_short_per_m: float = 0.5
    z_hit: float = 0.7
    z_short: float = 0.1
    z_max: float = 0.1
    z_rand: float = 0.1
    random_range_m: float = 30.0

    def __post_init__(self) -> None:
        for name in ("sigma_hit_m", "lambda_short_per_m", "random_range_m"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise UsageError(f"beam model: {name} must be a positive number, got {v!r}")
        weights = (self.z_hit, self.z_short, self.z_max, self.z_rand)
        if not all(isinstance(w, int | float) and math.isfinite(w) and w >= 0 for w in weights):
            raise UsageError("beam model: the weights z_hit, z_short, z_max, z_rand must be >= 0")
        if self.z_hit <= 0:
            raise UsageError("beam model: z_hit must be > 0")


def no_return_mask(ranges_m: ArrayLike, scanner: ScannerModel) -> NDArray[np.bool_]:
    """``(..., B)`` True where a beam has no usable return (not finite, outside the range limits)."""
    r = np.asarray(ranges_m, dtype=np.float64)
    with np.errstate(invalid="ignore"):
        return np.asarray(~np.isfinite(r) | (r >= scanner.range_max_m) | (r < scanner.range_min_m))


def beam_responsibilities(
    measured_m: ArrayLike,
    expected_m: ArrayLike,
    measured_none: ArrayLike,
    expected_none: ArrayLike,
    model: BeamModel | None = None,
) -> NDArray[np.float64]:
    """The hit part's share of every beam's likelihood, ``(..., B)`` in ``[0, 1]``.

    Args:
        measured_m: ``(..., B)`` measured ranges, metres (ignored where ``measured_none``).
        expected_m: ``(..., B)`` ranges the map predicts at the pose, metres.
        measured_none: ``(..., B)`` True where the beam returned nothing.
        expected_none: ``(..., B)`` True where the map predicts nothing within range.
        model: the beam model (default :class:`BeamModel`).
    """
    bm = model or BeamModel()
    z = np.asarray(measured_m, dtype=np.float64)
    r = np.asarray(expected_m, dtype=np.float64)
    zn = np.asarray(measured_none, dtype=bool)
    rn = np.asarray(expected_none, dtype=bool)
    total = bm.z_hit + bm.z_short + bm.z_max + bm.z_rand
    w_hit, w_short, w_rand = bm.z_hit / total, bm.z_short / total, bm.z_rand / total
    both = ~zn & ~rn & (r > 0.0)
    zf = np.where(both, z, 0.0)
    rf = np.where(both, r, 1.0)
    sig = bm.sigma_hit_m
    p_hit = np.exp(-0.5 * ((zf - rf) / sig) ** 2) / (sig * math.sqrt(2.0 * math.pi))
    lam = bm.lambda_short_per_m
    with np.errstate(over="ignore", invalid="ignore"):
        p_short = np.where(zf < rf, lam * np.exp(-lam * zf) / (1.0 - np.exp(-lam * rf)), 0.0)
    p_rand = 1.0 / bm.random_range_m
    hit = w_hit * p_hit
    resp = hit / (hit + w_short * p_short + w_rand * p_rand)
    out = np.where(both, resp, 0.0)
    return np.asarray(np.where(zn & rn, 1.0, out), dtype=np.float64)


#: The scorer's rays stop at unknown cells as at walls.
_UNKNOWN: Final = "occupied"


def scorer_tables(m: OccupancyMap) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
    """What :class:`ScanScorer` builds per map: the raycaster's lookup table ``(H + 2, W + 2)`` and
    the distance field of the occupied cells ``(H, W)`` clipped at 1 m (a map index stores them)."""
    from mapkit.localize.field import distance_field

    table = Raycaster(m, unknown=_UNKNOWN).lookup_table
    return np.array(table), distance_field(m.occupied_mask, m.resolution_m, 1.0)


class ScanScorer:
    """Scores scans at candidate robot poses against a map with the exact raycaster.

    Built once per map and scanner (the raycaster's tables are built here).

    Args:
        m: the map.
        scanner: the beam geometry and mount of the scans.
        model: the beam model (default :class:`BeamModel`).
    """

    def __init__(
        self,
        m: OccupancyMap,
        scanner: ScannerModel,
        model: BeamModel | None = None,
        *,
        through_walls: bool = True,
        lookup_table: NDArray[np.float32] | None = None,
        distance_m: NDArray[np.float32] | None = None,
    ) -> None:
        """``lookup_table`` and ``distance_m``: the raycaster's table and the 1 m distance field
        of this map, built before (:func:`scorer_tables`, :mod:`mapkit.localize.index`)."""
        if lookup_table is None or distance_m is None:
            lookup_table, distance_m = scorer_tables(m)
        self.map = m
        self.scanner = scanner
        self.model = model or BeamModel()
        self.through_walls = through_walls
        self._caster = Raycaster(m, unknown=_UNKNOWN, table=lookup_table)
        self._angles = scanner.angles_array()
        self._cos, self._sin = np.cos(self._angles), np.sin(self._angles)
        if distance_m.shape != m.grid.shape:
            raise ValueError(f"scorer: a distance field {distance_m.shape} is not of this map {m.grid.shape}")
        self._dist_m = distance_m

    def expected_ranges(self, T_map_base: ArrayLike, *, threads: int | None = 1) -> NDArray[np.float32]:
        """``(..., B)`` ranges the map predicts from robot poses ``(..., 3)`` (``+inf`` = none)."""
        p = np.asarray(T_map_base, dtype=np.float64)
        flat = self.scanner.laser_poses(p.reshape(-1, 3))
        r = self._caster.cast(flat, self._angles, self.scanner.range_max_m, threads=threads)
        return r.reshape(*p.shape[:-1], self._angles.shape[0])

    def score(
        self, ranges_m: ArrayLike, T_map_base: ArrayLike, *, threads: int | None = 1
    ) -> NDArray[np.float64]:
        """Scores of ``N`` scans at ``K`` poses each.

        Args:
            ranges_m: ``(N, B)`` measured ranges, metres (no return as ``inf``/NaN/out of limits).
            T_map_base: ``(N, K, 3)`` candidate robot poses; NaN poses score NaN.
            threads: raycaster threads (1 suits per-scan calls; ``None`` chooses).

        Returns:
            ``(N, K)`` scores in ``[0, 1]`` (NaN where the pose is NaN): the mean over the
            beams of :meth:`responsibilities`.
        """
        return np.asarray(self.responsibilities(ranges_m, T_map_base, threads=threads).mean(axis=2))

    def responsibilities(
        self, ranges_m: ArrayLike, T_map_base: ArrayLike, *, threads: int | None = 1
    ) -> NDArray[np.float64]:
        """``(N, K, B)``: how well the map explains each beam of ``N`` scans at ``K`` poses each,
        in ``[0, 1]`` (NaN where the pose is NaN); arguments as :meth:`score`."""
        z = np.asarray(ranges_m, dtype=np.float64)
        poses = np.asarray(T_map_base, dtype=np.float64)
        if z.ndim != 2 or z.shape[1] != self._angles.shape[0]:
            raise UsageError(f"ranges must be (N, {self._angles.shape[0]}), got {z.shape}")
        if poses.ndim != 3 or poses.shape[0] != z.shape[0] or poses.shape[2] != 3:
            raise UsageError(f"poses must be ({z.shape[0]}, K, 3), got {poses.shape}")
        n, k = poses.shape[:2]
        out = np.full((n, k, z.shape[1]), np.nan)
        ok = np.all(np.isfinite(poses), axis=2)
        if not ok.any():
            return out
        rows = np.nonzero(ok)
        expected = self.expected_ranges(poses[rows], threads=threads).astype(np.float64)
        measured = z[rows[0]]
        resp = beam_responsibilities(
            measured,
            expected,
            no_return_mask(measured, self.scanner),
            ~np.isfinite(expected),
            self.model,
        )
        if self.through_walls:
            resp = np.maximum(resp, self._through_wall(measured, expected, poses[rows]))
        out[rows] = resp
        return out

    def _through_wall(
        self, measured: NDArray[np.float64], expected: NDArray[np.float64], T_map_base: NDArray[np.float64]
    ) -> NDArray[np.float64]:
        """Agreement of beams that went *through* a mapped wall and ended on another one.

        A map can show a wall where the scanner sees through: a door closed in the map but
        open now, a doorway ``mapkit clean`` closed, glass. Such a beam (measured longer
        than the map predicts) still agrees when its endpoint lies on a mapped surface:
        ``exp(-d^2 / 2 sigma_hit^2)`` of the endpoint's distance ``d`` to the nearest
        occupied cell (the likelihood field of Probabilistic Robotics ch. 6.4).
        """
        sig = self.model.sigma_hit_m
        long = np.isfinite(measured) & (measured > expected + 3.0 * sig) & np.isfinite(expected)
        out = np.zeros_like(measured)
        if not long.any():
            return out
        laser = self.scanner.laser_poses(T_map_base)  # (n, 3)
        i, j = np.nonzero(long)
        a = laser[i, 2]
        c, s = np.cos(a), np.sin(a)
        z = measured[i, j]
        lx, ly = z * self._cos[j], z * self._sin[j]
        xy = np.stack([laser[i, 0] + c * lx - s * ly, laser[i, 1] + s * lx + c * ly], axis=-1)
        rr, cc = self.map.world_to_cell(xy)
        inside = self.map.in_bounds(rr, cc)
        d = np.full(z.shape, np.inf)
        d[inside] = self._dist_m[rr[inside], cc[inside]]
        out[i, j] = np.exp(-0.5 * (d / sig) ** 2)
        return out
