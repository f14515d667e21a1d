"""
ROS 2 node ``detector``: PointCloud2 -> OverlapNet loop closures on ``/loop_closures``.

A thin shell around ``overlapnet_ros.core.detection.detector.LoopDetector``. The cloud
callback does the intake (decode + range images + leg embedding) and hands the scan to a
worker thread through a bounded queue (when full, the oldest waiting scan is dropped and
counted, or the newest with ``drop_policy: drop_newest``); the worker runs the loop search
in scan order and publishes. A malformed cloud is logged, counted and skipped. On
SIGINT/SIGTERM the worker stops and, with ``persistence_dir``, the feature cache is written
so that a restart resumes.
Run: ``ros2 run overlapnet_ros detector --ros-args --params-file config/detector.yaml`` (or
``python -m overlapnet_ros.ros.detector_node``). Parameters: see ``config/detector.yaml``.
"""

from collections import deque
from dataclasses import dataclass
import sys
import threading
import time
import typing
from typing import Literal

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from nav_msgs.msg import Odometry
import numpy as np
from overlapnet_ros.core.detection.detector import DetectorConfig, EmbeddedScan, LoopDetector
from overlapnet_ros.core.images.pointcloud import decode_pointcloud2
from overlapnet_ros.core.network.checkpoint import default_weights_path
from overlapnet_ros.ros.detector_messages import (cloud_qos, LatencyWindow, lio_sam_message,
                                                  loop_marker, odometry_message, StampGaps)
from overlapnet_ros.ros.messages import (diagnostic_status, loop_closure_to_message,
                                         odometry_to_arrays, stamp_to_seconds)
from pydantic import BaseModel, ConfigDict, Field, ValidationError
from rcl_interfaces.msg import ParameterDescriptor
import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import PointCloud2
from std_msgs.msg import Float64MultiArray
from visualization_msgs.msg import MarkerArray
import yaml

_STANDARD_PARAMETERS = ('use_sim_time', 'start_type_description_service')
# Short ROS names for the DetectorConfig fields users set most; the rest keep dotted paths.
ALIASES = {'odometry_source': 'odometry.source', 'exclude_recent': 'selector.exclude_recent',
           'sigma': 'selector.sigma', 'top_k': 'selector.top_k', 'mode': 'selector.mode',
           'min_overlap': 'selector.min_overlap', 'gate': 'selector.gate',
           'max_candidates': 'selector.max_candidates'}
_NOT_PARAMETERS = {'keep_scores'}  # evaluation only
# Where the node's default differs from the core's: intake and search call torch from two
# threads at once, and a shared multi-thread pool then stalls (measured on 2 busy cores:
# leg p50 9 ms with 1 thread, 590 ms with 2).
_NODE_DEFAULTS = {'threads': 1}
_DESCRIPTIONS = {
    'weights': "OverlapNet checkpoint; '': the shipped overlapnet_ros/models/default.pt",
    'device': 'cpu | cuda: where the leg and the heads run',
    'threads': 'torch threads per call; 1: intake and search run side by side on their own '
               "threads; 0: torch's default (all cores)",
    'persistence_dir': 'folder the feature cache is resumed from and saved to at shutdown; '
                       "'': no persistence",
    'selector.mode': "best_overlap | cov_nearest_of_top_k (the paper's CovNearestOfTop10)",
    'selector.top_k': 'predicted overlaps kept before the ranking',
    'selector.max_candidates': 'at most this many gated candidates per query, nearest first; '
                               '0: all',
    'odometry.internal.voxel_size_m': 'KISS-ICP map voxel; 0: max_range_m / 100',
    'cache.max_entries': 'bound on cached scans; 0: unbounded',
    'cache.when_full': 'drop_oldest | refuse: what a full cache does with a new scan',
    'odometry.internal.deskew': "KISS-ICP deskewing with the cloud's per-point time field "
                                '(t, time, timestamp or time_offset)',
    'odometry.internal.max_points_per_voxel': 'KISS-ICP max_points_per_voxel',
    'odometry.internal.max_iterations': 'KISS-ICP ICP iterations per scan',
    'odometry.internal.convergence_criterion': 'KISS-ICP convergence criterion',
    'odometry.internal.initial_threshold_m': 'KISS-ICP adaptive threshold at start',
    'odometry.internal.min_motion_m': 'KISS-ICP minimum motion to adapt the threshold',
    'verification.stage_max_correspondence_m': 'ICP max correspondence distance per stage',
    'verification.convergence_criterion': 'ICP convergence criterion per stage'}


class NodeConfig(BaseModel):
    """Topics, frames, QoS and the intake queue; the pipeline's settings are DetectorConfig."""

    model_config = ConfigDict(extra='forbid', frozen=True)

    cloud_topic: str = Field('/points', min_length=1, description='sensor_msgs/PointCloud2 in')
    cloud_reliability: Literal['best_effort', 'reliable'] = Field(
        'best_effort', description='best_effort: sensor-data QoS; reliable: no loss from a '
        'RELIABLE publisher such as a bag replay')
    odometry_topic: str = Field('/odometry', min_length=1, description='nav_msgs/Odometry in '
                                '(odometry_source: topic)')
    odometry_out_topic: str = Field('/overlapnet/odometry', min_length=1,
                                    description='nav_msgs/Odometry out (odometry_source: '
                                    'internal), pose covariance included')
    loop_topic: str = Field('/loop_closures', min_length=1,
                            description='std_msgs/Float64MultiArray 48-value loop records')
    markers_topic: str = Field('/loop_closures/markers', min_length=1,
                               description='visualization_msgs/MarkerArray, one line per loop')
    lio_sam_topic: str = Field('', description='[t_query, t_match] Float64MultiArray for '
                               "LIO-SAM, e.g. lio_loop/loop_closure_detection; '': off")
    frame_id: str = Field('odom', min_length=1, description='odometry frame of the markers '
                          "and of the odometry out (topic source: the input's frame)")
    queue_size: int = Field(5, ge=1, description='embedded scans waiting for the search')
    drop_policy: Literal['drop_oldest', 'drop_newest'] = Field(
        'drop_oldest', description='which scan a full queue drops (counted)')
    odometry_wait_s: float = Field(0.5, ge=0, description='topic source: how long a scan '
                                   'waits for odometry at its stamp before it is searched')
    min_points: int = Field(100, ge=1, description='clouds with fewer points are skipped')
    diagnostics_period_s: float = Field(1.0, gt=0, description='seconds between diagnostics')


def _leaves(model, prefix=''):
    """Yield (dotted path, FieldInfo) of every leaf setting of a pydantic config class."""
    for name, field in model.model_fields.items():
        if name in _NOT_PARAMETERS:
            continue
        if isinstance(field.annotation, type) and issubclass(field.annotation, BaseModel):
            yield from _leaves(field.annotation, f'{prefix}{name}.')
        else:
            yield f'{prefix}{name}', field


def _empty_value(field):
    """Return the ROS stand-in for a None default: '' for text, 0 for numbers."""
    kinds = [a for a in typing.get_args(field.annotation) if a is not type(None)]
    return '' if str in kinds else 0.0 if float in kinds else 0


@dataclass(frozen=True)
class ParameterSpec:
    """One ROS parameter: its name, the DetectorConfig path (None: NodeConfig), default."""

    name: str
    path: str | None
    default: object
    description: str
    optional: bool


def parameter_table() -> list:
    """Every parameter of the node in declaration order: NodeConfig, then DetectorConfig."""
    names = {path: name for name, path in ALIASES.items()}
    table = [ParameterSpec(name, None, field.default, field.description or '', False)
             for name, field in NodeConfig.model_fields.items()]
    for path, field in _leaves(DetectorConfig):
        default = _NODE_DEFAULTS.get(path, field.default)
        optional = field.default is None
        default = _empty_value(field) if optional else default
        default = list(default) if isinstance(default, tuple) else default
        description = _DESCRIPTIONS.get(path, field.description or path.replace('.', ' '))
        table.append(ParameterSpec(names.get(path, path), path, default, description, optional))
    return table


def configs_from_parameters(values: dict):
    """
    Validate ROS parameter values {name: value} into (NodeConfig, DetectorConfig).

    Missing names take their defaults. Raises ValueError naming every invalid parameter by
    its ROS name.
    """
    table = parameter_table()
    nested = {}
    for p in table:
        if p.path is None:
            continue
        value = values.get(p.name, p.default)
        if hasattr(value, 'typecode') or isinstance(value, tuple):  # array.array from rclpy
            value = list(value)
        if p.optional and not isinstance(value, (bool, list)) and value in ('', 0):
            value = None
        section = nested
        *parents, leaf = p.path.split('.')
        for parent in parents:
            section = section.setdefault(parent, {})
        section[leaf] = value
    names = {p.path: p.name for p in table if p.path}
    node_values = {k: values[k] for k in NodeConfig.model_fields if k in values}
    problems, configs = [], []
    for model, data in ((NodeConfig, node_values), (DetectorConfig, nested)):
        try:
            configs.append(model.model_validate(data))
        except ValidationError as error:
            problems += [_problem(e, names) for e in error.errors()]
    if problems:
        raise ValueError('invalid parameters: ' + '; '.join(problems))
    return tuple(configs)


def _problem(error: dict, names: dict) -> str:
    """Format one pydantic error as 'ros_name: message (got value)'."""
    loc = [str(part) for part in error['loc']]
    path = next(('.'.join(loc[:n]) for n in range(len(loc), 0, -1)
                 if '.'.join(loc[:n]) in names), '.'.join(loc))
    got = repr(error['input'])
    got = got if len(got) <= 60 else got[:57] + '...'
    return f"{names.get(path, path)}: {error['msg']} (got {got})"


class SearchWorker:
    """
    A thread that runs ``process(item)`` on queued items in order, from a bounded queue.

    ``submit`` never blocks: on a full queue it drops the oldest waiting item (or refuses the
    new one with 'drop_newest') and counts it in ``dropped``. ``ready(item)``, if given, is
    polled up to ``wait_s`` before an item is processed. Exceptions are counted in
    ``errors`` and passed to ``on_error``; the thread keeps going.
    """

    def __init__(self, process, queue_size: int, drop_policy: str = 'drop_oldest',
                 ready=None, wait_s: float = 0.0, on_error=None):
        self._process, self._ready, self._wait_s = process, ready, wait_s
        self._on_error = on_error or (lambda error: None)
        self._queue, self._size, self._policy = deque(), queue_size, drop_policy
        self._condition = threading.Condition()
        self._stopping = self._busy = False
        self.dropped = self.processed = self.errors = 0
        self._thread = threading.Thread(target=self._run, name='loop_search', daemon=True)
        self._thread.start()

    def __len__(self) -> int:
        """Return the number of items waiting."""
        return len(self._queue)

    def submit(self, item) -> bool:
        """Queue an item; False when the queue was full and an item was dropped."""
        with self._condition:
            full = len(self._queue) >= self._size
            if full:
                self.dropped += 1
                if self._policy == 'drop_newest':
                    return False
                self._queue.popleft()
            self._queue.append(item)
            self._condition.notify()
        return not full

    def idle(self) -> bool:
        """Whether nothing is queued or being processed."""
        with self._condition:
            return not self._queue and not self._busy

    def stop(self, timeout_s: float = 30.0) -> int:
        """Finish the current item, discard the waiting ones; returns how many were discarded."""
        with self._condition:
            self._stopping = True
            discarded = len(self._queue)
            self._queue.clear()
            self._condition.notify_all()
        self._thread.join(timeout_s)
        return discarded

    def _run(self):
        while True:
            with self._condition:
                while not self._queue and not self._stopping:
                    self._condition.wait()
                if self._stopping:
                    return
                item, self._busy = self._queue.popleft(), True
            deadline = time.monotonic() + self._wait_s
            while (self._ready is not None and not self._ready(item) and not self._stopping
                   and time.monotonic() < deadline):
                time.sleep(0.005)
            try:
                self._process(item)
                self.processed += 1
            except Exception as error:  # one bad scan must not end the search thread
                self.errors += 1
                self._on_error(error)
            finally:
                with self._condition:
                    self._busy = False


@dataclass
class Intake:
    """An embedded scan on its way to the search: its frame and intake timing."""

    scan: EmbeddedScan
    frame_id: str
    received: float
    intake_ms: float


class _LockedOdometry:
    """The topic odometry shared by the subscription and the search thread, behind a lock."""

    def __init__(self, odometry):
        self._odometry, self._lock = odometry, threading.Lock()
        self.stats = odometry.stats

    def add_message(self, stamp, pose, cov_ros) -> bool:
        with self._lock:
            return self._odometry.add_message(stamp, pose, cov_ros)

    def update(self, points_xyz=None, stamp: float = 0.0, point_times=None):
        with self._lock:
            return self._odometry.update(points_xyz, stamp, point_times)

    @property
    def latest_stamp(self) -> float:
        with self._lock:
            return self._odometry.latest_stamp


class DetectorNode(Node):
    """Subscribe clouds (and odometry), detect loops, publish; see the module docstring."""

    def __init__(self):
        super().__init__('detector')
        self.settings, config = self._read_parameters()
        s = self.settings
        if config.weights is None and not default_weights_path().is_file():
            raise FileNotFoundError(
                f"weights '' means the shipped default model {default_weights_path()}, which "
                'does not exist yet: train it, or set the weights parameter to a checkpoint')
        self.detector = LoopDetector(config)
        self.counts = dict.fromkeys(('received', 'malformed', 'too_few_points', 'intake_errors',
                                     'loops_published', 'markers'), 0)
        self.gaps = StampGaps()
        self.latency = {name: LatencyWindow() for name in
                        ('intake', 'search', 'queue_wait', 'odometry', 'heads', 'verify')}
        self.frame_id = s.frame_id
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
            self.detector.odometry = _LockedOdometry(self.detector.odometry)
            self.create_subscription(Odometry, s.odometry_topic, self._on_odometry, reliable)
            # Wait for odometry at the scan's stamp, once the stream has started at all.
            ready = self._odometry_covers
        self.worker = SearchWorker(self._search, s.queue_size, s.drop_policy, ready,
                                   s.odometry_wait_s, self._on_search_error)
        self.create_subscription(PointCloud2, s.cloud_topic, self._on_cloud,
                                 cloud_qos(s.cloud_reliability))
        self.create_timer(s.diagnostics_period_s, self._publish_diagnostics)
        c = config.selector
        self.get_logger().info(
            f'detector: {s.cloud_topic} -> {s.loop_topic}; odometry {source}, gate {c.gate} '
            f'{c.sigma:g} sigma, {c.mode} (top {c.top_k}), exclude {c.exclude_recent} recent, '
            f'{len(self.detector.cache)} cached scans')

    def _read_parameters(self):
        """Declare every parameter with its description; validate them all at once."""
        values = {}
        for p in parameter_table():
            descriptor = ParameterDescriptor(description=p.description, read_only=True,
                                             dynamic_typing=True)
            values[p.name] = self.declare_parameter(p.name, p.default, descriptor).value
        unknown = sorted(
            name for name in getattr(self, '_parameter_overrides', {})
            if name not in values and name not in _STANDARD_PARAMETERS
            and not name.startswith('qos_overrides.'))
        if unknown:
            raise ValueError(f'unknown parameter(s): {", ".join(unknown)}')
        return configs_from_parameters(values)

    def _on_cloud(self, msg: PointCloud2):
        """Intake: decode, embed, queue. Never raises: a bad cloud is counted and skipped."""
        start = time.perf_counter()
        self.counts['received'] += 1
        self.gaps.add(stamp_to_seconds(msg.header.stamp))
        try:
            cloud = decode_pointcloud2(msg)
            if len(cloud.points) < self.settings.min_points:
                self._skip('too_few_points', f'{len(cloud.points)} valid points, fewer than '
                           f'min_points {self.settings.min_points}')
                return
            scan = self.detector.embed(cloud.points, stamp_to_seconds(msg.header.stamp),
                                       self._point_times(cloud.times))
        except ValueError as error:
            self._skip('malformed', str(error))
            return
        except Exception as error:  # never die on one message
            self._skip('intake_errors', f'{type(error).__name__}: {error}')
            return
        intake_ms = 1e3 * (time.perf_counter() - start)
        self.latency['intake'].add(intake_ms)
        no_drop = self.worker.submit(Intake(scan, msg.header.frame_id, start, intake_ms))
        dropped = self.worker.dropped
        if not no_drop and (dropped <= 10 or dropped % 100 == 0):
            self.get_logger().warning(
                f'search queue full ({self.settings.queue_size}): {self.worker.dropped} scans '
                f'dropped so far ({self.settings.drop_policy})')

    def _point_times(self, times):
        """Per-point times scaled to [0, 1] when the odometry deskews, else None."""
        odometry = self.detector.config.odometry
        if times is None or odometry.source != 'internal' or not odometry.internal.deskew:
            return None
        span = float(times.max() - times.min()) if len(times) else 0.0
        return (times - times.min()) / span if span > 0 else None

    def _skip(self, kind: str, reason: str):
        self.counts[kind] += 1
        n = self.counts[kind]
        if n <= 20 or n % 100 == 0:  # every one at first, then a sample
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
        result = self.detector.search(item.scan)
        self.latency['search'].add(1e3 * (time.perf_counter() - start))
        for stage in ('odometry', 'heads', 'verify'):
            self.latency[stage].add(result.timings_ms.get(stage, 0.0))
        estimate = result.odometry
        if self.odom_pub is not None and estimate is not None:
            self.odom_pub.publish(odometry_message(
                item.scan.stamp, self.frame_id, item.frame_id, estimate.pose,
                estimate.pose_covariance_ros()))
        loop = result.loop
        if loop is None:
            return
        self.loop_pub.publish(loop_closure_to_message(loop))
        self.counts['loops_published'] += 1
        if self.lio_pub is not None:
            self.lio_pub.publish(lio_sam_message(loop.t_query, loop.t_match))
        self.get_logger().info(
            f'loop {loop.t_query:.3f} s -> {loop.t_match:.3f} s: overlap {loop.overlap:.2f}, '
            f'yaw {loop.yaw_deg:.1f} deg, fitness {loop.fitness:.2f}, '
            f'|t| {np.linalg.norm(loop.pose[:3, 3]):.2f} m')
        match_pose = self._match_pose(result.match_index)
        if estimate is not None and match_pose is not None:
            self.marker_pub.publish(loop_marker(self.counts['markers'], loop.t_query,
                                                self.frame_id, estimate.pose[:3, 3],
                                                match_pose[:3, 3]))
            self.counts['markers'] += 1

    def _match_pose(self, scan_index: int):
        """Odometry pose (4, 4) of a cached scan of this session, or None."""
        cache = self.detector.cache
        rows = np.flatnonzero(cache.scan_indices == scan_index)
        if not len(rows) or cache.sessions[rows[0]] != cache.session:
            return None  # another session's odometry frame: no line to draw
        pose = cache.poses[rows[0]]
        return pose if np.all(np.isfinite(pose)) else None

    def _on_search_error(self, error: Exception):
        self.get_logger().error(f'loop search failed ({self.worker.errors} so far): '
                                f'{type(error).__name__}: {error}')

    def diagnostic_values(self) -> dict:
        """Counters and latency percentiles (ms) as shown on /diagnostics."""
        d, w = self.detector, self.worker
        stats = d.verifier.stats
        values = {'scans_received': self.counts['received'],
                  'scans_malformed': self.counts['malformed'],
                  'scans_too_few_points': self.counts['too_few_points'],
                  'scans_intake_errors': self.counts['intake_errors'],
                  'scans_dropped_load': w.dropped, 'scans_searched': w.processed,
                  'scans_missed_upstream': self.gaps.missed,
                  'search_errors': w.errors, 'queue_length': len(w),
                  'queue_size': self.settings.queue_size, 'cache_entries': len(d.cache),
                  'loop_subscribers': self.loop_pub.get_subscription_count(),
                  'odometry_subscribers': (self.odom_pub.get_subscription_count()
                                           if self.odom_pub is not None else 0),
                  'cache_session': d.cache.session, 'scans_without_odometry':
                  d.counters['no_odometry'], 'candidates_gated': d.counters['gated'],
                  'heads_evaluated': d.counters['evaluated'], 'icp_accepted': stats.accepted,
                  'icp_rejected': stats.verified - stats.accepted,
                  'loops_published': self.counts['loops_published']}
        if hasattr(d.odometry, 'stats'):
            values['odometry_messages'] = d.odometry.stats.messages
            values['odometry_messages_refused'] = d.odometry.stats.messages_refused
        for name, window in self.latency.items():
            values.update(window.as_values(name))
        return values

    def _publish_diagnostics(self):
        values = self.diagnostic_values()
        skipped = (values['scans_malformed'] + values['scans_too_few_points']
                   + values['scans_intake_errors'])
        problems = [f'{n} {what}' for n, what in (
            (skipped, 'clouds skipped'), (values['scans_dropped_load'], 'scans dropped for load'),
            (values['scans_missed_upstream'], 'clouds missed upstream (stamp gaps)'),
            (values['search_errors'], 'search errors')) if n]
        msg = DiagnosticArray()
        msg.header.stamp = self.get_clock().now().to_msg()
        msg.status = [diagnostic_status(
            f'{self.get_name()}: loop closure', self.get_name(), values,
            '; '.join(problems) or 'ok',
            DiagnosticStatus.WARN if problems else DiagnosticStatus.OK)]
        self.diag_pub.publish(msg)

    def close(self) -> str:
        """Stop the search thread and, with persistence_dir, save the cache; returns a summary."""
        discarded = self.worker.stop()
        summary = (f'{self.worker.processed} scans searched, {discarded} waiting scans '
                   'discarded at shutdown')
        folder = self.detector.save()
        if folder is not None:
            config = self.detector.config.model_dump(mode='json')
            (folder / 'detector_config.yaml').write_text(yaml.safe_dump(
                {'detector': config, 'node': self.settings.model_dump()}, sort_keys=False))
            summary += f'; saved {len(self.detector.cache)} cached scans to {folder}'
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
