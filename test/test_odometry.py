"""
Odometry with covariance: eq. 13 against Monte Carlo, the chain, KISS-ICP, the topic source.

The drift floor is per metre and per radian (standing still does not grow it, dropped scans
do not shrink it); a topic's unusable covariances fall back to it with one warning each.
"""

import logging

import numpy as np
from overlapnet_ros.core.detection.odometry import (get_odometry, NoOdometry, OdometryConfig,
                                                    TopicOdometryConfig)
from overlapnet_ros.core.detection.odometry.kiss import KissOdometry
from overlapnet_ros.core.detection.odometry.topic import FALLBACKS, TopicOdometry
from overlapnet_ros.core.geometry import lie
from overlapnet_ros.core.geometry.covariance import (chain_increment, covariance_ros, mahalanobis,
                                                     relative_covariance)
from overlapnet_ros.core.geometry.drift import DriftRates
from overlapnet_ros.data.kitti import KittiSequence
import pytest
from scipy.spatial.transform import Rotation

NO_DRIFT = DriftRates(translation_m_per_sqrt_m=0.0, rotation_rad_per_sqrt_m=0.0,
                      rotation_rad_per_sqrt_rad=0.0)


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
        # The drift model dominates eq. 13: 0.05 m x sqrt(step length) per axis.
        step = np.linalg.norm(est.increment[:3, 3])
        sigma_t = np.sqrt(np.diag(est.increment_cov)[:3])
        np.testing.assert_allclose(sigma_t, 0.05 * np.sqrt(step), rtol=0.05)
        sigma_r = np.degrees(np.sqrt(np.diag(est.increment_cov)[3:]))
        assert np.all(sigma_r < 0.5), sigma_r
        pose_cov = est.pose_covariance_ros()
        assert np.linalg.eigvalsh(pose_cov).min() > 0
        traces.append(np.trace(pose_cov))
    assert np.all(np.diff(traces) > 0)  # the pose covariance grows along the trajectory
    # Eq. 13 alone is millimetres: far below KISS-ICP's real drift, hence the floor.
    eq13 = KissOdometry(OdometryConfig(drift=NO_DRIFT, min_increment_sigmas=(0.0,) * 6))
    eq13_estimates = [eq13.update(seq[i], seq.timestamps[i]) for i in range(3)]
    sigma_x_mm = 1e3 * np.sqrt(eq13_estimates[-1].increment_cov[0, 0])
    print(f'eq. 13 increment sigma x: {sigma_x_mm:.2f} mm')
    assert 0.01 < sigma_x_mm < 10.0


def _position_sigma_m(estimate):
    """Largest position sigma (m) of a pose's covariance, in its own frame: the gate's size."""
    body = lie.world_to_body(estimate.cumulative_cov, estimate.pose)
    return float(np.sqrt(np.linalg.eigvalsh(body[:3, :3]).max()))


def test_kiss_floor_is_per_metre_standing_still_and_dropped_scans(kitti_dir):
    """
    KITTI 00 scans 0-9 (6.8 m) with KISS-ICP: all, every other one, then standing still.

    The floor grows with the distance travelled, so processing half the scans gives the
    same covariance at scan 9, and ten more scans of a robot standing at scan 9 add next to
    nothing; a per-scan floor (the old ``min_increment_sigmas`` alone) grows by ~40 % there.
    """
    seq = KittiSequence(kitti_dir)
    scans = [seq[i] for i in range(len(seq))]

    def last(order, config=OdometryConfig()):
        odom = KissOdometry(config)
        return [odom.update(scans[i], 0.1 * k) for k, i in enumerate(order)][-1]

    every = _position_sigma_m(last(range(10)))
    dropped = _position_sigma_m(last([0, 2, 4, 6, 8, 9]))
    standing = _position_sigma_m(last(list(range(10)) + [9] * 10))
    per_scan = OdometryConfig(drift=NO_DRIFT, min_increment_sigmas=(0.05,) * 3 + (5e-4,) * 3)
    per_scan_every = _position_sigma_m(last(range(10), per_scan))
    per_scan_standing = _position_sigma_m(last(list(range(10)) + [9] * 10, per_scan))
    print(f'position sigma at scan 9: {every:.4f} m, every other scan {dropped:.4f} m, '
          f'after 10 scans standing {standing:.4f} m; per-scan floor: {per_scan_every:.4f} '
          f'-> {per_scan_standing:.4f} m')
    assert every == pytest.approx(0.05 * np.sqrt(6.8), rel=0.05)
    assert 0.99 * every <= dropped <= 1.05 * every
    assert every <= standing <= 1.01 * every
    assert per_scan_standing > 1.3 * per_scan_every


def test_dropped_scans_are_bridged_by_a_guess_constant_in_time(kitti_dir):
    """
    KITTI 00 scans 0-3, then 7 and 9 (the ones between dropped), stamped as recorded.

    The constant-velocity guess scales with the stamp gap (4 scan periods, then 2), so the
    chain still matches the ground truth within 10 cm; with a per-scan guess the first
    registration after the gap starts 2.1 m short of the answer.
    """
    seq = KittiSequence(kitti_dir)
    odometry = KissOdometry(OdometryConfig())
    order = [0, 1, 2, 3, 7, 9]
    poses = [odometry.update(seq[i], 0.1 * i).pose for i in order]
    guess = odometry._predicted_motion(0.1 * 9 + 0.3)  # 3 periods of the last (2-period) step
    truth = [lie.inverse(seq.poses[0]) @ seq.poses[i] for i in order]
    for pose, true in zip(poses, truth):
        assert np.linalg.norm(pose[:3, 3] - true[:3, 3]) < 0.1
    step = np.linalg.norm((lie.inverse(poses[-2]) @ poses[-1])[:3, 3])
    assert np.linalg.norm(guess[:3, 3]) == pytest.approx(1.5 * step, rel=1e-3)


def _planar_track(n, rate_hz=100.0):
    stamps = np.arange(n) / rate_hz
    xi = np.zeros((n, 6))
    xi[:, 0] = 10.0 * stamps  # 10 m/s forward
    xi[:, 5] = 0.2 * stamps  # turning at 0.2 rad/s
    return stamps, lie.exp(xi)


def test_kiss_icp_in_a_worker_process_gives_the_same_chain(kitti_dir):
    """The node's KISS-ICP child process: the same poses and covariances as in-process."""
    from overlapnet_ros.core.detection.odometry.process import ProcessOdometry
    kitti = KittiSequence(kitti_dir)
    here = get_odometry(OdometryConfig())
    child = get_odometry(OdometryConfig(internal={'worker_process': True}))
    assert isinstance(child, ProcessOdometry)
    try:
        for i in range(len(kitti)):
            a = here.update(kitti[i][:, :3], 0.1 * i)
            b = child.update(kitti[i][:, :3], 0.1 * i)
            np.testing.assert_allclose(b.pose, a.pose, atol=1e-9)
            np.testing.assert_allclose(b.cumulative_cov, a.cumulative_cov, atol=1e-12)
        with pytest.raises(RuntimeError, match='odometry process: '):
            child.update(np.zeros((0, 2)), 1.0)  # a bad scan is the child's error, raised here
        assert child.update(kitti[0][:, :3], 1.1) is not None  # and the child goes on
    finally:
        child.close()
    child.close()  # idempotent


def test_topic_odometry_matches_and_interpolates_stamps():
    stamps, poses = _planar_track(101)
    sigma = np.diag([0.01, 0.01, 0.01, 1e-3, 1e-3, 1e-3]) ** 2
    topic = TopicOdometry(OdometryConfig(source='topic', min_increment_sigmas=(1e-9,) * 6,
                                         drift=NO_DRIFT))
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


def test_topic_increment_mode_equals_the_chain():
    stamps, poses = _planar_track(21, rate_hz=10.0)
    step = np.diag([0.02, 0.01, 0.01, 1e-3, 1e-3, 2e-3]) ** 2
    floor = (1e-4,) * 6
    config = OdometryConfig(source='topic', min_increment_sigmas=floor, drift=NO_DRIFT,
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
    assert not topic.stats.covariance_fallbacks


def _fallback_covariances(kind, n):
    """Return n message covariances of one unusable kind (or None)."""
    sigma = np.diag([0.01, 0.01, 0.01, 1e-3, 1e-3, 1e-3]) ** 2
    if kind == 'missing':
        return [None] * n
    if kind == 'zero':
        return [np.zeros((6, 6))] * n
    if kind == 'non_finite':
        return [np.full((6, 6), np.nan)] * n
    if kind == 'not_psd':
        return [-sigma] * n
    if kind == 'constant':
        return [sigma] * n
    return [sigma * (n + 1 - k) for k in range(n)]  # shrinking


# A constant or shrinking step covariance is valid in increment mode.
@pytest.mark.parametrize('kind, mode', [(kind, mode) for kind in sorted(FALLBACKS)
                                        for mode in ('accumulated', 'increment')
                                        if mode == 'accumulated'
                                        or kind not in ('constant', 'shrinking')])
def test_unusable_topic_covariance_falls_back_to_the_drift_model_with_one_warning(
        kind, mode, caplog):
    stamps, poses = _planar_track(31, rate_hz=10.0)  # 1 m steps, 0.02 rad turns
    topic = TopicOdometry(OdometryConfig(source='topic',
                                         topic=TopicOdometryConfig(covariance=mode)))
    with caplog.at_level(logging.WARNING):
        for s, p, cov in zip(stamps, poses, _fallback_covariances(kind, len(stamps))):
            assert topic.add_message(s, p, cov)
        estimates = [topic.update(None, s) for s in stamps]
    warnings = [r for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warnings) == 1 and FALLBACKS[kind] in warnings[0].getMessage()
    assert 'drift model' in warnings[0].getMessage()
    assert topic.stats.covariance_fallbacks == {kind: len(stamps) - 1}
    for est in estimates[1:]:
        assert np.all(np.isfinite(est.increment_cov)) and np.all(np.isfinite(est.cumulative_cov))
        assert np.linalg.eigvalsh(est.increment_cov).min() > 0
        assert np.linalg.eigvalsh(est.cumulative_cov).min() > 0
        # The drift model: 0.05 m per sqrt(m) of the 1 m step.
        assert np.sqrt(est.increment_cov[0, 0]) == pytest.approx(0.05, rel=0.01)


def test_accumulated_covariance_is_read_as_the_chain_or_as_its_growth():
    """
    Read a chain publisher exactly, and a linearly growing one by its growth.

    A publisher that propagates along the chain as we do is reproduced exactly (from a zero
    covariance at the start); one whose ROS-form variances just grow linearly (a common
    simple model; its world-frame differences are indefinite) is read by that growth: no
    fallback, the rotation variances as published, positive definite throughout.
    """
    poses, increments, covs = _random_chain(np.random.default_rng(5), 40)
    cums = _cumulative(poses, covs)
    quiet = OdometryConfig(source='topic', drift=NO_DRIFT, min_increment_sigmas=(0.0,) * 6)
    chain = TopicOdometry(quiet)
    for k in range(len(poses)):
        chain.add_message(0.1 * k, poses[k], lie.world_to_ros(cums[k], poses[k]))
    np.testing.assert_allclose(chain.update(None, 0.1 * 39).cumulative_cov, cums[39],
                               rtol=1e-9, atol=1e-15)
    assert not chain.stats.covariance_fallbacks
    step = np.diag([0.1, 0.1, 0.1, 0.002, 0.002, 0.002]) ** 2
    linear = TopicOdometry(quiet)
    for k in range(len(poses)):
        linear.add_message(0.1 * k, poses[k], k * step)
    assert not linear.stats.covariance_fallbacks
    last = linear.update(None, 0.1 * 39)
    np.testing.assert_allclose(np.diag(last.pose_covariance_ros())[3:], 39 * step[3, 3],
                               rtol=1e-6)
    assert np.linalg.eigvalsh(last.cumulative_cov).min() > 0


def test_a_growing_covariance_with_a_bad_message_keeps_the_rest():
    stamps, poses = _planar_track(21, rate_hz=10.0)
    sigma = np.diag([0.01, 0.01, 0.01, 1e-3, 1e-3, 1e-3]) ** 2
    topic = TopicOdometry(OdometryConfig(source='topic', drift=NO_DRIFT))
    for k, (s, p) in enumerate(zip(stamps, poses)):
        cov = np.full((6, 6), np.nan) if k == 10 else sigma * (1 + k)
        assert topic.add_message(s, p, cov)
    assert topic.stats.covariance_fallbacks == {'non_finite': 1}
    est = topic.update(None, stamps[5])
    # Before the bad message, P is the message covariance (nav_msgs semantics).
    np.testing.assert_allclose(est.pose_covariance_ros(), sigma * 6, rtol=1e-3, atol=1e-9)
    last = topic.update(None, stamps[-1])
    assert np.linalg.eigvalsh(last.increment_cov).min() > 0


def test_no_odometry_source_gives_nothing():
    source = get_odometry(OdometryConfig(source='none'))
    assert isinstance(source, NoOdometry) and source.update(np.zeros((5, 3)), 0.0) is None
