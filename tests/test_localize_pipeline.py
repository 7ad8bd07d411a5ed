"""The four-stage localizer: global fixes, ambiguity between twin rooms, refusals, determinism."""

from __future__ import annotations

import math
import os

import numpy as np
import pytest

from mapkit.errors import MapkitError, UsageError
from mapkit.geometry import wrap_angle
from mapkit.localize.pipeline import LocalizerOptions, MapLocalizer
from mapkit.occupancy.generate import generate_apartment
from mapkit.occupancy.occmap import FREE, OCCUPIED, UNKNOWN, OccupancyMap
from mapkit.scans.sampling import sample_poses
from mapkit.scans.scanner import ScannerModel
from mapkit.scans.synth import ScanMaker

SCANNER = ScannerModel(
    name="t360", angles_rad=tuple(np.linspace(-math.pi, math.pi, 180, endpoint=False)),
    range_min_m=0.05, range_max_m=12.0,
)  # fmt: skip


def _twin_rooms() -> OccupancyMap:
    """Two identical closed 3 x 2.5 m rooms with the same furniture, side by side."""
    res = 0.05
    grid = np.full((70, 150), UNKNOWN, dtype=np.int8)
    for x0 in (5, 80):
        room = np.full((60, 65), OCCUPIED, dtype=np.int8)
        room[2:-2, 2:-2] = FREE
        room[10:14, 10:30] = OCCUPIED  # a shelf
        room[35:50, 45:49] = OCCUPIED  # a cupboard
        grid[5:65, x0 : x0 + 65] = room
    return OccupancyMap(grid=grid, resolution_m=res)


def _scans(m: OccupancyMap, n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    poses = sample_poses(m, n, rng, clearance_m=0.3, heading="uniform")
    return poses, ScanMaker(m, SCANNER, threads=1).scans_at(SCANNER.laser_poses(poses), rng, encode=False)


def _errors(est: np.ndarray, gt: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return np.hypot(est[:, 0] - gt[:, 0], est[:, 1] - gt[:, 1]), np.abs(wrap_angle(est[:, 2] - gt[:, 2]))


@pytest.fixture(scope="module")
def apartment() -> MapLocalizer:
    m = generate_apartment(rooms=3, seed=5, size_m=(8.0, 10.0))
    return MapLocalizer(m, SCANNER, options=LocalizerOptions(surface="boundary"))


def test_noise_free_scans_are_found_anywhere_with_any_heading(apartment: MapLocalizer) -> None:
    gt, scans = _scans(apartment.map, 12, seed=1)
    hyp = apartment.localize(scans)
    d, dyaw = _errors(hyp.best(), gt)
    assert np.all(hyp.localized())
    assert np.mean((d < 0.05) & (dyaw < math.radians(1.0))) >= 0.9
    assert np.median(d) < 0.02
    assert np.mean(hyp.ambiguous) <= 0.25  # an apartment is mostly not ambiguous
    assert hyp.covariance is not None and np.all(np.linalg.eigvalsh(hyp.covariance[hyp.localized()]) > 0)
    assert np.all(np.diff(hyp.scores, axis=1)[np.isfinite(np.diff(hyp.scores, axis=1))] <= 0)


def test_twin_rooms_are_ambiguous_with_the_runner_up_in_the_other_room() -> None:
    m = _twin_rooms()
    loc = MapLocalizer(m, SCANNER, options=LocalizerOptions(surface="boundary"))
    _, scans = _scans(m, 6, seed=3)
    hyp = loc.localize(scans)
    assert hyp.ambiguous is not None and hyp.confident is not None
    assert hyp.ambiguous.mean() >= 0.8
    assert not np.any(hyp.confident & hyp.ambiguous)
    shift = np.abs(hyp.poses[:, 0, 0] - hyp.poses[:, 1, 0])
    assert np.median(shift) == pytest.approx(75 * 0.05, abs=0.1)  # the twin, one room over


def test_a_scan_with_too_few_returns_is_not_localized_with_its_reason(apartment: MapLocalizer) -> None:
    _, scans = _scans(apartment.map, 1, seed=2)
    few = np.full_like(scans, np.inf)
    few[0, :5] = scans[0, :5]
    hyp = apartment.localize(np.vstack([few, scans]))
    assert not hyp.localized()[0] and hyp.localized()[1]
    assert hyp.reasons is not None and "too few returns" in hyp.reasons[0] and hyp.reasons[1] == ""
    assert np.all(np.isnan(hyp.poses[0]))


def test_returns_clustered_within_a_metre_are_not_localized_with_their_reason(
    apartment: MapLocalizer,
) -> None:
    """30 returns from one box 0.4 m ahead make 20+ returns but a few points after the search's
    voxel decimation: that scan is "not localized" with why, the run goes on (issue 18)."""
    _, scans = _scans(apartment.map, 1, seed=2)
    clustered = np.full_like(scans, np.inf)
    clustered[0, 80:110] = 0.4  # 30 beams ahead, within 0.2 m of each other
    hyp = apartment.localize(np.vstack([clustered, scans]))
    assert not hyp.localized()[0] and hyp.localized()[1]
    assert hyp.reasons is not None and hyp.reasons[0].startswith(
        "too few distinct returns (30 returns within"
    )
    assert np.all(np.isnan(hyp.poses[0])) and hyp.confident is not None and not hyp.confident[0]


def test_a_corridor_whose_ends_are_out_of_range_gets_a_wide_finite_covariance() -> None:
    """A straight 60 m corridor seen by a 4 m scanner: the refinement's normal matrix is singular
    along it. The fix keeps a finite covariance as wide as the range along the corridor, is not
    confident, and the scan is not lost (issue 18)."""
    grid = np.full((44, 1204), OCCUPIED, dtype=np.int8)
    grid[2:42, 2:1202] = FREE  # 2 m x 60 m at 5 cm
    m = OccupancyMap(grid=grid, resolution_m=0.05)
    short = ScannerModel(name="short", angles_rad=SCANNER.angles_rad, range_min_m=0.05, range_max_m=4.0)
    loc = MapLocalizer(m, short, options=LocalizerOptions(surface="boundary"))
    pose = np.array([[30.0, 1.1, 0.0]])
    scan = ScanMaker(m, short, threads=1).scans_at(
        short.laser_poses(pose), np.random.default_rng(0), encode=False
    )
    hyp = loc.localize(scan)
    assert hyp.localized()[0] and hyp.covariance is not None and hyp.confident is not None
    cov = hyp.covariance[0]
    assert np.isfinite(cov).all() and np.all(np.linalg.eigvalsh(cov) > 0)
    assert math.sqrt(cov[0, 0]) > 1.0 > math.sqrt(cov[1, 1])  # wide along the corridor, not across
    assert not hyp.confident[0]
    assert abs(hyp.best()[0, 1] - 1.1) < 0.05  # across the corridor it is well placed


def test_parallel_workers_give_the_same_answers(
    apartment: MapLocalizer, monkeypatch: pytest.MonkeyPatch
) -> None:
    import mapkit.localize.pipeline as pipeline_module

    monkeypatch.setattr(pipeline_module, "SCANS_PER_WORKER", 10)  # 40 scans -> 2 spawned workers
    _, scans = _scans(apartment.map, 40, seed=4)
    a = apartment.localize(scans)
    b = apartment.localize_parallel(scans, workers=2)
    np.testing.assert_array_equal(a.poses, b.poses)
    np.testing.assert_array_equal(a.confident, b.confident)


class _DiesInAWorker:
    """A proposer that kills the process it runs in when that is not the test's own."""

    def __init__(self) -> None:
        self.parent_pid = os.getpid()

    def propose(self, points_laser_m: np.ndarray, yaw_rad: float | None, ranges_m: np.ndarray) -> np.ndarray:
        if os.getpid() != self.parent_pid:
            os._exit(3)  # what the kernel's out-of-memory killer does to a worker
        return np.zeros((0, 3))


def test_a_worker_that_dies_is_an_error_not_a_hang(
    apartment: MapLocalizer, monkeypatch: pytest.MonkeyPatch
) -> None:
    import mapkit.localize.pipeline as pipeline_module

    monkeypatch.setattr(pipeline_module, "SCANS_PER_WORKER", 10)
    _, scans = _scans(apartment.map, 40, seed=4)
    dying = MapLocalizer(apartment.map, SCANNER, _DiesInAWorker())
    assert not dying.localize(scans[:2]).localized().any()  # harmless in this process
    with pytest.raises(MapkitError, match="worker process died"):
        dying.localize_parallel(scans, workers=2)


def test_bad_input_is_refused() -> None:
    empty = OccupancyMap(grid=np.full((20, 20), OCCUPIED, dtype=np.int8), resolution_m=0.05)
    with pytest.raises(UsageError, match="no free space"):
        MapLocalizer(empty, SCANNER)
    m = generate_apartment(rooms=2, seed=1, size_m=(6.0, 8.0))
    loc = MapLocalizer(m, SCANNER)
    with pytest.raises(UsageError, match="scans must be"):
        loc.localize(np.ones((2, 10)))


def test_the_covariance_holds_for_scans_of_known_noise(apartment: MapLocalizer) -> None:
    """Scans of one pose with 3 cm range noise, 60 draws: the refined poses' spread matches the
    cluster-robust covariance of the refinement alone (map terms off: the scans are raycast
    from the map itself), and the default ("map") model's 95 % ellipse holds every draw."""
    from dataclasses import replace

    from mapkit.scans.effects import SensorEffects

    m = apartment.map
    rng = np.random.default_rng(11)
    pose = sample_poses(m, 1, rng, clearance_m=0.5, heading="uniform")
    maker = ScanMaker(m, SCANNER, effects=SensorEffects(noise_sigma_m=0.03), threads=1)
    scans = maker.scans_at(np.repeat(SCANNER.laser_poses(pose), 60, axis=0), rng, encode=False)
    plain = MapLocalizer(m, SCANNER, options=replace(apartment.options, map_wall_sigma_cells=0.0,
                                                     map_surface_sigma_cells=0.0))  # fmt: skip
    for loc, check in ((plain, "spread"), (apartment, "ellipse")):
        hyp = loc.localize(scans)
        est = hyp.best()
        assert hyp.covariance is not None and np.all(np.isfinite(hyp.covariance))
        err = est - pose
        err[:, 2] = wrap_angle(err[:, 2])
        if check == "spread":
            empirical = np.cov((est - est.mean(axis=0)).T)
            predicted = hyp.covariance.mean(axis=0)
            ratio = np.trace(empirical[:2, :2]) / np.trace(predicted[:2, :2])
            assert 0.4 <= ratio <= 2.5, (ratio, empirical, predicted)
        else:
            nees = np.einsum("ni,nij,nj->n", err[:, :2], np.linalg.inv(hyp.covariance[:, :2, :2]), err[:, :2])
            assert np.mean(nees <= 5.991) >= 0.95
