"""Geometry round trips and hand-computed frames (docs/DESIGN.md section 2)."""
import numpy as np
import pytest

from conftest import project_points, wrap_angle
from oracles import cell_index
from pipelines.core import geometry as g

pyquaternion = pytest.importorskip("pyquaternion")


def _random_quats(n: int, seed: int = 0) -> np.ndarray:
    q = np.random.default_rng(seed).normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return q * np.sign(q[:, :1])


def test_quaternion_matrix_round_trip_and_devkit_agreement():
    q = _random_quats(200)
    r = g.quat_to_matrix(q)
    np.testing.assert_allclose(g.matrix_to_quat(r), q, atol=1e-12)
    ref = np.stack([pyquaternion.Quaternion(x).rotation_matrix for x in q])
    np.testing.assert_allclose(r, ref, atol=1e-12)
    np.testing.assert_allclose(r @ np.swapaxes(r, -1, -2), np.broadcast_to(np.eye(3), r.shape), atol=1e-12)


def test_matrix_to_quat_handles_half_turns():
    for axis in np.eye(3):
        r = g.quat_to_matrix(np.concatenate([[0.0], axis]))  # 180 degrees about each axis
        np.testing.assert_allclose(g.quat_to_matrix(g.matrix_to_quat(r)), r, atol=1e-12)


def test_yaw_conventions_match_devkit():
    from nuscenes.eval.common.utils import quaternion_yaw

    q = _random_quats(50, 1)
    ours = g.quat_to_yaw(q)
    ref = np.array([quaternion_yaw(pyquaternion.Quaternion(x)) for x in q])
    np.testing.assert_allclose(ours, ref, atol=1e-12)
    yaw = np.linspace(-3.1, 3.1, 13)
    np.testing.assert_allclose(g.quat_to_yaw(g.yaw_to_quat(yaw)), yaw, atol=1e-12)


def test_box_corners_match_devkit_box():
    from nuscenes.utils.data_classes import Box

    center, size, yaw = np.array([10.0, -4.0, 0.9]), np.array([1.9, 4.6, 1.7]), 0.6
    ours = g.box_corners(center, size, yaw)
    ref = Box(center, size, pyquaternion.Quaternion(g.yaw_to_quat(yaw))).corners().T
    np.testing.assert_allclose(ours, ref, atol=1e-12)
    # Length runs along the heading: the front face centre is l/2 ahead of the centre.
    front = ours[:4].mean(0)
    np.testing.assert_allclose(front - center, [2.3 * np.cos(yaw), 2.3 * np.sin(yaw), 0.0], atol=1e-12)


def test_points_in_boxes():
    center, size, yaw = np.array([[0.0, 0, 1]]), np.array([[2.0, 4.0, 2.0]]), np.array([np.pi / 2])
    pts = np.array([[0.0, 1.9, 1.0], [1.9, 0.0, 1.0], [0.0, 0.0, 2.5]])
    # Rotated 90 degrees: length (4 m) lies along y.
    assert g.points_in_boxes(pts, center, size, yaw).tolist() == [[True, False, False]]


def test_transform_inverse_and_cam2bev_by_hand():
    t = g.make_transform([1.0, 2.0, 3.0], g.yaw_to_quat(0.3))
    np.testing.assert_allclose(g.invert_transform(t) @ t, np.eye(4), atol=1e-12)
    # Ego at the lidar time sits at the global origin; at the camera time it has moved 1 m forward (+x).
    ego_lidar = g.make_transform([0.0, 0, 0], [1.0, 0, 0, 0])
    ego_cam = g.make_transform([1.0, 0, 0], [1.0, 0, 0, 0])
    # Camera 1.5 m up, looking forward: camera z -> ego x, camera x -> ego -y, camera y -> ego -z.
    r = np.array([[0.0, 0, 1], [-1, 0, 0], [0, -1, 0]])
    sensor = g.make_transform([0.5, 0.0, 1.5], r)
    m = g.cam2bev(ego_lidar, ego_cam, sensor)
    # A point 10 m in front of the camera lands 1 + 0.5 + 10 m ahead of the lidar-time ego, 1.5 m up.
    np.testing.assert_allclose(g.apply_transform(m, [0.0, 0.0, 10.0]), [11.5, 0.0, 1.5], atol=1e-12)
    np.testing.assert_allclose(g.apply_transform(m, [1.0, 0.0, 10.0]), [11.5, -1.0, 1.5], atol=1e-12)


def test_projection_and_intrinsic_scaling():
    k = np.array([[1000.0, 0, 800], [0, 1000, 450], [0, 0, 1]])
    uv, depth = project_points(k, np.array([[1.0, -0.5, 10.0]]))
    np.testing.assert_allclose(uv, [[900.0, 400.0]])
    assert depth[0] == 10.0
    half = g.scale_intrinsic(k, 0.5, 0.5)
    uv2, _ = project_points(half, np.array([[1.0, -0.5, 10.0]]))
    # Pixel centres: u' + 0.5 = (u + 0.5) / 2.
    np.testing.assert_allclose(uv2 + 0.5, (uv + 0.5) * 0.5)


def test_bev_grid_mapping():
    grid = g.BevGrid()
    assert grid.shape == (128, 128)
    row, col, inside = cell_index(grid, np.array([[-51.2, -51.2], [0.0, 0.0], [51.1, -0.1], [51.2, 0.0]]))
    assert row.tolist()[:3] == [0, 64, 63] and col.tolist()[:3] == [0, 64, 127]
    assert inside.tolist() == [True, True, True, False]
    centres = grid.centres()
    np.testing.assert_allclose(centres[0, 0], [-50.8, -50.8])
    np.testing.assert_allclose(centres[5, 7], [-51.2 + 7.5 * 0.8, -51.2 + 5.5 * 0.8])
    np.testing.assert_allclose(grid.to_metres(grid.to_cell(centres)), centres, atol=1e-12)


def test_wrap_angle():
    np.testing.assert_allclose(wrap_angle(np.array([3 * np.pi, -np.pi / 2, 2 * np.pi + 0.1])),
                               [np.pi, -np.pi / 2, 0.1], atol=1e-12)
