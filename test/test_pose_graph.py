"""
The iSAM2 pose graph on simulated drift: loops correct it, wrong loops are rejected.

The route drives four laps of a 40 m square (640 nodes, 1 m apart); odometry drifts with a
yaw bias, a 0.2 % scale error and random noise; loops join each node of laps 2-4 to the
same place on lap 1, every 5 m, with 5 cm / 0.3 deg noise.
"""

import gtsam
import numpy as np
from overlapnet_ros.core.detection.loop_record import LoopClosure
from overlapnet_ros.core.geometry import lie
from overlapnet_ros.core.mapping.gtsam_tangent import adjoint
from overlapnet_ros.core.mapping.pose_graph import (PoseGraph, PoseGraphConfig,
                                                    ros_to_tangent_covariance,
                                                    tangent_to_ros_covariance)
from overlapnet_ros.core.mapping.trajectory import ate_rmse
from pydantic import ValidationError
import pytest
from scipy.spatial.transform import Rotation

DT = 0.1  # s between odometry nodes
ODOMETRY_COV = np.diag([0.02 ** 2] * 3 + [0.004 ** 2] * 3)  # ROS order
LOOP_COV = np.diag([0.05 ** 2] * 3 + [0.005 ** 2] * 3)


def se3(yaw=0.0, xyz=(0.0, 0.0, 0.0), roll=0.0, pitch=0.0):
    out = np.eye(4)
    out[:3, :3] = Rotation.from_euler('xyz', [roll, pitch, yaw]).as_matrix()
    out[:3, 3] = xyz
    return out


def square_route(side=40, laps=4):
    """(N, 4, 4) ground-truth poses with a little weave, roll and height change."""
    per_lap = 4 * side
    i = np.arange(laps * per_lap)
    edge, along = np.divmod(i % per_lap, side)
    heading = edge * np.pi / 2
    corner = np.array([(0, 0), (side, 0), (side, side), (0, side)], dtype=float)[edge]
    lateral = 0.5 * np.sin(2 * np.pi * i / 37)
    x = corner[:, 0] + along * np.cos(heading) - lateral * np.sin(heading)
    y = corner[:, 1] + along * np.sin(heading) + lateral * np.cos(heading)
    poses = [se3(h + 0.05 * np.sin(k / 7), (px, py, 0.2 * np.sin(k / 11)), roll=0.01 * np.sin(k))
             for k, h, px, py in zip(i, heading, x, y)]
    return np.array(poses), per_lap


def drifted(gt, rng, yaw_bias=2e-4, scale=0.002, sigma_t=0.01, sigma_r=0.003):
    """Odometry poses: the true steps with a yaw bias, scale error and noise."""
    out = [gt[0]]
    for k in range(1, len(gt)):
        step = lie.inverse(gt[k - 1]) @ gt[k]
        step[:3, 3] *= 1.0 + scale
        noise = se3(yaw_bias + rng.normal(0, sigma_r), rng.normal(0, sigma_t, 3),
                    rng.normal(0, sigma_r), rng.normal(0, sigma_r))
        out.append(out[-1] @ step @ noise)
    return np.array(out)


def true_loops(gt, per_lap, rng, every=5):
    """(query, match, measured relative pose) for laps 2 and later against lap 1."""
    loops = []
    for query in range(per_lap, len(gt), every):
        match = query % per_lap
        noise = se3(rng.normal(0, 0.005), rng.normal(0, 0.05, 3))
        loops.append((query, match, lie.inverse(gt[match]) @ gt[query] @ noise))
    return loops


def record(query, match, rel, cov=LOOP_COV):
    return LoopClosure(query * DT, match * DT, 0.8, 0.0, 0.9, rel, cov)


def run(odometry, loops, **config):
    """Feed odometry and each loop right after its query node; returns the graph."""
    graph = PoseGraph(PoseGraphConfig(odometry_covariance='increment', **config))
    by_query = {}
    for loop in loops:
        by_query.setdefault(loop[0], []).append(loop)
    for k, pose in enumerate(odometry):
        graph.add_odometry(k * DT, pose, ODOMETRY_COV)
        for loop in by_query.get(k, []):
            graph.add_loop(record(*loop))
    return graph


def check_counters(graph):
    s = graph.stats
    assert s.loops_received == (s.loops_added + s.loops_rejected + s.loops_invalid
                                + s.loops_dropped_unknown_stamp + s.loops_pending)
    assert s.loops_added == len(graph.active_loops())
    assert s.loops_rejected == len(graph.rejected)


@pytest.fixture(scope='module')
def scenario():
    rng = np.random.default_rng(0)
    gt, per_lap = square_route()
    odometry = drifted(gt, rng)
    loops = true_loops(gt, per_lap, rng)
    wrong_at = rng.choice(len(loops), len(loops) // 10, replace=False)
    mixed = list(loops)
    for w in wrong_at:  # the detector matched a place 3-40 m away along the route
        query, match, rel = loops[w]
        shift = int(rng.integers(3, 40)) * int(rng.choice([-1, 1]))
        mixed[w] = (query, (match + shift) % per_lap, rel)
    correct = run(odometry, loops)
    return gt, odometry, loops, mixed, [mixed[w] for w in wrong_at], correct


def test_true_loops_remove_most_of_the_drift(scenario):
    gt, odometry, loops, _, _, graph = scenario
    ate_odometry, ate_loops = ate_rmse(odometry, gt), ate_rmse(graph.poses(), gt)
    print(f'\nATE odometry {ate_odometry:.3f} m, with {len(loops)} true loops '
          f'{ate_loops:.3f} m: {ate_odometry / ate_loops:.1f}x lower')
    assert ate_odometry > 1.5
    assert ate_odometry / ate_loops > 10.0
    assert graph.stats.loops_added == len(loops) and graph.stats.loops_rejected == 0
    assert graph.stats.odometry_nodes == len(gt)
    check_counters(graph)


@pytest.mark.parametrize('kernel, width', [('huber', 1.345), ('cauchy', 3.0)])
def test_wrong_loops_are_rejected_and_do_not_wreck_the_map(scenario, kernel, width):
    gt, _, loops, mixed, wrong, correct = scenario
    graph = run(scenario[1], mixed, robust_kernel=kernel, robust_kernel_width=width)
    ate_correct, ate_mixed = ate_rmse(correct.poses(), gt), ate_rmse(graph.poses(), gt)
    rejected = {(round(r.record.t_query / DT), round(r.record.t_match / DT))
                for r in graph.rejected}
    wrong_pairs = {(query, match) for query, match, _ in wrong}
    print(f'\n{kernel}: ATE all-correct {ate_correct:.3f} m, with {len(wrong)} of {len(loops)} '
          f'loops wrong {ate_mixed:.3f} m ({ate_mixed / ate_correct:.2f}x); rejected '
          f'{len(rejected & wrong_pairs)}/{len(wrong)} wrong, {len(rejected - wrong_pairs)} true')
    assert ate_mixed < 1.5 * ate_correct
    assert wrong_pairs <= rejected
    assert len(rejected - wrong_pairs) <= 2
    check_counters(graph)


def test_pcm_window_bounds_its_graph_and_keeps_the_loops_that_leave_it(scenario):
    # 96 loops, 9 of them wrong, through a PCM graph of at most 20: a loop that leaves it
    # in use stays in the pose graph, a wrong one stays rejected; the map as with all loops.
    gt, odometry, loops, mixed, wrong, correct = scenario
    graph = run(odometry, mixed, pcm_window=20)
    unbounded = run(odometry, mixed, pcm_window=0)
    assert len(graph._pcm) == 20 and len(graph._vertices) == 20
    assert len(unbounded._pcm) > 80  # every loop past the chi-square gate
    rejected = {(round(r.record.t_query / DT), round(r.record.t_match / DT))
                for r in graph.rejected}
    assert {(query, match) for query, match, _ in wrong} <= rejected
    assert graph.stats.loops_added >= len(loops) - len(wrong) - 2
    ate, ate_unbounded = ate_rmse(graph.poses(), gt), ate_rmse(unbounded.poses(), gt)
    print(f'\nPCM window 20: ATE {ate:.3f} m, unbounded {ate_unbounded:.3f} m, all-correct '
          f'{ate_rmse(correct.poses(), gt):.3f} m; {graph.stats.loops_added} loops in use')
    assert ate < 1.05 * ate_unbounded
    check_counters(graph)


@pytest.mark.parametrize('consistency', ['none', 'pcm'])
def test_a_wrong_loop_that_passed_the_gate_is_taken_out_again(consistency):
    # A loose odometry covariance lets a 1.5 m-wrong first loop through the gate; the
    # true loops after it make it stand out: by its residual (chi-square tests alone), or as
    # the odd one out of the largest consistent set (PCM; the first true loop, rejected
    # while the two were tied one to one, comes back).
    rng = np.random.default_rng(4)
    gt, per_lap = square_route(side=10, laps=2)
    odometry = drifted(gt, rng, yaw_bias=0.0, sigma_r=0.002)
    graph = PoseGraph(PoseGraphConfig(odometry_covariance='fixed', loop_consistency=consistency,
                                      odometry_sigmas=(0.1, 0.1, 0.1, 0.02, 0.02, 0.02)))
    for k, pose in enumerate(odometry):
        graph.add_odometry(k * DT, pose, None)
    wrong = lie.inverse(gt[0]) @ gt[per_lap] @ se3(xyz=(1.5, 0.0, 0.0))
    assert graph.add_loop(record(per_lap, 0, wrong)) == 'added'
    statuses = [graph.add_loop(record(per_lap + j, j, lie.inverse(gt[j]) @ gt[per_lap + j]))
                for j in range(1, 10)]
    assert [r.reason for r in graph.rejected] == [
        'residual' if consistency == 'none' else 'consistency']
    assert graph.rejected[0].record.t_match == 0.0
    assert graph.stats.loops_added == 9
    assert sorted(r.t_match for r in graph.active_loops()) == [j * DT for j in range(1, 10)]
    if consistency == 'none':
        assert graph.rejected[0].chi2 > graph.chi2_threshold
        assert statuses.count('added') == 9
    else:
        assert statuses.count('added') == 8 and graph.stats.loops_readmitted == 1
    check_counters(graph)


def test_loops_wait_for_their_odometry_and_unknown_stamps_are_dropped():
    graph = PoseGraph(PoseGraphConfig(stamp_tolerance_s=0.02))
    assert graph.add_loop(record(3, 0, np.eye(4))) == 'pending'  # before any odometry
    for k in range(3):
        graph.add_odometry(k * DT, se3(xyz=(k, 0, 0)), ODOMETRY_COV * (k + 1))
    assert graph.stats.loops_pending == 1
    graph.add_odometry(3 * DT, se3(xyz=(0.02, 0, 0)), ODOMETRY_COV * 4)
    assert graph.stats.loops_pending == 0 and graph.stats.loops_added == 1
    rel = se3(xyz=(0.02, 0.0, 0.0))
    assert graph.add_loop(LoopClosure(0.29, 0.01, 0.8, 0, 0.9, rel, LOOP_COV)) == 'added'
    # Newer than the newest node: it waits, as a closer node may still come.
    assert graph.add_loop(LoopClosure(0.31, 0.0, 0.8, 0, 0.9, rel, LOOP_COV)) == 'pending'
    assert graph.add_loop(LoopClosure(0.25, 0.0, 0.8, 0, 0.9, rel, LOOP_COV)) == \
        'dropped_unknown_stamp'  # between nodes, 50 ms from both
    assert graph.add_loop(LoopClosure(0.3, -1.0, 0.8, 0, 0.9, rel, LOOP_COV)) == \
        'dropped_unknown_stamp'  # before the first node
    assert graph.add_loop(LoopClosure(0.3, 0.3, 0.8, 0, 0.9, rel, LOOP_COV)) == 'invalid'
    graph.add_odometry(0.4, se3(xyz=(1.0, 0, 0)), ODOMETRY_COV * 5)  # 0.31 goes to node 3
    assert graph.stats.as_dict() == {
        'odometry_nodes': 5, 'sessions': 1, 'loops_between_sessions': 0,
        'loops_received': 6, 'loops_added': 3, 'loops_rejected': 0,
        'loops_dropped_unknown_stamp': 2, 'loops_invalid': 1, 'loops_pending': 0,
        'odometry_drift_steps': 1,  # the jump back from x = 2 m is no accumulated covariance
        'solver_failures': 0, 'loops_readmitted': 0}
    placed = sorted((r.t_query, r.t_match) for r in graph.active_loops())
    np.testing.assert_allclose(placed, [(0.29, 0.01), (0.3, 0.0), (0.31, 0.0)])
    np.testing.assert_allclose(graph.stamps, [0.0, 0.1, 0.2, 0.3, 0.4])


@pytest.mark.parametrize('kernel', ['huber', 'cauchy'])
def test_loop_factors_become_robust_on_the_next_update(kernel):
    graph = PoseGraph(PoseGraphConfig(robust_kernel=kernel, robust_kernel_width=2.0))
    for k in range(5):
        graph.add_odometry(k * DT, se3(xyz=(0.01 * k, 0, 0)), None)
    assert graph.add_loop(record(4, 0, se3(xyz=(0.04, 0, 0)))) == 'added'

    def loop_noise():
        loops = [f for f in graph._isam.factors()
                 if isinstance(f, gtsam.BetweenFactorPose3) and set(f.keys()) == {0, 4}]
        assert len(loops) == 1  # the Gaussian one is removed, not kept beside
        return loops[0].noiseModel()

    assert not isinstance(loop_noise(), gtsam.noiseModel.Robust)
    graph.add_odometry(5 * DT, se3(xyz=(0.05, 0, 0)), None)
    assert isinstance(loop_noise(), gtsam.noiseModel.Robust)
    assert f'{kernel} (2' in str(loop_noise())


def test_pending_loops_are_bounded():
    graph = PoseGraph(PoseGraphConfig(max_pending_loops=3))
    graph.add_odometry(0.0, np.eye(4), None)
    for k in range(5):
        assert graph.add_loop(record(10 + k, 0, np.eye(4))) == 'pending'
    assert graph.stats.loops_pending == 3 and graph.stats.loops_dropped_unknown_stamp == 2
    check_counters(graph)


def test_bad_odometry_raises_and_leaves_the_graph_unchanged():
    graph = PoseGraph()
    graph.add_odometry(1.0, np.eye(4), ODOMETRY_COV)
    with pytest.raises(ValueError, match='does not increase'):
        graph.add_odometry(1.0, se3(xyz=(1, 0, 0)), ODOMETRY_COV)
    with pytest.raises(ValueError, match='not a rigid transform'):
        graph.add_odometry(2.0, 2 * np.eye(4), ODOMETRY_COV)
    with pytest.raises(ValueError, match='must be 6x6'):
        graph.add_odometry(2.0, np.eye(4), ODOMETRY_COV[:3, :3])
    assert graph.stats.odometry_nodes == 1 and len(graph.poses()) == 1
    graph.add_odometry(2.0, se3(xyz=(1, 0, 0)), 2 * ODOMETRY_COV)
    np.testing.assert_allclose(graph.latest_pose(), se3(xyz=(1, 0, 0)), atol=1e-9)


def test_covariance_conversion_matches_the_pose3_tangent():
    # Perturb a pose the ROS way (translation added in the parent frame, small rotation
    # about the parent axes) and read the Pose3 local coordinates: the Jacobian J maps the
    # ROS covariance to the tangent one.
    rng = np.random.default_rng(2)
    pose = se3(yaw=2.0, xyz=(5.0, -3.0, 1.0), roll=0.3, pitch=-0.4)
    root = rng.normal(0, 0.1, (6, 6))
    cov_ros = root @ root.T
    h, jac = 1e-7, np.zeros((6, 6))
    for axis in range(6):
        eps = np.zeros(6)
        eps[axis] = h
        moved = pose.copy()
        moved[:3, 3] += eps[:3]
        moved[:3, :3] = Rotation.from_rotvec(eps[3:]).as_matrix() @ pose[:3, :3]
        jac[:, axis] = gtsam.Pose3(pose).localCoordinates(gtsam.Pose3(moved)) / h
    tangent = ros_to_tangent_covariance(cov_ros, pose[:3, :3])
    np.testing.assert_allclose(tangent, jac @ cov_ros @ jac.T, atol=1e-7)
    np.testing.assert_allclose(tangent_to_ros_covariance(tangent, pose[:3, :3]), cov_ros,
                               atol=1e-12)


def test_adjoint_matches_gtsam():
    poses = np.array([se3(yaw=0.7, xyz=(1.0, 2.0, -3.0), roll=0.2), se3(pitch=-1.0)])
    for pose, adj in zip(poses, adjoint(poses)):
        np.testing.assert_allclose(adj, gtsam.Pose3(pose).AdjointMap(), atol=1e-12)


@pytest.mark.parametrize('mode', ['accumulated', 'increment'])
def test_odometry_covariance_modes_give_the_propagated_marginal(mode):
    # Propagate step covariances along a curved path; in either message convention the
    # graph's marginal of the newest node (odometry only) equals the propagated covariance.
    rng = np.random.default_rng(5)
    prior = (1e-3, 1e-3, 1e-3, 1e-3, 1e-3, 1e-3)
    graph = PoseGraph(PoseGraphConfig(odometry_covariance=mode, prior_sigmas=prior,
                                      min_sigma=1e-6))
    pose = se3(yaw=0.5, xyz=(3, 4, 0))
    accumulated = ros_to_tangent_covariance(np.diag(np.square(prior)), pose[:3, :3])
    graph.add_odometry(0.0, pose, tangent_to_ros_covariance(accumulated, pose[:3, :3]))
    for k in range(1, 30):
        step = se3(yaw=0.1, xyz=(1.0, 0.1, 0.05), pitch=0.02)
        root = np.diag([0.02, 0.02, 0.02, 0.05, 0.05, 0.05]) @ rng.normal(0, 1, (6, 6))
        # Conditioned within 1:1e6, so that the graph's eigenvalue floor leaves it alone.
        step_cov = root @ root.T / 6 + np.diag([0.002 ** 2] * 3 + [0.005 ** 2] * 3)
        adj = adjoint(lie.inverse(step))
        accumulated = adj @ accumulated @ adj.T + step_cov
        pose = pose @ step
        message = (tangent_to_ros_covariance(accumulated, pose[:3, :3]) if mode == 'accumulated'
                   else tangent_to_ros_covariance(step_cov, step[:3, :3]))
        graph.add_odometry(k * DT, pose, message)
    np.testing.assert_allclose(graph.latest_pose(), pose, atol=1e-9)
    expected = tangent_to_ros_covariance(accumulated, pose[:3, :3])
    np.testing.assert_allclose(graph.latest_covariance(), expected, rtol=1e-6, atol=1e-12)


@pytest.mark.parametrize('bad', [
    {'robust_kernel': 'gaussian'}, {'robust_kernel_width': 0.0}, {'stamp_tolerance_s': -1.0},
    {'odometry_sigmas': (0.1, 0.1, 0.1, 0.0, 0.1, 0.1)}, {'odometry_sigmas': (0.1, 0.1)},
    {'outlier_quantile': 1.0}, {'odometry_covariance': 'none'}, {'loop_topic': '/x'}])
def test_config_rejects_bad_values(bad):
    with pytest.raises(ValidationError):
        PoseGraphConfig(**bad)


def test_chi2_threshold_is_the_6_dof_quantile():
    from scipy.stats import chi2
    graph = PoseGraph(PoseGraphConfig(outlier_quantile=0.99))
    assert graph.chi2_threshold == pytest.approx(chi2.ppf(0.99, 6), rel=1e-12)
