from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from mapkit.geometry import (
    Pose2D,
    se2_compose,
    se2_from_matrix,
    se2_inverse,
    se2_to_matrix,
    se2_transform_points,
    wrap_angle,
)

coord = st.floats(-100, 100, allow_nan=False)
angle = st.floats(-10, 10, allow_nan=False)
pose = st.tuples(coord, coord, angle)


def test_wrap_angle_range() -> None:
    a = wrap_angle(np.linspace(-20, 20, 1001))
    assert a.min() >= -np.pi and a.max() < np.pi
    assert wrap_angle(np.pi) == pytest.approx(-np.pi)
    assert wrap_angle(3 * np.pi / 2) == pytest.approx(-np.pi / 2)


def test_compose_known_values() -> None:
    a = np.array([1.0, 2.0, np.pi / 2])
    b = np.array([1.0, 0.0, 0.0])
    np.testing.assert_allclose(se2_compose(a, b), [1.0, 3.0, np.pi / 2], atol=1e-12)
    np.testing.assert_allclose(se2_transform_points(a, [1.0, 0.0]), [1.0, 3.0], atol=1e-12)


@given(pose, pose)
def test_compose_matches_matrices(p: tuple[float, float, float], q: tuple[float, float, float]) -> None:
    m = se2_to_matrix(p) @ se2_to_matrix(q)
    got = se2_compose(p, q)
    np.testing.assert_allclose(got[:2], se2_from_matrix(m)[:2], atol=1e-9)
    assert abs(wrap_angle(got[2] - se2_from_matrix(m)[2])) < 1e-9


@given(pose)
def test_inverse_composes_to_identity(p: tuple[float, float, float]) -> None:
    ident = se2_compose(p, se2_inverse(p))
    np.testing.assert_allclose(ident, [0.0, 0.0, 0.0], atol=1e-9)
    ident = se2_compose(se2_inverse(p), p)
    np.testing.assert_allclose(ident, [0.0, 0.0, 0.0], atol=1e-9)


def test_vectorized_broadcasting() -> None:
    rng = np.random.default_rng(0)
    poses = rng.uniform(-5, 5, (7, 3))
    pts = rng.uniform(-5, 5, (7, 2))
    out = se2_transform_points(poses, pts)
    assert out.shape == (7, 2)
    for i in range(7):
        np.testing.assert_allclose(out[i], se2_transform_points(poses[i], pts[i]))
    one_pose_many_points = se2_transform_points(poses[0], rng.uniform(size=(11, 2)))
    assert one_pose_many_points.shape == (11, 2)
    assert se2_compose(poses, poses[0]).shape == (7, 3)


def test_pose2d_roundtrip_and_errors() -> None:
    p = Pose2D(1.0, -2.0, 0.5)
    q = Pose2D.from_array(p.as_array())
    assert q == p
    r = (p @ p.inverse()).as_array()
    np.testing.assert_allclose(r, 0.0, atol=1e-12)
    with pytest.raises(ValueError, match="3 numbers"):
        Pose2D.from_array([1.0, 2.0])
    with pytest.raises(ValueError, match="last dimension of 3"):
        se2_compose(np.zeros(2), np.zeros(3))
