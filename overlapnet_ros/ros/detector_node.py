"""
ROS 2 node ``detector``: PointCloud2 -> OverlapNet loop closures on ``/loop_closures``.

A thin shell around ``overlapnet_ros.core.detection.detector.LoopDetector``: it converts
messages and wires parameters, nothing else. The cloud callback does the intake (decode +
range images + leg embedding); the odometry thread tracks every scan in order (its queue,
if ever full, thins the waiting scans evenly); the search thread takes tracked scans from a
bounded queue (``core.detection.worker.QueueWorker``: drops the oldest waiting, or the
newest, and skips scans while the odometry has a backlog; all counted). A malformed cloud
is logged, counted and skipped; so is one without a field the model needs (said once). On
SIGINT/SIGTERM the search stops and, with ``persistence_dir``, the cache is written. The
parameters (``ros.detector_parameters``, ``config/detector.yaml``) are declared from the
config models by ``ros.parameters``. Run: ``ros2 run overlapnet_ros detector --ros-args
--params-file config/detector.yaml`` (or ``python -m overlapnet_ros.ros.detector_node``).
"""

from dataclasses import dataclass
import sys
import time

from diagnostic_msgs.msg import DiagnosticArray
from nav_msgs.msg import Odometry
import numpy as np
from overlapnet_ros.core.detection.detector import LoopDetector
from overlapnet_ros.core.detection.scans import EmbeddedScan, TrackedScan
# The node's search thread; test_benchmark_detector imports it from here by this name.
from overlapnet_ros.core.detection.worker import QueueWorker
from overlapnet_ros.core.images.pointcloud import decode_pointcloud2
from overlapnet_ros.core.network.checkpoint import default_weights_path
from overlapnet_ros.ros.detector_messages import (cloud_qos, deskew_times, detector_diagnostics,
                                                  header_problem, LatencyWindow,
                                                  lio_sam_message, loop_marker, model_fields,
                                                  node_values, odometry_message, StampGaps)
from overlapnet_ros.ros.detector_parameters import PARAMETERS
from overlapnet_ros.ros.messages import (loop_closure_to_message, odometry_to_arrays,
                                         stamp_to_seconds)
import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import PointCloud2
from std_msgs.msg import Float64MultiArray
from visualization_msgs.msg import MarkerArray
import yaml

# Clouds skipped at intake, by kind (each a /diagnostics counter scans_<kind>).
REFUSED = ('malformed', 'too_few_points', 'too_many_points', 'intake_errors', 'bad_stamp',
           'stale_stamp', 'stamp_jump', 'wrong_frame', 'missing_fields')


@dataclass
class Intake:
    """A scan on its way to the odometry (embedded) and the search (tracked)."""

    scan: EmbeddedScan | TrackedScan
    frame_id: str
    received: float
    intake_ms: float


class DetectorNode(Node):
    """Subscribe clouds (and odometry), detect loops, publish; see the module docstring."""

    def __init__(self):
        super().__init__('detector')
        self.settings, config = PARAMETERS.declare(self)  # validated, all at once
        s = self.settings
        if config.weights is None and not default_weights_path().is_file():
            raise FileNotFoundError(
                f"weights '' means the shipped default model {default_weights_path()}, which "
                'does not exist yet: train it, or set the weights parameter to a checkpoint')
        self.detector = LoopDetector(config)
        if self.detector.persistence_message:  # restored n scans, or refused a checkpoint
            log = self.get_logger()
            (log.info if self.detector.restored else log.warning)(
                self.detector.persistence_message)
        self.counts = dict.fromkeys(REFUSED + ('received', 'loops_published', 'markers',
                                               'unpublished_at_shutdown', 'yielded',
                                               'follow_only'), 0)
        self.gaps = StampGaps()
        self.latency = {name: LatencyWindow() for name in
                        ('intake', 'search', 'queue_wait', 'odometry', 'heads', 'verify',
                         'follow', 'loop', 'checkpoint')}
        self.frame_id, self.cloud_frame = s.frame_id, None
        reliable = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)
        self.loop_pub = self.create_publisher(Float64MultiArray, s.loop_topic, reliable)
        self.marker_pub = self.create_publisher(MarkerArray, s.markers_topic, 10)
        self.lio_pub = (self.create_publisher(Float64MultiArray, s.lio_sam_topic, reliable)
                        if s.lio_sam_topic else None)
        self.odom_pub = None
        self.diag_pub = self.create_publisher(DiagnosticArray, '/diagnostics', 10)
        source, ready = config.odometry.source, None
        if source == 'internal':
            self.odom_pub = self.create_publisher(Odometry, s.odometry_out_topic, 10)
        elif source == 'topic':
            self.create_subscription(Odometry, s.odometry_topic, self._on_odometry, reliable)
            # Wait for odometry at the scan's stamp, once the stream has started at all.
            ready = self._odometry_covers
        # Two threads: odometry + cache on every scan in order; the search may shed load.
        self.worker = QueueWorker(self._search, s.queue_size, s.drop_policy,
                                  on_error=self._on_search_error, name='loop_search')
        self.tracker = QueueWorker(self._track, s.odometry_queue_size, 'thin', ready,
                                   s.odometry_wait_s, self._on_track_error, 'odometry')
        self.create_subscription(PointCloud2, s.cloud_topic, self._on_cloud,
                                 cloud_qos(s.cloud_reliability, s.cloud_depth))
        self.create_timer(s.diagnostics_period_s, self._publish_diagnostics)
        c = config.selector
        self.get_logger().info(
            f'detector: {s.cloud_topic} -> {s.loop_topic}; odometry {source}, gate {c.gate} '
            f'(p {c.gate_probability:g}, place {c.place_radius_m:g} m), {c.mode} '
            f'(top {c.top_k}), exclude {c.exclude_recent} recent, '
            f'{len(self.detector.cache)} cached scans')

    def _on_cloud(self, msg: PointCloud2):
        """Intake: decode, embed, queue. Never raises: a bad cloud is counted and skipped."""
        start = time.perf_counter()
        self.counts['received'] += 1
        problem = header_problem(msg, self.cloud_frame, self.settings.max_points)
        if problem:  # another sensor's cloud, or an absurd size: not even decoded
            self._skip(*problem)
            return
        try:
            cloud = decode_pointcloud2(msg, semantics=self.detector.needs_semantics)
            if len(cloud.points) < self.settings.min_points:
                self._skip('too_few_points', f'{len(cloud.points)} valid points, fewer than '
                           f'min_points {self.settings.min_points}')
                return
            semantics, problem = model_fields(cloud, self.detector.model_config.channels,
                                              self.settings.label_encoding)
            if problem:  # model and sensor disagree: not malformed, and said once
                self._skip('missing_fields', problem)
                return
            scan = self.detector.embed(cloud.points, stamp_to_seconds(msg.header.stamp),
                                       deskew_times(cloud.times,
                                                    self.detector.config.odometry), semantics)
        except ValueError as error:  # ScanRefused: a stamp out of order or far ahead
            self._skip(getattr(error, 'kind', 'malformed'), str(error))
            return
        except Exception as error:  # never die on one message
            self._skip('intake_errors', f'{type(error).__name__}: {error}')
            return
        intake_ms = 1e3 * (time.perf_counter() - start)
        self.latency['intake'].add(intake_ms)
        self.cloud_frame = msg.header.frame_id  # the first accepted cloud's sets the stream's
        self.gaps.add(scan.stamp)  # accepted stamps only: a far-future one says nothing
        if not self.tracker.submit(Intake(scan, msg.header.frame_id, start, intake_ms)):
            dropped = self.tracker.dropped
            if dropped <= 10 or dropped % 100 == 0:
                self.get_logger().error(
                    f'odometry queue full ({self.settings.odometry_queue_size}): {dropped} '
                    'scans not tracked so far: the odometry has a gap')

    def _track(self, item: Intake):
        """Odometry thread: every scan, in order; then it is offered to the search."""
        tracked = self.detector.track(item.scan)
        self.latency['odometry'].add(tracked.odometry_ms)
        if tracked.rejected:  # neither cached nor searched; the chain goes on
            n = self.detector.counters['odometry_rejected']
            if n <= 20 or n % 100 == 0:
                self.get_logger().warning(f'odometry rejected the scan at {item.scan.stamp:.3f}'
                                          f' s (#{n}): {tracked.rejected}')
            return
        estimate = tracked.odometry
        if not self.context.ok():  # shutting down: tracked and cached, nowhere to publish
            self.counts['unpublished_at_shutdown'] += 1
        elif self.odom_pub is not None and estimate is not None:
            self.odom_pub.publish(odometry_message(
                item.scan.stamp, self.frame_id, item.frame_id, estimate.pose,
                estimate.pose_covariance_ros()))
        if not self.worker.submit(Intake(tracked, item.frame_id, item.received,
                                         item.intake_ms)):
            dropped = self.worker.dropped
            if dropped <= 10 or dropped % 100 == 0:
                self.get_logger().warning(
                    f'search queue full ({self.settings.queue_size}): {dropped} scans not '
                    f'searched so far ({self.settings.drop_policy}; odometry and cache have '
                    'them all)')

    def _on_track_error(self, error: Exception):
        self.get_logger().error(f'odometry failed ({self.tracker.errors} so far): '
                                f'{type(error).__name__}: {error}')

    def _skip(self, kind: str, reason: str):
        self.counts[kind] += 1
        n = self.counts[kind]
        if kind == 'missing_fields':  # the same for every cloud of the stream: once
            if n == 1:
                self.get_logger().error(reason)
        elif n <= 20 or n % 100 == 0:  # every one at first, then a sample
            self.get_logger().warning(f'skipped cloud #{self.counts["received"]} '
                                      f'({kind.replace("_", " ")} #{n}): {reason}')

    def _on_odometry(self, msg: Odometry):
        try:
            stamp, pose, cov = odometry_to_arrays(msg)
        except ValueError as error:
            self.get_logger().warning(f'skipped bad odometry message: {error}')
            return
        if msg.header.frame_id:
            self.frame_id = msg.header.frame_id
        self.detector.odometry.add_message(stamp, pose, cov)

    def _odometry_covers(self, item: Intake) -> bool:
        latest = self.detector.odometry.latest_stamp
        return latest == -np.inf or latest >= item.scan.stamp

    def _search(self, item: Intake):
        """Worker thread: the loop search for one scan, then its messages."""
        start = time.perf_counter()
        self.latency['queue_wait'].add(1e3 * (start - item.received) - item.intake_ms)
        # The odometry first: while search_yield_backlog scans wait for it, only a followed
        # loop is tried (one head, the finest ICP stage in the niced child), no full search.
        behind = 0 < self.settings.search_yield_backlog <= len(self.tracker)
        result = self.detector.search(item.scan, full_search=not behind)
        if behind:  # a followed loop tried (n_evaluated 1), or nothing done at all
            self.counts['follow_only' if result.n_evaluated else 'yielded'] += 1
        self.latency['search'].add(1e3 * (time.perf_counter() - start))
        for stage in ('heads', 'verify'):
            self.latency[stage].add(result.timings_ms.get(stage, 0.0))
        for stage in ('follow', 'checkpoint'):  # only when it ran (in the search's time too)
            if stage in result.timings_ms:
                self.latency[stage].add(result.timings_ms[stage])
        estimate = result.odometry
        loop = result.loop
        if loop is None:
            return
        self.loop_pub.publish(loop_closure_to_message(loop))
        self.counts['loops_published'] += 1
        self.latency['loop'].add(1e3 * (time.perf_counter() - item.received))  # cloud to loop
        if self.lio_pub is not None:
            self.lio_pub.publish(lio_sam_message(loop.t_query, loop.t_match))
        self.get_logger().info(
            f'loop {loop.t_query:.3f} s -> {loop.t_match:.3f} s: overlap {loop.overlap:.2f}, '
            f'yaw {loop.yaw_deg:.1f} deg, fitness {loop.fitness:.2f}, '
            f'|t| {np.linalg.norm(loop.pose[:3, 3]):.2f} m')
        match_pose = self.detector.session_pose(result.match_index)
        if estimate is not None and match_pose is not None:
            self.marker_pub.publish(loop_marker(self.counts['markers'], loop.t_query,
                                                self.frame_id, estimate.pose[:3, 3],
                                                match_pose[:3, 3]))
            self.counts['markers'] += 1

    def _on_search_error(self, error: Exception):
        self.get_logger().error(f'loop search failed ({self.worker.errors} so far): '
                                f'{type(error).__name__}: {error}')

    def _publish_diagnostics(self):
        self.diag_pub.publish(detector_diagnostics(
            self.get_name(), self.get_clock().now().to_msg(), node_values(self, REFUSED),
            REFUSED))

    def close(self) -> str:
        """Track what is waiting, stop both threads, checkpoint (persistence_dir); summary."""
        deadline = time.monotonic() + 10.0  # the embedded scans still waiting get tracked
        while not self.tracker.idle() and time.monotonic() < deadline:
            time.sleep(0.01)
        untracked = self.tracker.stop()
        discarded = self.worker.stop()
        self.detector.close()  # its worker processes
        summary = (f'{self.tracker.processed} scans tracked, {self.worker.processed} '
                   f'searched, {discarded} waiting searches discarded at shutdown')
        if untracked:
            summary += f', {untracked} scans not tracked'
        if self.counts['unpublished_at_shutdown']:  # the signal ended ROS before the drain
            summary += (f" ({self.counts['unpublished_at_shutdown']} tracked after ROS shut "
                        'down: cached, their odometry not published)')
        try:
            folder = self.detector.save()
        except OSError as error:  # a full disk: the last complete checkpoint stays
            return summary + f'; the checkpoint at shutdown failed ({error})'
        if folder is not None:
            config = self.detector.config.model_dump(mode='json')
            (folder / 'detector_config.yaml').write_text(yaml.safe_dump(
                {'detector': config, 'node': self.settings.model_dump()}, sort_keys=False))
            summary += f'; checkpointed {len(self.detector.cache)} cached scans to {folder}'
        return summary


def main(args=None) -> int:
    """Run the node until SIGINT/SIGTERM; save the cache on the way out (persistence_dir)."""
    rclpy.init(args=args)
    node, code = None, 0
    try:
        node = DetectorNode()
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except (ValueError, FileNotFoundError) as error:  # parameters, weights: at start
        print(f'detector: {error}', file=sys.stderr)
        code = 2
    except Exception:
        if rclpy.ok():
            raise
        # A signal shut the context down while starting (rcl raises its own error then).
    finally:
        if node is not None:
            try:
                print(f'detector: {node.close()}', file=sys.stderr)
            except Exception as error:
                print(f'detector: could not save the cache: {error}', file=sys.stderr)
                code = 1
            node.destroy_node()
        rclpy.try_shutdown()
    return code


if __name__ == '__main__':
    sys.exit(main())
