"""
The ``detector`` node in its own process, driven over real DDS on loopback.

The test process publishes real KITTI clouds (KITTI 00 revisits, scans of other
sequences, malformed clouds), or simulator scans with ground-truth odometry, and reads
``/diagnostics``, ``/overlapnet/odometry``, ``/loop_closures`` and its markers; every loop is
checked against the ground truth (overlap, pose). It stops the node with signals and
restarts it on a saved cache.
"""

import json
import os
from pathlib import Path
import signal
import subprocess
import sys
import time

from diagnostic_msgs.msg import DiagnosticArray
from nav_msgs.msg import Odometry
import numpy as np
from overlapnet_ros.core.detection.checkpoints import (CheckpointStore, MANIFEST,
                                                       SEGMENT_PREFIX, SEGMENTS)
from overlapnet_ros.core.detection.feature_cache import FeatureCacheConfig
from overlapnet_ros.core.detection.loop_record import LABEL, LoopClosure
from overlapnet_ros.core.geometry.poses import pose_error, relative_pose
from overlapnet_ros.core.images.ground_truth import overlap_and_yaw
from overlapnet_ros.core.images.pointcloud import encode_xyzi
from overlapnet_ros.core.network.checkpoint import default_weights_path, save_checkpoint
from overlapnet_ros.core.network.model import OverlapNet
from overlapnet_ros.data.kitti import KittiSequence
from overlapnet_ros.data.scan_files import read_scan
from overlapnet_ros.ros.detector_messages import StampGaps
from overlapnet_ros.ros.detector_parameters import PARAMETERS
from overlapnet_ros.ros.messages import (matrix_to_pose, pose_to_matrix, seconds_to_stamp,
                                         stamp_to_seconds)
import pytest
import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions
from scipy.spatial.transform import Rotation
from sensor_msgs.msg import PointCloud2, PointField
from std_msgs.msg import Float64MultiArray
import torch
from visualization_msgs.msg import Marker, MarkerArray
import yaml

ROOT = Path(__file__).resolve().parents[1]
DOMAIN = 73
T0 = 1700000000.0  # epoch-sized stamps, as a live robot sends them
RELIABLE = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)


def node_env():
    return dict(os.environ, ROS_DOMAIN_ID=str(DOMAIN), ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST',
                AMENT_PREFIX_PATH=sys.prefix, PYTHONUNBUFFERED='1')


def start_node(log_path, *params):
    """Start the node with the shipped params file and overrides; output goes to log_path."""
    args = [sys.executable, '-m', 'overlapnet_ros.ros.detector_node', '--ros-args',
            '--params-file', str(ROOT / 'config' / 'detector.yaml')]
    for param in params:
        args += ['-p', param]
    with open(log_path, 'w') as log:  # a file, not a pipe: a full pipe would block the node
        return subprocess.Popen(args, env=node_env(), stdout=log, stderr=subprocess.STDOUT)


def stop(process, log_path, sig=signal.SIGINT):
    """Signal the node, wait for it; returns (exit code, its output)."""
    if process.poll() is None:
        process.send_signal(sig)
    try:
        process.wait(timeout=60)
    except subprocess.TimeoutExpired:
        process.kill()
        process.wait()
    return process.returncode, Path(log_path).read_text()


@pytest.fixture
def ros(monkeypatch):
    monkeypatch.setenv('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    context = rclpy.Context()
    rclpy.init(context=context, domain_id=DOMAIN, signal_handler_options=SignalHandlerOptions.NO)
    node = rclpy.create_node('detector_test', context=context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    yield node, executor
    executor.shutdown()
    node.destroy_node()
    rclpy.shutdown(context=context)


@pytest.fixture(scope='module')
def random_weights(tmp_path_factory):
    """Write a checkpoint of an untrained OverlapNet: the pipeline runs, scores are arbitrary."""
    torch.manual_seed(0)
    return save_checkpoint(tmp_path_factory.mktemp('weights') / 'random.pt', OverlapNet())


@pytest.fixture(scope='module')
def kitti(kitti_dir):
    """KITTI 00 scans 0-9 with their LiDAR poses (from poses.txt and calib.txt)."""
    return KittiSequence(kitti_dir)


@pytest.fixture(scope='module')
def kitti_scans(kitti):
    return [kitti[i] for i in range(len(kitti))]


def spin_until(executor, predicate, timeout_s, what, process=None):
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            pytest.fail(f'timed out after {timeout_s} s waiting for {what}')
        if process is not None and process.poll() is not None:
            pytest.fail(f'the node exited with {process.returncode} while waiting for {what}')
        executor.spin_once(timeout_sec=0.02)


def cloud_message(points, stamp, frame_id='velodyne', labels=None):
    """Build an rclpy PointCloud2 of (N, 4) x, y, z, intensity float32 (+ uint32 label)."""
    encoded = encode_xyzi(points, labels)
    msg = PointCloud2(height=encoded['height'], width=encoded['width'],
                      point_step=encoded['point_step'], row_step=encoded['row_step'],
                      is_bigendian=False, is_dense=True, data=encoded['data'])
    msg.fields = [PointField(name=f.name, offset=f.offset, datatype=f.datatype, count=f.count)
                  for f in encoded['fields']]
    msg.header.stamp, msg.header.frame_id = seconds_to_stamp(stamp), frame_id
    return msg


def malformed_clouds(points, stamp):
    """(defect the node must name, message): each fails to decode in its own way."""
    no_z = cloud_message(points, stamp)
    no_z.fields = [f for f in no_z.fields if f.name != 'z']
    short = cloud_message(points, stamp)
    short.data = bytes(short.data[:len(short.data) // 2])
    bad_type = cloud_message(points, stamp)
    bad_type.fields[0].datatype = 42
    narrow = cloud_message(points, stamp)
    narrow.point_step, narrow.row_step = 8, 8 * narrow.width
    return [('no z field', no_z), ('fewer than', short), ('unknown datatype code 42', bad_type),
            ('point_step 8 is smaller', narrow)]


class Listener:
    """The test side of the node's topics: diagnostics, odometry, loops, markers."""

    def __init__(self, node, cloud_reliability=ReliabilityPolicy.BEST_EFFORT):
        self.diagnostics, self.odometry, self.loops, self.markers = [], [], [], []
        self.cloud_pub = node.create_publisher(PointCloud2, '/points', RELIABLE)
        self.odom_pub = node.create_publisher(Odometry, '/odometry', RELIABLE)
        node.create_subscription(DiagnosticArray, '/diagnostics', self.diagnostics.append, 10)
        node.create_subscription(Odometry, '/overlapnet/odometry', self.odometry.append, 100)
        node.create_subscription(Float64MultiArray, '/loop_closures', self.loops.append,
                                 RELIABLE)
        node.create_subscription(MarkerArray, '/loop_closures/markers', self.markers.append,
                                 100)

    def values(self) -> dict:
        if not self.diagnostics:
            return {}
        return {kv.key: kv.value for kv in self.diagnostics[-1].status[0].values}

    def count(self, key) -> int:
        return int(self.values().get(key, -1))

    def wait_ready(self, executor, process):
        spin_until(executor, lambda: self.cloud_pub.get_subscription_count() > 0
                   and self.diagnostics, 60, 'the node', process)

    def publish_and_wait(self, executor, msg, key, process, timeout_s=60):
        """Publish a cloud and wait until the counter ``key`` has grown by one."""
        before = self.count(key)
        self.cloud_pub.publish(msg)
        spin_until(executor, lambda: self.count(key) > before, timeout_s, f'{key} > {before}',
                   process)


def shipped_model():
    """Return the shipped model's path (the loop tests check behaviour, not its numbers)."""
    if not default_weights_path().is_file():
        pytest.skip(f'default model not trained yet ({default_weights_path()} missing)')
    return default_weights_path()


def check_true_loop(loop, query_scan, match_scan, kitti):
    """Assert that a loop between two KITTI 00 scans is true and has the true pose."""
    overlap, _ = overlap_and_yaw(kitti[query_scan], kitti.poses[query_scan], kitti[match_scan],
                                 kitti.poses[match_scan])
    truth = relative_pose(kitti.poses[match_scan], kitti.poses[query_scan])
    shift, angle = pose_error(loop.pose, truth)
    assert overlap > 0.3, (query_scan, match_scan, overlap)
    assert shift < 0.3 and angle < 2.0, (query_scan, match_scan, shift, angle)


def test_node_skips_malformed_clouds_publishes_odometry_and_closes_true_loops(
        ros, tmp_path, kitti_scans, kitti):
    """
    KITTI 00: the even scans 0-8 out, the odd scans 9-1 back, malformed clouds in between.

    Every way-back scan is a real revisit of the way out, 0.7-1.4 m from the nearest scan
    there, each cloud its own (nothing is published twice). Shipped model, default
    min_overlap and top_k, KISS-ICP odometry (checked against the ground truth) and the
    default gate (position, p 0.997, 7.5 m place extent: a 1 m revisit passes however tight
    KISS-ICP's covariance is). Every loop must be true, its pose within 0.3 m / 2 deg of
    poses.txt's.
    """
    node, executor = ros
    log_path = tmp_path / 'node.log'
    process = start_node(log_path, f'weights:={shipped_model()}', 'diagnostics_period_s:=0.1',
                         'exclude_recent:=3', 'cloud_reliability:=reliable')
    try:
        io = Listener(node)
        io.wait_ready(executor, process)
        order = [0, 2, 4, 6, 8, 9, 7, 5, 3, 1]
        stamps = T0 + 0.1 * np.arange(len(order))
        defects = malformed_clouds(kitti_scans[0], T0)
        for k, (scan, stamp) in enumerate(zip(order, stamps)):
            io.publish_and_wait(executor, cloud_message(kitti_scans[scan], stamp),
                                'scans_searched', process)
            if k in (1, 3, 5, 7):  # stamped as the scan before: no gap in the stamps
                defect = malformed_clouds(kitti_scans[0], stamp)[k // 2][1]
                io.publish_and_wait(executor, defect, 'scans_malformed', process)
        spin_until(executor, lambda: len(io.odometry) == len(order)
                   and io.count('loops_published') == len(io.loops) == len(io.markers), 20,
                   'all messages')
        values = io.values()
        assert process.poll() is None, 'the node died'
        assert values['scans_received'] == str(len(order) + len(defects))
        assert values['scans_malformed'] == str(len(defects))
        assert values['scans_searched'] == str(len(order))
        assert values['scans_dropped_load'] == '0' and values['scans_missed_upstream'] == '0'
        assert io.diagnostics[-1].status[0].level == b'\x01'  # WARN: clouds were skipped
        assert io.diagnostics[-1].status[0].message == f'{len(defects)} clouds skipped'
        for key in ('intake_ms_p50', 'intake_ms_p95', 'intake_ms_max', 'search_ms_p50',
                    'search_ms_p95', 'search_ms_max', 'heads_ms_max', 'verify_ms_max'):
            assert float(values[key]) > 0, key
        # memory by process: the node holds the model (> 100 MB), each child its library
        assert float(values['rss_mb']) > 100
        assert 20 < float(values['rss_mb_odometry_process']) < float(values['rss_mb'])
        assert 20 < float(values['rss_mb_verification_process']) < float(values['rss_mb'])
        assert 10 < float(values['heap_in_use_mb']) < float(values['rss_mb'])

        # Odometry: KISS-ICP on the real scans, against KITTI's ground truth.
        assert [stamp_to_seconds(m.header.stamp) for m in io.odometry] == pytest.approx(
            stamps.tolist(), abs=1e-6)
        assert {m.header.frame_id for m in io.odometry} == {'odom'}
        assert {m.child_frame_id for m in io.odometry} == {'velodyne'}
        poses = np.array([pose_to_matrix(m.pose.pose) for m in io.odometry])
        for k, scan in enumerate(order):
            shift, _ = pose_error(relative_pose(poses[0], poses[k]),
                                  relative_pose(kitti.poses[0], kitti.poses[scan]))
            assert shift < 0.3, (scan, shift)
        covariances = np.array([m.pose.covariance for m in io.odometry]).reshape(-1, 6, 6)
        assert np.all(np.linalg.eigvalsh(covariances[1:]).min(axis=1) > 0)
        assert covariances[4, 0, 0] > covariances[1, 0, 0]  # it grows along the path

        # Loops: real revisits, checked against the ground truth.
        assert values['icp_accepted'] == str(len(io.loops))
        revisits = set()
        for msg in io.loops:
            assert (msg.layout.dim[0].label, msg.layout.dim[0].size,
                    msg.layout.dim[0].stride) == (LABEL, 48, 48)
            loop = LoopClosure.from_array(msg.data)
            query = int(np.argmin(np.abs(stamps - loop.t_query)))
            match = int(np.argmin(np.abs(stamps - loop.t_match)))
            assert query - match > 3
            check_true_loop(loop, order[query], order[match], kitti)
            if query >= 5:
                revisits.add(query)
        assert len(revisits) >= 3, log_path.read_text()  # of the 5 way-back scans
        assert len(io.markers) == len(io.loops)
        for marker, msg in zip(io.markers, io.loops):
            line, loop = marker.markers[0], LoopClosure.from_array(msg.data)
            assert line.type == Marker.LINE_LIST and line.header.frame_id == 'odom'
            assert stamp_to_seconds(line.header.stamp) == pytest.approx(loop.t_query, abs=1e-6)
            query = int(np.argmin(np.abs(stamps - loop.t_query)))
            match = int(np.argmin(np.abs(stamps - loop.t_match)))
            ends = np.array([[p.x, p.y, p.z] for p in line.points])
            np.testing.assert_allclose(ends, poses[[query, match], :3, 3], atol=1e-6)

        # A burst: whatever the queue does, every received cloud is accounted for.
        for k in range(10):
            io.cloud_pub.publish(cloud_message(kitti_scans[k], stamps[-1] + 0.1 * (k + 1)))
        spin_until(executor, lambda: io.values()['queue_length'] == '0'
                   and io.count('scans_received') == io.count('scans_malformed')
                   + io.count('scans_searched') + io.count('scans_dropped_load')
                   and io.count('scans_received') > len(order) + len(defects), 60,
                   'the burst to be accounted for', process)
        code, log = stop(process, log_path)
    finally:
        if process.poll() is None:
            process.kill()
    assert code == 0, log
    for reason, _ in defects:
        assert reason in log
    assert 'Traceback' not in log


# Scans of other KITTI sequences, never near KITTI 00's first 10: the frames of 01-10 that
# the shipped model scored highest against them (predicted overlap up to 0.48, above the
# default min_overlap), so that the verification, not the network alone, must refuse them.
FOREIGN_SCANS = ('01/velodyne/000000.bin', '04/velodyne/000005.bin', '08/velodyne/000009.bin',
                 '10/velodyne/000009.bin')


def test_revisits_close_true_loops_and_scans_of_elsewhere_close_none(
        ros, tmp_path, kitti_scans, kitti, kitti_dir):
    """
    KITTI 00 even scans 0-8, four scans of other sequences, then the odd scans 9-1.

    No odometry prior (odometry_source none): every scan more than exclude_recent (3) back
    is a candidate, the foreign scans included, so only the network (shipped model, default
    min_overlap) and the ICP verification decide. Every revisit of the way out must close a
    true loop with the ground-truth pose, and no loop may start or end at a foreign scan.
    """
    foreign = [read_scan(kitti_dir.parent / name) for name in FOREIGN_SCANS]
    stream = ([('00', s) for s in (0, 2, 4, 6, 8)] + [('foreign', k) for k in range(4)]
              + [('00', s) for s in (9, 7, 5, 3, 1)])
    stamps = T0 + 0.1 * np.arange(len(stream))
    node, executor = ros
    log_path = tmp_path / 'node.log'
    process = start_node(log_path, f'weights:={shipped_model()}', 'odometry_source:=none',
                         'exclude_recent:=3', 'cloud_reliability:=reliable',
                         'diagnostics_period_s:=0.1')
    try:
        io = Listener(node)
        io.wait_ready(executor, process)
        for (source, index), stamp in zip(stream, stamps):
            points = kitti_scans[index] if source == '00' else foreign[index]
            io.publish_and_wait(executor, cloud_message(points, stamp), 'scans_searched',
                                process)
        spin_until(executor, lambda: io.count('loops_published') == len(io.loops), 20,
                   'the loops', process)
        values = io.values()
        code, log = stop(process, log_path)
    finally:
        if process.poll() is None:
            process.kill()
    assert code == 0, log
    # Every foreign scan was scored: as a query against the earlier scans, and as a
    # candidate of every later one.
    eligible = sum(max(0, k - 3) for k in range(len(stream)))
    assert values['candidates_gated'] == values['heads_evaluated'] == str(eligible)
    assert values['scans_searched'] == str(len(stream))
    assert not io.odometry and not io.markers  # no odometry: nothing to draw
    found = {}
    for msg in io.loops:
        loop = LoopClosure.from_array(msg.data)
        query = int(np.argmin(np.abs(stamps - loop.t_query)))
        match = int(np.argmin(np.abs(stamps - loop.t_match)))
        assert stream[query][0] == stream[match][0] == '00', (
            f'false loop {stream[query]} -> {stream[match]}\n{log}')
        check_true_loop(loop, stream[query][1], stream[match][1], kitti)
        found[stream[query][1]] = stream[match][1]
    print(f'\nloops (KITTI 00 scan -> scan): {found}')
    assert len(set(found) & {9, 7, 5, 3, 1}) >= 4, log  # the revisits, bar one at most


def test_a_burst_sheds_searches_but_the_odometry_and_cache_get_every_scan(
        ros, tmp_path, kitti_scans, kitti):
    """
    Ten KITTI 00 clouds published at once into a search queue of one (issue 11).

    The search (no gate, three ICP tries a scan) cannot keep up and drops scans, counted;
    the odometry takes every scan in order: ten /overlapnet/odometry messages whose poses
    follow KITTI's ground truth within 0.3 m (no gap in the chain), and ten cache entries.
    """
    node, executor = ros
    log_path = tmp_path / 'node.log'
    process = start_node(log_path, f'weights:={shipped_model()}', 'diagnostics_period_s:=0.1',
                         'cloud_reliability:=reliable', 'queue_size:=1', 'gate:=none',
                         'exclude_recent:=0', 'verify_top:=3', 'min_overlap:=0.0',
                         'cache.keyframe_distance_m:=0.0', 'cache.keyframe_angle_deg:=0.0')
    try:
        io = Listener(node)
        io.wait_ready(executor, process)
        stamps = T0 + 0.1 * np.arange(len(kitti_scans))
        for scan, stamp in zip(kitti_scans, stamps):
            io.cloud_pub.publish(cloud_message(scan, stamp))
        spin_until(executor, lambda: len(io.odometry) == len(stamps)
                   and io.count('scans_searched') + io.count('scans_dropped_load')
                   == len(stamps) and io.count('queue_length') == 0, 120, 'every scan',
                   process)
        values = io.values()
        code, log = stop(process, log_path)
    finally:
        if process.poll() is None:
            process.kill()
    assert code == 0, log
    print(f"\nsearched {values['scans_searched']}, dropped {values['scans_dropped_load']}")
    assert values['scans_tracked'] == values['cache_entries'] == str(len(stamps))
    assert values['scans_dropped_odometry'] == '0' and values['scans_missed_upstream'] == '0'
    assert int(values['scans_dropped_load']) >= 1
    assert [stamp_to_seconds(m.header.stamp) for m in io.odometry] == pytest.approx(
        stamps.tolist(), abs=1e-6)
    poses = np.array([pose_to_matrix(m.pose.pose) for m in io.odometry])
    for k in range(len(stamps)):
        shift, _ = pose_error(relative_pose(poses[0], poses[k]),
                              relative_pose(kitti.poses[0], kitti.poses[k]))
        assert shift < 0.3, (k, shift)
    assert f'{len(stamps)} scans tracked' in log


def test_sigint_saves_the_cache_and_a_restart_resumes_it(ros, tmp_path, kitti_scans, kitti):
    node, executor = ros
    cache_dir, log_path = tmp_path / 'cache', tmp_path / 'node.log'
    params = (f'weights:={shipped_model()}', f'persistence_dir:={cache_dir}',
              'diagnostics_period_s:=0.1', 'exclude_recent:=0', 'verify_top:=3',
              'cloud_reliability:=reliable')
    first_stamps = T0 + 0.1 * np.arange(3)
    process = start_node(log_path, *params)
    try:
        io = Listener(node)
        io.wait_ready(executor, process)
        for k, stamp in enumerate(first_stamps):
            io.publish_and_wait(executor, cloud_message(kitti_scans[3 * k], stamp),
                                'scans_searched', process)
        code, log = stop(process, log_path)
    finally:
        if process.poll() is None:
            process.kill()
    assert code == 0, log
    folder = CheckpointStore(cache_dir).latest()
    assert f'checkpointed 3 cached scans to {folder}' in log
    cache = checkpointed_cache(cache_dir)
    np.testing.assert_allclose(cache.stamps, first_stamps)
    used = yaml.safe_load((folder / 'detector_config.yaml').read_text())
    assert used['detector']['persistence_dir'] == str(cache_dir)

    log_path = tmp_path / 'node2.log'
    process = start_node(log_path, *params)
    try:
        io = Listener(node)
        spin_until(executor, lambda: io.values().get('cache_session') == '1'
                   and io.cloud_pub.get_subscription_count() > 0, 60, 'the restart', process)
        assert io.values()['cache_entries'] == '3'
        # Scan 5, new: the first run's scans 0, 3, 6 (within 4.3 m of it) are candidates,
        # ungated across sessions; the loop must be a true one into that first run.
        io.publish_and_wait(executor, cloud_message(kitti_scans[5], T0 + 10.0),
                            'scans_searched', process)
        assert io.values()['cache_entries'] == '4'
        spin_until(executor, lambda: io.loops, 10, 'a loop into the first session', process)
        loop = LoopClosure.from_array(io.loops[0].data)
        assert loop.t_query == pytest.approx(T0 + 10.0)
        match = int(np.argmin(np.abs(first_stamps - loop.t_match)))
        assert abs(first_stamps[match] - loop.t_match) < 1e-6
        check_true_loop(loop, 5, 3 * match, kitti)
        assert not io.markers  # no line between two odometry frames
        code, log = stop(process, log_path, signal.SIGTERM)
    finally:
        if process.poll() is None:
            process.kill()
    assert code == 0, log
    assert f'restored 3 cached scans from {folder}' in log
    assert len(checkpointed_cache(cache_dir)) == 4


def test_a_checkpoint_that_fails_at_shutdown_is_said_and_the_last_one_stays(
        ros, tmp_path, kitti_scans):
    node, executor = ros
    cache_dir, log_path = tmp_path / 'cache', tmp_path / 'node.log'
    process = start_node(log_path, f'weights:={shipped_model()}', f'persistence_dir:={cache_dir}',
                         'checkpoint_every_scans:=2', 'diagnostics_period_s:=0.1',
                         'cloud_reliability:=reliable')
    try:
        io = Listener(node)
        io.wait_ready(executor, process)
        for k in range(3):
            io.publish_and_wait(executor, cloud_message(kitti_scans[3 * k], T0 + 0.1 * k),
                                'scans_searched', process)
        assert io.values()['checkpoints'] == '1'  # after the first two scans
        # The next segment's path taken by a folder: its write fails (an OSError, even for
        # root, where a read-only folder would not be), as on a full disk.
        (cache_dir / SEGMENTS / f'{SEGMENT_PREFIX}000002.npz').mkdir()
        code, log = stop(process, log_path)
    finally:
        if process.poll() is None:
            process.kill()
    assert code == 0, log
    assert '3 scans tracked' in log and 'the checkpoint at shutdown failed' in log, log
    assert CheckpointStore(cache_dir).latest().name == 'checkpoint-000001'
    assert len(checkpointed_cache(cache_dir)) == 2  # the last complete checkpoint


def checkpointed_cache(root: Path):
    """Read the feature cache of the newest checkpoint under root, by the model it names."""
    store = CheckpointStore(root)
    manifest = json.loads((store.latest() / MANIFEST).read_text())
    return store.read(FeatureCacheConfig(), manifest['fingerprint'],
                      tuple(manifest['feature_shape'])).cache


def sim_odometry(seq, index, step_sigmas):
    """Ground-truth pose of scan ``index`` with the covariance of a random-walk drift."""
    msg = Odometry()
    msg.header.stamp = seconds_to_stamp(T0 + seq.timestamps[index])
    msg.header.frame_id, msg.child_frame_id = 'map', 'lidar'
    msg.pose.pose = matrix_to_pose(seq.poses[index])
    msg.pose.covariance = (index * np.diag(np.square(step_sigmas))).ravel().tolist()
    return msg


def test_loop_found_over_dds_is_a_true_loop(ros, tmp_path):
    """
    Simulator seed 0: the revisit of scans 30-50 by scans 620-640 in the other lane (3.5 m).

    Ground-truth odometry for every scan 0-640 goes out on /odometry with the covariance of
    a 0.1 m / 0.002 rad per-scan random walk (so the gate spans several metres there);
    only the clouds of the two stretches are published, so a revisit is 18-30 stream scans
    back: exclude_recent 10 (10 m back along the road is 30 sigma away, outside the gate),
    max_candidates 5 keep the test short. Every loop must be a true one (ground-truth
    overlap > 0.3) with its pose within 0.3 m / 2 deg of the truth.
    """
    if not default_weights_path().is_file():
        pytest.skip(f'default model not trained yet ({default_weights_path()} missing)')
    check_simulated_loop(ros, tmp_path, default_weights_path())


def check_simulated_loop(ros, tmp_path, weights, *params):
    """Run the scenario of ``test_loop_found_over_dds_is_a_true_loop``: weights, params."""
    from overlapnet_ros.data.simulator import SimulatedSequence, SimulatorConfig
    seq = SimulatedSequence(SimulatorConfig(seed=0))
    first = list(range(30, 51))
    published = first + list(range(620, 641))
    node, executor = ros
    log_path = tmp_path / 'node.log'
    process = start_node(log_path, f'weights:={weights}', 'odometry_source:=topic',
                         'cloud_reliability:=reliable',
                         'exclude_recent:=10', 'max_candidates:=5', 'queue_size:=100',
                         'search_yield_backlog:=0',  # every scan searched, however slow
                         'diagnostics_period_s:=0.2', *params)
    try:
        io = Listener(node)
        spin_until(executor, lambda: io.odom_pub.get_subscription_count() > 0
                   and io.cloud_pub.get_subscription_count() > 0 and io.diagnostics, 60,
                   'the node', process)
        sigmas = [0.1, 0.1, 0.1, 0.002, 0.002, 0.002]
        for index in range(published[-1] + 1):
            if index % 50 == 0:  # stay within the history depths (100) of both sides
                spin_until(executor, lambda: io.count('odometry_messages') >= index - 50, 30,
                           'the odometry', process)
            io.odom_pub.publish(sim_odometry(seq, index, sigmas))
        spin_until(executor, lambda: io.count('odometry_messages') == published[-1] + 1, 30,
                   'the odometry', process)
        for k, index in enumerate(published):
            msg = cloud_message(seq[index], T0 + seq.timestamps[index], 'lidar')
            # Stay within the node's input depth (5): a full reader history drops even
            # reliable samples.
            spin_until(executor, lambda: io.count('scans_received') >= k - 2, 60,
                       'the intake', process)
            io.cloud_pub.publish(msg)
        spin_until(executor, lambda: io.count('scans_searched') == len(published), 240,
                   'every scan to be searched', process)
        # A marker follows its loop: wait for both before the node stops.
        spin_until(executor, lambda: len(io.loops) == io.count('loops_published')
                   == len(io.markers), 10, 'the loops and their markers')
        values = io.values()
        code, log = stop(process, log_path)
    finally:
        if process.poll() is None:
            process.kill()
    assert code == 0, log
    assert values['scans_dropped_load'] == '0' and values['scans_without_odometry'] == '0'
    search_p50, search_p95 = values['search_ms_p50'], values['search_ms_p95']
    print(f'\n{len(io.loops)} loops from {len(published)} scans; search p50 {search_p50} ms, '
          f'p95 {search_p95} ms')
    assert len(io.loops) >= 5, log
    for msg in io.loops:
        loop = LoopClosure.from_array(msg.data)
        query = int(round((loop.t_query - T0) * 10))
        match = int(round((loop.t_match - T0) * 10))
        overlap, _ = overlap_and_yaw(seq[query], seq.poses[query], seq[match], seq.poses[match])
        truth = relative_pose(seq.poses[match], seq.poses[query])
        error = np.linalg.inv(truth) @ loop.pose
        angle = np.degrees(Rotation.from_matrix(error[:3, :3]).magnitude())
        print(f'loop {query} -> {match}: ground-truth overlap {overlap:.2f}, error '
              f'{np.linalg.norm(error[:3, 3]):.3f} m, {angle:.2f} deg')
        assert query in published[len(first):] and match in first
        assert overlap > 0.3
        assert np.linalg.norm(error[:3, 3]) < 0.3 and angle < 2.0
    assert len(io.markers) == len(io.loops)
    assert io.markers[0].markers[0].header.frame_id == 'map'  # the odometry's frame


def run_to_exit(tmp_path, *params):
    """Start the node, wait for it to exit; returns (exit code, output)."""
    process = start_node(tmp_path / 'node.log', *params)
    try:
        process.wait(timeout=60)
    finally:
        if process.poll() is None:
            process.kill()
    return process.returncode, (tmp_path / 'node.log').read_text()


def test_invalid_parameters_stop_the_node_naming_each_one(tmp_path):
    code, out = run_to_exit(tmp_path, 'mode:=foo', 'top_k:=0', 'odometry_source:=bar',
                            'queue_size:=0', 'verification.min_fitness:=2.0')
    assert code == 2, out
    for message in ("mode: Input should be 'best_overlap' or 'cov_nearest_of_top_k' "
                    "(got 'foo')", 'top_k: Input should be greater than 0 (got 0)',
                    "odometry_source: Input should be 'internal', 'topic' or 'none'",
                    'queue_size: Input should be greater than or equal to 1',
                    'verification.min_fitness: Input should be less than or equal to 1'):
        assert message in out


@pytest.mark.parametrize('param, message', [
    ('tpo_k:=3', 'unknown parameter(s): tpo_k'),
    ('weights:=/nonexistent/model.pt', 'weights file not found: /nonexistent/model.pt'),
])
def test_unknown_parameters_and_missing_weights_stop_the_node(param, message, tmp_path):
    code, out = run_to_exit(tmp_path, param)
    assert code == 2, out
    assert message in out


def test_missing_weights_file_is_named(tmp_path):
    missing = tmp_path / 'nowhere' / 'model.pt'
    code, out = run_to_exit(tmp_path, f'weights:={missing}')
    assert code == 2, out
    assert str(missing) in out


def test_default_qos_and_sigterm(ros, tmp_path, random_weights):
    """Sensor-data (best effort) cloud input, RELIABLE loops; SIGTERM ends it cleanly."""
    node, executor = ros
    log_path = tmp_path / 'node.log'
    process = start_node(log_path, f'weights:={random_weights}', 'lio_sam_topic:=/lio_loop')
    try:
        spin_until(executor, lambda: node.get_subscriptions_info_by_topic('/points')
                   and node.get_publishers_info_by_topic('/loop_closures')
                   and node.get_publishers_info_by_topic('/lio_loop'), 60, 'the node', process)
        cloud = node.get_subscriptions_info_by_topic('/points')[0].qos_profile
        loops = node.get_publishers_info_by_topic('/loop_closures')[0].qos_profile
        assert cloud.reliability == ReliabilityPolicy.BEST_EFFORT
        assert loops.reliability == ReliabilityPolicy.RELIABLE
        assert not node.get_publishers_info_by_topic('/odometry')
        assert node.get_publishers_info_by_topic('/overlapnet/odometry')
        code, log = stop(process, log_path, signal.SIGTERM)
    finally:
        if process.poll() is None:
            process.kill()
    assert code == 0, log
    assert '0 scans tracked, 0 searched' in log


def test_an_all_cues_model_reads_labels_and_names_the_fields_clouds_lack(ros, tmp_path, kitti):
    """Real SemanticKITTI-labelled clouds are searched; unlabelled ones are said once."""
    from overlapnet_ros.core.images.channels import SemanticPCA
    from overlapnet_ros.core.network.checkpoint import load_checkpoint
    from overlapnet_ros.training.inputs import widen_model
    pca = SemanticPCA.fit(np.eye(20)[np.arange(100) % 20])
    wide = widen_model(load_checkpoint(shipped_model()),
                       ('range', 'normal', 'semantic', 'intensity'), pca)
    weights = save_checkpoint(tmp_path / 'all_cues.pt', wide)
    node, executor = ros
    listener = Listener(node)
    log_path = tmp_path / 'node.log'
    process = start_node(log_path, f'weights:={weights}', 'exclude_recent:=2',
                         'cloud_reliability:=reliable')
    try:
        listener.wait_ready(executor, process)
        for i in range(3):  # no label field: counted apart, not malformed
            listener.publish_and_wait(executor, cloud_message(kitti[i], T0 + 0.1 * i),
                                      'scans_missing_fields', process)
        for i in range(6):
            points, labels = kitti.labelled(i)
            listener.publish_and_wait(executor, cloud_message(points, T0 + 1 + 0.1 * i,
                                                              labels=labels),
                                      'scans_tracked', process)
        spin_until(executor, lambda: listener.count('scans_searched') == 6, 60,
                   'six searches', process)
        values = listener.values()
        code, log = stop(process, log_path)
    finally:
        if process.poll() is None:
            process.kill()
    assert code == 0, log
    assert int(values['scans_missing_fields']) == 3 and int(values['scans_malformed']) == 0
    assert int(values['heads_evaluated']) > 0
    assert log.count('its clouds need the field(s)') == 1, log
    assert 'label (integer) or probabilities' in log and "'intensity', 'x', 'y', 'z'" in log


def flatten(tree, prefix=''):
    for key, value in tree.items():
        if isinstance(value, dict):
            yield from flatten(value, f'{prefix}{key}.')
        else:
            yield f'{prefix}{key}', value


def test_params_file_lists_every_parameter_with_its_default():
    params = yaml.safe_load((ROOT / 'config' / 'detector.yaml').read_text())
    params = dict(flatten(params['detector']['ros__parameters']))
    table = {p.name: p for p in PARAMETERS}
    assert set(params) == set(table)
    for name, value in params.items():
        assert value == table[name].default, name
        assert table[name].description, name
    for name in ('cloud_topic', 'odometry_source', 'odometry_topic', 'loop_topic',
                 'exclude_recent', 'gate_probability', 'top_k', 'min_overlap', 'mode', 'weights',
                 'device', 'lio_sam_topic', 'persistence_dir', 'queue_size'):
        assert name in params
    node, config = PARAMETERS.validate(params)
    assert config.weights is None and config.persistence_dir is None
    assert config.cache.max_entries is None and config.selector.max_candidates is None
    node, config = PARAMETERS.validate(dict(params, top_k=7, mode='best_overlap',
                                            **{'cache.max_entries': 500}))
    assert (config.selector.top_k, config.selector.mode, config.cache.max_entries) == (
        7, 'best_overlap', 500)


def test_stamp_gaps_count_clouds_lost_upstream():
    gaps = StampGaps()
    stamps = [0.1 * k for k in range(10)] + [1.3, 1.4] + [0.0, 0.1]  # 3 lost, then a loop
    assert [gaps.add(t) for t in stamps][10] == 3
    assert gaps.missed == 3
