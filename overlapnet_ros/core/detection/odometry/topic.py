"""
The ``topic`` odometry source: a SLAM stack's nav_msgs/Odometry stream, matched to scans.

Messages (stamp, pose, 6x6 ROS-order covariance) are buffered with their cumulative world
covariance P (covariance.py). A scan stamp takes the nearest message within the tolerance,
or the interpolation between the two messages around it. Message covariances are read as
configured (``TopicOdometryConfig.covariance``); an all-zero covariance (many SLAM stacks
publish none) falls back to the drift model for that step.
"""

from dataclasses import dataclass

import numpy as np
from overlapnet_ros.core.detection.odometry.config import OdometryConfig
from overlapnet_ros.core.detection.odometry.estimate import OdometryEstimate
from overlapnet_ros.core.geometry import lie
from overlapnet_ros.core.geometry.covariance import chain_increment


@dataclass
class TopicOdometryStats:
    """Counters: messages kept / refused (out of order, bad), scans matched / unmatched."""

    messages: int = 0
    messages_refused: int = 0
    scans_matched: int = 0
    scans_interpolated: int = 0
    scans_unmatched: int = 0


class TopicOdometry:
    """Odometry from buffered nav_msgs/Odometry messages; same ``update`` as KissOdometry."""

    def __init__(self, config: OdometryConfig | None = None):
        self.config = config or OdometryConfig(source='topic')
        self.topic = self.config.topic
        self._floor = np.diag(np.asarray(self.config.min_increment_sigmas) ** 2)
        size = self.topic.max_messages
        self._stamps = np.zeros(size)
        self._poses = np.zeros((size, 4, 4))
        self._cums = np.zeros((size, 6, 6))
        self._count = 0
        self._floor_cum = np.zeros((6, 6))
        self._previous: OdometryEstimate | None = None
        self.stats = TopicOdometryStats()

    @property
    def latest_stamp(self) -> float:
        """Stamp of the newest message (s); -inf before the first one."""
        return float(self._stamps[self._count - 1]) if self._count else -np.inf

    def add_message(self, stamp: float, pose: np.ndarray, cov_ros: np.ndarray | None) -> bool:
        """
        Buffer one message: stamp (s), (4, 4) pose in the odometry frame, (6, 6) covariance.

        Returns False (and counts it) for a stamp not newer than the last or a non-finite
        pose/covariance. None or all-zero covariance: the drift model.
        """
        pose = np.asarray(pose, dtype=np.float64)
        cov = np.zeros((6, 6)) if cov_ros is None else np.asarray(cov_ros, dtype=np.float64)
        if (stamp <= self.latest_stamp or not np.isfinite(stamp)
                or not np.all(np.isfinite(pose)) or not np.all(np.isfinite(cov))):
            self.stats.messages_refused += 1
            return False
        self._append(float(stamp), pose, self._cumulative(pose, cov))
        self.stats.messages += 1
        return True

    def _cumulative(self, pose, cov_ros):
        scale = self.config.covariance_scale
        first = self._count == 0
        previous_pose = pose if first else self._poses[self._count - 1]
        known = self.topic.covariance != 'drift' and np.any(cov_ros)
        cov_ros = 0.5 * (cov_ros + cov_ros.T)
        if not first:
            # The floor accrues per message, so that even a constant published covariance
            # leaves P_i - P_j positive definite between distinct scans.
            self._floor_cum = chain_increment(self._floor_cum, pose, self._floor)
        if self.topic.covariance == 'accumulated' and known:
            return scale * lie.ros_to_world(cov_ros, pose) + self._floor_cum
        if first:
            return np.zeros((6, 6))
        if known:  # increment mode: the step's covariance, in the sensor frame
            step_cov = scale * cov_ros + self._floor
        else:
            step_cov = self._drift(lie.inverse(previous_pose) @ pose) + self._floor
        return chain_increment(self._cums[self._count - 1], pose, step_cov)

    def _drift(self, step):
        length = float(np.linalg.norm(step[:3, 3]))
        sig_t = self.topic.drift_translation * length
        sig_r = self.topic.drift_rotation_rad_per_m * length
        return np.diag([sig_t ** 2] * 3 + [sig_r ** 2] * 3)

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
