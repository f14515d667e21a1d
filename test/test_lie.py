"""SE(3) helpers against GTSAM and against their definitions."""

import gtsam
import numpy as np
from overlapnet_ros.core.geometry import lie
import pytest


def _random_twists(rng, n, max_angle=3.0):
    axis = rng.normal(size=(n, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    angle = rng.uniform(0.0, max_angle, size=(n, 1))
    return np.concatenate([rng.normal(scale=5.0, size=(n, 3)), axis * angle], axis=1)


def test_exp_and_log_match_gtsam_with_the_blocks_swapped():
    rng = np.random.default_rng(0)
    xis = _random_twists(rng, 50)
    poses = lie.exp(xis)
    for xi, pose in zip(xis, poses):
        expected = gtsam.Pose3.Expmap(lie.to_gtsam_order(xi)).matrix()
        np.testing.assert_allclose(pose, expected, atol=1e-10)
        np.testing.assert_allclose(
            lie.from_gtsam_order(gtsam.Pose3.Logmap(gtsam.Pose3(pose))), xi, atol=1e-8)
    np.testing.assert_allclose(lie.log(poses), xis, atol=1e-8)


def test_log_is_accurate_near_zero_and_near_pi():
    tiny = np.array([[1e-3, -2e-3, 3e-3, 1e-9, -2e-9, 5e-10]])
    np.testing.assert_allclose(lie.log(lie.exp(tiny)), tiny, rtol=1e-9, atol=1e-15)
    half_turn = np.array([[1.0, 2.0, 0.5, 0.0, 0.0, np.pi - 1e-7]])
    np.testing.assert_allclose(lie.log(lie.exp(half_turn)), half_turn, atol=1e-6)
    assert lie.log(np.eye(4)[None]) == pytest.approx(np.zeros((1, 6)))


def test_adjoint_matches_gtsam_and_its_defining_identity():
    rng = np.random.default_rng(1)
    pose = lie.exp(_random_twists(rng, 1))[0]
    adj = lie.adjoint(pose)
    gtsam_adj = gtsam.Pose3(pose).AdjointMap()
    np.testing.assert_allclose(lie.to_gtsam_order(adj), gtsam_adj, atol=1e-10)
    xi = _random_twists(rng, 1, max_angle=0.5)[0]
    np.testing.assert_allclose(pose @ lie.exp(xi) @ lie.inverse(pose), lie.exp(adj @ xi),
                               atol=1e-10)


def test_covariance_frames_agree_with_first_order_sampling():
    """A body-frame covariance maps to ROS and world forms that sampling reproduces."""
    rng = np.random.default_rng(2)
    pose = lie.exp(np.array([10.0, -4.0, 1.0, 0.1, -0.2, 2.0]))
    sigmas = np.array([0.02, 0.03, 0.01, 0.002, 0.003, 0.004])
    cov_body = np.diag(sigmas ** 2)
    eps = rng.normal(size=(20000, 6)) * sigmas
    samples = pose @ lie.exp(eps)
    # ROS errors: position difference and rotation about the parent axes.
    d_t = samples[:, :3, 3] - pose[:3, 3]
    d_phi = lie.log(samples @ lie.inverse(pose))[:, 3:]
    empirical_ros = np.cov(np.concatenate([d_t, d_phi], 1).T)
    predicted_ros = lie.body_to_ros(cov_body, pose)
    np.testing.assert_allclose(empirical_ros, predicted_ros, atol=3e-2 * predicted_ros.max())
    empirical_world = np.cov(lie.log(samples @ lie.inverse(pose)).T)
    predicted_world = lie.body_to_world(cov_body, pose)
    np.testing.assert_allclose(empirical_world, predicted_world,
                               atol=3e-2 * predicted_world.max())
    # Round trips between all three forms.
    np.testing.assert_allclose(lie.ros_to_body(predicted_ros, pose), cov_body, atol=1e-15)
    np.testing.assert_allclose(lie.world_to_ros(predicted_world, pose), predicted_ros,
                               atol=1e-12)
    np.testing.assert_allclose(lie.ros_to_world(predicted_ros, pose), predicted_world,
                               atol=1e-12)
    np.testing.assert_allclose(lie.world_to_body(predicted_world, pose), cov_body,
                               atol=1e-14)


def test_inverse_is_the_rigid_inverse():
    rng = np.random.default_rng(3)
    poses = lie.exp(_random_twists(rng, 200))
    inverses = lie.inverse(poses)
    np.testing.assert_allclose(inverses @ poses, np.broadcast_to(np.eye(4), poses.shape),
                               atol=1e-12)
    np.testing.assert_allclose(inverses, np.linalg.inv(poses), atol=1e-12)
    # A quarter turn about z at (1, 2, 3): the inverse takes the point back to the origin.
    quarter = np.array([[0.0, -1.0, 0.0, 1.0], [1.0, 0.0, 0.0, 2.0], [0.0, 0.0, 1.0, 3.0],
                        [0.0, 0.0, 0.0, 1.0]])
    np.testing.assert_array_equal(lie.inverse(quarter)[:3, 3], [-2.0, 1.0, -3.0])
    assert lie.inverse(poses[:3].reshape(3, 1, 4, 4)).shape == (3, 1, 4, 4)


def test_ros_to_body_takes_a_pose_or_its_rotation():
    rng = np.random.default_rng(4)
    pose = lie.exp(_random_twists(rng, 1))[0]
    a = rng.normal(size=(6, 6))
    cov_ros = a @ a.T
    body = lie.ros_to_body(cov_ros, pose)
    np.testing.assert_array_equal(lie.ros_to_body(cov_ros, pose[:3, :3]), body)
    np.testing.assert_allclose(lie.body_to_ros(body, pose[:3, :3]), cov_ros, atol=1e-12)
    # The rotation blocks are R^T cov R, not a function of the translation.
    moved = pose.copy()
    moved[:3, 3] += 100.0
    np.testing.assert_array_equal(lie.ros_to_body(cov_ros, moved), body)
