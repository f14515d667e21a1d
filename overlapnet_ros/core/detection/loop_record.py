"""
The ``/loop_closures`` record: one loop constraint as 48 float64 values.

Layout (DESIGN.md, topic contract): 0 ``t_query``, 1 ``t_match`` (stamps, s); 2 ``overlap``
(0-1); 3 ``yaw`` (deg); 4 ``fitness`` (ICP inlier fraction); 5-11 ``x, y, z, qx, qy, qz, qw``:
pose of the query scan in the matched scan's frame, ``inv(T_match) @ T_query``; 12-47 the 6x6
row-major covariance of that pose in ROS order x, y, z, roll, pitch, yaw. This module is the
codec shared by the detector (writer) and the pose graph (reader); it never imports rclpy.
"""

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

RECORD_LENGTH = 48
_AXES = ('x', 'y', 'z', 'roll', 'pitch', 'yaw')
FIELD_NAMES = (
    ('t_query', 't_match', 'overlap', 'yaw', 'fitness', 'x', 'y', 'z', 'qx', 'qy', 'qz', 'qw')
    + tuple(f'cov_{row}_{col}' for row in _AXES for col in _AXES))
LABEL = ','.join(FIELD_NAMES)
# Tolerances at the boundary: float32 round trips of a unit quaternion stay far inside these.
QUATERNION_NORM_TOLERANCE = 1e-3
_ROTATION_TOLERANCE = 1e-6
_COVARIANCE_TOLERANCE = 1e-9


def check_covariance(cov: np.ndarray, name: str = 'covariance') -> np.ndarray:
    """
    Validate a (6, 6) covariance: finite, symmetric and positive semi-definite.

    Returns it as float64, exactly symmetrised. Raises ValueError with the reason.
    """
    cov = np.asarray(cov, dtype=np.float64)
    if cov.shape != (6, 6):
        raise ValueError(f'{name} must be 6x6, got shape {cov.shape}')
    if not np.all(np.isfinite(cov)):
        raise ValueError(f'{name} has non-finite entries')
    scale = max(float(np.abs(cov).max()), 1e-300)
    if np.abs(cov - cov.T).max() > _COVARIANCE_TOLERANCE * scale:
        raise ValueError(f'{name} is not symmetric')
    cov = 0.5 * (cov + cov.T)
    min_eig = float(np.linalg.eigvalsh(cov).min())
    if min_eig < -_COVARIANCE_TOLERANCE * scale:
        raise ValueError(f'{name} is not positive semi-definite (eigenvalue {min_eig:.3g})')
    return cov


def check_pose(pose: np.ndarray, name: str = 'pose') -> np.ndarray:
    """Validate a (4, 4) rigid transform (finite, orthonormal rotation, last row 0 0 0 1)."""
    pose = np.asarray(pose, dtype=np.float64)
    if pose.shape != (4, 4):
        raise ValueError(f'{name} must be 4x4, got shape {pose.shape}')
    if not np.all(np.isfinite(pose)):
        raise ValueError(f'{name} has non-finite entries')
    rot = pose[:3, :3]
    if (np.abs(rot @ rot.T - np.eye(3)).max() > _ROTATION_TOLERANCE
            or np.linalg.det(rot) < 0 or np.abs(pose[3] - [0, 0, 0, 1]).max() > 0):
        raise ValueError(f'{name} is not a rigid transform')
    return pose


def quaternion_to_rotation(quat_xyzw) -> np.ndarray:
    """(4,) quaternion x, y, z, w (near unit norm) -> (3, 3) rotation; ValueError otherwise."""
    quat = np.asarray(quat_xyzw, dtype=np.float64)
    norm = float(np.linalg.norm(quat))
    if not np.isfinite(norm) or abs(norm - 1.0) > QUATERNION_NORM_TOLERANCE:
        raise ValueError(f'quaternion {quat.tolist()} is not unit norm (|q| = {norm:.6g})')
    return Rotation.from_quat(quat / norm).as_matrix()


@dataclass
class LoopClosure:
    """
    One verified loop constraint between the scan at ``t_query`` and the older ``t_match``.

    pose: (4, 4) float64, pose of the query scan in the matched scan's frame.
    cov: (6, 6) float64 covariance of that pose, ROS order x, y, z, roll, pitch, yaw
    (metres, radians). Validated on construction.
    """

    t_query: float
    t_match: float
    overlap: float
    yaw_deg: float
    fitness: float
    pose: np.ndarray
    cov: np.ndarray

    def __post_init__(self):
        """Check the values and normalise types; raise ValueError on bad input."""
        for name in ('t_query', 't_match', 'overlap', 'yaw_deg', 'fitness'):
            value = float(getattr(self, name))
            if not np.isfinite(value):
                raise ValueError(f'{name} is not finite: {value}')
            setattr(self, name, value)
        self.pose = check_pose(self.pose, 'loop pose')
        self.cov = check_covariance(self.cov, 'loop covariance')

    def to_array(self) -> np.ndarray:
        """Encode as the (48,) float64 record."""
        quat = Rotation.from_matrix(self.pose[:3, :3]).as_quat()
        head = [self.t_query, self.t_match, self.overlap, self.yaw_deg, self.fitness]
        return np.concatenate([head, self.pose[:3, 3], quat, self.cov.ravel()])

    @classmethod
    def from_array(cls, values) -> 'LoopClosure':
        """Decode a 48-value record; ValueError for a wrong length or invalid contents."""
        values = np.asarray(values, dtype=np.float64).ravel()
        if values.size != RECORD_LENGTH:
            raise ValueError(
                f'a loop record has {RECORD_LENGTH} values, got {values.size}')
        if not np.all(np.isfinite(values)):
            bad = [FIELD_NAMES[i] for i in np.flatnonzero(~np.isfinite(values))]
            raise ValueError(f'loop record has non-finite values in {", ".join(bad)}')
        pose = np.eye(4)
        pose[:3, :3] = quaternion_to_rotation(values[8:12])
        pose[:3, 3] = values[5:8]
        return cls(t_query=values[0], t_match=values[1], overlap=values[2],
                   yaw_deg=values[3], fitness=values[4], pose=pose,
                   cov=values[12:].reshape(6, 6))
