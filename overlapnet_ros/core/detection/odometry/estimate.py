"""
What every odometry source yields per scan, and the stub source for ``source: none``.

``OdometryRejected``: a scan whose registration was not trusted (internal source); the chain
goes on from the last good pose.

``OdometryEstimate``: the pose, the increment since the previous scan with its body-frame
covariance, and the cumulative world-frame covariance P (``geometry.covariance``) that the
feature cache stores and the selector gates with.
"""

from dataclasses import dataclass

import numpy as np
from overlapnet_ros.core.geometry import lie


@dataclass
class OdometryEstimate:
    """
    Odometry at one scan.

    pose: (4, 4) T_odom_sensor; increment: (4, 4) T_prev^-1 T (identity for the first scan);
    increment_cov: (6, 6) its covariance in the scan's frame, ROS order x y z roll pitch yaw
    (m^2, rad^2); cumulative_cov: (6, 6) P, world (left-perturbation) covariance of ``pose``
    in (rho, phi) order, the quantity to store per scan for the gate. reset: the source
    lost track and started over here (a new local map): earlier poses are not comparable.
    """

    stamp: float
    pose: np.ndarray
    increment: np.ndarray
    increment_cov: np.ndarray
    cumulative_cov: np.ndarray
    reset: bool = False

    def pose_covariance_ros(self) -> np.ndarray:
        """(6, 6) pose covariance as nav_msgs/Odometry carries it (parent axes, ROS order)."""
        return lie.world_to_ros(self.cumulative_cov, self.pose)


@dataclass
class OdometryRejected:
    """A registration the odometry did not trust; its state is as before the scan."""

    stamp: float
    reason: str


class NoOdometry:
    """The stub source for ``source: none``: no poses, so the selector does not gate."""

    def update(self, points_xyz=None, stamp: float = 0.0, point_times=None) -> None:
        """Return None: there is no odometry."""
        return None
