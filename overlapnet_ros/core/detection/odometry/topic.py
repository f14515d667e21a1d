"""
The ``topic`` odometry source: a SLAM stack's nav_msgs/Odometry stream, matched to scans.

Messages (stamp, pose, 6x6 ROS-order covariance) are buffered with their cumulative world
covariance P (covariance.py), built as a chain of increments: each step gets the part of
the message covariance that it explains (``TopicOdometryConfig.covariance``) plus the drift
model (drift.py), so P stays a sum of positive semi-definite terms whatever the stream says.
A message covariance that explains nothing (missing, all zero, non-finite, not positive
semi-definite; in ``accumulated`` mode also constant while moving, or shrinking) is replaced
by the drift model for that step, and each such kind is logged once at WARN. A scan stamp
takes the nearest message within the tolerance, or the interpolation between the two
messages around it.
"""

from dataclasses import dataclass, field
import logging
import threading

import numpy as np
from overlapnet_ros.core.detection.odometry.config import OdometryConfig
from overlapnet_ros.core.detection.odometry.drift import DriftModel
from overlapnet_ros.core.detection.odometry.estimate import OdometryEstimate
from overlapnet_ros.core.geometry import lie
from overlapnet_ros.core.geometry.covariance import chain_increment

LOG = logging.getLogger(__name__)
# Relative tolerance for "equal" and "not positive semi-definite" (float32-rounded messages).
_TOLERANCE = 1e-6
_MOVED_M, _MOVED_RAD = 1e-3, 1e-4  # a step shorter than this counts as standing still
FALLBACKS = {
    'missing': 'the message has no covariance',
    'zero': 'the message covariance is all zeros',
    'non_finite': 'the message covariance has NaN or inf entries',
    'not_psd': 'the message covariance is not positive semi-definite',
    'constant': 'the accumulated covariance does not grow while the robot moves',
    'shrinking': 'the accumulated covariance shrinks between messages (its trace)',
}


@dataclass
class TopicOdometryStats:
    """
    Counters: messages kept / refused (out of order, bad pose), scans matched / unmatched.

    covariance_fallbacks: steps that used the drift model instead of the message, by kind
    (``FALLBACKS``).
    """

    messages: int = 0
    messages_refused: int = 0
    scans_matched: int = 0
    scans_interpolated: int = 0
    scans_unmatched: int = 0
    covariance_fallbacks: dict = field(default_factory=dict)


class TopicOdometry:
    """
    Odometry from buffered nav_msgs/Odometry messages; same ``update`` as KissOdometry.

    Thread-safe: a subscription may add messages while another thread updates.
    """

    def __init__(self, config: OdometryConfig | None = None):
        self.config = config or OdometryConfig(source='topic')
        self.topic = self.config.topic
        self._drift = DriftModel(self.config)
        size = self.topic.max_messages
        self._stamps = np.zeros(size)
        self._poses = np.zeros((size, 4, 4))
        self._cums = np.zeros((size, 6, 6))
        self._count = 0
        self._last_cov: np.ndarray | None = None  # previous message's usable ROS covariance
        self._previous: OdometryEstimate | None = None
        self.stats = TopicOdometryStats()
        self._lock = threading.RLock()

    @property
    def latest_stamp(self) -> float:
        """Stamp of the newest message (s); -inf before the first one."""
        return float(self._stamps[self._count - 1]) if self._count else -np.inf

    def add_message(self, stamp: float, pose: np.ndarray, cov_ros: np.ndarray | None) -> bool:
        """
        Buffer one message: stamp (s), (4, 4) pose in the odometry frame, (6, 6) covariance.

        Returns False (and counts it) for a stamp not newer than the last or a non-finite
        pose. A covariance that is None, zero, non-finite or otherwise unusable is replaced
        by the drift model for the step (``FALLBACKS``; logged once per kind).
        """
        with self._lock:
            return self._add_message(stamp, pose, cov_ros)

    def _add_message(self, stamp, pose, cov_ros) -> bool:
        pose = np.asarray(pose, dtype=np.float64)
        if (not np.isfinite(stamp) or stamp <= self.latest_stamp
                or pose.shape != (4, 4) or not np.all(np.isfinite(pose))):
            self.stats.messages_refused += 1
            return False
        cov = None if cov_ros is None else np.asarray(cov_ros, dtype=np.float64).reshape(6, 6)
        if self._count == 0:  # the chain starts from the first message's covariance
            origin = cov is not None and np.all(cov == 0)  # a chain may start at zero
            self._last_cov = np.zeros((6, 6)) if origin else self._usable(cov, count=False)
            cum = (self.config.covariance_scale * lie.ros_to_world(self._last_cov, pose)
                   if self._last_cov is not None and self.topic.covariance == 'accumulated'
                   else np.zeros((6, 6)))
        else:
            previous_pose = self._poses[self._count - 1]
            step = lie.inverse(previous_pose) @ pose
            cum = chain_increment(self._cums[self._count - 1], pose,
                                  self._step_covariance(cov, previous_pose, pose, step)
                                  + self._drift.covariance(step))
        self._append(float(stamp), pose, cum)
        self.stats.messages += 1
        return True

    def _step_covariance(self, cov, previous_pose, pose, step):
        """Body-frame covariance of the step that the message explains (zeros: none)."""
        mode, scale, none = self.topic.covariance, self.config.covariance_scale, np.zeros((6, 6))
        if mode == 'drift':
            return none
        cov = self._usable(cov, count=True)
        previous, self._last_cov = self._last_cov, cov
        if cov is None:
            return none
        if mode == 'increment':
            return scale * cov
        if previous is None:  # nothing to difference with: this step is the drift's
            return none
        moved = (np.linalg.norm(step[:3, 3]) > _MOVED_M
                 or np.linalg.norm(lie.log(step)[3:]) > _MOVED_RAD)
        if moved and np.allclose(cov, previous, rtol=_TOLERANCE, atol=0.0):
            return self._fall_back('constant')
        # P_i - P_(i-1) in the world frame is the step's contribution when the publisher
        # propagates along the chain as we do (exact then). Many publish a simpler model
        # (e.g. variances growing linearly in their own ROS form), whose world difference is
        # indefinite: then the growth in the ROS form is the step's covariance.
        world, world_previous = (lie.ros_to_world(cov, pose),
                                 lie.ros_to_world(previous, previous_pose))
        tolerance = _TOLERANCE * max(float(np.abs(world).max()),
                                     float(np.abs(world_previous).max()))
        vals, vecs = np.linalg.eigh(0.5 * (world - world_previous + (world - world_previous).T))
        if vals.min() >= -tolerance:
            return scale * lie.world_to_body((vecs * np.maximum(vals, 0.0)) @ vecs.T, pose)
        growth = cov - previous
        for block in (slice(0, 3), slice(3, 6)):  # total variance, metres and radians apart
            if np.trace(growth[block, block]) < -_TOLERANCE * np.trace(previous[block, block]):
                return self._fall_back('shrinking')
        vals, vecs = np.linalg.eigh(growth)
        return scale * lie.ros_to_body((vecs * np.maximum(vals, 0.0)) @ vecs.T, pose)

    def _usable(self, cov, count: bool):
        """Return the symmetrised message covariance, or None when it is unusable."""
        kind = None
        if cov is None:
            kind = 'missing'
        elif not np.all(np.isfinite(cov)):
            kind = 'non_finite'
        elif not np.any(cov):
            kind = 'zero'
        else:
            cov = 0.5 * (cov + cov.T)
            if np.linalg.eigvalsh(cov).min() < -_TOLERANCE * float(np.abs(cov).max()):
                kind = 'not_psd'
        if kind is None:
            return cov
        if count:
            self._fall_back(kind)
        return None

    def _fall_back(self, kind: str) -> np.ndarray:
        """Count a step that the drift model covers; log the first of each kind at WARN."""
        counts = self.stats.covariance_fallbacks
        counts[kind] = counts.get(kind, 0) + 1
        if counts[kind] == 1:
            LOG.warning('odometry topic: %s; using the drift model for such steps (%.3g m '
                        'and %.3g rad per sqrt(m), %.3g rad per sqrt(rad))', FALLBACKS[kind],
                        *(getattr(self.config.drift, k) for k in (
                            'translation_m_per_sqrt_m', 'rotation_rad_per_sqrt_m',
                            'rotation_rad_per_sqrt_rad')))
        return np.zeros((6, 6))

    def _append(self, stamp, pose, cum):
        if self._count == len(self._stamps):
            keep = len(self._stamps) // 2  # drop the older half: amortised O(1) per message
            for buf in (self._stamps, self._poses, self._cums):
                buf[:keep] = buf[self._count - keep:self._count]
            self._count = keep
        i = self._count
        self._stamps[i], self._poses[i], self._cums[i] = stamp, pose, cum
        self._count += 1

    def lookup(self, stamp: float):
        """Return (pose (4, 4), P (6, 6)) at a scan stamp, or None when no message matches."""
        stamps, tol = self._stamps[:self._count], self.topic.stamp_tolerance_s
        if not len(stamps):
            return None
        right = int(np.searchsorted(stamps, stamp))
        if (self.topic.interpolate and 0 < right < len(stamps)
                and stamps[right] - stamps[right - 1] <= 2.0 * tol):
            a, b = right - 1, right
            alpha = (stamp - stamps[a]) / (stamps[b] - stamps[a])
            step = lie.log(lie.inverse(self._poses[a]) @ self._poses[b])
            pose = self._poses[a] @ lie.exp(alpha * step)
            self.stats.scans_interpolated += 1
            return pose, (1.0 - alpha) * self._cums[a] + alpha * self._cums[b]
        near = [i for i in (right - 1, right) if 0 <= i < len(stamps)]
        best = min(near, key=lambda i: abs(stamps[i] - stamp))
        if abs(stamps[best] - stamp) > tol:
            return None
        return self._poses[best].copy(), self._cums[best].copy()

    def update(self, points_xyz=None, stamp: float = 0.0,
               point_times=None) -> OdometryEstimate | None:
        """
        Odometry at a scan stamp (s); the points are not used. None when unmatched.

        The increment is relative to the previous matched scan, its covariance the chain
        between the two: world_to_body(P - P_prev).
        """
        with self._lock:
            return self._update(stamp)

    def _update(self, stamp: float) -> OdometryEstimate | None:
        found = self.lookup(stamp)
        if found is None:
            self.stats.scans_unmatched += 1
            return None
        self.stats.scans_matched += 1
        pose, cum = found
        if self._previous is None:
            increment, increment_cov = np.eye(4), np.zeros((6, 6))
        else:
            increment = lie.inverse(self._previous.pose) @ pose
            increment_cov = lie.world_to_body(cum - self._previous.cumulative_cov, pose)
        self._previous = OdometryEstimate(float(stamp), pose, increment,
                                          0.5 * (increment_cov + increment_cov.T), cum)
        return self._previous
