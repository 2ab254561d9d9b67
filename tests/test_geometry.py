import numpy as np
import pytest

from navsim_io import geometry as g


def test_relative_pose_hand_computed():
    origin = np.array([10.0, 5.0, np.pi / 2])
    # a point 2 m ahead of the origin (along +y globally) and 1 m to its left (-x globally)
    pose = np.array([9.0, 7.0, np.pi / 2 + 0.1])
    rel = g.absolute_to_relative_se2(origin, pose)
    np.testing.assert_allclose(rel, [2.0, 1.0, 0.1], atol=1e-12)


def test_relative_absolute_round_trip_and_wrap():
    rng = np.random.default_rng(0)
    origin = np.array([3.0, -4.0, 3.0])
    poses = np.column_stack([rng.normal(size=20) * 50, rng.normal(size=20) * 50, rng.uniform(-np.pi, np.pi, 20)])
    rel = g.absolute_to_relative_se2(origin, poses)
    assert np.all(np.abs(rel[:, 2]) <= np.pi)
    back = g.relative_to_absolute_se2(origin, rel)
    np.testing.assert_allclose(back[:, :2], poses[:, :2], atol=1e-9)
    np.testing.assert_allclose(g.wrap_angle(back[:, 2] - poses[:, 2]), 0, atol=1e-12)
    np.testing.assert_allclose(g.absolute_to_relative_points(origin, poses[:, :2]), rel[:, :2], atol=1e-9)
    np.testing.assert_allclose(g.relative_to_absolute_points(origin, rel[:, :2]), poses[:, :2], atol=1e-9)


def test_quaternion_yaw_round_trip():
    for yaw in [-3.0, -1.0, 0.0, 0.5, 3.1]:
        q = g.quaternion_from_yaw(yaw)
        assert g.yaw_from_quaternion(q) == pytest.approx(yaw)
        m = g.rotation_matrix_from_quaternion(q)
        np.testing.assert_allclose(m[:2, :2], g.rotation_2d(yaw), atol=1e-12)
        np.testing.assert_allclose(g.quaternion_from_rotation_matrix(m), q if q[0] >= 0 else -q, atol=1e-12)
    with pytest.raises(ValueError):
        g.yaw_from_quaternion([0, 0, 0, 0])


def test_box_corners():
    corners = g.box_corners(1.0, 2.0, np.pi / 2, 4.0, 2.0)
    # heading +y: front-left is at (x - 1, y + 2)
    np.testing.assert_allclose(corners, [[0.0, 4.0], [0.0, 0.0], [2.0, 0.0], [2.0, 4.0]], atol=1e-12)
