"""
The detector node's own messages (odometry, loop markers, LIO-SAM pairs) and diagnostics aids.

The aids: latency percentiles per stage and an estimate of the clouds lost upstream.

Complements messages.py (the loop-record codec, pose conversions, DiagnosticStatus), which the
detector reuses. Poses are (4, 4) float64 matrices, covariances (6, 6) in ROS order (x, y, z,
roll, pitch, yaw), stamps float seconds, latencies milliseconds.
"""

from collections import deque
from pathlib import Path
import threading

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import Point
from nav_msgs.msg import Odometry
import numpy as np
from overlapnet_ros.core.detection import heap
from overlapnet_ros.ros.messages import diagnostic_status, matrix_to_pose, seconds_to_stamp
from rclpy.qos import qos_profile_sensor_data, QoSProfile, ReliabilityPolicy
from std_msgs.msg import ColorRGBA, Float64MultiArray
from visualization_msgs.msg import Marker, MarkerArray

LOOP_MARKER_NAMESPACE = 'loop_closures'


def cloud_qos(reliability: str, depth: int = 20) -> QoSProfile:
    """
    Return the PointCloud2 input's QoS: 'best_effort' is the sensor-data profile.

    'reliable' asks for RELIABLE delivery, which a RELIABLE publisher (a bag replay) then
    honours for the large clouds that best effort loses on a busy link. depth: the clouds
    the DDS reader holds while the intake is busy (the sensor-data profile's 5 lost half of
    a 10-cloud burst, silently: the newest clouds leave no stamp gap).
    """
    profile = QoSProfile(depth=depth, reliability=qos_profile_sensor_data.reliability,
                         durability=qos_profile_sensor_data.durability)
    if reliability == 'reliable':
        profile.reliability = ReliabilityPolicy.RELIABLE
    return profile


def odometry_message(stamp: float, frame_id: str, child_frame_id: str, pose: np.ndarray,
                     cov_ros: np.ndarray) -> Odometry:
    """Build nav_msgs/Odometry: pose (4, 4) of child in frame_id, its (6, 6) covariance."""
    msg = Odometry()
    msg.header.stamp = seconds_to_stamp(stamp)
    msg.header.frame_id = frame_id
    msg.child_frame_id = child_frame_id
    msg.pose.pose = matrix_to_pose(pose)
    msg.pose.covariance = np.asarray(cov_ros, dtype=np.float64).ravel().tolist()
    return msg


def loop_marker(marker_id: int, stamp: float, frame_id: str, query_xyz, match_xyz,
                width_m: float = 0.3) -> MarkerArray:
    """
    One RViz line between the positions (3,) of a loop's query and match scans (metres).

    Each loop gets its own id in the ``loop_closures`` namespace and no lifetime, so RViz
    keeps every line of the session.
    """
    marker = Marker()
    marker.header.stamp = seconds_to_stamp(stamp)
    marker.header.frame_id = frame_id
    marker.ns = LOOP_MARKER_NAMESPACE
    marker.id = int(marker_id)
    marker.type = Marker.LINE_LIST
    marker.action = Marker.ADD
    marker.pose.orientation.w = 1.0
    marker.scale.x = float(width_m)
    marker.color = ColorRGBA(r=0.1, g=0.9, b=0.2, a=1.0)
    marker.points = [Point(x=float(x), y=float(y), z=float(z))
                     for x, y, z in (np.asarray(query_xyz, float), np.asarray(match_xyz, float))]
    return MarkerArray(markers=[marker])


def lio_sam_message(t_query: float, t_match: float) -> Float64MultiArray:
    """``[t_query, t_match]`` as LIO-SAM's ``lio_loop/loop_closure_detection`` expects."""
    return Float64MultiArray(data=[float(t_query), float(t_match)])


class LatencyWindow:
    """The latest ``size`` durations (ms) of one stage; thread-safe; percentiles on demand."""

    def __init__(self, size: int = 1000):
        self._values = deque(maxlen=size)
        self._lock = threading.Lock()

    def add(self, milliseconds: float) -> None:
        """Record one duration in milliseconds."""
        with self._lock:
            self._values.append(float(milliseconds))

    def __len__(self) -> int:
        """Return the number of durations kept."""
        return len(self._values)

    def percentiles(self) -> dict:
        """Return p50, p95 and max (ms) of the window; NaN when empty."""
        with self._lock:
            values = np.array(self._values)
        if not len(values):
            return {'p50': float('nan'), 'p95': float('nan'), 'max': float('nan')}
        p50, p95 = np.percentile(values, [50, 95])
        return {'p50': float(p50), 'p95': float(p95), 'max': float(values.max())}

    def as_values(self, prefix: str) -> dict:
        """Diagnostic key/values ``<prefix>_ms_p50`` etc., formatted to 0.1 ms."""
        return {f'{prefix}_ms_{k}': f'{v:.1f}' for k, v in self.percentiles().items()}


class StampGaps:
    """
    Estimate clouds lost before the callback (DDS, a full reader queue) from stamp gaps.

    The scan period is the median of the last ``size`` stamp steps; a step of more than
    1.5 periods counts the scans that should have come in between. Steps back in time (a
    bag replayed in a loop) and the first few scans count nothing.
    """

    def __init__(self, size: int = 50, min_steps: int = 5):
        self._steps = deque(maxlen=size)
        self._min_steps = min_steps
        self._last: float | None = None
        self.missed = 0

    def add(self, stamp: float) -> int:
        """Record a cloud's stamp (s); returns the scans missed right before it."""
        last, self._last = self._last, float(stamp)
        if last is None or stamp <= last:
            return 0
        step = stamp - last
        missed = 0
        if len(self._steps) >= self._min_steps:
            period = float(np.median(self._steps))
            if step > 1.5 * period:
                missed = int(round(step / period)) - 1
        self.missed += missed
        if not missed:  # a gap would skew the period
            self._steps.append(step)
        return missed


def detector_diagnostics(name: str, stamp, values: dict, refused: tuple) -> DiagnosticArray:
    """
    Build the detector's /diagnostics: its counters and latencies, WARN with what went wrong.

    refused: the kinds of clouds skipped at intake (counters ``scans_<kind>``).
    """
    skipped = sum(values[f'scans_{kind}'] for kind in refused)
    problems = [f'{n} {what}' for n, what in (
        (skipped, 'clouds skipped'), (values['scans_dropped_load'], 'scans dropped for load'),
        (values['scans_dropped_odometry'], 'scans dropped before the odometry'),
        (values['odometry_errors'], 'odometry errors'),
        (values['scans_odometry_rejected'], 'scans rejected by the odometry'),
        (values['scans_missed_upstream'], 'clouds missed upstream (stamp gaps)'),
        (values['search_errors'], 'search errors')) if n]
    msg = DiagnosticArray()
    msg.header.stamp = stamp
    msg.status = [diagnostic_status(
        f'{name}: loop closure', name, values, '; '.join(problems) or 'ok',
        DiagnosticStatus.WARN if problems else DiagnosticStatus.OK)]
    return msg


def deskew_times(times, odometry) -> np.ndarray | None:
    """Per-point times scaled to [0, 1] when the odometry (OdometryConfig) deskews, else None."""
    span = float(np.ptp(times)) if times is not None and len(times) else 0.0
    if span <= 0 or odometry.source != 'internal' or not odometry.internal.deskew:
        return None
    return (times - times.min()) / span


def header_problem(msg, stream_frame: str | None, max_points: int):
    """
    Return (kind, reason) for a cloud to skip unread, else None.

    stream_frame: the frame_id of the accepted clouds so far (None before the first).
    """
    frame = msg.header.frame_id
    if stream_frame is not None and frame != stream_frame:
        return 'wrong_frame', (f"frame_id '{frame}', not the stream's '{stream_frame}': "
                               "another sensor's cloud")
    if msg.width * msg.height > max_points:
        return 'too_many_points', (f'{msg.width} x {msg.height} points claimed, more than '
                                   f'max_points {max_points}')
    return None


def model_fields(cloud, channels, encoding: str = 'semantic_kitti'):
    """
    Check a decoded cloud against the fields a model's channels need.

    Returns (semantics, problem): semantics for ``LoopDetector.embed`` (None if the model
    uses none); problem None, or a message naming the fields expected and those found.
    """
    from overlapnet_ros.core.images.semantics import point_semantics
    semantics, missing = None, []
    if 'semantic' in channels:
        semantics = point_semantics(cloud.labels, cloud.probabilities, encoding)
        if semantics is None:
            missing.append('label (integer) or probabilities / prob_0, prob_1, ... (float)')
    if 'intensity' in channels and not cloud.has_intensity:
        missing.append('intensity')
    if not missing:
        return semantics, None
    return None, (f'the model uses channels {list(channels)}: its clouds need the field(s) '
                  f'{"; ".join(missing)}, but the clouds have {list(cloud.field_names)}. They '
                  'are counted in scans_missing_fields and skipped (not as malformed): '
                  'publish those fields, or run a model on channels the sensor gives (the '
                  'geometric default)')


def resident_mb(pid='self') -> float:
    """Resident memory (MB) of one process, from /proc; NaN where it cannot be read."""
    try:
        status = Path(f'/proc/{pid}/status').read_text()
    except OSError:  # gone, or not Linux
        return float('nan')
    kb = next((line.split()[1] for line in status.splitlines() if line.startswith('VmRSS')),
              'nan')
    return round(float(kb) / 1024, 1)


def node_values(node, refused) -> dict:
    """Return the detector node's counters and latency percentiles (ms) for /diagnostics."""
    d, w = node.detector, node.worker
    stats = d.verifier.stats
    values = {'scans_received': node.counts['received'],
              **{f'scans_{kind}': node.counts[kind] for kind in refused},
              'scans_odometry_rejected': d.counters['odometry_rejected'],
              'odometry_resets': d.counters['odometry_resets'],
              'scans_tracked': node.tracker.processed,
              'scans_dropped_odometry': node.tracker.dropped,
              'odometry_errors': node.tracker.errors,
              'odometry_queue_length': len(node.tracker),
              'scans_dropped_load': w.dropped + node.counts['yielded'],
              'scans_yielded_to_odometry': node.counts['yielded'],  # of those
              'scans_searched': w.processed - node.counts['yielded'],
              'scans_follow_only': node.counts['follow_only'],  # of those
              'scans_missed_upstream': node.gaps.missed,
              'search_errors': w.errors, 'queue_length': len(w),
              'queue_size': node.settings.queue_size, 'cache_entries': len(d.cache),
              'loop_subscribers': node.loop_pub.get_subscription_count(),
              'odometry_subscribers': (node.odom_pub.get_subscription_count()
                                       if node.odom_pub is not None else 0),
              'cache_session': d.cache.session, 'scans_without_odometry':
              d.counters['no_odometry'], 'candidates_gated': d.counters['gated'],
              'heads_evaluated': d.counters['evaluated'], 'icp_accepted': stats.accepted,
              'icp_rejected': stats.verified - stats.accepted,
              'icp_accepted_on_retry': stats.accepted_on_retry,  # of icp_accepted
              'loops_published': node.counts['loops_published'],
              'loops_followed': d.counters['followed'] - d.counters['follow_failed'],
              'follow_failed': d.counters['follow_failed'],
              'checkpoints': d.counters['checkpoints'],
              'checkpoint_errors': d.counters['checkpoint_errors']}
    # memory by process: the node, and its KISS-ICP and verification children if any
    values['rss_mb'] = resident_mb()
    values['heap_in_use_mb'] = heap.in_use_mb()  # of it, the C heap really in use
    for name, part in (('odometry', d.odometry), ('verification', d.verifier)):
        if getattr(part, 'pid', None):
            values[f'rss_mb_{name}_process'] = resident_mb(part.pid)
    if hasattr(d.odometry, 'stats'):
        values['odometry_messages'] = d.odometry.stats.messages
        values['odometry_messages_refused'] = d.odometry.stats.messages_refused
    for name, window in node.latency.items():
        values.update(window.as_values(name))
    return values
