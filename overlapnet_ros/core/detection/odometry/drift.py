"""
The drift model: a random walk in distance travelled and angle turned, per increment.

It floors every source's increment covariance (KISS-ICP's eq. 13 is far smaller than its real
drift) and stands in for a topic's covariance where that is unusable.
"""

import numpy as np
from overlapnet_ros.core.detection.odometry.config import OdometryConfig
from overlapnet_ros.core.geometry.drift import drift_variances


class DriftModel:
    """Body-frame (6, 6) covariance of an increment, ROS order x y z roll pitch yaw."""

    def __init__(self, config: OdometryConfig):
        self.rates = config.drift
        self.constant = np.diag(np.asarray(config.min_increment_sigmas, dtype=np.float64) ** 2)

    def covariance(self, increment: np.ndarray) -> np.ndarray:
        """
        Return the drift of one (4, 4) increment T_prev^-1 T plus the per-scan constant.

        Variances grow linearly with the step's length (m) and rotation angle (rad), so the
        sum over a stretch does not depend on how many scans it was cut into.
        """
        var_t, var_r = drift_variances(increment, self.rates)
        return np.diag([var_t] * 3 + [var_r] * 3) + self.constant
