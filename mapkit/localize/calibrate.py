"""Calibrating the ``confident`` rule on synthetic scans of the map itself.

At deployment there is no ground truth to tune a confidence threshold on, but the map is
known. :func:`calibrate` samples poses in the map's reachable free space (uniform headings;
``poses="drive"``: along the free space's skeleton facing along its corridors,
:func:`mapkit.scans.drive_poses.sample_drive_poses`), simulates the scanner there (a beam
that reaches an unknown cell returns nothing: nothing was measured there while mapping) with
the exact raycaster and realistic trouble (range noise, dropped beams, people and boxes the
map does not know), localizes them with the localizer as it will run, and picks the two
thresholds of :class:`~mapkit.localize.decide.DecisionRule` (``confident_score``: the share
of beams the best pose explains; ``confident_lead_z``: its lead over the runner-up beam by
beam, :func:`mapkit.localize.decide.lead_z`) that flag the most scans while the flagged ones
stay correct (within ``success_xy_m`` and ``success_yaw_rad``) at ``target_precision`` or
better. Among the threshold pairs that reach it the one with the largest coverage wins; ties
go to the stricter pair. When no pair reaches it, the strictest pair that flags anything is
taken and :attr:`Calibration.reached` is False: the caller says so.

The result is a small JSON file (:meth:`Calibration.save`), so a robot calibrates once per
map and scanner and loads it at start-up.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from mapkit.errors import MapkitError, UsageError
from mapkit.fileio import atomic_write_text
from mapkit.geometry import wrap_angle
from mapkit.localize.decide import DecisionRule
from mapkit.localize.pipeline import MapLocalizer
from mapkit.scans.effects import SensorEffects, deployment_effects
from mapkit.scans.scanner import ScannerModel

__all__ = [
    "Calibration",
    "CalibrationOptions",
    "calibrate",
    "calibration_options",
    "choose_thresholds",
    "scanner_sha256",
]

_FORMAT = "mapkit-confidence-calibration/1"


@dataclass(frozen=True)
class CalibrationOptions:
    """How the calibration scans are made and what "correct" means.

    Attributes:
        n_scans: synthetic scans (the precision is known to about ``1 / n_scans``).
        seed: the same seed gives the same scans and thresholds.
        effects: sensor effects of the synthetic scans (noise, dropout, unmapped obstacles).
        clearance_m: the poses keep this far from walls (a robot's body).
        unknown: what a synthetic beam reaching an unknown cell of the map measures
            (:class:`~mapkit.scans.synth.ScanMaker`): ``"no_return"`` (default: nothing was
            measured there while mapping, so the real scanner sees nothing there either) or
            ``"occupied"`` (a return at the unknown cell).
        feature: what the rule thresholds besides the score: ``"lead"`` (default, the lead over
            the runner-up beam by beam, :func:`~mapkit.localize.decide.lead_z`) or ``"gap"``
            (the score gap, the rule before issue 18; kept to compare with).
        poses: ``"uniform"`` (default): uniform in the free space with uniform headings (a
            robot picked up and put down anywhere); ``"drive"``: where robots drive
            (:func:`~mapkit.scans.drive_poses.sample_drive_poses`), measured and not the
            default: on Intel it made the rule stricter than the real drive needs (92 %
            confident against 95 %, the same precision; ``docs/localization.md``).
        target_precision: the share of flagged scans that must be correct.
        success_xy_m, success_yaw_rad: what counts as correct.
    """

    n_scans: int = 400
    seed: int = 0
    effects: SensorEffects = field(default_factory=deployment_effects)
    clearance_m: float = 0.2
    poses: str = "uniform"
    unknown: str = "no_return"
    feature: str = "lead"
    target_precision: float = 0.995
    success_xy_m: float = 0.25
    success_yaw_rad: float = math.radians(5.0)

    def __post_init__(self) -> None:
        n = self.n_scans
        if isinstance(n, bool) or not isinstance(n, int) or n < 20:
            raise UsageError(f"calibration needs at least 20 scans, got {n!r}")
        if self.unknown not in ("no_return", "occupied"):
            raise UsageError(f"calibration unknown must be 'no_return' or 'occupied', got {self.unknown!r}")
        if self.feature not in ("lead", "gap"):
            raise UsageError(f"calibration feature must be 'lead' or 'gap', got {self.feature!r}")
        if self.poses not in ("drive", "uniform"):
            raise UsageError(f"calibration poses must be 'drive' or 'uniform', got {self.poses!r}")
        if not 0.5 <= self.target_precision < 1.0:
            raise UsageError(f"target precision must lie in [0.5, 1), got {self.target_precision!r}")


def calibration_options(
    n_scans: int, seed: int, sensor_profile: str | Path | None = None, scanner: ScannerModel | None = None
) -> CalibrationOptions:
    """The options of ``--calibration-scans N --seed S [--sensor-profile P]``: the calibration
    scans get the profile's fitted effects instead of :func:`deployment_effects` (the profile
    is checked against ``scanner``, the recording's).

    Raises:
        MapkitError: a bad count, an unreadable profile or one of another scanner (one line).
    """
    if sensor_profile is None:
        return CalibrationOptions(n_scans=n_scans, seed=seed)
    from mapkit.scans.profile import load_profile

    prof = load_profile(sensor_profile)
    if scanner is not None:
        prof.check_scanner(scanner, what="the recording")
    return CalibrationOptions(n_scans=n_scans, seed=seed, effects=prof.effects)


@dataclass(frozen=True)
class Calibration:
    """The calibrated rule and what it achieved on the synthetic scans."""

    rule: DecisionRule
    n_scans: int
    correct: float
    """Share of synthetic scans whose best pose was correct."""
    coverage: float
    """Share of synthetic scans the calibrated rule flags confident."""
    precision: float
    """Share of those that are correct."""
    reached: bool
    """Whether ``precision >= target_precision``."""
    target_precision: float
    scanner: str
    scanner_sha256: str
    """Checksum of the beam geometry (:func:`scanner_sha256`): another bag of the same scanner matches."""
    map_sha256: str
    method: str = "correlative"
    """The localizer calibrated (``correlative``, ``net``, ``hybrid``)."""
    model_sha256: str | None = None
    """Checksum of the proposer model for ``net`` and ``hybrid``."""
    fallback_rule: DecisionRule | None = None
    """``hybrid``: the rule for the scans the correlative fallback answered (calibrated on the
    correlative method alone); ``rule`` is then the network's, which also decides whether to
    fall back."""

    def as_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["rule"] = self.rule.as_dict()
        d["fallback_rule"] = None if self.fallback_rule is None else self.fallback_rule.as_dict()
        return {"format": _FORMAT, **d}

    def save(self, path: str | Path) -> Path:
        """Write the calibration as JSON (atomically); returns the path."""
        p = Path(path)
        atomic_write_text(p, json.dumps(self.as_dict(), indent=2) + "\n")
        return p

    @classmethod
    def load(cls, path: str | Path) -> Calibration:
        """Read a calibration written by :meth:`save` (one-line errors for anything else)."""
        p = Path(path)
        try:
            data = json.loads(p.read_text())
        except FileNotFoundError:
            raise MapkitError(f"{p}: no such calibration file") from None
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
            raise MapkitError(f"{p}: not a mapkit calibration file ({err})") from None
        return cls.from_dict(data, str(p))

    @classmethod
    def from_dict(cls, data: Any, where: str) -> Calibration:
        """A calibration from :meth:`as_dict`'s dictionary (``where``: named in the errors)."""
        if not isinstance(data, dict) or data.get("format") != _FORMAT:
            raise MapkitError(f"{where}: not a mapkit calibration (format {_FORMAT} expected)")
        try:
            body = {k: v for k, v in data.items() if k != "format"}
            body["rule"] = DecisionRule.from_dict(body["rule"])
            if body.get("fallback_rule") is not None:
                body["fallback_rule"] = DecisionRule.from_dict(body["fallback_rule"])
            return cls(**body)
        except (KeyError, TypeError, UsageError) as err:
            raise MapkitError(f"{where}: damaged calibration ({err})") from None


def scanner_sha256(scanner: ScannerModel) -> str:
    """Checksum of what the calibration depends on: beam directions in the base frame, range
    limits and the mount position (rounded to 1e-6 rad and 1 mm), not the scanner's name."""
    import hashlib

    h = hashlib.sha256()
    h.update(np.round(scanner.angles_in_base_rad(), 6).tobytes())
    mount = scanner.T_base_laser
    h.update(np.round([scanner.range_min_m, scanner.range_max_m, mount.x_m, mount.y_m], 3).tobytes())
    return h.hexdigest()


def choose_thresholds(
    best: NDArray[np.float64],
    lead: NDArray[np.float64],
    correct: NDArray[np.bool_],
    eligible: NDArray[np.bool_],
    target_precision: float,
) -> tuple[float, float, bool]:
    """``(score, lead, reached)``: the pair of thresholds with the largest coverage at the
    precision; of pairs that flag as many scans, the strictest (the largest score threshold,
    then lead).

    Args:
        best: ``(N,)`` score of each scan's best pose (NaN: not localized).
        lead: ``(N,)`` its lead over the runner-up (:func:`~mapkit.localize.decide.lead_z`;
            ``inf`` without a runner-up; or the score gap).
        correct: ``(N,)`` whether the best pose is correct.
        eligible: ``(N,)`` scans the rule may flag at all (localized, not ambiguous).
        target_precision: the wanted share of correct among flagged.
    """
    ok = eligible & np.isfinite(best) & ~np.isnan(lead)
    if not ok.any():
        return 1.0, float(np.nanmax(np.where(np.isfinite(lead), lead, np.nan), initial=1.0)), False
    finite = lead[ok & np.isfinite(lead)]
    s_cands = np.unique(np.concatenate([[0.0], np.quantile(best[ok], np.linspace(0, 0.95, 40))]))
    q = np.quantile(finite, np.linspace(0, 0.95, 60)) if finite.size else np.zeros(0)
    g_cands = np.unique(np.concatenate([[0.0], np.maximum(q, 0.0)]))
    best_pick: tuple[int, float, float] | None = None  # (covered, s, g)
    strictest: tuple[float, float] = (float(s_cands[-1]), float(g_cands[-1]))
    for s in s_cands:
        for g in g_cands:
            flag = ok & (best >= s) & (lead >= g)
            k = int(flag.sum())
            if k == 0:
                continue
            # >=: the loops ascend, so of two pairs that flag as many scans the later, stricter
            # one (a larger score threshold, then a larger lead) is kept, as the docstring says
            if correct[flag].mean() >= target_precision and (best_pick is None or k >= best_pick[0]):
                best_pick = (k, float(s), float(g))
    if best_pick is None:
        return strictest[0], strictest[1], False
    return best_pick[1], best_pick[2], True


def calibrate(
    loc: MapLocalizer,
    options: CalibrationOptions | None = None,
    *,
    workers: int = 1,
    progress: Callable[[int], None] | None = None,
) -> Calibration:
    """Calibrate ``loc``'s confident rule on synthetic scans of its own map (module docstring)."""
    from mapkit.scans.drive_poses import sample_drive_poses
    from mapkit.scans.sampling import sample_poses
    from mapkit.scans.synth import ScanMaker, grid_sha256

    opts = options or CalibrationOptions()
    if loc.fallback is not None:
        return _calibrate_hybrid(loc, opts, workers, progress)
    m, scanner = loc.map, loc.scanner
    rng = np.random.default_rng(opts.seed)
    if opts.poses == "drive":
        poses = sample_drive_poses(m, opts.n_scans, rng, clearance_m=opts.clearance_m)
    else:
        poses = sample_poses(m, opts.n_scans, rng, clearance_m=opts.clearance_m, heading="uniform")
    maker = ScanMaker(m, scanner, opts.effects, threads=1, unknown=opts.unknown)  # type: ignore[arg-type]
    scans = maker.scans_at(scanner.laser_poses(poses), rng, encode=False)
    loose = loc.with_rule(loc.rule.with_confidence(0.0, 0.0))
    hyp = loose.localize_parallel(scans, workers=workers, progress=progress)
    est = hyp.best()
    d_xy = np.hypot(est[:, 0] - poses[:, 0], est[:, 1] - poses[:, 1])
    d_yaw = np.abs(wrap_angle(est[:, 2] - poses[:, 2]))
    correct = np.asarray((d_xy <= opts.success_xy_m) & (d_yaw <= opts.success_yaw_rad))  # NaN -> False
    best = hyp.scores[:, 0]
    assert hyp.ambiguous is not None and hyp.lead_z is not None
    if opts.feature == "lead":
        lead = hyp.lead_z
    else:
        lead = best - np.nan_to_num(hyp.runner_up()[1], nan=0.0)
    eligible = hyp.localized() & ~hyp.ambiguous
    s, z, reached = choose_thresholds(best, lead, correct, eligible, opts.target_precision)
    rule = loc.rule.with_confidence(s, 0.0, z) if opts.feature == "lead" else loc.rule.with_confidence(s, z)
    flag = eligible & (best >= s) & (lead >= z)
    n_flag = int(flag.sum())
    return Calibration(
        rule=rule,
        n_scans=opts.n_scans,
        correct=float(correct.mean()),
        coverage=n_flag / opts.n_scans,
        precision=float(correct[flag].mean()) if n_flag else float("nan"),
        reached=reached,
        target_precision=opts.target_precision,
        scanner=scanner.name,
        scanner_sha256=scanner_sha256(scanner),
        map_sha256=grid_sha256(m),
        method=loc.method,
        model_sha256=loc.model_sha256,
    )


def _calibrate_hybrid(
    loc: MapLocalizer, opts: CalibrationOptions, workers: int, progress: Callable[[int], None] | None
) -> Calibration:
    """A hybrid's two rules: the network's alone (it decides when to fall back, and flags the
    scans the network answers) and the fallback's alone (it flags the scans answered after the
    fallback), each calibrated on the same synthetic scans. The figures are the network's."""
    import dataclasses

    assert loc.fallback is not None
    n = opts.n_scans

    def half(offset: int) -> Callable[[int], None] | None:  # two passes fill one bar of n scans
        return None if progress is None else (lambda k: progress((offset + k) // 2))

    first = calibrate(loc.stages(loc.proposer), opts, workers=workers, progress=half(0))
    second = calibrate(loc.stages(loc.fallback), opts, workers=workers, progress=half(n))
    return dataclasses.replace(first, method=loc.method, fallback_rule=second.rule)
