"""Compile every numba kernel once, ahead of time, so the first real command pays nothing.

numba compiles a kernel on its first call and, with ``cache=True``, keeps the machine code
in ``__pycache__`` beside the source for every later process. On a fresh install that first
call happened inside the user's first command: measured on the 2-core development machine,
the first ``mapkit synth --n 50000`` took 12–15 s, the next ones 2.8 s. ``tools/install.sh``
runs ``python -m mapkit.warmup`` right after ``pip install``, which calls each compiled path
through its public API on a tiny map, with the same argument types the commands use (numba
caches one machine-code version per type signature), so the install fills the cache.

Run it by hand after changing a kernel's source (the cache is keyed on the file) or when
the package was installed somewhere the cache cannot be written (numba then falls back to
``NUMBA_CACHE_DIR``).
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable

import numpy as np

__all__ = ["warm_up"]


def _raycaster() -> None:
    from mapkit.occupancy.occmap import FREE, OCCUPIED, OccupancyMap
    from mapkit.scans.raycast import Raycaster, numba_available

    if not numba_available():
        return
    grid = np.full((12, 16), FREE, dtype=np.int8)
    grid[0, :] = grid[-1, :] = grid[:, 0] = grid[:, -1] = OCCUPIED
    m = OccupancyMap(grid=grid, resolution_m=0.1)
    poses = np.array([[0.8, 0.6, 0.3], [1.0, 0.5, -2.0]])
    angles = np.linspace(-np.pi, np.pi, 8, endpoint=False)
    for unknown in ("occupied", "free"):
        caster = Raycaster(m, unknown=unknown, backend="numba")
        for threads in (1, 2):  # the serial kernel and the parallel one
            caster.cast(poses, angles, 5.0, threads=threads)
            caster.cast(poses, angles, float("inf"), threads=threads)


def _refiner() -> None:
    from mapkit.localize.refine import prepare_lm, refine_lm

    occ = np.zeros((40, 40), dtype=bool)
    occ[[0, -1], :] = occ[:, [0, -1]] = True
    a = np.linspace(-np.pi, np.pi, 32, endpoint=False)
    pts = np.stack([0.8 * np.cos(a), 0.8 * np.sin(a)], axis=1)
    for surface in ("centre", "boundary"):
        field = prepare_lm(occ, 0.05, np.zeros(3), surface=surface)
        refine_lm(field, pts, np.array([[1.0, 1.0, 0.1], [0.9, 1.1, -0.1]]))


def _localizer() -> None:
    """The whole correlative localizer (search, refinement, scoring) on one scan of a small room."""
    from mapkit.localize.pipeline import MapLocalizer
    from mapkit.occupancy.occmap import FREE, OCCUPIED, OccupancyMap
    from mapkit.scans.scanner import ScannerModel
    from mapkit.scans.synth import ScanMaker

    grid = np.full((60, 80), FREE, dtype=np.int8)
    grid[[0, -1], :] = grid[:, [0, -1]] = OCCUPIED
    grid[10:20, 15:18] = grid[40:44, 50:70] = OCCUPIED
    m = OccupancyMap(grid=grid, resolution_m=0.05)
    angles = tuple(np.linspace(-np.pi / 2, np.pi / 2, 90))
    scanner = ScannerModel(name="warmup", angles_rad=angles, range_min_m=0.05, range_max_m=8.0)
    pose = np.array([[1.2, 1.5, 0.4]])
    maker = ScanMaker(m, scanner, threads=1)
    scan = maker.scans_at(scanner.laser_poses(pose), np.random.default_rng(0), encode=False)
    MapLocalizer(m, scanner).localize(scan)
    from mapkit.localize.retrieval import RetrievalProposer  # --method retrieval's kernels

    RetrievalProposer(m, scanner).propose(np.zeros((0, 2)), None, scan[0].astype(np.float64))


def _mapping() -> None:
    """The log-odds ray walk of ``mapkit map-from-bag``."""
    from mapkit.occupancy.logodds import integrate_scans

    angles = np.linspace(-np.pi / 2, np.pi / 2, 16)
    ranges = np.full((2, 16), 2.0)
    ranges[0, 3] = np.inf
    integrate_scans(ranges, angles, 0.05, 8.0, np.array([[0.0, 0.0, 0.0], [0.3, 0.1, 1.0]]))


#: What ``warm_up`` compiles, by name: each entry calls its kernels through the public API.
STAGES: dict[str, Callable[[], None]] = {
    "raycast": _raycaster,
    "refine": _refiner,
    "localize": _localizer,
    "mapping": _mapping,
}


def warm_up(*, verbose: bool = False) -> dict[str, float]:
    """Compile (or load from the cache) every kernel; returns seconds per stage."""
    seconds: dict[str, float] = {}
    for name, stage in STAGES.items():
        t0 = time.perf_counter()
        stage()
        seconds[name] = time.perf_counter() - t0
        if verbose:
            print(f"warmup: {name} compiled in {seconds[name]:.1f} s", flush=True)
    return seconds


if __name__ == "__main__":
    warm_up(verbose=True)
    sys.exit(0)
