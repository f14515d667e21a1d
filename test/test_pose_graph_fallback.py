"""
The pose graph on odometry covariances that mean nothing, and on updates iSAM2 cannot solve.

Odometry along a curve with a known step covariance per message; a message covariance made
constant, zero, missing, NaN, negative or shrinking must cost no pose: such steps take the
drift model, told once, and the marginal of the newest node is then exactly the propagation
of the step covariances the graph was meant to use. A real GTSAM "indeterminate system"
leaves the graph at its last good state, and the trajectory always saves.
"""

import gtsam
import numpy as np
from overlapnet_ros.core.detection.loop_record import LoopClosure
from overlapnet_ros.core.geometry import lie
from overlapnet_ros.core.mapping.gtsam_tangent import (adjoint, ros_to_tangent_covariance,
                                                       tangent_to_ros_covariance)
from overlapnet_ros.core.mapping.guarded_isam import GuardedISAM2, isam2_params, SolverError
from overlapnet_ros.core.mapping.loop_factors import LoopFactor
from overlapnet_ros.core.mapping.odometry_noise import drift_covariance
from overlapnet_ros.core.mapping.pose_graph import PoseGraph, PoseGraphConfig
from overlapnet_ros.core.mapping.trajectory import read_kitti, read_tum, write_trajectory
import pytest
from scipy.spatial.transform import Rotation

N = 30
DT = 0.1
PRIOR = (1e-3,) * 6
STEP = np.eye(4)
STEP[:3, :3] = Rotation.from_euler('xyz', [0.0, 0.02, 0.1]).as_matrix()
STEP[:3, 3] = (1.0, 0.1, 0.05)
# A pathological factor: two sigmas of 1e-6 beside ones of 1 (GTSAM order, rotation first).
INDETERMINATE = np.diag([1e-12, 1e-12, 1.0, 1.0, 1.0, 1.0])


def drive(seed=5):
    """Poses (N, 4, 4), step covariances (N, 6, 6) tangent, accumulated covariances (tangent)."""
    rng = np.random.default_rng(seed)
    poses, steps, accumulated = [np.eye(4)], [None], [np.diag(np.square(PRIOR))]
    for _ in range(1, N):
        mix = rng.normal(0, 1, (6, 6))
        scale = np.diag([0.01, 0.01, 0.01, 0.05, 0.05, 0.05])
        steps.append(scale @ (np.eye(6) + 0.1 * mix @ mix.T / 6) @ scale)
        adj = adjoint(lie.inverse(STEP))
        accumulated.append(adj @ accumulated[-1] @ adj.T + steps[-1])
        poses.append(poses[-1] @ STEP)
    return np.array(poses), steps, accumulated


def messages(mode, kind):
    """Poses, step covariances, each message's covariance (ROS order), the drift steps."""
    poses, steps, accumulated = drive()
    if mode == 'accumulated':
        covs = [tangent_to_ros_covariance(a, p) for a, p in zip(accumulated, poses)]
    else:
        covs = [np.zeros((6, 6))] + [tangent_to_ros_covariance(s, STEP) for s in steps[1:]]
    drift = {'constant': set(range(1, N)) if mode == 'accumulated' else set(),
             'zero': set(range(1, N)), 'none': set(range(1, N)),
             'nan': {10, 11} if mode == 'accumulated' else {10},
             'shrinking': {15}}[kind]
    if kind == 'constant':  # an increment covariance may well be constant
        covs = [np.diag([0.01] * 3 + [1e-4] * 3)] * N
        steps = [None] + [ros_to_tangent_covariance(covs[0], STEP)] * (N - 1)
    elif kind in ('zero', 'none'):
        covs = [np.zeros((6, 6)) if kind == 'zero' else None] * N
    elif kind == 'nan':
        covs[10] = np.full((6, 6), np.nan)
    elif kind == 'shrinking':  # the stack reset its covariance at message 15, then grew it
        restart = np.diag(np.square(PRIOR))
        covs[15] = tangent_to_ros_covariance(restart, poses[15])
        for k in range(16, N):
            adj = adjoint(lie.inverse(STEP))
            restart = adj @ restart @ adj.T + steps[k]
            covs[k] = tangent_to_ros_covariance(restart, poses[k])
    return poses, steps, covs, drift


WARNINGS = {'constant': 'does not grow', 'shrinking': 'does not grow', 'zero': 'all zeros',
            'none': 'all zeros', 'nan': 'unusable'}


@pytest.mark.parametrize('mode, kind', [
    ('accumulated', 'constant'), ('accumulated', 'zero'), ('accumulated', 'none'),
    ('accumulated', 'nan'), ('accumulated', 'shrinking'), ('increment', 'constant'),
    ('increment', 'zero'), ('increment', 'nan')])
def test_unusable_covariance_falls_back_to_the_drift_model_once(mode, kind):
    poses, steps, covs, drift = messages(mode, kind)
    config = PoseGraphConfig(odometry_covariance=mode, prior_sigmas=PRIOR, min_sigma=1e-6)
    graph = PoseGraph(config)
    for k, (pose, cov) in enumerate(zip(poses, covs)):
        assert graph.add_odometry(k * DT, pose, cov) == k
    assert graph.stats.odometry_nodes == N and len(graph.poses()) == N
    assert graph.stats.odometry_drift_steps == len(drift)
    np.testing.assert_allclose(graph.poses(), poses, atol=1e-9)
    if drift:
        assert len(graph.notices) == 1 and WARNINGS[kind] in graph.notices[0]
        assert 'drift model' in graph.notices[0]
    else:
        assert graph.notices == []
    # The newest node's marginal is the propagation of exactly the steps meant: drift model
    # where the message covariance was unusable, the message's step covariance elsewhere.
    expected = ros_to_tangent_covariance(np.diag(np.square(PRIOR)), poses[0])
    for k in range(1, N):
        adj = adjoint(lie.inverse(STEP))
        step = drift_covariance(STEP, config) if k in drift else steps[k]
        expected = adj @ expected @ adj.T + step
    np.testing.assert_allclose(graph.latest_covariance(),
                               tangent_to_ros_covariance(expected, poses[-1]), rtol=1e-6,
                               atol=1e-12)


def test_negative_covariance_is_unusable_but_the_pose_is_kept():
    poses, _, covs, _ = messages('accumulated', 'nan')
    covs[10] = -np.eye(6)
    graph = PoseGraph(PoseGraphConfig(prior_sigmas=PRIOR))
    for k, (pose, cov) in enumerate(zip(poses, covs)):
        graph.add_odometry(k * DT, pose, cov)
    assert graph.stats.odometry_nodes == N and graph.stats.odometry_drift_steps == 2
    assert len(graph.notices) == 1 and 'unusable' in graph.notices[0]


def test_drift_model_sigmas_and_their_size_on_straight_drives():
    config = PoseGraphConfig()
    cov = drift_covariance(STEP, config)
    distance, angle = np.linalg.norm(STEP[:3, 3]), Rotation.from_matrix(STEP[:3, :3]).magnitude()
    var_t = 0.05 ** 2 * distance + 1e-8
    var_r = 5e-4 ** 2 * distance + 0.01 ** 2 * angle + 1e-8
    np.testing.assert_allclose(cov, np.diag([var_r] * 3 + [var_t] * 3))
    # Defaults, straight drives: 0.5-1 % of the distance across the track (the heading's
    # random walk adds there), sqrt-growth along it; at 1 m or 0.25 m between scans alike.
    for length, step, across in ((100, 0.25, 0.58), (1000, 1.0, 9.44), (100, 1.0, 0.58)):
        graph = PoseGraph(PoseGraphConfig(odometry_covariance='drift'))
        for k in range(int(length / step) + 1):
            graph.add_odometry(k * DT, lie.exp(np.array([[k * step, 0, 0, 0, 0, 0.0]]))[0])
        sigmas = np.sqrt(np.diag(graph.latest_covariance()))
        # (min_sigma per step adds ~1.5 % across at 4 scans per metre)
        np.testing.assert_allclose(sigmas[:3], [0.05 * np.sqrt(length), across, across],
                                   rtol=0.02)
        assert 0.005 < sigmas[1] / length < 0.01
        assert graph.notices == [] and graph.stats.odometry_drift_steps == length / step
    assert np.degrees(sigmas[5]) == pytest.approx(0.29, abs=0.01)  # heading after 100 m


def test_guarded_isam2_recovers_from_an_indeterminate_system():
    noise = gtsam.noiseModel.Isotropic.Sigma(6, 0.1)
    isam = GuardedISAM2(gtsam.ISAM2Params())
    graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
    graph.add(gtsam.PriorFactorPose3(0, gtsam.Pose3(), noise))
    values.insert(0, gtsam.Pose3())
    assert isam.update(graph, values) == [0]
    step = gtsam.Pose3(gtsam.Rot3(), np.array([1.0, 0.0, 0.0]))
    bad, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
    bad.add(gtsam.BetweenFactorPose3(0, 1, step, gtsam.noiseModel.Gaussian.Covariance(
        INDETERMINATE)))
    values.insert(1, step)
    with pytest.raises(SolverError, match='Indeterminate linear system'):
        isam.update(bad, values)
    assert len(isam.factors()) == 1 and isam.estimate().size() == 1 and isam.rebuilds == 1
    # Plain iSAM2 keeps the bad factor and fails the next update too; the guarded one goes on.
    good = gtsam.NonlinearFactorGraph()
    good.add(gtsam.BetweenFactorPose3(0, 1, step, noise))
    assert isam.update(good, values) == [1]  # indices only for factors that went in
    np.testing.assert_allclose(isam.estimate_pose3(1).translation(), [1.0, 0.0, 0.0], atol=1e-9)
    assert isam.update(gtsam.NonlinearFactorGraph(), gtsam.Values(), remove=[1]) == []
    assert len(isam.factors()) == 1


def test_a_failed_update_keeps_the_last_estimate_and_the_trajectory_saves(tmp_path,
                                                                          monkeypatch):
    poses, _, covs, _ = messages('increment', 'nan')
    covs[10] = covs[9]
    graph = PoseGraph(PoseGraphConfig(odometry_covariance='increment', prior_sigmas=(0.1,) * 6))
    write_trajectory(tmp_path / 'empty', graph.stamps, graph.poses())
    assert read_kitti(tmp_path / 'empty' / 'trajectory_kitti.txt').shape == (0, 4, 4)
    noise_step = graph._noise.step

    def indeterminate_at_5(delta, *args):  # the factor a bad message used to make
        k = graph.stats.odometry_nodes
        return (INDETERMINATE, False) if k == 5 else noise_step(delta, *args)

    monkeypatch.setattr(graph._noise, 'step', indeterminate_at_5)
    for k, (pose, cov) in enumerate(zip(poses, covs)):
        graph.add_odometry(k * DT, pose, cov)
        if k == 0:
            write_trajectory(tmp_path / 'one', graph.stamps, graph.poses())
            assert len(read_tum(tmp_path / 'one' / 'trajectory_tum.txt')[0]) == 1
    # The step to node 5 failed in iSAM2, was retried with the drift model, and went in.
    assert graph.stats.solver_failures == 1 and graph.stats.odometry_drift_steps == 1
    assert len(graph.notices) == 1 and 'Indeterminate linear system' in graph.notices[0]
    assert 'trying again with the drift model' in graph.notices[0]
    assert graph.stats.odometry_nodes == N and len(graph.stamps) == len(graph.poses()) == N
    np.testing.assert_allclose(graph.poses(), poses, atol=1e-6)
    np.testing.assert_allclose(graph.map_to_odom(), np.eye(4), atol=1e-6)

    # A loop iSAM2 cannot take is left out; odometry goes on.
    def bad_loop(self):
        return gtsam.BetweenFactorPose3(self.match, self.query, self.measured,
                                        gtsam.noiseModel.Gaussian.Covariance(INDETERMINATE))

    monkeypatch.setattr(LoopFactor, 'gaussian', bad_loop)
    loop = LoopClosure((N - 1) * DT, 0.0, 0.8, 0.0, 0.9, lie.inverse(poses[0]) @ poses[-1],
                       np.diag([1e-4] * 3 + [1e-6] * 3))
    assert graph.add_loop(loop) == 'rejected'
    assert graph.rejected[-1].reason == 'solver' and graph.stats.solver_failures == 2
    assert graph.stats.loops_rejected == 1 and graph.active_loops() == []
    write_trajectory(tmp_path / 'all', graph.stamps, graph.poses())
    np.testing.assert_allclose(read_kitti(tmp_path / 'all' / 'trajectory_kitti.txt'), poses,
                               atol=1e-6)


@pytest.mark.parametrize('offset, relinearised', [
    ((0.0, 0.0, 0.0, 1.5, -1.0, 0.5), False),  # a stretch moved as a whole: under 2 m
    ((0.0, 0.0, 0.05, 0.0, 0.0, 0.0), True),  # turned 0.05 rad: over 0.02
    ((0.0, 0.0, 0.0, 3.0, 0.0, 0.0), True)])  # moved 3 m: over 2 m
def test_relinearisation_thresholds_apply_to_rotation_and_translation(offset, relinearised):
    # The thresholds are keyed by the symbol character: plain integer keys have none ('\0').
    isam = gtsam.ISAM2(isam2_params(0.02, 2.0))
    noise = gtsam.noiseModel.Isotropic.Sigma(6, 0.01)
    step = gtsam.Pose3(gtsam.Rot3.Yaw(0.1), np.array([1.0, 0.0, 0.0]))
    graph, values, pose = gtsam.NonlinearFactorGraph(), gtsam.Values(), gtsam.Pose3()
    graph.add(gtsam.PriorFactorPose3(0, pose, noise))
    values.insert(0, pose)
    for k in (1, 2):
        graph.add(gtsam.BetweenFactorPose3(k - 1, k, step, noise))
        pose = pose.compose(step)
        values.insert(k, pose.retract(np.array(offset)))  # off the solution by `offset`
    isam.update(graph, values)  # linearised where inserted; the solve moves them back
    result = isam.update()
    assert (result.getVariablesRelinearized() > 0) == relinearised
    assert isam.calculateEstimatePose3(2).equals(pose, 1e-3)
