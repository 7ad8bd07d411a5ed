"""Scanner models: which beams a 2D LiDAR fires, how far it sees, how it reports a miss.

A :class:`ScannerModel` is what the synthesizer needs to produce scans that match a real
sensor beam for beam, and what a dataset's ``meta.json`` records about the scans in it.

Conventions
-----------
* ``angles_rad`` are the beam directions **in the laser frame** (REP 103: x forward, y left,
  z up; angles grow counter-clockwise seen from above, 0 is straight ahead), in the order
  the driver reports them, the order of ``sensor_msgs/LaserScan.ranges``: beam ``i`` of a
  LaserScan points at ``angle_min + i * angle_increment``.
* ``T_base_laser`` is the pose of the laser frame in the robot's base frame (``T_a_b``
  convention of :mod:`mapkit.geometry`): a beam at ``angles_rad[i]`` points at
  ``T_base_laser.yaw_rad + angles_rad[i]`` relative to the robot heading and starts at
  ``(T_base_laser.x_m, T_base_laser.y_m)`` in the base frame. Identity unless known (for a
  bag, from ``/tf_static``).
* Ranges are metres. A beam that sees nothing between ``range_min_m`` and ``range_max_m``
  is a *no return*; ROS REP 117 says to write it as ``+inf``, which is mapkit's default.
  Some drivers write ``range_max`` or ``NaN`` instead; ``no_return`` records which, and
  :meth:`ScannerModel.encode_no_return` writes synthetic ranges the same way.

This module is core: numpy only. Reading a model from a recorded bag lives in
:mod:`mapkit.recordings.laserscans` (``scanner_from_bag``). Presets and their datasheet sources are listed
in ``docs/scanners.md``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Literal, cast, get_args

import numpy as np
from numpy.typing import ArrayLike, NDArray

from mapkit.errors import UsageError
from mapkit.geometry import Pose2D, se2_compose

__all__ = [
    "NO_RETURN_MODES",
    "PRESETS",
    "NoReturn",
    "ScannerModel",
    "preset_names",
    "scanner_preset",
]

NoReturn = Literal["inf", "range_max", "nan"]
NO_RETURN_MODES: tuple[str, ...] = get_args(NoReturn)

TWO_PI = 2.0 * math.pi
# Two beam spacings count as equal within this (float32 LaserScan fields give ~1e-8 rad).
_EVEN_ATOL_RAD = 1e-6
_EVEN_RTOL = 1e-4


@dataclass(frozen=True)
class ScannerModel:
    """A planar LiDAR: beam angles, range limits, no-return encoding, mounting offset.

    Build one from a preset (:func:`scanner_preset`), from a LaserScan's fields
    (:meth:`from_increment`), from an explicit list of angles, or from a bag
    (``mapkit.recordings.laserscans.scanner_from_bag``). Invalid values raise :class:`UsageError`.
    """

    name: str
    angles_rad: tuple[float, ...]
    """``(B,)`` beam angles in the laser frame, radians, in the driver's order."""
    range_min_m: float
    range_max_m: float
    no_return: NoReturn = "inf"
    """How a beam with no return is written: ``"inf"`` (REP 117), ``"range_max"`` or ``"nan"``."""
    T_base_laser: Pose2D = field(default_factory=Pose2D)
    """Pose of the laser frame in the robot base frame."""

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name.strip():
            raise UsageError("a scanner model needs a non-empty name")
        try:
            angles = tuple(float(a) for a in np.asarray(self.angles_rad, dtype=np.float64).reshape(-1))
        except (TypeError, ValueError) as err:
            raise UsageError(f"scanner {self.name!r}: beam angles must be numbers ({err})") from None
        object.__setattr__(self, "angles_rad", angles)
        if len(angles) == 0:
            raise UsageError(f"scanner {self.name!r}: beam count 0 (a scanner needs at least one beam)")
        if not all(math.isfinite(a) for a in angles):
            raise UsageError(f"scanner {self.name!r}: beam angles must be finite numbers")
        rmin = _finite_float(self.range_min_m, f"scanner {self.name!r}: range_min_m")
        rmax = _finite_float(self.range_max_m, f"scanner {self.name!r}: range_max_m")
        if rmin < 0.0:
            raise UsageError(f"scanner {self.name!r}: range_min_m must be >= 0, got {rmin:g}")
        if rmax <= rmin:
            raise UsageError(
                f"scanner {self.name!r}: range_max_m ({rmax:g} m) must be greater than "
                f"range_min_m ({rmin:g} m)"
            )
        object.__setattr__(self, "range_min_m", rmin)
        object.__setattr__(self, "range_max_m", rmax)
        if self.no_return not in NO_RETURN_MODES:
            raise UsageError(
                f"scanner {self.name!r}: no_return must be one of {', '.join(NO_RETURN_MODES)}, "
                f"got {self.no_return!r}"
            )
        if not isinstance(self.T_base_laser, Pose2D):
            raise UsageError(f"scanner {self.name!r}: T_base_laser must be a Pose2D")
        if not all(math.isfinite(v) for v in self.T_base_laser.as_array()):
            raise UsageError(f"scanner {self.name!r}: T_base_laser must be finite")

    # -- construction -----------------------------------------------------------------

    @classmethod
    def from_increment(
        cls,
        name: str,
        angle_min_rad: float,
        angle_increment_rad: float,
        count: int,
        range_min_m: float,
        range_max_m: float,
        **kw: Any,
    ) -> ScannerModel:
        """Evenly spaced beams as a LaserScan describes them: beam ``i`` at ``angle_min + i * inc``.

        ``count`` is the number of beams (``len(ranges)``); ``**kw`` passes ``no_return`` and
        ``T_base_laser`` through. The increment may be negative (a clockwise driver).
        """
        if isinstance(count, bool) or not isinstance(count, (int, np.integer)):
            raise UsageError(f"scanner {name!r}: beam count must be an integer, got {count!r}")
        if count <= 0:
            raise UsageError(f"scanner {name!r}: beam count {count} (a scanner needs at least one beam)")
        a0 = _finite_float(angle_min_rad, f"scanner {name!r}: angle_min_rad")
        inc = _finite_float(angle_increment_rad, f"scanner {name!r}: angle_increment_rad")
        if count > 1 and inc == 0.0:
            raise UsageError(f"scanner {name!r}: angle_increment_rad is 0 with {count} beams")
        angles = a0 + inc * np.arange(int(count), dtype=np.float64)
        return cls(name, tuple(float(a) for a in angles), range_min_m, range_max_m, **kw)

    # -- derived properties -----------------------------------------------------------

    @property
    def beam_count(self) -> int:
        """Number of beams ``B``."""
        return len(self.angles_rad)

    @property
    def angle_min_rad(self) -> float:
        """Angle of the first beam reported (LaserScan ``angle_min``)."""
        return self.angles_rad[0]

    @property
    def angle_increment_rad(self) -> float | None:
        """The constant spacing between consecutive beams, or ``None`` when not evenly spaced.

        ``None`` also for a single beam.
        """
        if self.beam_count < 2:
            return None
        d = np.diff(self.angles_array())
        mean = float(d.mean())
        if mean == 0.0 or not np.allclose(d, mean, rtol=_EVEN_RTOL, atol=_EVEN_ATOL_RAD):
            return None
        return mean

    @property
    def is_evenly_spaced(self) -> bool:
        return self.angle_increment_rad is not None

    @property
    def span_rad(self) -> float:
        """Angle between the outermost beams (a datasheet's "scanning angle" for 181 beams at 1°: 180°)."""
        a = self.angles_array()
        return float(a.max() - a.min())

    @property
    def fov_rad(self) -> float:
        """Field of view in radians, at most ``2*pi``.

        Evenly spaced beams: the span from first to last beam plus one increment (each beam
        stands for one increment of the circle), so 360 beams 1 degree apart give 360
        degrees. Otherwise the span between the smallest and largest angle. One beam: 0.
        """
        inc = self.angle_increment_rad
        fov = self.span_rad + (abs(inc) if inc is not None else 0.0)
        return float(min(fov, TWO_PI))

    @property
    def is_full_circle(self) -> bool:
        """Whether the beams cover 360 degrees: evenly spaced and ``count * increment ~ 2*pi``.

        "About" is within one and a half increments, so drivers that leave out the beam at
        the seam or repeat it (first and last beam in the same direction, as some
        rplidar_ros versions do) count as full circle, float32 rounding included.
        """
        inc = self.angle_increment_rad
        if inc is None:
            return False
        return abs(self.beam_count * abs(inc) - TWO_PI) <= 1.5 * abs(inc)

    # -- arrays -----------------------------------------------------------------------

    def angles_array(self) -> NDArray[np.float64]:
        """``(B,)`` float64 beam angles in the laser frame (a fresh array)."""
        return np.array(self.angles_rad, dtype=np.float64)

    def angles_in_base_rad(self) -> NDArray[np.float64]:
        """``(B,)`` beam directions relative to the robot heading: ``T_base_laser.yaw + angles``.

        Not wrapped, so the order and spacing of ``angles_rad`` are kept.
        """
        return self.angles_array() + self.T_base_laser.yaw_rad

    def laser_poses(self, T_world_base: ArrayLike) -> NDArray[np.float64]:
        """Poses of the laser in the world for robot poses: ``(..., 3) -> (..., 3)``.

        ``T_world_base`` holds ``[x_m, y_m, yaw_rad]`` of the robot base; the result is
        ``T_world_base * T_base_laser``, where the rays of :attr:`angles_rad` start.
        """
        return se2_compose(T_world_base, self.T_base_laser.as_array())

    def encode_no_return(self, ranges_m: ArrayLike) -> NDArray[np.float32]:
        """Write raw ranges the way this scanner's driver does.

        ``ranges_m`` has shape ``(..., B)``: true ranges in metres, ``+inf`` where nothing
        was hit within ``range_max_m``. A reading is a *no return* when it is not finite,
        greater than ``range_max_m`` or smaller than ``range_min_m`` (too close to measure);
        those become ``+inf``, ``range_max_m`` or ``NaN`` according to :attr:`no_return`.
        Everything else is kept. Returns a new float32 array of the same shape.
        """
        r = np.asarray(ranges_m)
        if r.dtype != np.float32:
            r = r.astype(np.float64, copy=False)
        if r.ndim == 0 or r.shape[-1] != self.beam_count:
            raise UsageError(
                f"scanner {self.name!r} has {self.beam_count} beams, but the ranges have shape {r.shape}"
            )
        hi: float | np.float32 = self.range_max_m
        lo: float | np.float32 = self.range_min_m
        if r.dtype == np.float32:  # compared in float32 with the limits rounded inwards: same test
            with np.errstate(over="ignore"):
                hi32, lo32 = np.float32(self.range_max_m), np.float32(self.range_min_m)
            hi = hi32 if float(hi32) <= self.range_max_m else np.nextafter(hi32, np.float32(-np.inf))
            lo = lo32 if float(lo32) >= self.range_min_m else np.nextafter(lo32, np.float32(np.inf))
        with np.errstate(invalid="ignore"):
            miss = ~np.isfinite(r) | (r > hi) | (r < lo)
        out = r.astype(np.float32)  # a copy, also of float32 input
        out[miss] = self.no_return_value
        return out

    @property
    def no_return_value(self) -> float:
        """The number a no-return beam is written as (``inf``, ``range_max_m`` or ``nan``)."""
        if self.no_return == "inf":
            return math.inf
        if self.no_return == "nan":
            return math.nan
        return float(np.float32(self.range_max_m))

    # -- serialisation ----------------------------------------------------------------

    def as_dict(self) -> dict[str, Any]:
        """A JSON-able description (the dataset ``meta.json`` stores it).

        Holds the defining fields (``name``, ``angles_rad``, ``range_min_m``,
        ``range_max_m``, ``no_return``, ``T_base_laser``) plus derived, informational ones
        (``beam_count``, ``angle_min_rad``, ``angle_increment_rad`` or ``null``,
        ``fov_rad``, ``is_full_circle``) that :meth:`from_dict` checks but does not need.
        """
        return {
            "name": self.name,
            "angles_rad": list(self.angles_rad),
            "range_min_m": self.range_min_m,
            "range_max_m": self.range_max_m,
            "no_return": self.no_return,
            "T_base_laser": {
                "x_m": self.T_base_laser.x_m,
                "y_m": self.T_base_laser.y_m,
                "yaw_rad": self.T_base_laser.yaw_rad,
            },
            "beam_count": self.beam_count,
            "angle_min_rad": self.angle_min_rad,
            "angle_increment_rad": self.angle_increment_rad,
            "fov_rad": self.fov_rad,
            "is_full_circle": self.is_full_circle,
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> ScannerModel:
        """The inverse of :meth:`as_dict`. Missing or inconsistent keys raise :class:`UsageError`."""
        if not isinstance(data, Mapping):
            raise UsageError(f"a scanner description must be a mapping, got {type(data).__name__}")
        missing = [k for k in ("name", "angles_rad", "range_min_m", "range_max_m") if k not in data]
        if missing:
            raise UsageError(f"scanner description lacks {', '.join(missing)}")
        unknown = sorted(set(data) - _DICT_KEYS)
        if unknown:
            raise UsageError(f"scanner description has unknown keys: {', '.join(unknown)}")
        mount = data.get("T_base_laser") or {}
        if not isinstance(mount, Mapping):
            raise UsageError("scanner description: T_base_laser must be a mapping of x_m, y_m, yaw_rad")
        try:
            pose = Pose2D(
                float(mount.get("x_m", 0.0)), float(mount.get("y_m", 0.0)), float(mount.get("yaw_rad", 0.0))
            )
        except (TypeError, ValueError) as err:
            raise UsageError(f"scanner description: T_base_laser is not numeric ({err})") from None
        angles = data["angles_rad"]
        if not isinstance(angles, (list, tuple)):
            raise UsageError("scanner description: angles_rad must be a list of numbers")
        model = cls(
            name=str(data["name"]),
            angles_rad=tuple(angles),
            range_min_m=data["range_min_m"],
            range_max_m=data["range_max_m"],
            no_return=cast(NoReturn, data.get("no_return", "inf")),
            T_base_laser=pose,
        )
        count = data.get("beam_count")
        if count is not None and count != model.beam_count:
            raise UsageError(
                f"scanner description: beam_count {count} but {model.beam_count} angles in angles_rad"
            )
        return model


_DICT_KEYS = frozenset(
    {
        "name",
        "angles_rad",
        "range_min_m",
        "range_max_m",
        "no_return",
        "T_base_laser",
        "beam_count",
        "angle_min_rad",
        "angle_increment_rad",
        "fov_rad",
        "is_full_circle",
    }
)


def _finite_float(value: Any, what: str) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise UsageError(f"{what} must be a number, got {value!r}") from None
    if not math.isfinite(v):
        raise UsageError(f"{what} must be finite, got {v}")
    return v


# -- presets (values and sources: docs/scanners.md) -----------------------------------------


def _deg(d: float) -> float:
    return math.radians(d)


PRESETS: dict[str, ScannerModel] = {
    # The paper's synthetic apartments (utils/python-map-image-generator): 360 rays, 1 degree
    # apart, each to the first wall, with a ray length chosen to cover the whole apartment
    # (1000 px rays in 200-300 px rooms). 30 m covers any apartment; beam 0 straight ahead,
    # counter-clockwise.
    "paper": ScannerModel.from_increment("paper", 0.0, TWO_PI / 360, 360, 0.0, 30.0),
    # TurtleBot3's LDS-01, the paper's Gazebo and real robot (ros/.../generate_dataset.py stores
    # LaserScan.ranges as is): 360 beams, 1 degree, 0.12-3.5 m (LDS-01 specification).
    "lds-01": ScannerModel.from_increment("lds-01", 0.0, TWO_PI / 360, 360, 0.12, 3.5),
    # Slamtec RPLIDAR A1M8: 0.15-12 m, 1 degree at 5.5 Hz (360 samples per scan). The ROS driver
    # (rplidar_ros) reports counter-clockwise from -pi.
    "rplidar-a1": ScannerModel.from_increment("rplidar-a1", -math.pi, TWO_PI / 360, 360, 0.15, 12.0),
    # Slamtec RPLIDAR A2M8: 12 m, 0.45 degree at the typical 10 Hz (8000 samples/s).
    "rplidar-a2": ScannerModel.from_increment("rplidar-a2", -math.pi, TWO_PI / 800, 800, 0.2, 12.0),
    # Hokuyo UTM-30LX: 0.1-30 m, 270 degrees, 0.25 degree (1440 steps per turn), steps 0..1080,
    # front step 540: 1081 beams from -135 degrees.
    "hokuyo-utm-30lx": ScannerModel.from_increment(
        "hokuyo-utm-30lx", _deg(-135.0), TWO_PI / 1440, 1081, 0.1, 30.0
    ),
    # SICK LMS200 / LMS291: 180 degrees at 1 degree (181 beams from -90 degrees), up to 80 m.
    "sick-lms200": ScannerModel.from_increment("sick-lms200", _deg(-90.0), _deg(1.0), 181, 0.0, 80.0),
    "sick-lms291": ScannerModel.from_increment("sick-lms291", _deg(-90.0), _deg(1.0), 181, 0.0, 80.0),
}


def preset_names() -> list[str]:
    """The preset names, in the order of :data:`PRESETS`."""
    return list(PRESETS)


def scanner_preset(name: str) -> ScannerModel:
    """The preset called ``name`` (case and ``_``/``-`` do not matter).

    An unknown name raises :class:`UsageError` listing the known ones.
    """
    key = str(name).strip().lower().replace("_", "-")
    try:
        return PRESETS[key]
    except KeyError:
        raise UsageError(
            f"unknown scanner preset {name!r}; choose one of: {', '.join(PRESETS)} "
            "(or read one from a recording with --scanner-from BAG)"
        ) from None
