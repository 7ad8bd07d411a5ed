"""A localizer as four stages: propose -> refine -> score -> decide.

:class:`MapLocalizer` implements :class:`~mapkit.localize.interface.Localizer` for any
**proposal** stage (:class:`Proposer`: a scan's endpoints in, candidate laser poses out); the
other three are shared by every method:

1. **propose**: candidate poses ``T_map_laser`` of the scan; for ``--method correlative``
   the global branch-and-bound search over the whole map (:class:`CorrelativeProposer`,
   :mod:`mapkit.localize.correlative`); the network proposes in the next issue;
2. **refine**: each candidate registered to the map to sub-cell accuracy
   (:func:`mapkit.localize.refine.refine_lm`), with its covariance;
3. **score**: each refined pose scored with the exact raycaster and the beam model
   (:class:`mapkit.localize.score.ScanScorer`: the share of beams the map explains);
4. **decide**: distinct places, the best and its runner-up, ``ambiguous``, ``confident``,
   or not localized with a reason (:func:`mapkit.localize.decide.decide`).

Frames: the stages work on the laser pose ``T_map_laser`` (where the beams start);
hypotheses are returned as robot base poses ``T_map_base = T_map_laser * T_base_laser^-1``,
like every :class:`Localizer`. Maps whose origin has a yaw are searched in their grid frame.

Many scans: :meth:`MapLocalizer.localize` runs scan after scan in this process;
:meth:`MapLocalizer.localize_parallel` hands chunks of scans to worker processes (each
stage's kernels are single-threaded). Workers are *spawned*, not forked: a process that has
run a numba parallel kernel must not fork (its thread pool does not survive it). A
localizer pickles as what it was built from (map, scanner, stages' options) and rebuilds its
tables in the worker, a fraction of a second.
"""

from __future__ import annotations

import math
import multiprocessing
from collections.abc import Callable, Iterator
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray

from mapkit.errors import MapkitError, UsageError
from mapkit.geometry import se2_compose, se2_inverse
from mapkit.localize.decide import DecisionRule, decide, lead_z
from mapkit.localize.interface import Hypotheses
from mapkit.localize.refine import DEFAULT_LM_STAGES, LMField, Surface, prepare_lm, refine_lm
from mapkit.localize.score import BeamModel, ScanScorer, no_return_mask
from mapkit.occupancy.occmap import OccupancyMap
from mapkit.scans.scanner import ScannerModel

if TYPE_CHECKING:
    from mapkit.localize.correlative import SearchMap, SearchParams
    from mapkit.localize.index import MapFields

__all__ = [
    "DEGENERATE_STD_M",
    "SCANS_PER_WORKER",
    "CorrelativeProposer",
    "LocalizerOptions",
    "MapLocalizer",
    "Proposer",
    "ScanFix",
    "workers_for",
]

#: A spawned worker costs about a second to start (it rebuilds the localizer's tables), so
#: :meth:`MapLocalizer.localize_parallel` uses at most one worker per this many scans.
SCANS_PER_WORKER = 100

#: A fix whose position standard deviation exceeds this along some direction (a corridor whose
#: ends the scan cannot see) is never ``confident``.
DEGENERATE_STD_M = 0.5


def workers_for(n_scans: int, workers: int) -> int:
    """Worker processes for ``n_scans`` scans: at most ``workers``, one per :data:`SCANS_PER_WORKER`."""
    return max(1, min(workers, -(-n_scans // SCANS_PER_WORKER)))


class Proposer(Protocol):
    """The proposal stage: candidate laser poses for one scan.

    A proposer that works best on many scans at once (the network) may also define
    ``propose_batch(ranges_m (N, B), yaw_rad (N,) | None) -> list of (K_i, 3)``; the localizer
    then asks it once per chunk of scans.
    """

    def propose(
        self, points_laser_m: NDArray[np.float64], yaw_rad: float | None, ranges_m: NDArray[np.float64]
    ) -> NDArray[np.float64]:
        """``(M, 2)`` endpoints in the laser frame (the laser's yaw when known, and the scan's
        ``(B,)`` ranges) -> ``(K, 3)`` candidate ``T_map_laser``, best first (``K`` may be 0)."""
        ...


@dataclass(frozen=True)
class LocalizerOptions:
    """Options of the shared stages.

    Attributes:
        surface: where the map's walls lie for refinement: ``"centre"`` of the occupied
            cells (maps made from real scans) or their ``"boundary"`` (scans raycast by
            mapkit); see :mod:`mapkit.localize.refine`.
        max_distance_m: clip of the distance field.
        beam_model: the scoring model.
        rule: the decision thresholds (replaced by a calibration).
        covariance: the refinement's covariance model (:func:`mapkit.localize.refine.refine_lm`):
            ``"map"`` (default): cluster-robust (the beams of each ``cluster_deg`` sector
            share their error) plus the map's own error, each sector's wall drawn off by
            ``map_wall_sigma_cells`` cells and every wall thicker or thinner together by
            ``map_surface_sigma_cells``; ``"scaled"``: ``sigma^2 H^-1`` (independent beams:
            millimetres, too sure on real scans), then the floors below.
        map_wall_sigma_cells, map_surface_sigma_cells, cluster_deg: the ``"map"`` model's
            terms, in cells of the map (1 and 1/2: a raster's wall is known to its cell)
            and degrees.
        covariance_floor_xy_m: standard deviation added to x and y of every covariance
            (default 0: the ``"map"`` model needs none; 1.3 cm made the ``"scaled"`` model
            match the Intel lab's median error).
        covariance_floor_yaw_rad: the same for the heading.
    """

    surface: Surface = "centre"
    max_distance_m: float = 1.0
    beam_model: BeamModel = field(default_factory=BeamModel)
    rule: DecisionRule = field(default_factory=DecisionRule)
    covariance: str = "map"
    map_wall_sigma_cells: float = 1.0
    map_surface_sigma_cells: float = 0.5
    cluster_deg: float = 16.0
    covariance_floor_xy_m: float = 0.0
    covariance_floor_yaw_rad: float = 0.0

    def __post_init__(self) -> None:
        if self.surface not in ("centre", "boundary"):
            raise UsageError(f"surface must be 'centre' or 'boundary', got {self.surface!r}")
        if self.covariance not in ("map", "scaled"):
            raise UsageError(f"covariance must be 'map' or 'scaled', got {self.covariance!r}")


@dataclass(frozen=True)
class ScanFix:
    """What the stages say about one scan (see :class:`~mapkit.localize.interface.Hypotheses`).

    ``poses`` ``(K, 3)`` base poses best first (distinct places), ``scores`` ``(K,)``,
    ``covariance`` ``(3, 3)`` of the best (NaN when not localized).
    """

    poses: NDArray[np.float64]
    scores: NDArray[np.float64]
    covariance: NDArray[np.float64]
    localized: bool
    reason: str
    ambiguous: bool
    confident: bool
    lead_z: float = math.nan
    """:func:`~mapkit.localize.decide.lead_z` of the best over the runner-up (``inf``: none)."""


def search_map_for(m: OccupancyMap, params: SearchParams) -> SearchMap:
    """The correlative search's per-map pyramid (what :class:`CorrelativeProposer` builds; a map
    index stores it): candidates in the free cells, in the grid frame."""
    from mapkit.localize.correlative import build_search_map

    return build_search_map(m.occupied_mask, m.free_mask, m.resolution_m, (0.0, 0.0), params)


def lm_field_for(m: OccupancyMap, options: LocalizerOptions) -> LMField:
    """The refinement's distance fields of ``m`` for ``options`` (surface, clip): what
    :class:`MapLocalizer` builds; a map index stores them."""
    return prepare_lm(
        m.occupied_mask, m.resolution_m, m.origin.as_array(),
        max_distance_m=options.max_distance_m, surface=options.surface,
    )  # fmt: skip


class CorrelativeProposer:
    """Global correlative search by branch and bound (:mod:`mapkit.localize.correlative`).

    Candidates lie in the map's free cells; the search runs in the grid frame (so an origin
    yaw is handled by one composition) on the likelihood field of the occupied cells.
    """

    def __init__(
        self,
        m: OccupancyMap,
        params: SearchParams | None = None,
        search_map: SearchMap | None = None,
        index: Path | None = None,
    ) -> None:
        """``search_map``: built before for this map and these ``params``; ``index``: the map index
        file it is mapped from (a pickled proposer then carries the path, not the pyramid)."""
        from mapkit.localize.correlative import SearchParams

        self.map = m
        self._index = index
        self.params = params if params is not None else SearchParams()
        self.T_map_grid = m.origin.as_array()
        if search_map is not None and search_map.params != self.params:
            raise UsageError("a search map built with other search parameters")
        self.search_map = search_map if search_map is not None else search_map_for(m, self.params)

    def __getstate__(self) -> dict[str, object]:
        return {"map": self.map, "params": self.params, "index": self._index}

    def __setstate__(self, state: dict[str, object]) -> None:
        index = state.get("index")
        search_map = None
        if index is not None:  # mapped from the same file as in the parent
            from mapkit.localize.index import mapped_fields

            search_map = mapped_fields(str(index)).search
        self.__init__(state["map"], state["params"], search_map, index)  # type: ignore[misc]

    def propose(
        self,
        points_laser_m: NDArray[np.float64],
        yaw_rad: float | None,
        ranges_m: NDArray[np.float64] | None = None,
    ) -> NDArray[np.float64]:
        from mapkit.localize.correlative import match_bnb

        params = self.params
        if yaw_rad is not None:
            # known heading: search a small window around it (in the grid frame)
            params = params.with_(
                yaw_center_rad=float(yaw_rad - self.T_map_grid[2]), yaw_window_rad=math.radians(10.0)
            )
        res = match_bnb(self.search_map, points_laser_m, params)
        if len(res.poses_xyyaw) == 0:
            return np.zeros((0, 3))
        return np.asarray(se2_compose(self.T_map_grid, res.poses_xyyaw), dtype=np.float64)


def _sure(cov: NDArray[np.float64]) -> bool:
    """A position unknown by more than :data:`DEGENERATE_STD_M` along some direction is not a fix
    to hand on."""
    return bool(np.isfinite(cov).all() and np.sqrt(np.linalg.eigvalsh(cov[:2, :2]).max()) <= DEGENERATE_STD_M)


def _covariance_of_base(
    cov_laser: NDArray[np.float64], T_map_laser: NDArray[np.float64], T_map_base: NDArray[np.float64]
) -> NDArray[np.float64]:
    """Carry a ``(3, 3)`` covariance of ``T_map_laser`` to the rigidly attached base pose."""
    dx = T_map_base[0] - T_map_laser[0]
    dy = T_map_base[1] - T_map_laser[1]
    J = np.array([[1.0, 0.0, -dy], [0.0, 1.0, dx], [0.0, 0.0, 1.0]])
    if not np.isfinite(cov_laser).all():  # a refinement too poorly constrained to say
        return np.full((3, 3), np.nan)
    return np.asarray(J @ cov_laser @ J.T, dtype=np.float64)


class MapLocalizer:
    """A :class:`~mapkit.localize.interface.Localizer` from a proposal stage and the shared stages.

    Args:
        m: the map (the one the scans are localized in).
        scanner: the scans' beam geometry and mount.
        proposer: the proposal stage (default: :class:`CorrelativeProposer` on ``m``).
        options: options of the shared stages.
        top_k: hypotheses kept per scan (distinct places, best first).
        fallback: a second proposal stage asked only for the scans whose first answer is not
            ``confident`` (``--method hybrid``: the network first, the correlative search
            after); its candidates join the first ones and the decision is taken again,
            with ``fallback_rule`` (the rule calibrated for the fallback's own answers) when
            set, else ``options.rule``.
        fields: the per-map fields built before (:class:`~mapkit.localize.index.MapFields`,
            from a map index), checked against ``m`` and ``options``; ``None``: built here.
    """

    def __init__(
        self,
        m: OccupancyMap,
        scanner: ScannerModel,
        proposer: Proposer | None = None,
        options: LocalizerOptions | None = None,
        *,
        top_k: int = 4,
        fallback: Proposer | None = None,
        fallback_rule: DecisionRule | None = None,
        fields: MapFields | None = None,
    ) -> None:
        if not m.free_mask.any():
            raise UsageError("the map has no free space to localize in")
        if not m.occupied_mask.any():
            raise UsageError("the map has no occupied cells to match scans against")
        if isinstance(top_k, bool) or not isinstance(top_k, int) or top_k < 2:
            raise UsageError(f"top_k must be an integer >= 2 (the best and a runner-up), got {top_k!r}")
        self.map = m
        self._scanner = scanner
        self.options = options or LocalizerOptions()
        self.top_k = top_k
        if fields is not None:
            fields.check(m, self.options)
        self._fields = fields
        self.proposer: Proposer = (
            proposer if proposer is not None
            else CorrelativeProposer(
                m, search_map=None if fields is None else fields.search,
                index=None if fields is None else fields.source,
            )
        )  # fmt: skip
        self.fallback = fallback
        self.fallback_rule = fallback_rule
        #: what the stages are, for calibration files and reports (set by
        #: :func:`mapkit.localize.setup.build_localizer`)
        self.method = "correlative"
        self.model_sha256: str | None = None
        self.lm_field: LMField = fields.lm if fields is not None else lm_field_for(m, self.options)
        self.scorer = ScanScorer(
            m, scanner, self.options.beam_model,
            lookup_table=None if fields is None else fields.raycast_table,
            distance_m=None if fields is None else fields.score_distance_m,
        )  # fmt: skip
        self._cos = np.cos(scanner.angles_array())
        self._sin = np.sin(scanner.angles_array())
        self._T_laser_base = se2_inverse(scanner.T_base_laser.as_array())
        floor = np.array([self.options.covariance_floor_xy_m] * 2 + [self.options.covariance_floor_yaw_rad])
        self._cov_floor = np.diag(floor**2)

    def __getstate__(self) -> dict[str, object]:
        # fields mapped from an index travel as its path (the worker maps the same file);
        # fields built here are built again in the worker rather than copied
        mapped = self._fields if self._fields is not None and self._fields.source is not None else None
        return {"m": self.map, "scanner": self._scanner, "proposer": self.proposer,
                "options": self.options, "top_k": self.top_k, "fallback": self.fallback,
                "fallback_rule": self.fallback_rule, "method": self.method,
                "model_sha256": self.model_sha256, "fields": mapped}  # fmt: skip

    def __setstate__(self, state: dict[str, object]) -> None:
        method, model_sha256 = state.pop("method"), state.pop("model_sha256")
        self.__init__(**state)  # type: ignore[misc]
        self.method, self.model_sha256 = method, model_sha256  # type: ignore[assignment]

    # -- the Localizer interface --------------------------------------------------------

    @property
    def scanner(self) -> ScannerModel:
        return self._scanner

    @property
    def needs_yaw(self) -> bool:
        return False

    @property
    def rule(self) -> DecisionRule:
        return self.options.rule

    def with_rule(self, rule: DecisionRule, fallback_rule: DecisionRule | None = None) -> MapLocalizer:
        """This localizer with other decision thresholds (the tables are shared, not rebuilt);
        ``fallback_rule`` replaces the fallback's rule when given."""
        from dataclasses import replace

        other = object.__new__(MapLocalizer)
        other.__dict__.update(self.__dict__)
        other.options = replace(self.options, rule=rule)
        if fallback_rule is not None:
            other.fallback_rule = fallback_rule
        return other

    def stages(self, proposer: Proposer, fallback: Proposer | None = None) -> MapLocalizer:
        """This localizer with other proposal stages (refinement and scoring tables shared)."""
        other = object.__new__(MapLocalizer)
        other.__dict__.update(self.__dict__)
        other.proposer, other.fallback = proposer, fallback
        return other

    def localize(self, ranges_m: ArrayLike, *, yaw_rad: ArrayLike | None = None) -> Hypotheses:
        """Scans ``(N, B)`` metres -> :class:`Hypotheses` (``top_k`` per scan, decided)."""
        r, yaw = self._check(ranges_m, yaw_rad)
        return self._collect(iter(self.localize_fixes(r, yaw)))

    def localize_parallel(
        self,
        ranges_m: ArrayLike,
        *,
        yaw_rad: ArrayLike | None = None,
        workers: int = 1,
        progress: Callable[[int], None] | None = None,
    ) -> Hypotheses:
        """:meth:`localize` over at most ``workers`` spawned processes (:func:`workers_for`);
        ``progress(n_done)`` after each chunk."""
        r, yaw = self._check(ranges_m, yaw_rad)
        n = r.shape[0]
        workers = workers_for(n, workers)
        chunk = 16
        starts = list(range(0, n, chunk))
        fixes: list[ScanFix] = []
        if workers <= 1 or n <= chunk:
            for s in starts:
                part = self.localize_fixes(r[s : s + chunk], None if yaw is None else yaw[s : s + chunk])
                fixes.extend(part)
                if progress is not None:
                    progress(len(fixes))
            return self._collect(iter(fixes))
        spans = [(r[s : s + chunk], None if yaw is None else yaw[s : s + chunk]) for s in starts]
        # an executor, not multiprocessing.Pool: a worker that dies (killed for memory, a crash)
        # breaks the executor with an error, where a Pool waits for its answer forever
        ctx = multiprocessing.get_context("spawn")
        with ProcessPoolExecutor(
            min(workers, len(spans)), mp_context=ctx, initializer=_init_worker, initargs=(self,)
        ) as pool:
            try:
                for part in pool.map(_work, spans):
                    fixes.extend(part)
                    if progress is not None:
                        progress(len(fixes))
            except BrokenProcessPool as e:
                raise MapkitError(
                    f"a localization worker process died ({e}); rerun with --threads 1 to see why"
                ) from None
        return self._collect(iter(fixes))

    # -- the stages -------------------------------------------------------------------

    def endpoints(self, ranges_m: NDArray[np.float64]) -> NDArray[np.float64]:
        """``(B,)`` ranges -> ``(M, 2)`` endpoints of the beams with a return, laser frame."""
        ok = ~no_return_mask(ranges_m, self._scanner)
        r = ranges_m[ok]
        return np.stack([r * self._cos[ok], r * self._sin[ok]], axis=1)

    def fix(
        self,
        ranges_m: NDArray[np.float64],
        yaw_rad: float | None = None,
        candidates: NDArray[np.float64] | None = None,
    ) -> ScanFix:
        """One scan ``(B,)`` through the four stages (``yaw_rad``: the base's yaw, when known;
        ``candidates``: the proposal stage's ``(K, 3)`` answer when it was asked already)."""
        rule = self.options.rule
        pts = self.endpoints(ranges_m)
        nan_cov = np.full((3, 3), np.nan)
        if pts.shape[0] < rule.min_returns:
            d = decide(np.zeros((0, 3)), np.zeros(0), pts.shape[0], rule)
            return ScanFix(np.zeros((0, 3)), np.zeros(0), nan_cov, False, d.reason, False, False)
        yaw_laser = None if yaw_rad is None else yaw_rad + self._scanner.T_base_laser.yaw_rad
        from mapkit.localize.correlative import TooFewPoints

        try:
            cand = candidates if candidates is not None else self.proposer.propose(pts, yaw_laser, ranges_m)
        except TooFewPoints as e:  # returns clustered within a metre: not localized, with why
            return ScanFix(np.zeros((0, 3)), np.zeros(0), nan_cov, False, str(e), False, False)
        fix, first = self._refine_score_decide(ranges_m, pts, cand)
        if self.fallback is not None and not fix.confident:
            try:
                more = self.fallback.propose(pts, yaw_laser, ranges_m)
            except TooFewPoints:
                more = np.zeros((0, 3))
            if more.shape[0]:
                second = self._refine_score_decide(ranges_m, pts, more)[1]
                both = (np.concatenate(pair) for pair in zip(first, second, strict=True))
                fix = self._decide_refined(ranges_m, pts.shape[0], *both, rule=self.fallback_rule)
        return self._with_covariance(fix, pts)

    def _with_covariance(self, fix: ScanFix, pts: NDArray[np.float64]) -> ScanFix:
        """The best pose's covariance by ``options.covariance`` (``"map"``: computed here, for
        that pose alone, at its refined optimum; a degenerate direction bounded as in
        :meth:`_bounded`), and ``confident`` dropped where it is wider than
        :data:`DEGENERATE_STD_M` in some direction."""
        from dataclasses import replace

        o = self.options
        if not fix.localized or o.covariance != "map":
            return fix
        res = self.map.resolution_m
        T_map_laser = se2_compose(fix.poses[0], self._scanner.T_base_laser.as_array())[None]
        last = DEFAULT_LM_STAGES[-1]
        ref = refine_lm(
            self.lm_field, pts, T_map_laser, stages=(replace(last, max_iters=1),), min_points=1,
            covariance_model="map", cluster_deg=o.cluster_deg, map_wall_sigma_m=o.map_wall_sigma_cells * res,
            map_surface_sigma_m=o.map_surface_sigma_cells * res,
        )  # fmt: skip
        cov_laser = self._bounded(ref.information, ref.covariance)[0]
        cov = _covariance_of_base(cov_laser, T_map_laser[0], fix.poses[0]) + self._cov_floor
        sure = fix.confident and _sure(cov)
        return replace(fix, covariance=cov, confident=sure)

    def _refine_score_decide(
        self, ranges_m: NDArray[np.float64], pts: NDArray[np.float64], cand: NDArray[np.float64]
    ) -> tuple[ScanFix, tuple[NDArray[np.float64], ...]]:
        """Refine candidates ``(K, 3)`` laser poses, score them, decide; also returns the refined
        candidates (:meth:`refine_and_score`)."""
        refined = self.refine_and_score(ranges_m, pts, cand)
        return self._decide_refined(ranges_m, pts.shape[0], *refined), refined

    def refine_and_score(
        self, ranges_m: NDArray[np.float64], pts: NDArray[np.float64], cand: NDArray[np.float64]
    ) -> tuple[NDArray[np.float64], ...]:
        """The refine and score stages for candidates ``(K, 3)`` (laser poses) of one scan
        (ranges ``(B,)``, endpoints ``pts`` ``(M, 2)``): ``(base poses (K, 3), scores (K,),
        laser poses (K, 3), covariances (K, 3, 3))``, in the candidates' order."""
        if cand.shape[0] == 0:
            return (np.zeros((0, 3)), np.zeros(0), np.zeros((0, 3)), np.zeros((0, 3, 3)))
        ref = refine_lm(self.lm_field, pts, cand, min_points=1)  # covariance: the best's, in fix()
        T_map_laser = ref.T_map_laser
        T_map_base = se2_compose(T_map_laser, self._T_laser_base)
        scores = self.scorer.score(ranges_m[None, :], T_map_base[None])[0]
        return (T_map_base, scores, T_map_laser, self._bounded(ref.information, ref.covariance))

    def lead(
        self, ranges_m: NDArray[np.float64], T_map_base_a: ArrayLike, T_map_base_b: ArrayLike
    ) -> float:
        """:func:`~mapkit.localize.decide.lead_z` of base pose ``a`` over ``b`` ``(3,)`` on one
        scan ``(B,)``: how far ``a`` explains it better, beam by beam, in standard errors."""
        pair = np.stack([np.asarray(T_map_base_a), np.asarray(T_map_base_b)]).astype(np.float64)
        resp = self.scorer.responsibilities(ranges_m[None, :], pair[None])[0]
        return lead_z(resp[0], resp[1])

    def _bounded(self, info: NDArray[np.float64], cov: NDArray[np.float64]) -> NDArray[np.float64]:
        """Covariances ``(K, 3, 3)`` with a degenerate direction (a corridor whose ends are out of
        range: a singular normal matrix, an infinite variance) made finite: the information plus
        a prior as wide as the scanner's range in x, y and half a turn in yaw. Such a fix is
        never ``confident`` (:data:`DEGENERATE_STD_M`)."""
        bad = ~np.isfinite(cov).all(axis=(1, 2))
        if not bad.any():
            return cov
        out = cov.copy()
        wide = min(self._scanner.range_max_m, 100.0)
        prior = np.diag([1.0 / wide**2, 1.0 / wide**2, 1.0 / math.pi**2])
        info_ok = np.where(np.isfinite(info), info, 0.0)
        out[bad] = np.linalg.inv(info_ok[bad] + prior)
        return out

    def _decide_refined(
        self,
        ranges_m: NDArray[np.float64],
        n_returns: int,
        T_map_base: NDArray[np.float64],
        scores: NDArray[np.float64],
        T_map_laser: NDArray[np.float64],
        cov_laser: NDArray[np.float64],
        *,
        rule: DecisionRule | None = None,
    ) -> ScanFix:
        rule = rule or self.options.rule
        d = decide(T_map_base, scores, n_returns, rule)
        lead = math.inf
        if d.localized and d.order.size > 1:  # the best against the runner-up, beam by beam
            lead = self.lead(ranges_m, T_map_base[d.order[0]], T_map_base[d.order[1]])
            d = decide(T_map_base, scores, n_returns, rule, lead)
        order = d.order[: self.top_k]
        cov = np.full((3, 3), np.nan)
        if d.localized:
            b = int(order[0])
            cov = _covariance_of_base(cov_laser[b], T_map_laser[b], T_map_base[b]) + self._cov_floor
        sure = d.confident and _sure(cov)
        return ScanFix(
            T_map_base[order], scores[order], cov, d.localized, d.reason, d.ambiguous, sure,
            lead if d.localized else math.nan,
        )  # fmt: skip

    def localize_fixes(
        self, ranges_m: NDArray[np.float64], yaw_rad: NDArray[np.float64] | None
    ) -> list[ScanFix]:
        batch = getattr(self.proposer, "propose_batch", None)
        cands: list[NDArray[np.float64]] | None = None
        if batch is not None:
            yaw_laser = None if yaw_rad is None else yaw_rad + self._scanner.T_base_laser.yaw_rad
            cands = batch(ranges_m, yaw_laser)
        return [
            self.fix(
                ranges_m[i],
                None if yaw_rad is None else float(yaw_rad[i]),
                None if cands is None else cands[i],
            )
            for i in range(len(ranges_m))
        ]

    # -- helpers ----------------------------------------------------------------------

    def _check(
        self, ranges_m: ArrayLike, yaw_rad: ArrayLike | None
    ) -> tuple[NDArray[np.float64], NDArray[np.float64] | None]:
        r = np.asarray(ranges_m, dtype=np.float64)
        b = self._scanner.beam_count
        if r.ndim != 2 or r.shape[1] != b:
            raise UsageError(
                f"scans must be (N, {b}) ranges for scanner {self._scanner.name!r}, got {r.shape}"
            )
        yaw = None if yaw_rad is None else np.asarray(yaw_rad, dtype=np.float64).reshape(-1)
        if yaw is not None and yaw.shape[0] != r.shape[0]:
            raise UsageError(f"yaw_rad must have one value per scan ({r.shape[0]}), got {yaw.shape[0]}")
        return r, yaw

    def _collect(self, fixes: Iterator[ScanFix]) -> Hypotheses:
        items = list(fixes)
        n, k = len(items), self.top_k
        poses = np.full((n, k, 3), np.nan)
        scores = np.full((n, k), np.nan)
        cov = np.full((n, 3, 3), np.nan)
        conf = np.zeros(n, dtype=bool)
        amb = np.zeros(n, dtype=bool)
        lead = np.full(n, np.nan)
        reasons: list[str] = []
        for i, f in enumerate(items):
            if f.localized:
                poses[i, : len(f.poses)] = f.poses
                scores[i, : len(f.scores)] = f.scores
                cov[i] = f.covariance
            conf[i], amb[i], lead[i] = f.confident, f.ambiguous, f.lead_z
            reasons.append(f.reason)
        return Hypotheses(
            poses, scores, True, covariance=cov, confident=conf, ambiguous=amb, reasons=tuple(reasons),
            lead_z=lead,
        )  # fmt: skip


_WORKER: MapLocalizer | None = None


def _init_worker(loc: MapLocalizer) -> None:
    global _WORKER
    _WORKER = loc


def _work(span: tuple[NDArray[np.float64], NDArray[np.float64] | None]) -> list[ScanFix]:
    """A worker's share: one chunk of scans (and their yaws)."""
    assert _WORKER is not None
    return _WORKER.localize_fixes(*span)
