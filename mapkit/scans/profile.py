"""A sensor profile: how one scanner's real scans depart from the map, as a small YAML file.

``mapkit fit-sensor`` measures it on a robot's own unlabelled drive
(:mod:`mapkit.localize.fitsensor`); ``mapkit synth``, ``mapkit simulate``, ``mapkit train``,
``mapkit localizability`` and the localizer's calibration (``mapkit localize``, ``evaluate``)
take it with ``--sensor-profile sensor.yaml`` instead of the hand-chosen effects
(:func:`mapkit.scans.effects.deployment_effects`, :func:`~mapkit.scans.effects.training_effects`),
which stay for users with no recording.

The file (``format: mapkit-sensor-profile/1``)::

    format: mapkit-sensor-profile/1
    scanner:        what it was fitted for: name, beams, fov_deg, angle_min_rad, angle_max_rad,
                    range_min_m, range_max_m (a profile of another scanner is refused)
    effects:        the generator: every field of SensorEffects (noise, bias, no-return table by
                    range x incidence, objects the map lacks, vanished map structure, ...)
    fitted_from:    bag, topic, window, map and its checksum, scans read, confident fixes used,
                    beams compared, whether ground truth was read (only for --use-ground-truth)
    measured:       what was measured, for people and plots: the distributions behind every
                    fitted number (by range, by incidence), the returns past the map's walls,
                    max-range behaviour, the residual by beam angle, the mount (see below)

The ``effects`` block is all a generator reads; ``measured`` is the evidence. The scanner's
mount offset and angular offset cannot be seen from scans and a map alone (a shifted or turned
scanner moves the fix, not its fit); with ``--use-ground-truth`` the profile records the mean
of the fixes' offsets from the ground truth in the laser frame under ``measured.mount``, for
the user to correct the mount (it is not applied).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from mapkit.errors import MapkitError, UsageError
from mapkit.scans.effects import SensorEffects
from mapkit.scans.scanner import ScannerModel

__all__ = ["FORMAT", "SensorProfile", "load_profile", "scanner_record"]

FORMAT = "mapkit-sensor-profile/1"
#: Beam geometry within these counts as the same scanner.
_ANGLE_TOL_RAD = 1e-4
_RANGE_TOL_M = 1e-3


def scanner_record(scanner: ScannerModel) -> dict[str, Any]:
    """What a profile records of its scanner (and checks against another one)."""
    a = scanner.angles_array()
    return {
        "name": scanner.name,
        "beams": int(scanner.beam_count),
        "fov_deg": float(math.degrees(scanner.fov_rad)),
        "angle_min_rad": float(a[0]),
        "angle_max_rad": float(a[-1]),
        "range_min_m": float(scanner.range_min_m),
        "range_max_m": float(scanner.range_max_m),
    }


@dataclass(frozen=True)
class SensorProfile:
    """A fitted sensor profile (module docstring).

    Attributes:
        effects: the sensor effects a generator applies.
        scanner: :func:`scanner_record` of the scanner it was fitted for.
        fitted_from: where it came from (bag, window, map, counts).
        measured: the measured distributions (plain YAML data).
        path: the file it was read from, if any.
    """

    effects: SensorEffects
    scanner: dict[str, Any]
    fitted_from: dict[str, Any] = field(default_factory=dict)
    measured: dict[str, Any] = field(default_factory=dict)
    path: Path | None = None

    def as_dict(self) -> dict[str, Any]:
        return {
            "format": FORMAT,
            "scanner": dict(self.scanner),
            "effects": self.effects.as_dict(),
            "fitted_from": dict(self.fitted_from),
            "measured": dict(self.measured),
        }

    def yaml_text(self) -> str:
        import yaml

        head = (
            "# mapkit sensor profile: how this scanner's real scans depart from the map.\n"
            "# Written by mapkit fit-sensor; read by synth, simulate, train, localizability and the\n"
            "# localizer's calibration with --sensor-profile. 'effects' is what they apply;\n"
            "# 'measured' is the evidence behind it.\n"
        )
        return head + yaml.safe_dump(_plain(self.as_dict()), sort_keys=False, width=110)

    def save(self, path: str | Path) -> Path:
        """Write the profile (atomically)."""
        from mapkit.fileio import atomic_write_text

        p = Path(path)
        atomic_write_text(p, self.yaml_text())
        return p

    def check_scanner(self, scanner: ScannerModel, *, what: str = "the scans") -> None:
        """Refuse, in one line, a scanner other than the one the profile was fitted for."""
        mine, theirs = self.scanner, scanner_record(scanner)
        same = (
            int(mine.get("beams", -1)) == theirs["beams"]
            and abs(float(mine.get("angle_min_rad", math.nan)) - theirs["angle_min_rad"]) <= _ANGLE_TOL_RAD
            and abs(float(mine.get("angle_max_rad", math.nan)) - theirs["angle_max_rad"]) <= _ANGLE_TOL_RAD
            and abs(float(mine.get("range_max_m", math.nan)) - theirs["range_max_m"]) <= _RANGE_TOL_M
        )
        if not same:
            src = f"{self.path}" if self.path else "the sensor profile"
            raise MapkitError(
                f"{src} was fitted for another scanner ({_describe(mine)}), not the one of {what} "
                f"({_describe(theirs)}); fit a profile for this scanner with mapkit fit-sensor"
            )


def _describe(rec: dict[str, Any]) -> str:
    try:
        return (
            f"{int(rec['beams'])} beams over {float(rec['fov_deg']):.1f} deg, "
            f"range {float(rec['range_max_m']):g} m"
        )
    except (KeyError, TypeError, ValueError):
        return "unknown geometry"


def _plain(v: Any) -> Any:
    """Numpy scalars and arrays, tuples and paths as plain YAML values."""
    if isinstance(v, dict):
        return {str(k): _plain(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_plain(x) for x in v]
    if isinstance(v, np.ndarray):
        return [_plain(x) for x in v.tolist()]
    if isinstance(v, (np.integer,)):
        return int(v)
    if isinstance(v, (np.floating, float)):
        f = float(v)
        return f if math.isfinite(f) else None
    if isinstance(v, (np.bool_,)):
        return bool(v)
    if isinstance(v, Path):
        return str(v)
    return v


def load_profile(path: str | Path) -> SensorProfile:
    """Read a sensor profile written by :meth:`SensorProfile.save` (one-line errors).

    Raises:
        UsageError: a missing file.
        MapkitError: not a profile, or a damaged one.
    """
    import yaml

    p = Path(path).expanduser()
    if not p.is_file():
        raise UsageError(f"--sensor-profile {p}: no such file")
    try:
        data = yaml.safe_load(p.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, yaml.YAMLError) as err:
        first = str(err).splitlines()[0] if str(err) else type(err).__name__
        raise MapkitError(f"{p}: not a mapkit sensor profile ({first})") from None
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise MapkitError(
            f"{p}: not a mapkit sensor profile (format {FORMAT} expected; write one with mapkit fit-sensor)"
        )
    try:
        effects = SensorEffects.from_dict(data["effects"])
        scanner = dict(data["scanner"])
    except (KeyError, TypeError, ValueError) as err:
        raise MapkitError(f"{p}: damaged sensor profile ({err})") from None
    except UsageError as err:
        raise MapkitError(f"{p}: damaged sensor profile: {err}") from None
    return SensorProfile(
        effects=effects,
        scanner=scanner,
        fitted_from=dict(data.get("fitted_from") or {}),
        measured=dict(data.get("measured") or {}),
        path=p,
    )
