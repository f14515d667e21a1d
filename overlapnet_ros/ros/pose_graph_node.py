"""
ROS 2 node ``pose_graph``: odometry + ``/loop_closures`` -> GTSAM iSAM2 -> optimised path.

Thin layer over ``overlapnet_ros.core.mapping.pose_graph``: it converts messages, calls the
core, publishes the path, the corrected pose, the map -> odom correction and diagnostics, logs
the core's notices at WARN, and writes the trajectory (KITTI and TUM) on ``~/save`` and at
shutdown. The correction (REP 105: ``T_map_odom = T_map_base T_odom_base^-1``, newest node) is
always a ``geometry_msgs/TransformStamped`` on ``map_to_odom_topic``, and also goes to ``/tf``
through ``tf2_ros`` where that imports (any ROS 2 install; the PyPI wheels have none). Its
parameters are NodeConfig's and PoseGraphConfig's fields, declared and validated by
``ros.parameters``.
Run: ``ros2 run overlapnet_ros pose_graph --ros-args --params-file config/pose_graph.yaml``
(or ``python -m overlapnet_ros.ros.pose_graph_node``).
"""

import importlib
from pathlib import Path
import sys
import time

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import PoseWithCovarianceStamped, TransformStamped
from nav_msgs.msg import Odometry, Path as PathMsg
import numpy as np
from overlapnet_ros.core.detection import heap
from overlapnet_ros.core.detection.threads import limit_blas
from overlapnet_ros.core.mapping.pose_graph import PoseGraph, PoseGraphConfig
from overlapnet_ros.core.mapping.trajectory import write_trajectory
from overlapnet_ros.ros.messages import (diagnostic_status, loop_closure_from_message,
                                         path_message, pose_to_matrix,
                                         pose_with_covariance_message, stamp_to_seconds,
                                         thinned_path_indices, transform_message)
from overlapnet_ros.ros.parameters import ParameterSchema
from pydantic import BaseModel, ConfigDict, Field
import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from std_msgs.msg import Float64MultiArray
from std_srvs.srv import Trigger
import yaml


class NodeConfig(BaseModel):
    """Topics, frames and output of the node; the graph's settings are PoseGraphConfig."""

    model_config = ConfigDict(extra='forbid', frozen=True)

    odometry_topic: str = Field('/overlapnet/odometry', min_length=1,
                                description='nav_msgs/Odometry with pose covariance')
    loop_topic: str = Field('/loop_closures', min_length=1,
                            description='std_msgs/Float64MultiArray loop records (48 values)')
    path_topic: str = Field('/pose_graph/path', min_length=1,
                            description='nav_msgs/Path of the optimised trajectory')
    pose_topic: str = Field('/pose_graph/pose', min_length=1,
                            description='latest corrected pose with marginal covariance')
    map_to_odom_topic: str = Field('/pose_graph/map_to_odom', min_length=1,
                                   description='geometry_msgs/TransformStamped map -> odom '
                                   'correction, latched; published whether or not tf2_ros is')
    map_frame: str = Field('map', min_length=1,
                           description='frame of path and pose, parent of the correction')
    odom_frame: str = Field('', description='child frame of the correction; empty: the '
                            "odometry message's header.frame_id ('odom' if that is empty)")
    publish_tf: bool = Field(True, description='also broadcast map -> odom on /tf with tf2_ros '
                             'where it is importable')
    trajectory_out: str = Field('pose_graph_out', description='folder for trajectory_kitti.txt '
                                'and trajectory_tum.txt on ~/save and at shutdown; empty: off')
    path_period_s: float = Field(1.0, ge=0, description='min seconds between path messages '
                                 '(building a 5,000-pose path takes ~0.1 s); 0: after every '
                                 'update')
    path_max_poses: int = Field(
        2000, ge=2, description='a longer path is published thinned to every k-th pose (and '
        'the newest), so that its cost stays bounded on a long run (20,000 poses: 0.33 s a '
        'message); the saved trajectories keep every pose')
    diagnostics_period_s: float = Field(1.0, gt=0, description='seconds between diagnostics')
    heap_trim_period_s: float = Field(
        10.0, ge=0, description="seconds between giving the C heap's free pages back "
        '(malloc_trim; glibc); 0: never')


# What a bad message's error says -> the kind it is counted as (bad_<topic>_<kind>).
BAD_KINDS = (('covariance', ('covariance',)), ('stamp', ('stamp',)),
             ('not_finite', ('finite', 'nan')),
             ('rotation', ('quaternion', 'rotation', 'orthonormal')),
             ('size', ('values', 'size', 'layout', 'label')))


def bad_kind(error: Exception) -> str:
    """Return the kind of a bad message from its error ('other' when none fits)."""
    text = str(error).lower()
    return next((kind for kind, words in BAD_KINDS if any(w in text for w in words)), 'other')


# Flat: every setting of both models is a parameter of its own name.
PARAMETERS = ParameterSchema((NodeConfig, PoseGraphConfig))


class PoseGraphNode(Node):
    """Subscribe odometry and loops, optimise, publish; see the module docstring."""

    def __init__(self, **node_options):
        super().__init__('pose_graph', **node_options)  # e.g. context, parameter_overrides
        self.settings, graph_config = PARAMETERS.declare(self)  # validated, all at once
        self.graph = PoseGraph(graph_config)
        limit_blas(1)  # GTSAM is single-threaded here; idle BLAS threads would spin beside it
        self.bad_messages = {'odometry': 0, 'loop': 0}
        self.bad_kinds: dict[str, int] = {}  # e.g. 'odometry_stamp', 'loop_size': counts
        self._logged_rejections = self._logged_notices = 0
        self._odom_frame = self.settings.odom_frame or 'odom'
        self._last_update_ms = 0.0
        self._path_dirty, self._last_path_time = False, -float('inf')
        s = self.settings
        reliable = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)
        latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)
        self.path_pub = self.create_publisher(PathMsg, s.path_topic, latched)
        self.pose_pub = self.create_publisher(PoseWithCovarianceStamped, s.pose_topic, 10)
        self.map_to_odom_pub = self.create_publisher(TransformStamped, s.map_to_odom_topic,
                                                     latched)
        self.tf_broadcaster = tf_broadcaster(self) if s.publish_tf else None
        self.diag_pub = self.create_publisher(DiagnosticArray, '/diagnostics', 10)
        self.create_subscription(Odometry, s.odometry_topic, self._on_odometry, reliable)
        self.create_subscription(Float64MultiArray, s.loop_topic, self._on_loop, reliable)
        self.create_service(Trigger, '~/save', self._on_save)
        self.create_timer(s.diagnostics_period_s, self._publish_diagnostics)
        if s.path_period_s > 0:
            self.create_timer(s.path_period_s, self._publish_path)
        if s.heap_trim_period_s > 0:
            self.create_timer(s.heap_trim_period_s, heap.trim)
        tf = 'and /tf' if self.tf_broadcaster else '(no /tf: tf2_ros not importable or off)'
        self.get_logger().info(
            f'pose graph: {s.odometry_topic} + {s.loop_topic} -> {s.path_topic}, map -> odom on '
            f'{s.map_to_odom_topic} {tf}; {graph_config.robust_kernel} kernel, outlier chi2 > '
            f'{self.graph.chi2_threshold:.1f}; odometry covariance: '
            f'{graph_config.odometry_covariance}')

    def _on_odometry(self, msg: Odometry):
        start = time.perf_counter()
        try:
            # The core judges the covariance: NaN or zeros cost the drift model, not the pose.
            cov = np.asarray(msg.pose.covariance, dtype=np.float64).reshape(6, 6)
            self.graph.add_odometry(stamp_to_seconds(msg.header.stamp),
                                    pose_to_matrix(msg.pose.pose), cov, msg.header.frame_id)
        except Exception as error:  # a bad message must never stop the node
            self._log_notices()
            self._bad('odometry', error)
            return
        if not self.settings.odom_frame and msg.header.frame_id:
            self._odom_frame = msg.header.frame_id
        self._after_update(start)

    def _on_loop(self, msg: Float64MultiArray):
        start = time.perf_counter()
        try:
            loop = loop_closure_from_message(msg)
            status = self.graph.add_loop(loop)
        except Exception as error:  # a bad message must never stop the node
            self._bad('loop', error)
            return
        self.get_logger().info(f'loop {loop.t_query:.3f} s -> {loop.t_match:.3f} s: {status}')
        if status in ('added', 'rejected'):
            self._after_update(start)
        else:
            self._log_rejections()
            self._log_notices()

    def _bad(self, topic: str, error: Exception):
        self.bad_messages[topic] += 1
        kind = f'{topic}_{bad_kind(error)}'
        self.bad_kinds[kind] = self.bad_kinds.get(kind, 0) + 1
        n = self.bad_messages[topic]
        if n <= 20 or n % 100 == 0:  # every one at first, then a sample
            self.get_logger().warning(f'skipped bad {topic} message #{n} ({kind}): '
                                      f'{type(error).__name__}: {error}')

    def _after_update(self, start: float):
        self._last_update_ms = 1e3 * (time.perf_counter() - start)
        self._log_rejections()
        self._log_notices()
        self._path_dirty = True
        try:
            stamp, frame = float(self.graph.stamps[-1]), self.settings.map_frame
            correction = transform_message(stamp, frame, self._odom_frame,
                                           self.graph.map_to_odom())
            self.map_to_odom_pub.publish(correction)
            if self.tf_broadcaster is not None:
                self.tf_broadcaster.sendTransform(correction)
            self.pose_pub.publish(pose_with_covariance_message(
                stamp, frame, self.graph.latest_pose(), self.graph.latest_covariance()))
            if self.settings.path_period_s == 0:
                self._publish_path()
        except Exception as error:  # nothing escapes a callback
            self.get_logger().error(f'could not publish the update: {type(error).__name__}: '
                                    f'{error}')

    def _log_rejections(self):
        for rejection in self.graph.rejected[self._logged_rejections:]:
            loop = rejection.record
            why = ('iSAM2 could not solve with it' if rejection.reason == 'solver' else
                   f'as an outlier ({rejection.reason} chi2 {rejection.chi2:.1f} > '
                   f'{self.graph.chi2_threshold:.1f})')
            self.get_logger().warning(
                f'rejected loop {loop.t_query:.3f} s -> {loop.t_match:.3f} s {why}')
        self._logged_rejections = len(self.graph.rejected)

    def _log_notices(self):
        for notice in self.graph.notices[self._logged_notices:]:
            self.get_logger().warning(notice)
        self._logged_notices = len(self.graph.notices)

    def _publish_path(self):
        if not self._path_dirty or self.graph.stats.odometry_nodes == 0:
            return
        try:
            stamps, poses = self.graph.stamps, self.graph.poses()
            keep = thinned_path_indices(len(poses), self.settings.path_max_poses)
            self.path_pub.publish(path_message(stamps[keep], poses[keep],
                                               self.settings.map_frame))
        except Exception as error:  # nothing escapes a timer either
            self.get_logger().error(f'could not publish the path: {type(error).__name__}: '
                                    f'{error}')
        self._path_dirty = False

    def _publish_diagnostics(self):
        values = {**self.graph.stats.as_dict(),
                  'bad_odometry_messages': self.bad_messages['odometry'],
                  'bad_loop_messages': self.bad_messages['loop'],
                  **{f'bad_{kind}': n for kind, n in sorted(self.bad_kinds.items())},
                  'last_update_ms': f'{self._last_update_ms:.2f}'}
        bad, stats = sum(self.bad_messages.values()), self.graph.stats
        drift = (stats.odometry_drift_steps
                 if self.graph.config.odometry_covariance in ('accumulated', 'increment') else 0)
        problems = [f'{n} {what}' for n, what in (
            (bad, 'bad messages skipped'), (stats.solver_failures, 'iSAM2 failures'),
            (drift, 'odometry steps on the drift model (covariance unusable)')) if n]
        level = DiagnosticStatus.WARN if problems else DiagnosticStatus.OK
        message = '; '.join(problems) or 'ok'
        msg = DiagnosticArray()
        msg.header.stamp = self.get_clock().now().to_msg()
        msg.status = [diagnostic_status(f'{self.get_name()}: pose graph', self.get_name(),
                                        values, message, level)]
        self.diag_pub.publish(msg)

    def save(self) -> Path:
        """Write the optimised trajectory (KITTI, TUM) and the config used; return the folder."""
        if not self.settings.trajectory_out:
            raise ValueError('trajectory_out is empty: nothing written')
        folder = Path(self.settings.trajectory_out)
        stamps, poses = self.graph.stamps, self.graph.poses()
        n = min(len(stamps), len(poses))  # equal by construction; never fail on the way out
        write_trajectory(folder, stamps[:n], poses[:n])
        used = {**self.settings.model_dump(), **self.graph.config.model_dump(mode='json')}
        (folder / 'pose_graph_config.yaml').write_text(
            yaml.safe_dump({'pose_graph': {'ros__parameters': used}}, sort_keys=False))
        return folder

    def _on_save(self, request, response):
        try:
            folder = self.save()
        except Exception as error:  # report, do not crash the node
            response.success, response.message = False, f'{type(error).__name__}: {error}'
            return response
        response.success = True
        response.message = f'wrote {self.graph.stats.odometry_nodes} poses to {folder}'
        return response


def tf_broadcaster(node: Node):
    """Return a ``tf2_ros.TransformBroadcaster`` for the node, or None without tf2_ros."""
    try:
        return importlib.import_module('tf2_ros').TransformBroadcaster(node)
    except ImportError:
        return None


def main(args=None) -> int:
    """Run the node until SIGINT/SIGTERM; write the trajectory on the way out."""
    rclpy.init(args=args)
    node, code = None, 0
    try:
        node = PoseGraphNode()
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except ValueError as error:  # invalid parameters at start
        print(f'pose_graph: {error}', file=sys.stderr)
        code = 2
    except Exception:
        if rclpy.ok():
            raise
        # A signal shut the context down while starting (rcl raises its own error then).
    finally:
        if node is not None:
            if node.settings.trajectory_out:
                try:
                    print(f'pose_graph: saved trajectory to {node.save()}', file=sys.stderr)
                except Exception as error:
                    print(f'pose_graph: could not save the trajectory: {error}',
                          file=sys.stderr)
                    code = 1
            node.destroy_node()
        rclpy.try_shutdown()
    return code


if __name__ == '__main__':
    sys.exit(main())
