"""Retrieval proposals: the scan's descriptor matched against scans rendered from the map.

The proposal stage of ``--method retrieval`` (:class:`RetrievalProposer`), chosen by
measurement on real scans (``docs/training.md``, "the proposal stage, chosen again"). Nothing
is trained: the map is raycast once on a lattice of laser positions in its free space, and
every scan is matched against those renderings.

* **The lattice** (:func:`lattice_positions`): free cells with at least
  ``clearance_m`` to the nearest non-free cell, every ``spacing_m`` in the grid (within the
  refinement's reach of any pose: 0.25 m spacing leaves a pose at most 0.18 m from a lattice
  point), and headings every ``heading_step_deg`` (2.5 deg at most from the true one).
* **The rendering**: one ring of rays per lattice position over the full circle at the
  scanner's angular increment (:class:`mapkit.scans.raycast.Raycaster`), so every heading's
  scan is a slice of the ring (the scanner's beams, to the nearest ring ray).
* **The descriptor** (:func:`describe`): the field of view cut into sectors of ``sector_deg``,
  each the log of a low quantile (``quantile``, 0.2) of its returns (a sector with none reads
  the range cap). Real beams depart from the map mostly by reading *longer* (8-13 % of the
  beams of the real pairs: open doors, glass, furniture moved; ``mapkit fit-sensor``) and
  seldom shorter (0.6-2 %), so a low quantile follows the map's nearest structure where the
  median moved with them (the truth in the shortlist of 81 % of CSAIL's scans with the median,
  every one of the 0.1-0.2 quantiles' top 16 proposals more: ``docs/training.md``); the log
  makes a sector's error relative to its range.
* **The search**: a shortlist of ``shortlist`` by L1 distance between descriptors (`faiss
  <https://github.com/facebookresearch/faiss>`_, ``IndexIVFFlat`` or exact ``IndexFlat``),
  re-ranked beam by beam against the rendered ring by the truncated distance
  ``sum_b min((log r_b - log r^_b)^2, tau^2)`` over the beams with a return (a beam the real
  world changed counts at most ``tau^2``: an M-estimator), then greedy non-maximum suppression
  to ``k`` distinct places (``distinct_xy_m`` apart or ``distinct_yaw_deg`` turned).

Measured on the second halves of the real recordings (``benchmarks/bench_retrieval.py``): see
``docs/training.md``. Memory: ``positions x headings x sectors`` float32 descriptors and the
``positions x ring`` float32 rendering (Intel lab, 6,300 positions x 72 headings x 30
sectors and 360 rays: 65 MB); building it takes 4-8 s on one thread.

Frames: proposals are laser poses ``T_map_laser`` in the map frame. This module imports
numpy at module level only (faiss when an index is built).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from mapkit.errors import UsageError
from mapkit.localize.score import no_return_mask
from mapkit.occupancy.occmap import OccupancyMap
from mapkit.scans.scanner import ScannerModel

__all__ = [
    "RetrievalIndex",
    "RetrievalParams",
    "RetrievalProposer",
    "beam_logs",
    "describe",
    "distinct_places",
    "lattice_positions",
]

#: the descriptor's shortest range: nearer returns (the robot's own body, a hand) read as this
MIN_RANGE_M = 0.2


@dataclass(frozen=True)
class RetrievalParams:
    """How the map is rendered and searched (the defaults were chosen on no real recording:
    the spacing and heading step from the refinement's reach, the rest in ``docs/training.md``).

    Attributes:
        spacing_m: lattice spacing of the laser positions.
        heading_step_deg: lattice spacing of the headings (must divide 360).
        clearance_m: least distance of a lattice position to the nearest non-free cell.
        sector_deg: the descriptor's sector width (sectors = field of view / this, rounded).
        quantile: which quantile of a sector's returns describes it, in ``[0, 1]``.
        range_cap_m: ranges beyond this (and no returns) read as it (``None``: the scanner's
            range limit, at most 30 m).
        index: ``"ivf"`` (faiss ``IndexIVFFlat``: the descriptors in ``sqrt(P * H)`` k-means
            cells, ``nprobe`` of them searched; about a tenth of the time, 0-2 points of
            recall) or ``"flat"`` (every descriptor compared: exact).
        nprobe: cells an ``ivf`` search visits.
        shortlist: candidates taken by the L1 search before the robust re-ranking.
        rerank: ``"beams"`` (every beam against the rendered ring) or ``"sectors"`` (the
            descriptors again, with the truncated distance).
        tau: the truncation of the robust distance (log range: 0.5 is a 65 % range error).
        k: proposals returned (distinct places).
        distinct_xy_m: two proposals closer than this and ...
        distinct_yaw_deg: ... turned less than this are one place.
    """

    spacing_m: float = 0.25
    heading_step_deg: float = 5.0
    clearance_m: float = 0.15
    sector_deg: float = 6.0
    quantile: float = 0.2
    range_cap_m: float | None = None
    index: str = "ivf"
    nprobe: int = 64
    shortlist: int = 1024
    rerank: str = "beams"
    tau: float = 0.5
    k: int = 16
    distinct_xy_m: float = 0.5
    distinct_yaw_deg: float = 20.0

    def __post_init__(self) -> None:
        for name in (
            "spacing_m",
            "heading_step_deg",
            "sector_deg",
            "tau",
            "distinct_xy_m",
            "distinct_yaw_deg",
        ):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise UsageError(f"retrieval {name} must be a positive number, got {v!r}")
        if not (isinstance(self.clearance_m, (int, float)) and self.clearance_m >= 0):
            raise UsageError(f"retrieval clearance_m must be >= 0, got {self.clearance_m!r}")
        n_h = 360.0 / self.heading_step_deg
        if abs(n_h - round(n_h)) > 1e-9:
            raise UsageError(f"retrieval heading_step_deg must divide 360, got {self.heading_step_deg}")
        if not (isinstance(self.quantile, (int, float)) and 0.0 <= self.quantile <= 1.0):
            raise UsageError(f"retrieval quantile must be in [0, 1], got {self.quantile!r}")
        if self.rerank not in ("beams", "sectors"):
            raise UsageError(f"retrieval rerank must be 'beams' or 'sectors', got {self.rerank!r}")
        if self.index not in ("ivf", "flat"):
            raise UsageError(f"retrieval index must be 'ivf' or 'flat', got {self.index!r}")
        for name in ("shortlist", "k", "nprobe"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise UsageError(f"retrieval {name} must be a positive integer, got {v!r}")
        if self.range_cap_m is not None and not self.range_cap_m > MIN_RANGE_M:
            raise UsageError(f"retrieval range_cap_m must exceed {MIN_RANGE_M} m, got {self.range_cap_m}")

    @property
    def headings(self) -> int:
        return round(360.0 / self.heading_step_deg)


def lattice_positions(m: OccupancyMap, spacing_m: float, clearance_m: float) -> NDArray[np.float64]:
    """``(P, 2)`` map-frame laser positions: free cells every ``spacing_m`` (in the grid) with at
    least ``clearance_m`` to the nearest non-free cell, row-major."""
    from mapkit.scans.sampling import cell_clearance_m

    step = max(1, round(spacing_m / m.resolution_m))
    ok = m.free_mask & (cell_clearance_m(m) >= clearance_m)
    rows, cols = np.nonzero(ok)
    keep = (rows % step == step // 2) & (cols % step == step // 2)
    return np.asarray(m.cell_centers_world(rows[keep], cols[keep]), dtype=np.float64).reshape(-1, 2)


def _sector_index(beams: int, sectors: int) -> NDArray[np.intp]:
    """``(sectors, S)`` beam indices of each sector, padded with ``beams`` (a NaN column)."""
    edges = np.linspace(0, beams, sectors + 1).round().astype(int)
    width = int(np.diff(edges).max())
    idx = np.full((sectors, width), beams, dtype=np.intp)
    for j in range(sectors):  # once per index, not per scan
        idx[j, : edges[j + 1] - edges[j]] = np.arange(edges[j], edges[j + 1])
    return idx


def _returns(r: NDArray[np.float32], scanner: ScannerModel, range_cap_m: float) -> NDArray[np.float32]:
    """``(N, B)`` ranges clipped to ``[MIN_RANGE_M, range_cap_m]``, NaN where no return."""
    with np.errstate(invalid="ignore"):
        ok = ~no_return_mask(r, scanner) & (r > 0)
    return np.where(ok, np.clip(r, MIN_RANGE_M, range_cap_m), np.nan).astype(np.float32)


def describe(
    ranges_m: NDArray[np.floating[Any]],
    scanner: ScannerModel,
    sectors: int,
    range_cap_m: float,
    quantile: float = 0.5,
) -> NDArray[np.float32]:
    """Scans ``(N, B)`` metres (``inf``/NaN/0 = no return) -> ``(N, sectors)`` float32 descriptors:
    per sector the log of the ``quantile`` of its returns (0.5: the median; interpolated),
    clipped to ``[MIN_RANGE_M, range_cap_m]``; a sector without a return reads
    ``log(range_cap_m)``."""
    r = np.asarray(ranges_m, dtype=np.float32)
    if r.ndim != 2 or r.shape[1] != scanner.beam_count:
        raise UsageError(f"scans must be (N, {scanner.beam_count}) ranges, got {r.shape}")
    v = _returns(r, scanner, range_cap_m)
    v = np.concatenate([v, np.full((r.shape[0], 1), np.nan, np.float32)], axis=1)
    grouped = np.sort(v[:, _sector_index(scanner.beam_count, sectors)], axis=2)  # (N, sectors, S), NaN last
    count = (~np.isnan(grouped)).sum(axis=2, keepdims=True)
    pos = quantile * np.maximum(count - 1, 0)  # the quantile of c sorted values, interpolated
    lo_i = np.floor(pos).astype(np.intp)
    lo = np.take_along_axis(grouped, lo_i, axis=2)[..., 0]
    hi = np.take_along_axis(grouped, np.ceil(pos).astype(np.intp), axis=2)[..., 0]
    frac = (pos - lo_i)[..., 0].astype(np.float32)
    med = np.where(count[..., 0] > 0, lo + frac * (hi - lo), np.float32(range_cap_m))
    return np.log(med).astype(np.float32)


def beam_logs(
    ranges_m: NDArray[np.floating[Any]], scanner: ScannerModel, range_cap_m: float
) -> NDArray[np.float32]:
    """Scans ``(N, B)`` -> ``(N, B)`` float32 log ranges clipped as :func:`describe` does; NaN
    where a beam has no return (it is left out of the beam re-ranking)."""
    return np.log(_returns(np.asarray(ranges_m, dtype=np.float32), scanner, range_cap_m))


class RetrievalIndex:
    """The map rendered on the lattice: poses ``(P * H, 3)`` ``T_map_laser`` (heading-major),
    their descriptors ``(P * H, D)`` float32, searched by L1 with faiss (``params.index``), and
    the rendered rings ``(P, R)`` (log range) the shortlist is re-ranked against.

    Raises:
        UsageError: the map has no lattice position (no free space with the clearance).
    """

    def __init__(
        self, m: OccupancyMap, scanner: ScannerModel, params: RetrievalParams, *, threads: int | None = 1
    ) -> None:
        from mapkit.scans.raycast import Raycaster

        self.params = params
        self.scanner = scanner
        fov = float(scanner.angles_array()[-1] - scanner.angles_array()[0])
        self.sectors = max(4, round(math.degrees(fov) / params.sector_deg))
        cap = params.range_cap_m if params.range_cap_m is not None else min(30.0, scanner.range_max_m)
        self.range_cap_m = float(min(cap, scanner.range_max_m))
        xy = lattice_positions(m, params.spacing_m, params.clearance_m)
        if xy.shape[0] == 0:
            raise UsageError(
                f"retrieval: no free cell of the map has {params.clearance_m} m clearance to render from"
            )
        ang = scanner.angles_array()
        inc = float(np.median(np.abs(np.diff(ang)))) if ang.size > 1 else math.radians(1.0)
        n_ring = max(8, round(2 * math.pi / inc))
        ring_step = 2 * math.pi / n_ring
        ring_rad = np.arange(n_ring) * ring_step
        ring = Raycaster(m).cast(np.column_stack([xy, np.zeros(len(xy))]), ring_rad, scanner.range_max_m,
                                 threads=threads)  # fmt: skip
        heads = np.arange(params.headings) * (2 * math.pi / params.headings)
        beam_at = np.round((heads[:, None] + ang[None, :]) / ring_step).astype(np.int64) % n_ring  # (H, B)
        desc = np.empty((params.headings, xy.shape[0], self.sectors), dtype=np.float32)
        for h in range(params.headings):  # one vectorized rendering per heading
            desc[h] = describe(ring[:, beam_at[h]], scanner, self.sectors, self.range_cap_m, params.quantile)
        self._beam_at = beam_at
        ring[~np.isfinite(ring)] = self.range_cap_m
        self._ring_log = np.log(np.clip(ring, MIN_RANGE_M, self.range_cap_m)).astype(np.float32)
        yaw = np.arctan2(np.sin(heads), np.cos(heads))
        self.poses = np.column_stack([np.tile(xy, (params.headings, 1)), np.repeat(yaw, xy.shape[0])])
        self.descriptors = np.ascontiguousarray(desc.reshape(-1, self.sectors))
        self.positions = xy.shape[0]
        self._faiss: Any = None
        self._index()  # built now: its cost is the start-up's, not the first scan's

    @property
    def nbytes(self) -> int:
        return int(self.descriptors.nbytes + self.poses.nbytes + self._ring_log.nbytes)

    def _index(self) -> Any:
        if self._faiss is None:
            import faiss

            faiss.omp_set_num_threads(1)
            n = self.descriptors.shape[0]
            index: Any
            if self.params.index == "flat" or n < 64 * 64:
                index = faiss.IndexFlat(self.sectors, faiss.METRIC_L1)
            else:
                nlist = round(math.sqrt(n))
                index = faiss.IndexIVFFlat(faiss.IndexFlatL2(self.sectors), self.sectors,
                                           nlist, faiss.METRIC_L1)  # fmt: skip
                index.cp.seed = 0  # the k-means: the same cells every run
                pick = np.random.default_rng(0).choice(n, size=min(n, 40 * nlist), replace=False)
                index.train(self.descriptors[np.sort(pick)])
                index.nprobe = min(self.params.nprobe, nlist)
            index.add(self.descriptors)
            self._faiss = index
        return self._faiss

    def search(
        self,
        queries: NDArray[np.float32],
        yaw_rad: NDArray[np.float64] | None = None,
        beams_log: NDArray[np.float32] | None = None,
    ) -> list[NDArray[np.float64]]:
        """Descriptors ``(N, D)`` -> per scan ``(K_i, 3)`` distinct ``T_map_laser`` proposals, best
        first. ``yaw_rad`` ``(N,)``: the laser's heading where known (then only the two nearest
        lattice headings are searched, exactly); ``beams_log`` ``(N, B)``: the scans'
        :func:`beam_logs` for the beam re-ranking (``None``: the sectors re-rank)."""
        import faiss

        p = self.params
        faiss.omp_set_num_threads(1)
        q = np.ascontiguousarray(queries, dtype=np.float32)
        out: list[NDArray[np.float64]] = []
        if yaw_rad is None:
            n_short = min(p.shortlist, self.descriptors.shape[0])
            _, nn = self._index().search(q, n_short)
            for i in range(q.shape[0]):
                out.append(self._rerank(q[i], nn[i][nn[i] >= 0], None if beams_log is None else beams_log[i]))
            return out
        for i in range(q.shape[0]):  # known heading: the positions at the nearest lattice headings
            h = float(yaw_rad[i]) / (2 * math.pi / p.headings)
            near = {math.floor(h) % p.headings, math.ceil(h) % p.headings}
            cand = np.concatenate(
                [np.arange(j * self.positions, (j + 1) * self.positions) for j in sorted(near)]
            )
            d = np.abs(self.descriptors[cand] - q[i]).sum(axis=1)
            top = cand[np.argsort(d, kind="stable")[: p.shortlist]]
            out.append(self._rerank(q[i], top, None if beams_log is None else beams_log[i]))
        return out

    def _rerank(
        self, q: NDArray[np.float32], nn: NDArray[np.int64], qb: NDArray[np.float32] | None
    ) -> NDArray[np.float64]:
        """Shortlist indices -> ``(K, 3)`` distinct proposals by the truncated distance."""
        from mapkit.localize import _retrieval_numba as kernels

        p = self.params
        if p.rerank == "beams" and qb is not None:
            d = kernels.rerank_costs(self._ring_log, self._beam_at, np.ascontiguousarray(nn, dtype=np.int64),
                                     self.positions, np.ascontiguousarray(qb, dtype=np.float32),
                                     np.float32(p.tau**2))  # fmt: skip
        else:
            d = np.minimum((self.descriptors[nn] - q) ** 2, np.float32(p.tau**2)).sum(axis=1)
        cand = self.poses[nn[np.argsort(d, kind="stable")]]
        return distinct_places(cand, p.k, p.distinct_xy_m, math.radians(p.distinct_yaw_deg))


def distinct_places(poses: NDArray[np.float64], k: int, xy_m: float, yaw_rad: float) -> NDArray[np.float64]:
    """Greedy non-maximum suppression: ``(M, 3)`` poses best first -> at most ``k`` of them, each
    ``xy_m`` away from or turned ``yaw_rad`` from every earlier one."""
    from mapkit.localize import _retrieval_numba as kernels

    x, y, yaw = (np.ascontiguousarray(poses[:, j], dtype=np.float64) for j in range(3))
    keep = kernels.distinct(x, y, yaw, int(k), float(xy_m) ** 2, float(yaw_rad))
    return np.asarray(poses[keep], dtype=np.float64).reshape(-1, 3)


class RetrievalProposer:
    """The proposal stage of ``--method retrieval`` (a :class:`~mapkit.localize.pipeline.Proposer`).

    Builds the :class:`RetrievalIndex` of ``m`` for ``scanner`` (a few seconds); pickles as
    the map, scanner and parameters (a worker rebuilds the index).
    """

    def __init__(self, m: OccupancyMap, scanner: ScannerModel, params: RetrievalParams | None = None) -> None:
        self.map, self.scanner = m, scanner
        self.params = params if params is not None else RetrievalParams()
        self.index = RetrievalIndex(m, scanner, self.params)

    def __getstate__(self) -> dict[str, object]:
        return {"m": self.map, "scanner": self.scanner, "params": self.params}

    def __setstate__(self, state: dict[str, object]) -> None:
        self.__init__(**state)  # type: ignore[misc]

    def propose(
        self, points_laser_m: NDArray[np.float64], yaw_rad: float | None, ranges_m: NDArray[np.float64]
    ) -> NDArray[np.float64]:
        yaw = None if yaw_rad is None else np.array([yaw_rad])
        return self.propose_batch(np.asarray(ranges_m)[None, :], yaw)[0]

    def propose_batch(
        self, ranges_m: NDArray[np.float64], yaw_rad: NDArray[np.float64] | None
    ) -> list[NDArray[np.float64]]:
        """Scans ``(N, B)`` (and the laser's ``(N,)`` yaw where known) -> per scan ``(K_i, 3)``."""
        ix = self.index
        q = describe(ranges_m, self.scanner, ix.sectors, ix.range_cap_m, self.params.quantile)
        return ix.search(q, yaw_rad, beam_logs(ranges_m, self.scanner, ix.range_cap_m))
