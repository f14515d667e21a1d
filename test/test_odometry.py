"""Odometry with covariance: eq. 13 against Monte Carlo, the chain, KISS-ICP, the topic source."""

import numpy as np
from overlapnet_ros.core.detection.odometry import (get_odometry, NoOdometry, OdometryConfig,
                                                    TopicOdometryConfig)
from overlapnet_ros.core.detection.odometry.kiss import KissOdometry
from overlapnet_ros.core.detection.odometry.topic import TopicOdometry
from overlapnet_ros.core.geometry import lie
from overlapnet_ros.core.geometry.covariance import (chain_increment, covariance_ros, mahalanobis,
                                                     relative_covariance)
from overlapnet_ros.data.kitti import KittiSequence
import pytest
from scipy.spatial.transform import Rotation


def _random_chain(rng, n):
    """Poses along a wiggly path and one random body covariance per increment."""
    xi = np.zeros((n, 6))
    xi[:, 0] = rng.uniform(0.5, 1.5, n)
    xi[:, 1:3] = rng.normal(scale=0.1, size=(n, 2))
    xi[:, 3:] = rng.normal(scale=[0.02, 0.02, 0.2], size=(n, 3))
    increments = lie.exp(xi)
    increments[0] = np.eye(4)
    poses = np.tile(np.eye(4), (n, 1, 1))
    for k in range(1, n):
        poses[k] = poses[k - 1] @ increments[k]
    a = rng.normal(size=(n, 6, 6)) * np.array([1e-2] * 3 + [1e-3] * 3)
    covs = a @ np.swapaxes(a, 1, 2) + np.diag([1e-6] * 3 + [1e-8] * 3)
    covs[0] = 0.0
    return poses, increments, covs


def _cumulative(poses, covs):
    cums = np.zeros((len(poses), 6, 6))
    for k in range(1, len(poses)):
        cums[k] = chain_increment(cums[k - 1], poses[k], covs[k])
    return cums


def test_chain_covariance_equals_brute_force_composition():
    """Prefix sums in the world frame give eq. 15 composed step by step, for every j."""
    poses, increments, covs = _random_chain(np.random.default_rng(0), 30)
    cums = _cumulative(poses, covs)
    i = len(poses) - 1
    fast = relative_covariance(poses[i], cums[i], cums[:i])
    for j in range(i):
        brute = np.zeros((6, 6))
        for k in range(j + 1, i + 1):
            # eq. 15: Sigma_(j,k) = J Sigma_(j,k-1) J^T + Sigma_(k-1,k), J = Ad(U_k^-1)
            brute = lie.transport(brute, lie.adjoint(lie.inverse(increments[k]))) + covs[k]
        np.testing.assert_allclose(fast[j], brute, rtol=1e-9, atol=1e-14)
        assert np.linalg.eigvalsh(fast[j]).min() > 0


def test_chain_covariance_matches_sampled_noisy_chains():
    rng = np.random.default_rng(1)
    poses, increments, covs = _random_chain(rng, 12)
    cums = _cumulative(poses, covs)
    j, i = 2, 11
    predicted = relative_covariance(poses[i], cums[i], cums[j:j + 1])[0]
    n = 20000
    sample = np.broadcast_to(np.eye(4), (n, 4, 4)).copy()
    for k in range(j + 1, i + 1):
        eps = rng.multivariate_normal(np.zeros(6), covs[k], size=n)
        sample = sample @ increments[k] @ lie.exp(eps)
    err = lie.log(lie.inverse(lie.inverse(poses[j]) @ poses[i])[None] @ sample)
    empirical = np.cov(err.T)
    ratio = np.linalg.eigvals(np.linalg.solve(predicted, empirical)).real
    assert ratio.min() > 0.9 and ratio.max() < 1.1, ratio
    # Mahalanobis distances of the samples: chi with 6 dof, mean square 6.
    d2 = mahalanobis(err, np.broadcast_to(predicted, (n, 6, 6))) ** 2
    assert d2.mean() == pytest.approx(6.0, rel=0.05)


def test_eq13_covariance_matches_monte_carlo_registration():
    """Register noisy copies of a box scene; eq. 13 predicts the spread of the estimates."""
    from kiss_icp.mapping import VoxelHashMap
    from kiss_icp.registration import Registration
    from scipy.spatial import cKDTree
    rng = np.random.default_rng(2)
    # Points on a ground plane and the faces of a few boxes: well conditioned in 6 dof.
    ground = np.c_[rng.uniform(-20, 20, (1500, 2)), np.zeros(1500)]
    faces = []
    for cx, cy, sx, sy, h in [(8, 3, 4, 2, 3), (-6, 7, 3, 5, 6), (2, -9, 6, 3, 2),
                              (-10, -6, 2, 2, 8)]:
        u = rng.uniform(-1, 1, (400, 2))
        z = h * (u[:, 1] + 1) / 2
        faces += [np.c_[cx + sx * u[:100, 0], np.full(100, cy - sy), z[:100]],
                  np.c_[cx + sx * u[100:200, 0], np.full(100, cy + sy), z[100:200]],
                  np.c_[np.full(100, cx - sx), cy + sy * u[200:300, 0], z[200:300]],
                  np.c_[np.full(100, cx + sx), cy + sy * u[300:, 0], z[300:]]]
    target = np.concatenate([ground] + faces)
    truth = lie.exp(np.array([0.3, -0.2, 0.05, 0.01, -0.01, 0.05]))
    clean_source = (target - truth[:3, 3]) @ truth[:3, :3]  # target = truth * source
    voxel_map = VoxelHashMap(0.5, 100.0, 1000)
    voxel_map.add_points(target)
    registration = Registration(100, 1e-6, 1)
    tree = cKDTree(target)
    noise, kernel = 0.02, 0.1
    errors, predicted = [], []
    for _ in range(150):
        source = clean_source + rng.normal(scale=noise, size=clean_source.shape)
        pose = registration.align_points_to_map(source, voxel_map, np.eye(4), 0.5, kernel)
        moved = source @ pose[:3, :3].T + pose[:3, 3]
        dist, index = tree.query(moved, distance_upper_bound=0.5)
        ok = np.isfinite(dist)
        predicted.append(covariance_ros(moved[ok], target[index[ok]], pose, kernel=kernel))
        # ROS-frame error: position difference, rotation about the parent axes.
        d_phi = Rotation.from_matrix(pose[:3, :3] @ truth[:3, :3].T).as_rotvec()
        errors.append(np.r_[pose[:3, 3] - truth[:3, 3], d_phi])
    empirical = np.cov(np.array(errors).T)
    mean_predicted = np.mean(predicted, axis=0)
    ratio = np.linalg.eigvals(np.linalg.solve(mean_predicted, empirical)).real
    print('eq. 13 Monte Carlo: eigenvalues of predicted^-1 empirical', np.round(ratio, 2))
    assert ratio.min() > 0.5 and ratio.max() < 2.0, ratio
    # Translation sigma is about noise / sqrt(points): sub-millimetre here.
    assert np.sqrt(mean_predicted[0, 0]) == pytest.approx(noise / np.sqrt(len(target)), rel=0.3)


def test_kiss_odometry_on_kitti_has_plausible_covariances(kitti_dir):
    seq = KittiSequence(kitti_dir)
    odom = KissOdometry(OdometryConfig())
    estimates = [odom.update(seq[i], seq.timestamps[i]) for i in range(len(seq))]
    truth = np.linalg.inv(seq.poses[0]) @ seq.poses
    drift = np.linalg.norm(estimates[-1].pose[:3, 3] - truth[-1][:3, 3])
    print(f'KISS-ICP over {len(seq)} scans: end drift {drift:.3f} m')
    assert drift < 0.3
    assert np.all(estimates[0].cumulative_cov == 0)
    traces = []
    for est in estimates[1:]:
        assert np.linalg.eigvalsh(est.increment_cov).min() > 0
        sigma_t = np.sqrt(np.diag(est.increment_cov)[:3])
        sigma_r = np.degrees(np.sqrt(np.diag(est.increment_cov)[3:]))
        assert np.all((sigma_t > 5e-4) & (sigma_t < 0.05)), sigma_t
        assert np.all(sigma_r < 0.5), sigma_r
        pose_cov = est.pose_covariance_ros()
        assert np.linalg.eigvalsh(pose_cov).min() > 0
        traces.append(np.trace(pose_cov))
    assert np.all(np.diff(traces) > 0)  # the pose covariance grows along the trajectory
    sigma_x_mm = [round(1e3 * float(np.sqrt(e.increment_cov[0, 0])), 2) for e in estimates[1:]]
    print('increment sigma x (mm):', sigma_x_mm)


def _planar_track(n, rate_hz=100.0):
    stamps = np.arange(n) / rate_hz
    xi = np.zeros((n, 6))
    xi[:, 0] = 10.0 * stamps  # 10 m/s forward
    xi[:, 5] = 0.2 * stamps  # turning at 0.2 rad/s
    return stamps, lie.exp(xi)


def test_topic_odometry_matches_and_interpolates_stamps():
    stamps, poses = _planar_track(101)
    sigma = np.diag([0.01, 0.01, 0.01, 1e-3, 1e-3, 1e-3]) ** 2
    topic = TopicOdometry(OdometryConfig(source='topic', min_increment_sigmas=(1e-9,) * 6))
    for s, p in zip(stamps, poses):
        assert topic.add_message(s, p, sigma * (1 + 10 * s))
    assert not topic.add_message(stamps[50], poses[50], sigma)  # out of order: refused
    assert topic.stats.messages_refused == 1
    # A scan between two messages: interpolated on SE(3), exact for this constant twist.
    est = topic.update(None, 0.4153)
    expected = lie.exp(np.array([10 * 0.4153, 0, 0, 0, 0, 0.2 * 0.4153]))
    np.testing.assert_allclose(est.pose, expected, atol=1e-9)
    assert topic.stats.scans_interpolated == 1
    # The world-frame P is interpolated linearly: equal to the ROS form to ~1e-4 relative.
    np.testing.assert_allclose(est.pose_covariance_ros(), sigma * (1 + 10 * 0.4153),
                               rtol=1e-4, atol=5e-8)
    # Beyond the newest message by more than the tolerance: no match.
    assert topic.update(None, 1.0 + 0.06) is None and topic.stats.scans_unmatched == 1
    near = topic.update(None, 1.0 + 0.04)
    np.testing.assert_allclose(near.pose, poses[-1])
    # The increment's covariance is the chain between the two scans (both matched).
    step_cov = near.increment_cov
    assert np.linalg.eigvalsh(step_cov).min() > 0
    np.testing.assert_allclose(near.increment, lie.inverse(est.pose) @ near.pose, atol=1e-12)


def test_topic_increment_mode_equals_the_chain_and_zero_covariance_uses_drift():
    stamps, poses = _planar_track(21, rate_hz=10.0)
    step = np.diag([0.02, 0.01, 0.01, 1e-3, 1e-3, 2e-3]) ** 2
    floor = (1e-4,) * 6
    config = OdometryConfig(source='topic', min_increment_sigmas=floor,
                            topic=TopicOdometryConfig(covariance='increment'))
    topic = get_odometry(config)
    assert isinstance(topic, TopicOdometry)
    for s, p in zip(stamps, poses):
        topic.add_message(s, p, step)
    first, last = topic.update(None, stamps[0]), topic.update(None, stamps[-1])
    expected = np.zeros((6, 6))
    for k in range(1, len(poses)):
        expected = chain_increment(expected, poses[k], step + np.diag(np.square(floor)))
    np.testing.assert_allclose(last.cumulative_cov, expected, rtol=1e-12)
    assert np.all(first.cumulative_cov == 0)
    # All-zero covariance: the drift model, 2 % of the 1 m steps.
    drift = TopicOdometry(OdometryConfig(source='topic', min_increment_sigmas=(1e-9,) * 6))
    for s, p in zip(stamps[:2], poses[:2]):
        drift.add_message(s, p, np.zeros((6, 6)))
    drift.update(None, stamps[0])
    est = drift.update(None, stamps[1])
    assert np.sqrt(est.increment_cov[0, 0]) == pytest.approx(0.02 * 1.0, rel=1e-3)


def test_no_odometry_source_gives_nothing():
    source = get_odometry(OdometryConfig(source='none'))
    assert isinstance(source, NoOdometry) and source.update(np.zeros((5, 3)), 0.0) is None
