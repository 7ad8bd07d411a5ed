"""The one preprocessing step shared by training, evaluation and the exported ONNX graph.

Raw scans ``(N, B)`` in metres become the network input ``(N, 2, R)`` float32 on a ring of
``R = ring_beams`` cells:

* channel 0: range / ``range_max_m`` for a real return (in ``(0, 1]``);
  ``no_return_value`` for a beam with no return; ``unseen_value`` for a ring cell no beam
  points at;
* channel 1: validity, 1.0 where the cell holds a real return, else 0.0 (left out with
  ``InputSpec.channels == 1``, the paper's input of ranges only).

So the pair (channel 0, channel 1) tells the three cases apart: ``(r, 1)`` a return at
``r * range_max``; ``(no_return_value, 0)`` the beam saw nothing within range;
``(unseen_value, 0)`` no beam looked there. Defaults: no return -> 1.0 (it saw nothing up
to ``range_max``, so "as far as it can see" is the physically nearest value and keeps
channel 0 continuous for a beam that flickers between a far return and none); unseen -> 0.0.

A reading is a no return when it is NaN, +/-inf, <= 0, < ``range_min_m`` or
> ``range_max_m`` (and, for drivers that write a miss as ``range_max``
(``no_return == "range_max"``), when it is >= ``range_max_m``).

Ring modes
----------
``"native"``: the scanner already delivers a full 360 degree ring of ``R`` evenly spaced
beams; beam ``i`` goes to cell ``i`` (the driver's order) and cyclic padding in the
network is correct because beam ``R-1`` really neighbours beam 0.

``"ring"``: for a field of view under 360 degrees (Intel's SICK: 180 degrees), or any
scanner whose beams do not form the model's ring. Each beam goes to the ring cell nearest
its direction: cell ``j`` is centred at ``j * 2*pi / R`` relative to the robot heading
(mount yaw included). The cells no beam reaches get validity 0. This is why the model's
cyclic padding stays correct: the two ends of a 180 degree scan are 180 degrees apart on
the ring with unseen cells between them, instead of being glued together as neighbours,
which "native" order plus wrap padding would do. When several beams fall into one cell
(a scanner finer than the ring) the cell keeps the nearest real return.

Known heading (``yaw_rad`` given, the robot base's yaw in the map frame, one per scan):
every beam is placed by its *world* angle ``yaw + mount_yaw + beam angle``, so cell ``j``
looks along map angle ``j * 2*pi / R`` (a map-aligned ring, in either mode). This is how
the paper's known heading enters the network. A yaw change of ``k`` cells rolls the ring
by ``k``. Without ``yaw_rad`` the ring is heading-aligned (sensor order in "native" mode).
Placement rounds to the nearest cell, so the heading is used to a resolution of one cell.

:func:`preprocess_ranges` (numpy, importable without torch) and
:func:`preprocess_ranges_torch` (torch ops only, no data-dependent Python branches, for the
ONNX graph) compute the same thing; a test checks that they agree.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

if TYPE_CHECKING:
    import torch

__all__ = [
    "RING_MODES",
    "InputSpec",
    "RingMode",
    "TargetNorm",
    "preprocess_ranges",
    "preprocess_ranges_torch",
]

RingMode = Literal["native", "ring"]
RING_MODES: tuple[str, ...] = ("native", "ring")
TWO_PI = 2.0 * math.pi

# Sort keys for the one scatter-min that merges beams into cells (see _keys): a real return
# has its normalized range (<= 1), a no return _KEY_NO_RETURN, an untouched cell _KEY_UNSEEN.
_KEY_NO_RETURN = 2.0
_KEY_UNSEEN = 3.0
_KEY_SPLIT = 2.5


@dataclass(frozen=True)
class InputSpec:
    """How raw ranges of one scanner become the network's ring input. Stored in checkpoints."""

    angles_rad: tuple[float, ...]
    """``(B,)`` beam angles in the laser frame, radians, in the order of the ranges."""
    range_min_m: float
    range_max_m: float
    ring_beams: int = 360
    """``R``, the model's input length (``ModelConfig.beams``)."""
    ring_mode: RingMode = "ring"
    mount_yaw_rad: float = 0.0
    """Yaw of the laser in the robot base frame (``T_base_laser.yaw_rad``)."""
    no_return_value: float = 1.0
    """Channel-0 value of a beam with no return (1.0 = at range_max)."""
    unseen_value: float = 0.0
    """Channel-0 value of a ring cell that no beam covers."""
    max_is_no_return: bool = False
    """True when the driver writes a miss as ``range_max`` (readings >= range_max are misses)."""
    channels: int = 2
    """2: normalized range + validity (mapkit's default); 1: the normalized range only (the paper's)."""

    def __post_init__(self) -> None:
        angles = tuple(float(a) for a in np.asarray(self.angles_rad, dtype=np.float64).reshape(-1))
        object.__setattr__(self, "angles_rad", angles)
        if not angles or not all(math.isfinite(a) for a in angles):
            raise ValueError("InputSpec needs at least one finite beam angle")
        if not (math.isfinite(self.range_max_m) and self.range_max_m > 0.0):
            raise ValueError(f"range_max_m must be finite and > 0, got {self.range_max_m}")
        if not (math.isfinite(self.range_min_m) and 0.0 <= self.range_min_m < self.range_max_m):
            raise ValueError(f"range_min_m must be in [0, range_max_m), got {self.range_min_m}")
        if isinstance(self.ring_beams, bool) or not isinstance(self.ring_beams, int) or self.ring_beams < 1:
            raise ValueError(f"ring_beams must be a positive integer, got {self.ring_beams!r}")
        if self.channels not in (1, 2):
            raise ValueError(f"channels must be 1 or 2, got {self.channels!r}")
        if self.ring_mode not in RING_MODES:
            raise ValueError(f"ring_mode must be one of {', '.join(RING_MODES)}, got {self.ring_mode!r}")
        for name in ("mount_yaw_rad", "no_return_value", "unseen_value"):
            if not math.isfinite(getattr(self, name)):
                raise ValueError(f"{name} must be finite, got {getattr(self, name)}")
        if self.ring_mode == "native" and not _is_native_ring(angles, self.ring_beams):
            raise ValueError(
                f"ring_mode 'native' needs {self.ring_beams} evenly spaced beams covering 360 degrees "
                f"(got {len(angles)} beams); use ring_mode 'ring'"
            )

    @classmethod
    def from_scanner_meta(
        cls,
        meta_scanner: Mapping[str, Any],
        *,
        ring_beams: int | None = None,
        ring_mode: RingMode | None = None,
        no_return_value: float = 1.0,
        unseen_value: float = 0.0,
        channels: int = 2,
    ) -> InputSpec:
        """Build the spec from a dataset's ``meta["scanner"]`` (``ScannerModel.as_dict()``).

        ``ring_beams`` defaults to the beam count of a full-circle scanner, else to the
        number of the scanner's increments in 360 degrees (Intel, 1 degree: 360), else 360.
        ``ring_mode`` defaults to "native" when the scan already is that ring, else "ring".
        """
        try:
            angles = tuple(float(a) for a in meta_scanner["angles_rad"])
            rmin = float(meta_scanner["range_min_m"])
            rmax = float(meta_scanner["range_max_m"])
        except (KeyError, TypeError, ValueError) as err:
            raise ValueError(f"scanner meta lacks angles_rad/range_min_m/range_max_m ({err})") from None
        mount = meta_scanner.get("T_base_laser") or {}
        mount_yaw = float(mount.get("yaw_rad", 0.0))
        if ring_beams is None:
            inc = _even_increment(angles)
            if inc is not None and _is_native_ring(angles, len(angles)):
                ring_beams = len(angles)
            elif inc is not None:
                ring_beams = max(1, round(TWO_PI / abs(inc)))
            else:
                ring_beams = 360
        if ring_mode is None:
            ring_mode = "native" if _is_native_ring(angles, ring_beams) else "ring"
        return cls(
            angles_rad=angles,
            range_min_m=rmin,
            range_max_m=rmax,
            ring_beams=ring_beams,
            ring_mode=ring_mode,
            mount_yaw_rad=mount_yaw,
            no_return_value=no_return_value,
            unseen_value=unseen_value,
            max_is_no_return=meta_scanner.get("no_return", "inf") == "range_max",
            channels=channels,
        )

    @property
    def beams(self) -> int:
        """``B``, the number of raw ranges per scan."""
        return len(self.angles_rad)

    @property
    def cell_rad(self) -> float:
        """Angular width of one ring cell, ``2*pi / ring_beams``."""
        return TWO_PI / self.ring_beams

    @property
    def accept_min_m(self) -> float:
        """Smallest reading counted as a return: ``range_min_m``, or its float32 rounding if lower.

        Datasets store float32 ranges; a reading of exactly ``range_min_m`` must not become a
        no return because float32 rounded it down by one ulp. Same for :attr:`accept_max_m`.
        """
        return min(self.range_min_m, float(np.float32(self.range_min_m)))

    @property
    def accept_max_m(self) -> float:
        """Largest reading counted as a return: ``range_max_m``, or its float32 rounding if higher."""
        return max(self.range_max_m, float(np.float32(self.range_max_m)))

    @property
    def miss_at_m(self) -> float:
        """With :attr:`max_is_no_return`, readings from here up are misses (float32-safe range_max)."""
        return min(self.range_max_m, float(np.float32(self.range_max_m)))

    def angles_in_base(self) -> NDArray[np.float64]:
        """``(B,)`` beam directions relative to the robot heading (mount yaw added), radians."""
        return np.asarray(self.angles_rad, dtype=np.float64) + self.mount_yaw_rad

    def static_cells(self) -> NDArray[np.int64]:
        """``(B,)`` ring cell of each beam without a heading (``preprocess_ranges(yaw_rad=None)``)."""
        if self.ring_mode == "native":
            return np.arange(self.beams, dtype=np.int64)
        return _cells_np(self.angles_in_base(), self.ring_beams)


def preprocess_ranges(
    ranges_m: ArrayLike, spec: InputSpec, *, yaw_rad: ArrayLike | None = None
) -> NDArray[np.float32]:
    """Raw scans to network input: ``(N, B)`` metres -> ``(N, 2, ring_beams)`` float32.

    ``yaw_rad`` ``(N,)``: the robot base's yaw in the map (known-heading mode); the ring is
    then map-aligned. See the module docstring for the channels and the ring placement.
    """
    r = np.asarray(ranges_m, dtype=np.float64)
    if r.ndim != 2 or r.shape[1] != spec.beams:
        raise ValueError(f"ranges must have shape (N, {spec.beams}), got {r.shape}")
    n = r.shape[0]
    if yaw_rad is None:
        cells = np.broadcast_to(spec.static_cells(), (n, spec.beams))
    else:
        yaw = np.asarray(yaw_rad, dtype=np.float64).reshape(-1)
        if yaw.shape != (n,):
            raise ValueError(f"yaw_rad must have shape ({n},), got {np.shape(yaw_rad)}")
        cells = _cells_np(yaw[:, None] + spec.angles_in_base()[None, :], spec.ring_beams)
    with np.errstate(invalid="ignore"):
        valid = np.isfinite(r) & (r > 0.0) & (r >= spec.accept_min_m) & (r <= spec.accept_max_m)
        if spec.max_is_no_return:
            valid &= r < spec.miss_at_m
    # A return's key is its normalized range, clipped to 1 (float32 rounding of range_max).
    key = np.where(valid, np.minimum(np.where(valid, r, 0.0) / spec.range_max_m, 1.0), _KEY_NO_RETURN)
    ring = np.full((n, spec.ring_beams), _KEY_UNSEEN, dtype=np.float64)
    rows = np.broadcast_to(np.arange(n)[:, None], cells.shape)
    # Per cell the smallest key wins (a return beats a miss beats unseen). Plain assignment
    # leaves one of the colliding keys in each cell; only the keys smaller than what was left
    # need the (slow) unbuffered minimum. Without collisions that set is empty.
    ring[rows, cells] = key
    lost = key < ring[rows, cells]
    if lost.any():
        np.minimum.at(ring, (rows[lost], cells[lost]), key[lost])
    return _channels_np(ring, spec)


def preprocess_ranges_torch(
    ranges_m: torch.Tensor, spec: InputSpec, yaw_rad: torch.Tensor | None = None
) -> torch.Tensor:
    """:func:`preprocess_ranges` in torch ops: ``(N, B)`` -> ``(N, 2, ring_beams)`` float32.

    Traceable for ONNX: the only Python branches depend on ``spec`` and on whether
    ``yaw_rad`` is given, never on the data; cells are merged with one ``scatter_reduce``
    ("amin"). Angles are computed in float64 like the numpy version.
    """
    import torch

    r = ranges_m.to(torch.float64)
    n = r.shape[0]
    base = torch.as_tensor(spec.angles_in_base(), dtype=torch.float64)
    if yaw_rad is None:
        cells = torch.as_tensor(spec.static_cells(), dtype=torch.int64).unsqueeze(0).expand(n, -1)
    else:
        world = yaw_rad.to(torch.float64).reshape(-1, 1) + base.unsqueeze(0)  # (N, B)
        idx = torch.round(torch.remainder(world, TWO_PI) / spec.cell_rad).to(torch.int64)
        cells = torch.remainder(idx, spec.ring_beams)
    valid = torch.isfinite(r) & (r > 0.0) & (r >= spec.accept_min_m) & (r <= spec.accept_max_m)
    if spec.max_is_no_return:
        valid = valid & (r < spec.miss_at_m)
    safe = torch.where(valid, r, torch.zeros_like(r))
    key = torch.where(
        valid, torch.clamp(safe / spec.range_max_m, max=1.0), torch.full_like(r, _KEY_NO_RETURN)
    )
    ring = torch.full((n, spec.ring_beams), _KEY_UNSEEN, dtype=torch.float64, device=r.device)
    ring = ring.scatter_reduce(1, cells.to(r.device), key, reduce="amin", include_self=True)
    is_return = ring <= 1.0
    value = torch.where(
        is_return,
        ring,
        torch.where(
            ring < _KEY_SPLIT,
            torch.full_like(ring, spec.no_return_value),
            torch.full_like(ring, spec.unseen_value),
        ),
    )
    if spec.channels == 1:
        return value.unsqueeze(1).to(torch.float32)
    return torch.stack([value, is_return.to(torch.float64)], dim=1).to(torch.float32)


# -- target normalization --------------------------------------------------------------------


@dataclass(frozen=True)
class TargetNorm:
    """Maps world positions (metres, map frame) to the network's targets and back.

    ``z = (xy - center_xy) / scale_m``. Built from the map's bounding box by
    :meth:`from_extent`, positions inside the map land in ``[-1, 1]`` on the longer side.
    Arrays are ``(..., 2)`` holding ``(x, y)``; heading outputs are not touched here.
    """

    center_xy: tuple[float, float]
    scale_m: float

    def __post_init__(self) -> None:
        c = tuple(float(v) for v in self.center_xy)
        if len(c) != 2 or not all(math.isfinite(v) for v in c):
            raise ValueError(f"center_xy must be two finite numbers, got {self.center_xy!r}")
        object.__setattr__(self, "center_xy", c)
        if not (math.isfinite(self.scale_m) and self.scale_m > 0.0):
            raise ValueError(f"scale_m must be finite and > 0, got {self.scale_m}")

    @classmethod
    def from_extent(cls, extent_xy: tuple[float, float, float, float]) -> TargetNorm:
        """From the map's world bounding box ``(x_min, y_min, x_max, y_max)`` in metres.

        Centre of the box; scale = half the longer side (so aspect ratio is kept).
        """
        x0, y0, x1, y1 = (float(v) for v in extent_xy)
        if not (x1 > x0 and y1 > y0):
            raise ValueError(f"extent must be (x_min, y_min, x_max, y_max) with max > min, got {extent_xy}")
        return cls(((x0 + x1) / 2.0, (y0 + y1) / 2.0), max(x1 - x0, y1 - y0) / 2.0)

    def normalize(self, xy_m: ArrayLike) -> NDArray[np.float64]:
        """``(..., 2)`` metres -> ``(..., 2)`` normalized."""
        out: NDArray[np.float64] = (
            np.asarray(xy_m, dtype=np.float64) - np.asarray(self.center_xy)
        ) / self.scale_m
        return out

    def denormalize(self, z: ArrayLike) -> NDArray[np.float64]:
        """``(..., 2)`` normalized -> ``(..., 2)`` metres."""
        out: NDArray[np.float64] = np.asarray(z, dtype=np.float64) * self.scale_m + np.asarray(self.center_xy)
        return out

    def normalize_torch(self, xy_m: torch.Tensor) -> torch.Tensor:
        """Torch version of :meth:`normalize` (keeps dtype and device)."""
        return (xy_m - xy_m.new_tensor(self.center_xy)) / self.scale_m

    def denormalize_torch(self, z: torch.Tensor) -> torch.Tensor:
        """Torch version of :meth:`denormalize` (keeps dtype and device)."""
        return z * self.scale_m + z.new_tensor(self.center_xy)


# -- helpers -----------------------------------------------------------------------------------


def _cells_np(angles_rad: NDArray[np.float64], ring_beams: int) -> NDArray[np.int64]:
    """Nearest ring cell of each angle: ``round((angle mod 2*pi) / cell) mod R``."""
    idx = np.round(np.mod(angles_rad, TWO_PI) / (TWO_PI / ring_beams)).astype(np.int64)
    return np.mod(idx, ring_beams)


def _channels_np(ring: NDArray[np.float64], spec: InputSpec) -> NDArray[np.float32]:
    is_return = ring <= 1.0
    value = np.where(is_return, ring, np.where(ring < _KEY_SPLIT, spec.no_return_value, spec.unseen_value))
    if spec.channels == 1:
        return value[:, None, :].astype(np.float32)
    return np.stack([value, is_return.astype(np.float64)], axis=1).astype(np.float32)


def _even_increment(angles: tuple[float, ...]) -> float | None:
    if len(angles) < 2:
        return None
    d = np.diff(np.asarray(angles, dtype=np.float64))
    mean = float(d.mean())
    if mean == 0.0 or not np.allclose(d, mean, rtol=1e-4, atol=1e-6):
        return None
    return mean


def _is_native_ring(angles: tuple[float, ...], ring_beams: int) -> bool:
    """``ring_beams`` evenly spaced beams whose spacing is exactly one ring cell (a 360 degree ring)."""
    inc = _even_increment(angles)
    if inc is None or len(angles) != ring_beams:
        return False
    return abs(abs(inc) - TWO_PI / ring_beams) <= 1e-3 * (TWO_PI / ring_beams)
