"""
Rigid-body helpers shared by ground truth, odometry, selection and the pose graph.

Poses are (4, 4) float64 homogeneous matrices ``T_world_sensor``; batches are (N, 4, 4).
"""

import numpy as np
from overlapnet_ros.core.geometry import lie


def wrap_deg(angle_deg):
    """Wrap angles in degrees to [-180, 180)."""
    return (np.asarray(angle_deg, dtype=np.float64) + 180.0) % 360.0 - 180.0


def relative_pose(pose_current: np.ndarray, pose_reference: np.ndarray) -> np.ndarray:
    """
    Pose of the reference sensor in the current sensor's frame: ``inv(T_c) @ T_r``.

    Both (4, 4) or broadcastable batches (..., 4, 4). Uses the rigid inverse.
    """
    return lie.inverse(pose_current) @ pose_reference


def yaw_deg(pose: np.ndarray):
    """Heading (rotation about z) of (..., 4, 4) poses, degrees in [-180, 180)."""
    return wrap_deg(np.degrees(np.arctan2(pose[..., 1, 0], pose[..., 0, 0])))


def relative_yaw_deg(pose_current: np.ndarray, pose_reference: np.ndarray):
    """
    Yaw of the reference scan's frame seen from the current scan's frame, degrees.

    Positive when the reference sensor is turned counter-clockwise (about +z) relative to
    the current one. This is the ground-truth yaw label of a pair (current, reference).
    """
    return yaw_deg(relative_pose(pose_current, pose_reference))


def rotation_angle_deg(pose: np.ndarray) -> float:
    """Return the angle (degrees) of the rotation of a (4, 4) pose or a (3, 3) matrix."""
    trace = np.trace(np.asarray(pose)[:3, :3])
    return float(np.degrees(np.arccos(np.clip((trace - 1) / 2, -1, 1))))


def pose_error(estimate: np.ndarray, truth: np.ndarray) -> tuple:
    """Return translation (m) and rotation (deg) of ``inv(truth) @ estimate``, (4, 4) poses."""
    error = lie.inverse(truth) @ estimate
    return float(np.linalg.norm(error[:3, 3])), rotation_angle_deg(error)


def transform_points(pose: np.ndarray, points_xyz: np.ndarray) -> np.ndarray:
    """
    Apply a (4, 4) pose to (N, 3) points; returns (N, 3) in the pose's parent frame.

    Written as three fused multiply-adds rather than a BLAS matmul: an (N, 3) x (3, 3)
    product is memory-bound, and BLAS threads slow it tens of times on a busy machine.
    """
    points_xyz = np.asarray(points_xyz)
    dtype = np.result_type(points_xyz.dtype, np.float32)
    rot = pose[:3, :3].astype(dtype)
    out = np.empty(points_xyz.shape[:-1] + (3,), dtype=dtype)
    for k in range(3):
        out[..., k] = (points_xyz[..., 0] * rot[k, 0] + points_xyz[..., 1] * rot[k, 1]
                       + points_xyz[..., 2] * rot[k, 2] + dtype.type(pose[k, 3]))
    return out
