"""Two sessions in one pose graph: a break starts a floating chain, loops between them place it."""

import numpy as np
from overlapnet_ros.core.geometry import lie
from overlapnet_ros.core.mapping.pose_graph import PoseGraph, PoseGraphConfig
from overlapnet_ros.core.mapping.sessions import session_break
from overlapnet_ros.core.mapping.trajectory import ate_rmse
import pytest

from test_pose_graph import drifted, ODOMETRY_COV, record, se3, square_route

DT = 0.1
GAP_S = 100.0  # between the two drives


def two_sessions(seed=0):
    """
    Session A: one lap of the square; session B: the same streets from another corner.

    B's odometry starts at the identity of its own frame (a restarted odometry): its true
    poses seen from an unknown frame 120 deg and 300 m away from A's.
    """
    rng = np.random.default_rng(seed)
    gt, per_lap = square_route(laps=2)
    gt_a, gt_b = gt[:per_lap], gt[per_lap + per_lap // 2:]  # B starts half a lap on
    odo_a = drifted(gt_a, rng)
    frame_b = se3(np.radians(120.0), (300.0, -200.0, 5.0)) @ lie.inverse(gt_b[0])
    odo_b = frame_b @ drifted(gt_b, rng)
    return gt_a, gt_b, odo_a, odo_b, per_lap


def feed(graph, odo_a, odo_b, loops, frames=('odom', 'odom')):
    """A's nodes, then B's (stamps after a gap), each loop right after its query node."""
    t_b = len(odo_a) * DT + GAP_S
    for k, pose in enumerate(odo_a):
        graph.add_odometry(k * DT, pose, ODOMETRY_COV, frame=frames[0])
    for k, pose in enumerate(odo_b):
        graph.add_odometry(t_b + k * DT, pose, ODOMETRY_COV, frame=frames[1])
        for query, match, rel in (loop for loop in loops if loop[0] == k):
            loop = record(0, match, rel)
            loop.t_query = t_b + query * DT
            graph.add_loop(loop)
    return t_b


def between_loops(gt_a, gt_b, per_lap, rng, every=5):
    """(query in B, match in A, measured pose) where B drives A's streets again."""
    loops = []
    for query in range(0, len(gt_b), every):
        match = (query + per_lap // 2) % per_lap
        noise = se3(rng.normal(0, 0.005), rng.normal(0, 0.05, 3))
        loops.append((query, match, lie.inverse(gt_a[match]) @ gt_b[query] @ noise))
    return loops


@pytest.mark.parametrize('frames', [('odom', 'odom'), ('odom', 'odom_b')])
def test_a_second_session_floats_until_loops_place_it_in_the_map(frames):
    gt_a, gt_b, odo_a, odo_b, per_lap = two_sessions()
    rng = np.random.default_rng(1)
    graph = PoseGraph(PoseGraphConfig(odometry_covariance='increment'))
    t_b = feed(graph, odo_a, odo_b, between_loops(gt_a, gt_b, per_lap, rng), frames)
    assert graph.stats.sessions == 2
    assert graph.sessions.of(len(odo_a) - 1) == 0 and graph.sessions.of(len(odo_a)) == 1
    assert any('session 2 starts' in notice for notice in graph.notices)
    assert graph.stats.loops_between_sessions == graph.stats.loops_added > 10
    assert graph.stats.loops_rejected == 0
    poses = graph.poses()
    # B lands where the loops put it on A's map (each loop within a few cm) ...
    for loop in graph.active_loops():
        q = int(round((loop.t_query - t_b) / DT)) + len(odo_a)
        m = int(round(loop.t_match / DT))
        assert np.linalg.norm((poses[m] @ loop.pose)[:3, 3] - poses[q, :3, 3]) < 0.2
    # ... so, in the map frame (A's odometry frame, which starts at A's true first pose),
    # B is as far from the truth as A's own drift, not the 350 m it started at.
    error_a, error_b = (np.linalg.norm(p[:, :3, 3] - g[:, :3, 3], axis=1) for p, g in (
        (poses[:len(odo_a)], gt_a), (poses[len(odo_a):], gt_b)))
    assert error_b.max() < error_a.max() + 0.3
    assert ate_rmse(poses, np.concatenate([gt_a, gt_b])) < 1.5 * ate_rmse(poses[:len(odo_a)],
                                                                          gt_a)


def test_without_loops_between_them_the_second_session_keeps_its_shape():
    gt_a, gt_b, odo_a, odo_b, _ = two_sessions()
    graph = PoseGraph(PoseGraphConfig(odometry_covariance='increment'))
    feed(graph, odo_a, odo_b, [])
    poses = graph.poses()[len(odo_a):]
    # Not placed, but not bent by the weak link either: B's own odometry, rigidly moved.
    assert ate_rmse(poses, odo_b) < 1e-3
    assert graph.stats.sessions == 2 and graph.stats.odometry_drift_steps == 0


def test_a_wrong_loop_between_sessions_loses_to_the_consistent_ones():
    gt_a, gt_b, odo_a, odo_b, per_lap = two_sessions()
    rng = np.random.default_rng(2)
    loops = between_loops(gt_a, gt_b, per_lap, rng)
    query, match, rel = loops[3]
    loops[3] = (query, (match + 25) % per_lap, rel)  # the same scan matched 25 m off
    graph = PoseGraph(PoseGraphConfig(odometry_covariance='increment'))
    feed(graph, odo_a, odo_b, loops)
    assert graph.stats.loops_added == len(loops) - 1
    assert [r.reason for r in graph.rejected] == ['consistency']
    poses = graph.poses()
    error_a, error_b = (np.linalg.norm(p[:, :3, 3] - g[:, :3, 3], axis=1) for p, g in (
        (poses[:len(odo_a)], gt_a), (poses[len(odo_a):], gt_b)))
    assert error_b.max() < error_a.max() + 0.3


@pytest.mark.parametrize('stamp, pose, frame, expected', [
    (0.1, se3(0.0, (1.0, 0, 0)), 'odom', None),
    (0.1, se3(0.0, (1.0, 0, 0)), 'odom_2', 'frame changed'),
    (31.0, se3(0.0, (1.0, 0, 0)), 'odom', 'no odometry for 31.0 s'),
    (0.1, se3(0.0, (80.0, 0, 0)), 'odom', 'jumped 80.0 m'),
    (0.1, se3(0.0, (1.0, 0, 0)), '', None),  # unknown frame: never a change
])
def test_session_breaks(stamp, pose, frame, expected):
    why = session_break(stamp, pose, frame, 0.0, np.eye(4), 'odom', PoseGraphConfig())
    assert (why is None) if expected is None else (expected in why)
    off = PoseGraphConfig(session_gap_s=0, session_max_speed_mps=0)
    if frame in ('odom', ''):
        assert session_break(stamp, pose, frame, 0.0, np.eye(4), 'odom', off) is None
