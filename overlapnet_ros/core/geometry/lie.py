"""
SE(3) exponential, logarithm and adjoint in numpy, and conversions between covariance frames.

Tangent vectors are ``xi = (rho, phi)``: translation part first, then rotation (radians), the
same order as ROS covariances (x, y, z, roll, pitch, yaw). GTSAM orders its Pose3 tangent
(rotation, translation); ``to_gtsam_order`` / ``from_gtsam_order`` swap the blocks.

Three covariance frames are used in this package, all (6, 6) in (translation, rotation) order:

- body: right perturbation ``T' = T exp(xi)``, xi in the pose's own frame (GTSAM's Pose3
  convention after reordering);
- world: left perturbation ``T' = exp(xi) T``, xi in the parent frame at its origin; these
  add up along a chain (covariance.py), which is why cumulative covariances are kept so;
- ros: ``geometry_msgs/PoseWithCovariance``, translation and rotation errors both about the
  pose's position and along the parent frame's axes: ``t' = t + dt``, ``R' = exp(dphi) R``.

All functions take batches (..., 6) / (..., 4, 4) / (..., 6, 6).
"""

import numpy as np
from scipy.spatial.transform import Rotation

_SMALL_ANGLE = 1e-4  # rad: below it the closed forms lose precision, series are used
_GTSAM_ORDER = np.array([3, 4, 5, 0, 1, 2])


def hat(vector: np.ndarray) -> np.ndarray:
    """Skew-symmetric matrices [v]x of (..., 3) vectors: (..., 3, 3)."""
    vector = np.asarray(vector, dtype=np.float64)
    out = np.zeros(vector.shape + (3,))
    x, y, z = vector[..., 0], vector[..., 1], vector[..., 2]
    out[..., 0, 1], out[..., 0, 2], out[..., 1, 2] = -z, y, -x
    out[..., 1, 0], out[..., 2, 0], out[..., 2, 1] = z, -y, x
    return out


def _so3_terms(phi: np.ndarray):
    """Return theta (...,), [phi]x, and the coefficients a = sin/th, b = (1-cos)/th^2, c."""
    theta = np.linalg.norm(phi, axis=-1)
    small = theta < _SMALL_ANGLE
    th = np.where(small, 1.0, theta)
    th2 = theta ** 2
    a = np.where(small, 1.0 - th2 / 6.0, np.sin(th) / th)
    b = np.where(small, 0.5 - th2 / 24.0, (1.0 - np.cos(th)) / th ** 2)
    c = np.where(small, 1.0 / 6.0 - th2 / 120.0, (th - np.sin(th)) / th ** 3)
    return theta, hat(phi), a, b, c


def exp(xi: np.ndarray) -> np.ndarray:
    """Exponential map of (..., 6) twists (rho, phi) -> (..., 4, 4) rigid transforms."""
    xi = np.asarray(xi, dtype=np.float64)
    _, k, a, b, c = _so3_terms(xi[..., 3:])
    k2 = k @ k
    eye = np.eye(3)
    out = np.zeros(xi.shape[:-1] + (4, 4))
    out[..., :3, :3] = eye + a[..., None, None] * k + b[..., None, None] * k2
    left_jacobian = eye + b[..., None, None] * k + c[..., None, None] * k2
    out[..., :3, 3] = (left_jacobian @ xi[..., :3, None])[..., 0]
    out[..., 3, 3] = 1.0
    return out


def log(pose: np.ndarray) -> np.ndarray:
    """Logarithm of (..., 4, 4) rigid transforms -> (..., 6) twists (rho, phi)."""
    pose = np.asarray(pose, dtype=np.float64)
    batch = pose.shape[:-2]
    rot = pose.reshape(-1, 4, 4)[:, :3, :3]
    # scipy's quaternion route stays accurate near theta = pi, where the trace formula fails.
    phi = Rotation.from_matrix(rot).as_rotvec().reshape(batch + (3,))
    theta, k, a, b, _ = _so3_terms(phi)
    small = theta < _SMALL_ANGLE
    th = np.where(small, 1.0, theta)
    # Inverse of the left Jacobian: I - K/2 + d K^2, d -> 1/12 as theta -> 0.
    d = np.where(small, 1.0 / 12.0 + theta ** 2 / 720.0, (1.0 - a / (2.0 * b)) / th ** 2)
    inv_left_jacobian = np.eye(3) - 0.5 * k + d[..., None, None] * (k @ k)
    rho = (inv_left_jacobian @ pose[..., :3, 3:4])[..., 0]
    return np.concatenate([rho, phi], axis=-1)


def inverse(pose: np.ndarray) -> np.ndarray:
    """
    Rigid inverse of (..., 4, 4) transforms: rotation R^T, translation -R^T t; float64.

    The package's one inverse of a pose: exact for a rigid transform and cheaper than
    ``np.linalg.inv``. Not for matrices that are only nearly rigid (e.g. a KITTI ``Tr`` read
    from 7-digit text), where the general inverse is the right one.
    """
    pose = np.asarray(pose, dtype=np.float64)
    rot_t = np.swapaxes(pose[..., :3, :3], -1, -2)
    out = np.zeros(pose.shape)
    out[..., :3, :3] = rot_t
    out[..., :3, 3] = -(rot_t @ pose[..., :3, 3:4])[..., 0]
    out[..., 3, 3] = 1.0
    return out


def adjoint(pose: np.ndarray) -> np.ndarray:
    """
    Adjoint of (..., 4, 4) transforms in (rho, phi) order: (..., 6, 6).

    ``T exp(xi) T^-1 = exp(Ad(T) xi)``; Ad = [[R, [t]x R], [0, R]].
    """
    pose = np.asarray(pose, dtype=np.float64)
    rot = pose[..., :3, :3]
    out = np.zeros(pose.shape[:-2] + (6, 6))
    out[..., :3, :3] = out[..., 3:, 3:] = rot
    out[..., :3, 3:] = hat(pose[..., :3, 3]) @ rot
    return out


def transport(cov: np.ndarray, jacobian: np.ndarray) -> np.ndarray:
    """Return ``J cov J^T`` for (..., 6, 6) covariances and Jacobians."""
    return jacobian @ cov @ np.swapaxes(jacobian, -1, -2)


def _rotation_blocks(rot: np.ndarray) -> np.ndarray:
    out = np.zeros(rot.shape[:-2] + (6, 6))
    out[..., :3, :3] = out[..., 3:, 3:] = rot
    return out


def body_to_ros(cov_body: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """
    Body-frame covariances of (..., 4, 4) poses -> ROS (parent-axes) covariances.

    Only the rotation enters, so ``pose`` may also be the (..., 3, 3) rotation itself.
    """
    return transport(cov_body, _rotation_blocks(np.asarray(pose)[..., :3, :3]))


def ros_to_body(cov_ros: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """ROS (parent-axes) covariances of (..., 4, 4) poses (or rotations) -> body frame."""
    rot_t = np.swapaxes(np.asarray(pose)[..., :3, :3], -1, -2)
    return transport(cov_ros, _rotation_blocks(rot_t))


def world_to_ros(cov_world: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """
    World (left-perturbation) covariances of (..., 4, 4) poses -> ROS covariances.

    Left ``exp(xi) T`` moves the position by ``rho + phi x t``, hence ``dt = rho - [t]x phi``.
    """
    jac = np.broadcast_to(np.eye(6), np.asarray(pose).shape[:-2] + (6, 6)).copy()
    jac[..., :3, 3:] = -hat(np.asarray(pose)[..., :3, 3])
    return transport(cov_world, jac)


def ros_to_world(cov_ros: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """Inverse of ``world_to_ros``."""
    jac = np.broadcast_to(np.eye(6), np.asarray(pose).shape[:-2] + (6, 6)).copy()
    jac[..., :3, 3:] = hat(np.asarray(pose)[..., :3, 3])
    return transport(cov_ros, jac)


def body_to_world(cov_body: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """Body-frame covariances of (..., 4, 4) poses -> world (left) covariances: Ad cov Ad^T."""
    return transport(cov_body, adjoint(pose))


def world_to_body(cov_world: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """World (left) covariances of (..., 4, 4) poses -> body-frame covariances."""
    return transport(cov_world, adjoint(inverse(pose)))


def to_gtsam_order(matrix: np.ndarray) -> np.ndarray:
    """Reorder (..., 6) vectors or (..., 6, 6) matrices from (rho, phi) to (phi, rho)."""
    matrix = np.asarray(matrix)
    if matrix.shape[-2:] == (6, 6):
        return matrix[..., _GTSAM_ORDER, :][..., :, _GTSAM_ORDER]
    return matrix[..., _GTSAM_ORDER]


def from_gtsam_order(matrix: np.ndarray) -> np.ndarray:
    """Reorder from GTSAM's (phi, rho) to (rho, phi); the swap is its own inverse."""
    return to_gtsam_order(matrix)
