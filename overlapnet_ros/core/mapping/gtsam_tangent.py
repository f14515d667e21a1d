"""
GTSAM's Pose3 tangent convention, written with ``core/geometry/lie.py``.

GTSAM perturbs a pose on the right, ``T' = T exp(xi)``, with ``xi = (phi, rho)``: lie.py's
body frame with the rotation block first. ROS covariances (``geometry_msgs``) are in the
parent frame, translation first. These three adapters only reorder lie's results.
"""

import numpy as np
from overlapnet_ros.core.geometry import lie


def ros_to_tangent_covariance(cov_ros: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """
    ROS-order, parent-frame covariances -> GTSAM Pose3 tangent covariances, (..., 6, 6).

    pose: (..., 4, 4), or just its (..., 3, 3) rotation: only the rotation enters.
    """
    return lie.to_gtsam_order(lie.ros_to_body(cov_ros, pose))


def tangent_to_ros_covariance(cov: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """Inverse of ``ros_to_tangent_covariance`` (pose or rotation, as there)."""
    return lie.body_to_ros(lie.from_gtsam_order(cov), pose)


def adjoint(poses: np.ndarray) -> np.ndarray:
    """(..., 4, 4) poses -> (..., 6, 6) adjoints in GTSAM tangent order (rotation first)."""
    return lie.to_gtsam_order(lie.adjoint(poses))
