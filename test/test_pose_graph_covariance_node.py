"""
The ``pose_graph`` node fed odometry whose covariance means nothing, over real DDS.

Many stacks (the kiss-icp ROS wrapper, several LIO systems) publish a constant pose
covariance, others all zeros. The test drives three laps of a 40 m square (480 scans, 1 m
apart) with such a covariance and a true loop record every 10 scans of laps 2 and 3, as a
new user did with the shipped config: the node must fall back to its drift model (one WARN),
keep every pose, correct the drift, publish the map -> odom correction and save the
trajectory through ``~/save`` and on SIGINT.
"""

import time

from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseWithCovarianceStamped, TransformStamped
from nav_msgs.msg import Odometry, Path as PathMsg
import numpy as np
from overlapnet_ros.core.geometry import lie
from overlapnet_ros.core.mapping.trajectory import ate_rmse, read_kitti, read_tum
from overlapnet_ros.ros.messages import path_to_arrays, pose_to_matrix, stamp_to_seconds
import pytest
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from scipy.spatial.transform import Rotation
from std_msgs.msg import Float64MultiArray
from std_srvs.srv import Trigger
from test_pose_graph_node import (loop_message as pose_graph_loop, odometry_message, participant,
                                  se3, spin_until, start_node, stop)

DOMAIN = 42  # test_pose_graph_node.py has 41
T0 = 1700000000.0
SIDE, LAPS = 40, 3
PER_LAP = 4 * SIDE
CONSTANT_COV = np.diag([0.01] * 3 + [1e-4] * 3)  # what the test drive published, ROS order
RELIABLE = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)
LATCHED = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL)
WARNING = 'odometry covariance'  # the start of the node's one fallback warning


def three_laps():
    """Ground truth (N, 4, 4) and odometry drifting about 1 % of distance (yaw bias + noise)."""
    gt = []
    for k in range(LAPS * PER_LAP):
        edge, along = divmod(k % PER_LAP, SIDE)
        corner = [(0, 0), (SIDE, 0), (SIDE, SIDE), (0, SIDE)][edge]
        heading = edge * np.pi / 2
        gt.append(se3(heading, (corner[0] + along * np.cos(heading),
                                corner[1] + along * np.sin(heading), 0.0)))
    gt = np.array(gt)
    rng = np.random.default_rng(3)
    odometry = [gt[0]]
    for k in range(1, len(gt)):
        noise = se3(3e-4 + rng.normal(0, 3e-4), rng.normal(0, 0.004, 3))
        odometry.append(odometry[-1] @ lie.inverse(gt[k - 1]) @ gt[k] @ noise)
    return gt, np.array(odometry)


def loop_message(gt, query):
    match = query % PER_LAP
    return pose_graph_loop(gt, query, match, rel=lie.inverse(gt[match]) @ gt[query])


@pytest.fixture
def ros(monkeypatch):
    monkeypatch.setenv('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    yield from participant(DOMAIN)


def transform_to_matrix(msg: TransformStamped) -> np.ndarray:
    t, q = msg.transform.translation, msg.transform.rotation
    out = np.eye(4)
    out[:3, :3] = Rotation.from_quat([q.x, q.y, q.z, q.w]).as_matrix()
    out[:3, 3] = [t.x, t.y, t.z]
    return out


@pytest.mark.parametrize('covariance', ['constant', 'zero'])
def test_meaningless_covariance_falls_back_to_drift_and_keeps_every_pose(
        ros, tmp_path, covariance):
    node, executor = ros
    gt, odometry = three_laps()
    cov = CONSTANT_COV if covariance == 'constant' else np.zeros((6, 6))
    out, log_path = tmp_path / 'trajectory', tmp_path / 'node.log'
    process = start_node(log_path, f'trajectory_out:={out}', 'path_period_s:=0.0',
                         'diagnostics_period_s:=0.2', domain=DOMAIN)
    try:
        paths, poses, corrections, diagnostics = [], [], [], []
        odom_pub = node.create_publisher(Odometry, '/overlapnet/odometry', RELIABLE)
        loop_pub = node.create_publisher(Float64MultiArray, '/loop_closures', RELIABLE)
        node.create_subscription(PathMsg, '/pose_graph/path', paths.append, LATCHED)
        node.create_subscription(PoseWithCovarianceStamped, '/pose_graph/pose', poses.append,
                                 RELIABLE)
        node.create_subscription(TransformStamped, '/pose_graph/map_to_odom',
                                 corrections.append, LATCHED)
        node.create_subscription(DiagnosticArray, '/diagnostics', diagnostics.append, 10)
        spin_until(executor, lambda: odom_pub.get_subscription_count() > 0
                   and loop_pub.get_subscription_count() > 0
                   and node.count_publishers('/pose_graph/pose') > 0, 30, 'the node')

        def newest():
            return stamp_to_seconds(poses[-1].header.stamp) if poses else -1.0

        for k, pose in enumerate(odometry):
            # At most 20 messages in flight: a burst would overrun the depth-100 history.
            spin_until(executor, lambda: k < 20 or newest() >= T0 + 0.1 * (k - 20) - 1e-6, 30,
                       f'the pose of message {k - 20}')
            odom_pub.publish(odometry_message(k, pose, cov))
            if k >= PER_LAP and k % 10 == 0:
                loop_pub.publish(loop_message(gt, k))
        n_loops = len(range(PER_LAP, len(gt), 10))

        def counters():
            return {kv.key: kv.value for kv in diagnostics[-1].status[0].values}

        spin_until(executor, lambda: diagnostics and counters()['loops_received'] == str(n_loops)
                   and counters()['loops_pending'] == '0', 60, 'every loop')
        spin_until(executor, lambda: paths and len(paths[-1].poses) == len(gt)
                   and newest() >= T0 + 0.1 * (len(gt) - 1) - 1e-6
                   and corrections and stamp_to_seconds(corrections[-1].header.stamp)
                   >= T0 + 0.1 * (len(gt) - 1) - 1e-6, 60, 'every pose in the path')
        drain = time.monotonic() + 1.0  # messages of the last updates still on their way
        while time.monotonic() < drain:
            executor.spin_once(timeout_sec=0.05)
        values = counters()
        assert values['loops_added'] == str(n_loops), log_path.read_text()
        assert values['odometry_nodes'] == str(len(gt))
        assert values['odometry_drift_steps'] == str(len(gt) - 1)  # every step
        assert values['solver_failures'] == '0'
        assert diagnostics[-1].status[0].level == b'\x01'  # WARN: the covariance is unusable
        assert 'drift model' in diagnostics[-1].status[0].message

        stamps, path_poses = path_to_arrays(paths[-1])
        np.testing.assert_allclose(stamps, T0 + 0.1 * np.arange(len(gt)), atol=1e-6)
        ate_odometry, ate_path = ate_rmse(odometry, gt), ate_rmse(path_poses, gt)
        print(f'\n{covariance} covariance: {len(path_poses)}/{len(gt)} poses, ATE odometry '
              f'{ate_odometry:.3f} m, path {ate_path:.3f} m')
        assert ate_odometry > 0.8
        assert ate_path < ate_odometry / 4

        # The correction REP 105 asks for: T_map_odom = T_map_base (optimised) T_odom_base^-1.
        correction = corrections[-1]
        assert (correction.header.frame_id, correction.child_frame_id) == ('map', 'odom')
        np.testing.assert_allclose(transform_to_matrix(correction),
                                   path_poses[-1] @ lie.inverse(odometry[-1]), atol=1e-6)
        np.testing.assert_allclose(pose_to_matrix(poses[-1].pose.pose), path_poses[-1],
                                   atol=1e-6)

        client = node.create_client(Trigger, '/pose_graph/save')
        assert client.wait_for_service(timeout_sec=10)
        future = client.call_async(Trigger.Request())
        spin_until(executor, future.done, 10, 'the save service')
        assert future.result().success, future.result().message
        assert f'{len(gt)} poses' in future.result().message
        np.testing.assert_allclose(read_kitti(out / 'trajectory_kitti.txt'), path_poses,
                                   atol=1e-6)
        for name in ('trajectory_kitti.txt', 'trajectory_tum.txt'):
            (out / name).unlink()
        code, log = stop(process, log_path)
    finally:
        if process.poll() is None:
            process.kill()
    assert code == 0, log
    assert 'could not save' not in log, log
    tum_stamps, tum_poses = read_tum(out / 'trajectory_tum.txt')
    np.testing.assert_allclose(tum_stamps, stamps, atol=1e-6)
    np.testing.assert_allclose(tum_poses, path_poses, atol=1e-6)
    warnings = [line for line in log.splitlines() if '[WARN]' in line and WARNING in line]
    assert len(warnings) == 1, log
    assert 'drift' in warnings[0]
    assert 'Indeterminate' not in log and 'skipped bad' not in log, log
