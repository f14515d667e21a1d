"""
A loop record as a pose-graph factor: Gaussian when it enters, robust from the next update.

The factor joins the match node to the query node with the measured pose. A redescending
kernel (Cauchy) linearised at the drifted estimate gives a consistent loop almost no weight,
so a loop enters with its Gaussian noise and the pose graph swaps it for the robust factor
(Huber or Cauchy) once iSAM2 has relinearised near the closed solution.
"""

from dataclasses import dataclass

import gtsam
import numpy as np
from overlapnet_ros.core.detection.loop_record import LoopClosure
from overlapnet_ros.core.mapping.gtsam_tangent import ros_to_tangent_covariance
from overlapnet_ros.core.mapping.odometry_noise import floored

_KERNELS = {'cauchy': gtsam.noiseModel.mEstimator.Cauchy,
            'huber': gtsam.noiseModel.mEstimator.Huber}


@dataclass
class LoopFactor:
    """A loop between two nodes; cov is its (6, 6) tangent covariance (GTSAM order)."""

    record: LoopClosure
    match: int
    query: int
    measured: gtsam.Pose3
    cov: np.ndarray
    information: np.ndarray  # its inverse, for the chi-square tests

    @classmethod
    def create(cls, record: LoopClosure, match: int, query: int, min_sigma: float):
        """Build the factor of a record placed on its nodes, the covariance floored."""
        cov = floored(ros_to_tangent_covariance(record.cov, record.pose), min_sigma)
        return cls(record, match, query, gtsam.Pose3(record.pose), cov, np.linalg.inv(cov))

    def gaussian(self) -> gtsam.BetweenFactorPose3:
        """Return the factor with Gaussian noise."""
        return gtsam.BetweenFactorPose3(self.match, self.query, self.measured,
                                        gtsam.noiseModel.Gaussian.Covariance(self.cov))

    def robust(self, kernel: str, width: float) -> gtsam.BetweenFactorPose3:
        """Return the factor under an M-estimator ('cauchy' or 'huber') of the given width."""
        noise = gtsam.noiseModel.Robust.Create(
            _KERNELS[kernel].Create(width), gtsam.noiseModel.Gaussian.Covariance(self.cov))
        return gtsam.BetweenFactorPose3(self.match, self.query, self.measured, noise)
