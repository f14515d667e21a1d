"""
Adversarial messages over DDS into the running ``detector`` and ``pose_graph`` nodes.

Both nodes run in their own processes on one loopback domain, wired as in the demo
(detector odometry and loops -> pose graph). The test publishes a valid stream, the KITTI 00
scans out and back (real revisits), and between its scans a seeded mix of bad messages on
all three inputs: clouds with random or missing fields, short data, enormous claimed sizes,
zero points, all NaN, 10 million real points, duplicate, late and far-future stamps, another
frame id and clouds of noise; odometry with NaN, non-unit quaternions, time going backwards
and a covariance that is not PSD; loop records of wrong sizes, with NaN, unknown stamps and
non-PSD covariances. Both nodes must stay up, count each bad message by kind, publish the
valid stream's odometry and only true loops, keep the pose graph's path on the ground
truth, and stay bounded in memory. OVERLAPNET_FUZZ_MESSAGES sets the number of bad messages
(default 1,000; the long run: 10,000).
"""

import os
from pathlib import Path
import subprocess
import sys
import time

from diagnostic_msgs.msg import DiagnosticArray
from nav_msgs.msg import Odometry, Path as PathMsg
import numpy as np
from overlapnet_ros.core.detection.loop_record import LoopClosure
from overlapnet_ros.core.geometry.poses import pose_error, relative_pose
from overlapnet_ros.data.kitti import KittiSequence
from overlapnet_ros.ros.messages import (loop_closure_to_message, pose_to_matrix,
                                         seconds_to_stamp, stamp_to_seconds)
from overlapnet_ros.ros.soak_run import tree_rss_mb
import pytest
import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions
from sensor_msgs.msg import PointCloud2, PointField
from std_msgs.msg import Float64MultiArray
from test_detector_node import check_true_loop, cloud_message, shipped_model, spin_until, stop

ROOT = Path(__file__).resolve().parents[1]
DOMAIN = 77
T0 = 1700000000.0
RELIABLE = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)
MESSAGES = int(os.environ.get('OVERLAPNET_FUZZ_MESSAGES', '1000'))
CLOUD_KINDS = ('random_fields', 'missing_fields', 'short_data', 'enormous_size', 'zero_points',
               'all_nan', 'duplicate_stamp', 'late_stamp', 'future_stamp', 'wrong_frame',
               'noise')
ODOMETRY_KINDS = ('nan', 'quaternion', 'backwards', 'not_psd')
LOOP_KINDS = ('size', 'nan', 'unknown_stamp', 'not_psd')


def start(module, params_file, log_path, *params):
    env = dict(os.environ, ROS_DOMAIN_ID=str(DOMAIN), ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST',
               AMENT_PREFIX_PATH=sys.prefix, PYTHONUNBUFFERED='1')
    args = [sys.executable, '-m', module, '--ros-args', '--params-file', str(params_file)]
    for param in params:
        args += ['-p', param]
    with open(log_path, 'w') as log:
        return subprocess.Popen(args, env=env, stdout=log, stderr=subprocess.STDOUT)


class Fuzzer:
    """Bad messages by kind; ``last`` is the valid stream's newest stamp."""

    def __init__(self, scan, rng):
        self.scan, self.rng, self.last, self.sent = scan, rng, T0, {}
        self.last_odometry = None  # the detector's newest odometry message
        self.odometry_stamp = T0  # the fuzzer's own valid odometry stamps increase

    def cloud(self, kind):
        rng, stamp = self.rng, self.last + 0.001 + 0.05 * self.rng.random()
        if kind in ('random_fields', 'missing_fields', 'short_data', 'enormous_size'):
            msg = cloud_message(self.scan[rng.choice(len(self.scan), 2000)], stamp)
            if kind == 'random_fields':
                # never a decodable x, y, z: a random set of other fields and layouts
                msg.fields = [PointField(name=str(rng.choice(['x', 'y', 'q', 'intensity', 't'])),
                                         offset=int(rng.integers(0, 40)),
                                         datatype=int(rng.integers(0, 12)),
                                         count=int(rng.integers(0, 3)))
                              for _ in range(int(rng.integers(0, 6)))]
            elif kind == 'missing_fields':
                gone = rng.choice(['x', 'y', 'z'])
                msg.fields = [f for f in msg.fields if f.name != gone]
            elif kind == 'short_data':
                msg.data = bytes(msg.data[:int(rng.integers(0, len(msg.data) - 1))])
            else:
                msg.width, msg.height = int(rng.integers(1, 2**31)), int(rng.integers(1, 2**10))
            return msg
        if kind == 'zero_points':
            return cloud_message(np.zeros((0, 4), np.float32), stamp)
        if kind == 'all_nan':
            return cloud_message(np.full((5000, 4), np.nan, np.float32), stamp)
        if kind in ('duplicate_stamp', 'late_stamp', 'future_stamp'):
            stamp = {'duplicate_stamp': self.last, 'late_stamp': self.last - rng.uniform(0, 100),
                     'future_stamp': self.last + rng.uniform(1e3, 1e8)}[kind]
            return cloud_message(self.scan, stamp)
        if kind == 'wrong_frame':
            return cloud_message(self.scan, stamp, frame_id='other_lidar')
        noise = rng.uniform(-40, 40, (60_000, 4)).astype(np.float32) * (1, 1, 0.075, 0.0)
        return cloud_message(noise, stamp)

    def odometry(self, kind):
        rng = self.rng
        msg = Odometry()
        msg.header.frame_id, msg.child_frame_id = 'odom', 'fuzz'  # the test tells them apart
        msg.header.stamp = seconds_to_stamp(self.last + 0.01 + 0.03 * rng.random())
        msg.pose.pose.orientation.w = 1.0
        msg.pose.covariance = (np.eye(6) * 1e-3).ravel().tolist()
        if kind == 'nan':
            msg.pose.pose.position.x = float('nan')
        elif kind == 'quaternion':
            msg.pose.pose.orientation.w = float(rng.uniform(1.5, 10))
        elif kind == 'backwards':
            msg.header.stamp = seconds_to_stamp(self.last - rng.uniform(0.5, 100))
        elif self.last_odometry is not None:  # the detector's pose again, a covariance < 0
            self.odometry_stamp = max(self.odometry_stamp, self.last) + 1e-4
            msg.header.stamp = seconds_to_stamp(self.odometry_stamp)
            msg.pose.pose = self.last_odometry.pose.pose
            msg.pose.covariance = (-np.eye(6)).ravel().tolist()
        else:
            return None
        return msg

    def loop(self, kind):
        rng = self.rng
        record = LoopClosure(self.last, T0, 0.8, 0.0, 0.9, np.eye(4), np.eye(6) * 1e-3)
        msg = loop_closure_to_message(record)
        data = np.array(msg.data)
        if kind == 'size':
            data = rng.normal(size=int(rng.choice([0, 1, 47, 49, 100])))
        elif kind == 'nan':
            data[int(rng.integers(0, len(data)))] = np.nan
        elif kind == 'unknown_stamp':
            data = np.array(loop_closure_to_message(LoopClosure(
                T0 - rng.uniform(1, 1e4), T0 - rng.uniform(1e4, 2e4), 0.8, 0.0, 0.9, np.eye(4),
                np.eye(6) * 1e-3)).data)
        else:
            data[-36:] = -np.eye(6).ravel()
        msg.data = data.tolist()
        return msg


@pytest.mark.timeout(1800)
def test_nodes_survive_fuzz_over_dds_and_keep_the_valid_stream(tmp_path, kitti_dir):
    kitti = KittiSequence(kitti_dir)
    kitti_scans = [kitti[i] for i in range(len(kitti))]
    context = rclpy.Context()
    rclpy.init(context=context, domain_id=DOMAIN, signal_handler_options=SignalHandlerOptions.NO)
    node = rclpy.create_node('fuzzer', context=context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    logs = {name: tmp_path / f'{name}.log' for name in ('detector', 'pose_graph')}
    detector = start('overlapnet_ros.ros.detector_node', ROOT / 'config' / 'detector.yaml',
                     logs['detector'], f'weights:={shipped_model()}', 'exclude_recent:=3',
                     'diagnostics_period_s:=0.2', 'cloud_reliability:=reliable',
                     'cloud_depth:=200')
    graph = start('overlapnet_ros.ros.pose_graph_node', ROOT / 'config' / 'pose_graph.yaml',
                  logs['pose_graph'], 'diagnostics_period_s:=0.2', f'trajectory_out:={tmp_path}')
    diagnostics, odometry, loops, paths = {}, [], [], []
    try:
        clouds = node.create_publisher(PointCloud2, '/points', RELIABLE)
        odom_pub = node.create_publisher(Odometry, '/overlapnet/odometry', RELIABLE)
        loop_pub = node.create_publisher(Float64MultiArray, '/loop_closures', RELIABLE)
        node.create_subscription(DiagnosticArray, '/diagnostics', lambda m: diagnostics.update(
            {s.hardware_id: {kv.key: kv.value for kv in s.values} for s in m.status}), 10)
        node.create_subscription(Float64MultiArray, '/loop_closures', loops.append, RELIABLE)
        node.create_subscription(PathMsg, '/pose_graph/path', paths.append, QoSProfile(
            depth=1, reliability=ReliabilityPolicy.RELIABLE,
            durability=DurabilityPolicy.TRANSIENT_LOCAL))
        fuzz = Fuzzer(kitti_scans[0], np.random.default_rng(0))

        def on_odometry(msg):
            if msg.child_frame_id != 'fuzz':  # the detector's
                odometry.append(msg)
                fuzz.last_odometry = msg
        node.create_subscription(Odometry, '/overlapnet/odometry', on_odometry, RELIABLE)
        spin_until(executor, lambda: clouds.get_subscription_count() > 0
                   and len(diagnostics) == 2, 90, 'both nodes', detector)

        def count(name, key):
            return int(diagnostics.get(name, {}).get(key, -1))

        def caught_up(k):
            # every message each node got is in one of its counters; a lost one never is
            g = diagnostics.get('pose_graph', {})
            handled = sum(int(g.get(key, 0)) for key in (
                'bad_odometry_messages', 'bad_loop_messages', 'loops_received',
                'odometry_nodes'))
            to_graph = sum(n for (t, _), n in sent.items() if t != 'cloud')
            clouds_sent = 1 + k + sum(n for (t, _), n in sent.items() if t == 'cloud')
            return (count('detector', 'scans_received') == clouds_sent and handled == to_graph
                    + len(odometry) + max(count('detector', 'loops_published'), 0))

        order = [0, 2, 4, 6, 8, 9, 7, 5, 3, 1]
        stamps = T0 + 0.1 * np.arange(len(order))
        rng = np.random.default_rng(1)
        sent = {}
        rss = {}
        for k, (scan, stamp) in enumerate(zip(order, stamps)):
            clouds.publish(cloud_message(kitti_scans[scan], stamp))
            fuzz.last = stamp
            spin_until(executor, lambda: len(odometry) >= k + 1, 120,
                       f'odometry {k} (have {len(odometry)})', detector)
            # the pose graph has the detector's odometry of this scan before the fuzzer sends
            # odometry stamped after it (else the valid message would arrive out of order)
            spin_until(executor, lambda: caught_up(k), 120, 'the pose graph', detector)
            for name, process in (('detector', detector), ('pose_graph', graph)):
                rss.setdefault(name, []).append(tree_rss_mb(process.pid))
            if k == len(order) - 1:
                break
            in_gap, i = -(-MESSAGES // (len(order) - 1)), -1
            while sum(sent.values()) < in_gap * (k + 1):
                i += 1
                topic = str(rng.choice(['cloud', 'odometry', 'loop'], p=[0.5, 0.25, 0.25]))
                kinds = {'cloud': CLOUD_KINDS, 'odometry': ODOMETRY_KINDS, 'loop': LOOP_KINDS}
                kind = str(rng.choice(kinds[topic]))
                msg = getattr(fuzz, topic)(kind)
                if msg is None or (kind == 'noise' and sent.get(('cloud', 'noise'), 0) >= k):
                    continue  # one noise cloud per gap at most: stamps stay in order
                {'cloud': clouds, 'odometry': odom_pub, 'loop': loop_pub}[topic].publish(msg)
                sent[(topic, kind)] = sent.get((topic, kind), 0) + 1
                executor.spin_once(timeout_sec=0.001)
                if i % 100 == 99:  # both nodes have taken all so far: no DDS history overflows
                    spin_until(executor, lambda: caught_up(k), 120, 'the nodes to catch up',
                               detector)
            if k == 4:  # 10 million real points, once
                big = cloud_message(np.tile(kitti_scans[scan], (81, 1)), stamp + 0.09)
                clouds.publish(big)
                sent[('cloud', 'ten_million')] = 1
            n_clouds = 1 + k + sum(n for (t, _), n in sent.items() if t == 'cloud')
            spin_until(executor, lambda: count('detector', 'scans_received') == n_clouds, 300,
                       f'{n_clouds} clouds received', detector)
            # and the pose graph has the gap's odometry before the next valid scan's (the
            # detector's odometry of it could overtake the fuzzer's: two publishers)
            spin_until(executor, lambda: caught_up(k), 120, 'the gap to be handled', detector)
        n_clouds = len(order) + sum(n for (t, _), n in sent.items() if t == 'cloud')
        unknown = sent.get(('loop', 'unknown_stamp'), 0)
        try:
            spin_until(executor, lambda: count('detector', 'scans_received') == n_clouds
                       and count('detector', 'queue_length') == 0
                       and count('detector', 'odometry_queue_length') == 0
                       and count('pose_graph', 'loops_received') == unknown + count(
                           'detector', 'loops_published'), 120, 'the last messages', detector)
        except BaseException:
            print(f'\nsent {dict(sorted(sent.items()))}, {n_clouds} clouds\n{diagnostics}')
            raise
        deadline = time.monotonic() + 2.5  # the next path (path_period_s 1 s)
        while time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.05)
        for name, process in (('detector', detector), ('pose_graph', graph)):
            assert process.poll() is None, f'{name} died:\n{logs[name].read_text()[-3000:]}'
            rss[name].append(tree_rss_mb(process.pid))
        d, g = diagnostics['detector'], diagnostics['pose_graph']
        print(f'\n{sum(sent.values())} bad messages by kind: {dict(sorted(sent.items()))}')
        print('detector:', {k: v for k, v in d.items() if k.startswith('scans_')})
        print('pose graph:', {k: v for k, v in g.items() if 'bad' in k or 'loops' in k
                              or k in ('odometry_nodes', 'odometry_drift_steps')})
        print('RSS MB after each valid scan, then at the end: ' + ', '.join(
            f'{name} {[round(v) for v in values]}' for name, values in rss.items()))
        code, log = stop(detector, logs['detector'])
        graph_code, graph_log = stop(graph, logs['pose_graph'])
    finally:
        for process in (detector, graph):
            if process.poll() is None:
                process.kill()
        executor.shutdown()
        node.destroy_node()
        rclpy.shutdown(context=context)
    assert code == 0 and graph_code == 0
    assert 'Traceback' not in log and 'Traceback' not in graph_log

    def n(*keys):
        return sum(sent.get(key, 0) for key in keys)
    # Detector: each bad cloud counted by kind; only the valid scans reach the odometry.
    assert int(d['scans_tracked']) - int(d['scans_odometry_rejected']) == len(order)
    assert int(d['scans_odometry_rejected']) == n(('cloud', 'noise'))
    assert int(d['scans_stale_stamp']) == n(('cloud', 'duplicate_stamp'), ('cloud', 'late_stamp'))
    assert int(d['scans_stamp_jump']) == n(('cloud', 'future_stamp'))
    assert int(d['scans_wrong_frame']) == n(('cloud', 'wrong_frame'))
    assert int(d['scans_too_few_points']) == n(('cloud', 'zero_points'), ('cloud', 'all_nan'))
    assert int(d['scans_too_many_points']) + int(d['scans_malformed']) == n(
        ('cloud', 'random_fields'), ('cloud', 'missing_fields'), ('cloud', 'short_data'),
        ('cloud', 'enormous_size'), ('cloud', 'ten_million'))
    assert [stamp_to_seconds(m.header.stamp) for m in odometry] == pytest.approx(
        stamps.tolist(), abs=1e-6)
    # Loops: every one the detector published is true.
    published = [LoopClosure.from_array(m.data) for m in loops
                 if len(m.data) == 48 and np.all(np.isfinite(m.data))
                 and m.data[0] in set(stamps) and np.linalg.eigvalsh(
                     np.reshape(m.data[-36:], (6, 6))).min() >= 0]
    assert len(published) == int(d['loops_published']) >= 3
    for loop in published:
        query = int(np.argmin(np.abs(stamps - loop.t_query)))
        match = int(np.argmin(np.abs(stamps - loop.t_match)))
        check_true_loop(loop, order[query], order[match], kitti)
    # Pose graph: bad messages by kind; the path on the ground truth at the valid stamps.
    assert int(g['bad_odometry_messages']) == n(*(('odometry', k) for k in (
        'nan', 'quaternion', 'backwards')))
    assert int(g['bad_loop_messages']) == n(*(('loop', k) for k in ('size', 'nan', 'not_psd')))
    assert int(g['loops_dropped_unknown_stamp']) == n(('loop', 'unknown_stamp'))
    assert int(g['odometry_nodes']) == len(order) + n(('odometry', 'not_psd'))
    assert int(g['loops_added']) >= 1
    path = paths[-1]
    path_stamps = np.array([stamp_to_seconds(p.header.stamp) for p in path.poses])
    poses = np.array([pose_to_matrix(p.pose) for p in path.poses])
    at = [int(np.argmin(np.abs(path_stamps - s))) for s in stamps]
    for k, scan in enumerate(order):
        shift, _ = pose_error(relative_pose(poses[at[0]], poses[at[k]]),
                              relative_pose(kitti.poses[0], kitti.poses[scan]))
        assert shift < 0.3, (scan, shift)
    # Memory: bounded. From scan 6 on (after the 10-million-point cloud and the first half
    # of the bad messages) it may not keep growing: a 10-scan cache, what DDS and Python keep.
    assert max(rss['detector'][5:]) - rss['detector'][5] < 100, rss
    assert max(rss['pose_graph'][5:]) - rss['pose_graph'][5] < 50, rss
