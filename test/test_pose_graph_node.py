"""
The ``pose_graph`` node in its own process, driven over real DDS on loopback.

The test process publishes drifting odometry (with accumulated covariance) and loop records,
including a wrong loop, a loop that arrives before its odometry, one for an unknown stamp
and malformed messages; it receives ``/pose_graph/path``, the pose and diagnostics, calls
``~/save``, reads the files back and stops the node with a signal.
"""

import os
from pathlib import Path
import signal
import subprocess
import sys
import time

from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseWithCovarianceStamped
import gtsam
from nav_msgs.msg import Odometry, Path as PathMsg
import numpy as np
from overlapnet_ros.core.detection.loop_record import LoopClosure
from overlapnet_ros.core.mapping.gtsam_tangent import adjoint, tangent_to_ros_covariance
from overlapnet_ros.core.mapping.pose_graph import PoseGraphConfig
from overlapnet_ros.core.mapping.trajectory import ate_rmse, read_kitti, read_tum
from overlapnet_ros.ros.messages import (loop_closure_to_message, matrix_to_pose, path_to_arrays,
                                         pose_to_matrix, seconds_to_stamp, stamp_to_seconds,
                                         thinned_path_indices)
from overlapnet_ros.ros.pose_graph_node import NodeConfig
import pytest
import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions
from scipy.spatial.transform import Rotation
from std_msgs.msg import Float64MultiArray, MultiArrayDimension
from std_srvs.srv import Trigger
import yaml

ROOT = Path(__file__).resolve().parents[1]
DOMAIN = 41
T0 = 1700000000.0  # epoch-sized stamps, as a live robot sends them
N_PER_LAP = 40
STEP_COV = np.diag([0.02 ** 2] * 3 + [0.03 ** 2] * 3)  # tangent order: rotation first
LOOP_COV = np.diag([0.05 ** 2] * 3 + [0.005 ** 2] * 3)  # ROS order
RELIABLE = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)


def se3(yaw=0.0, xyz=(0.0, 0.0, 0.0)):
    out = np.eye(4)
    out[:3, :3] = Rotation.from_euler('z', yaw).as_matrix()
    out[:3, 3] = xyz
    return out


def scenario():
    """Two laps of a 10 m square; odometry drifting as its propagated covariance says."""
    gt = []
    for k in range(2 * N_PER_LAP):
        edge, along = divmod(k % N_PER_LAP, 10)
        corner = [(0, 0), (10, 0), (10, 10), (0, 10)][edge]
        heading = edge * np.pi / 2
        gt.append(se3(heading, (corner[0] + along * np.cos(heading),
                                corner[1] + along * np.sin(heading), 0.0)))
    gt = np.array(gt)
    rng = np.random.default_rng(7)
    odometry, covariances = [gt[0]], [np.diag([1e-6] * 6)]
    for k in range(1, len(gt)):
        noise = gtsam.Pose3.Expmap(rng.multivariate_normal(np.zeros(6), STEP_COV)).matrix()
        step = np.linalg.inv(gt[k - 1]) @ gt[k] @ noise
        adj = adjoint(np.linalg.inv(step))
        covariances.append(adj @ covariances[-1] @ adj.T + STEP_COV)
        odometry.append(odometry[-1] @ step)
    ros_cov = [tangent_to_ros_covariance(c, p[:3, :3]) for c, p in zip(covariances, odometry)]
    return gt, np.array(odometry), ros_cov


def odometry_message(k, pose, cov):
    msg = Odometry()
    msg.header.stamp = seconds_to_stamp(T0 + 0.1 * k)
    msg.header.frame_id, msg.child_frame_id = 'odom', 'base_link'
    msg.pose.pose = matrix_to_pose(pose)
    msg.pose.covariance = cov.ravel().tolist()
    return msg


def loop_message(gt, query, match, stamp_match=None, rel=None):
    rel = np.linalg.inv(gt[match]) @ gt[query] if rel is None else rel
    t_match = T0 + 0.1 * match if stamp_match is None else stamp_match
    return loop_closure_to_message(
        LoopClosure(T0 + 0.1 * query, t_match, 0.7, 0.0, 0.9, rel, LOOP_COV))


def node_env(domain=DOMAIN):
    return dict(os.environ, ROS_DOMAIN_ID=str(domain), ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST',
                AMENT_PREFIX_PATH=sys.prefix, PYTHONUNBUFFERED='1')


def start_node(log_path, *params, domain=DOMAIN):
    """Start the node with the shipped params file and overrides; output goes to log_path."""
    args = [sys.executable, '-m', 'overlapnet_ros.ros.pose_graph_node', '--ros-args',
            '--params-file', str(ROOT / 'config' / 'pose_graph.yaml')]
    for param in params:
        args += ['-p', param]
    with open(log_path, 'w') as log:  # a file, not a pipe: a full pipe would block the node
        return subprocess.Popen(args, env=node_env(domain), stdout=log,
                                stderr=subprocess.STDOUT)


def stop(process, log_path, sig=signal.SIGINT):
    """Signal the node, wait for it; returns (exit code, its output)."""
    if process.poll() is None:
        process.send_signal(sig)
    try:
        process.wait(timeout=30)
    except subprocess.TimeoutExpired:
        process.kill()
        process.wait()
    return process.returncode, Path(log_path).read_text()


def participant(domain=DOMAIN):
    """Yield (node, executor) of a test participant on the domain; shut down after."""
    context = rclpy.Context()
    rclpy.init(context=context, domain_id=domain, signal_handler_options=SignalHandlerOptions.NO)
    node = rclpy.create_node('pose_graph_test', context=context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    yield node, executor
    executor.shutdown()
    node.destroy_node()
    rclpy.shutdown(context=context)


@pytest.fixture
def ros(monkeypatch):
    monkeypatch.setenv('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    yield from participant()


def spin_until(executor, predicate, timeout_s, what):
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            pytest.fail(f'timed out after {timeout_s} s waiting for {what}')
        executor.spin_once(timeout_sec=0.05)


def test_node_corrects_drift_rejects_outliers_and_saves(ros, tmp_path):
    node, executor = ros
    gt, odometry, covariances = scenario()
    out, log_path = tmp_path / 'trajectory', tmp_path / 'node.log'
    process = start_node(log_path, f'trajectory_out:={out}', 'path_period_s:=0.0',
                         'diagnostics_period_s:=0.2')
    try:
        paths, poses, diagnostics = [], [], []
        odom_pub = node.create_publisher(Odometry, '/overlapnet/odometry', RELIABLE)
        loop_pub = node.create_publisher(Float64MultiArray, '/loop_closures', RELIABLE)
        latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)
        node.create_subscription(PathMsg, '/pose_graph/path', paths.append, latched)
        node.create_subscription(PoseWithCovarianceStamped, '/pose_graph/pose', poses.append,
                                 10)
        node.create_subscription(DiagnosticArray, '/diagnostics', diagnostics.append, 10)
        spin_until(executor, lambda: (odom_pub.get_subscription_count() > 0
                                      and loop_pub.get_subscription_count() > 0
                                      and node.count_publishers('/diagnostics') > 0
                                      and len(diagnostics) > 0), 30, 'the node')

        last = len(gt) - 1
        loop_pub.publish(loop_message(gt, last, last - N_PER_LAP))  # before its odometry
        for k, (pose, cov) in enumerate(zip(odometry, covariances)):
            odom_pub.publish(odometry_message(k, pose, cov))
            if k == 5:
                broken = odometry_message(k, pose, cov)
                broken.pose.pose.orientation.w = float('nan')
                odom_pub.publish(broken)
        true_queries = list(range(N_PER_LAP, last, 2))
        for query in true_queries:
            loop_pub.publish(loop_message(gt, query, query - N_PER_LAP))
        # A false positive: node 61 claimed to be at the place of node 36, 15 m away.
        same_place = np.linalg.inv(gt[61 - N_PER_LAP]) @ gt[61]
        loop_pub.publish(loop_message(gt, 61, 61 - N_PER_LAP + 15, rel=same_place))
        loop_pub.publish(loop_message(gt, 63, 3, stamp_match=T0 - 10.0))  # no such stamp
        loop_pub.publish(Float64MultiArray(data=[1.0] * 47))
        mislabelled = loop_message(gt, 65, 25)
        mislabelled.layout.dim = [MultiArrayDimension(label='a,b,c', size=48, stride=48)]
        loop_pub.publish(mislabelled)

        received = len(true_queries) + 3

        def counters():
            return {kv.key: kv.value for kv in diagnostics[-1].status[0].values}

        spin_until(executor, lambda: counters()['loops_received'] == str(received)
                   and counters()['odometry_nodes'] == str(len(gt))
                   and counters()['bad_loop_messages'] == '2'
                   and paths and len(paths[-1].poses) == len(gt)
                   and counters()['loops_pending'] == '0', 60, 'all updates')
        values = counters()
        assert values['loops_rejected'] == '1', log_path.read_text()
        assert values['loops_added'] == str(len(true_queries) + 1)
        assert values['loops_dropped_unknown_stamp'] == '1'
        assert values['bad_odometry_messages'] == '1'
        assert values['odometry_drift_steps'] == '0'  # a true accumulated covariance is used
        assert diagnostics[-1].status[0].level == b'\x01'  # WARN: bad messages were skipped

        path = paths[-1]
        stamps, path_poses = path_to_arrays(path)
        assert path.header.frame_id == 'map'
        np.testing.assert_allclose(stamps, T0 + 0.1 * np.arange(len(gt)), atol=1e-6)
        ate_odometry, ate_path = ate_rmse(odometry, gt), ate_rmse(path_poses, gt)
        print(f'\nnode: ATE odometry {ate_odometry:.3f} m, /pose_graph/path {ate_path:.3f} m')
        assert ate_odometry > 0.5
        assert ate_path < ate_odometry / 4

        spin_until(executor, lambda: poses and stamp_to_seconds(
            poses[-1].header.stamp) == pytest.approx(stamps[-1], abs=1e-6), 10, 'the pose')
        np.testing.assert_allclose(pose_to_matrix(poses[-1].pose.pose), path_poses[-1],
                                   atol=1e-6)
        cov = np.array(poses[-1].pose.covariance).reshape(6, 6)
        assert np.linalg.eigvalsh(cov).min() > 0

        client = node.create_client(Trigger, '/pose_graph/save')
        assert client.wait_for_service(timeout_sec=10)
        future = client.call_async(Trigger.Request())
        spin_until(executor, future.done, 10, 'the save service')
        assert future.result().success, future.result().message
        assert f'{len(gt)} poses' in future.result().message
        np.testing.assert_allclose(read_kitti(out / 'trajectory_kitti.txt'), path_poses,
                                   atol=1e-6)
        tum_stamps, tum_poses = read_tum(out / 'trajectory_tum.txt')
        np.testing.assert_allclose(tum_stamps, stamps, atol=1e-6)
        np.testing.assert_allclose(tum_poses, path_poses, atol=1e-6)

        for name in ('trajectory_kitti.txt', 'trajectory_tum.txt'):
            (out / name).unlink()
        code, log = stop(process, log_path)
    finally:
        if process.poll() is None:
            process.kill()
    assert code == 0, log
    assert 'rejected loop' in log and 'as an outlier' in log
    assert 'skipped bad loop message' in log
    np.testing.assert_allclose(read_kitti(out / 'trajectory_kitti.txt'), path_poses, atol=1e-6)
    assert len(read_tum(out / 'trajectory_tum.txt')[0]) == len(gt)


@pytest.mark.parametrize('n, most', [(0, 2000), (1, 2000), (2000, 2000), (2001, 2000),
                                     (20000, 2000), (18_123, 2000)])
def test_a_long_path_is_thinned_evenly_and_keeps_both_ends(n, most):
    keep = thinned_path_indices(n, most)
    if n == 0:
        assert len(keep) == 0
        return
    assert keep[0] == 0 and keep[-1] == n - 1 and len(keep) <= most + 1
    assert np.all(np.diff(keep) > 0)
    if n <= most:
        assert len(keep) == n  # short paths are whole
    else:
        assert np.diff(keep)[:-1].max() == np.diff(keep)[:-1].min()  # every k-th


def test_sigterm_writes_files_and_the_config_used(ros, tmp_path):
    out, log_path = tmp_path / 'empty', tmp_path / 'node.log'
    process = start_node(log_path, f'trajectory_out:={out}', 'robust_kernel:=cauchy',
                         'diagnostics_period_s:=0.2')
    try:
        node, executor = ros
        diagnostics = []
        node.create_subscription(DiagnosticArray, '/diagnostics', diagnostics.append, 10)
        spin_until(executor, lambda: diagnostics, 30, 'the node to spin')
        code, log = stop(process, log_path, signal.SIGTERM)
    finally:
        if process.poll() is None:
            process.kill()
    assert code == 0, log
    assert (out / 'trajectory_kitti.txt').read_text() == ''
    used = yaml.safe_load((out / 'pose_graph_config.yaml').read_text())
    params = used['pose_graph']['ros__parameters']
    assert params['robust_kernel'] == 'cauchy' and params['trajectory_out'] == str(out)


@pytest.mark.parametrize('param, message', [
    ('robust_kernel:=gaussian', "robust_kernel: Input should be 'cauchy' or 'huber'"),
    ('stamp_tolerance_s:=-0.1', 'stamp_tolerance_s: Input should be greater than 0'),
    ('odometry_sigmas:=[0.1, 0.1]', 'odometry_sigmas'),
    ('robust_kernal:=huber', 'unknown parameter(s): robust_kernal'),
])
def test_invalid_parameters_stop_the_node_with_a_clear_message(param, message, tmp_path):
    process = start_node(tmp_path / 'node.log', param)
    try:
        process.wait(timeout=60)
    finally:
        if process.poll() is None:
            process.kill()
    out = (tmp_path / 'node.log').read_text()
    assert process.returncode == 2, out
    assert message in out


def test_params_file_lists_every_parameter_with_its_default():
    params = yaml.safe_load((ROOT / 'config' / 'pose_graph.yaml').read_text())
    params = params['pose_graph']['ros__parameters']
    graph = {k: v for k, v in params.items() if k in PoseGraphConfig.model_fields}
    node = {k: v for k, v in params.items() if k in NodeConfig.model_fields}
    assert set(params) == set(PoseGraphConfig.model_fields) | set(NodeConfig.model_fields)
    assert PoseGraphConfig(**graph) == PoseGraphConfig()
    assert NodeConfig(**node) == NodeConfig()
    for name in ('odometry_topic', 'loop_topic', 'path_topic', 'robust_kernel',
                 'trajectory_out'):
        assert name in params
