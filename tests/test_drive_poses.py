"""Poses where robots drive: on the free space's skeleton, facing along corridors."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mapkit.errors import UsageError
from mapkit.geometry import Pose2D, wrap_angle
from mapkit.occupancy.occmap import FREE, OCCUPIED, UNKNOWN, OccupancyMap
from mapkit.scans.drive_poses import corridor_axes, sample_drive_poses, skeleton_mask
from mapkit.scans.sampling import clearance_ok


def _corridor_and_room(yaw_rad: float = 0.0) -> OccupancyMap:
    """A 20 x 1.6 m corridor (along x) ending in a 6 x 6 m room, 0.05 m cells."""
    grid = np.full((160, 560), UNKNOWN, dtype=np.int8)
    grid[:, :] = OCCUPIED
    grid[64:96, 10:410] = FREE  # corridor: rows 64..95 (1.6 m), x 0.5 .. 20.5 m
    grid[20:140, 410:530] = FREE  # room: 6 x 6 m
    return OccupancyMap(grid=grid, resolution_m=0.05, origin=Pose2D(0.0, 0.0, yaw_rad))


@pytest.mark.parametrize("yaw_rad", [0.0, 0.6])
def test_corridor_poses_lie_near_its_centre_line_and_face_along_it(yaw_rad: float) -> None:
    m = _corridor_and_room(yaw_rad)
    poses = sample_drive_poses(m, 600, np.random.default_rng(3), clearance_m=0.2)
    assert poses.shape == (600, 3) and clearance_ok(m, poses[:, :2], 0.2).all()
    # back into the grid frame: the corridor's centre line is y = (160 - 80) * 0.05 = 4.0 m
    local = poses[:, :2] @ np.array(
        [[math.cos(yaw_rad), -math.sin(yaw_rad)], [math.sin(yaw_rad), math.cos(yaw_rad)]]
    )
    in_corridor = (local[:, 0] > 2.0) & (local[:, 0] < 19.0)
    assert in_corridor.mean() > 0.4  # the corridor's centre line is most of the skeleton
    off = np.abs(local[in_corridor, 1] - 4.0)
    assert np.median(off) < 0.2 and off.max() < 0.6
    along = np.abs(wrap_angle(2.0 * (poses[in_corridor, 2] - yaw_rad))) / 2.0  # 0 or pi: along
    assert np.mean(along < math.radians(30.0)) > 0.9


def test_the_skeleton_and_the_axes_of_a_corridor() -> None:
    m = _corridor_and_room()
    sk = skeleton_mask(m, clearance_m=0.2)
    assert sk[:, 60:380].any(axis=0).all()  # one centre line all along the corridor
    assert sk[:, 60:380].sum(axis=0).max() <= 2
    axis, coherence = corridor_axes(m)
    mid = (80, 200)
    assert coherence[mid] > 0.8
    assert abs(wrap_angle(2.0 * axis[mid])) / 2.0 < math.radians(5.0)


def test_the_same_seed_gives_the_same_poses_and_bad_arguments_are_refused() -> None:
    m = _corridor_and_room()
    a = sample_drive_poses(m, 50, np.random.default_rng(7))
    assert np.array_equal(a, sample_drive_poses(m, 50, np.random.default_rng(7)))
    assert not np.array_equal(a, sample_drive_poses(m, 50, np.random.default_rng(8)))
    with pytest.raises(UsageError, match="number of poses"):
        sample_drive_poses(m, 0, np.random.default_rng(0))
    with pytest.raises(UsageError, match="lateral_m"):
        sample_drive_poses(m, 5, np.random.default_rng(0), lateral_m=-1.0)
    with pytest.raises(UsageError, match="clearance"):
        sample_drive_poses(m, 5, np.random.default_rng(0), clearance_m=5.0)
