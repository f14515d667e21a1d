"""
The ``/loop_closures`` record: one loop constraint as 48 float64 values.

Layout (DESIGN.md, topic contract): 0 ``t_query``, 1 ``t_match`` (stamps, s); 2 ``overlap``
(0-1); 3 ``yaw`` (deg); 4 ``fitness`` (ICP inlier fraction); 5-11 ``x, y, z, qx, qy, qz, qw``:
pose of the query scan in the matched scan's frame, ``inv(T_match) @ T_query``; 12-47 the 6x6
row-major covariance of that pose in ROS order x, y, z, roll, pitch, yaw. This module is the
codec shared by the detector (writer) and the pose graph (reader); it never imports rclpy.

Yaw convention: index 3 is the predicted yaw of the query sensor in the matched scan's
frame, counter-clockwise positive, the convention of the pose at 5-11. The network predicts
the opposite (the match seen from the query, ``geometry.poses.relative_yaw_deg(T_query,
T_match)``); ``record_yaw_deg`` is the one conversion.
"""

from dataclasses import dataclass

import numpy as np
from overlapnet_ros.core.geometry.poses import wrap_deg
from overlapnet_ros.core.geometry.rigid import rigid_poses
from scipy.spatial.transform import Rotation

RECORD_LENGTH = 48
_AXES = ('x', 'y', 'z', 'roll', 'pitch', 'yaw')
FIELD_NAMES = (
    ('t_query', 't_match', 'overlap', 'yaw', 'fitness', 'x', 'y', 'z', 'qx', 'qy', 'qz', 'qw')
    + tuple(f'cov_{row}_{col}' for row in _AXES for col in _AXES))
LABEL = ','.join(FIELD_NAMES)
# Tolerances at the boundary: float32 round trips of a unit quaternion stay far inside these.
QUATERNION_NORM_TOLERANCE = 1e-3
_COVARIANCE_TOLERANCE = 1e-9


def record_yaw_deg(predicted_yaw_deg: float) -> float:
    """
    Turn the network's yaw into the record's: the query in the match's frame, degrees.

    The heads predict the yaw of the matched sensor seen from the query
    (``relative_yaw_deg(T_query, T_match)``); index 3 holds that of the query in the match's
    frame, the yaw of the pose at 5-11: the negation, wrapped to [-180, 180).
    """
    return float(wrap_deg(-float(predicted_yaw_deg)))


def check_label(label: str) -> None:
    """
    Accept a layout label that is empty or names the record's fields (whitespace ignored).

    Raises ValueError naming the first field that differs and the missing / unknown names.
    """
    names = ''.join(str(label).split()).split(',')
    if names == [''] or names == list(FIELD_NAMES):
        return
    first = next((i for i, (got, want) in enumerate(zip(names, FIELD_NAMES)) if got != want),
                 min(len(names), RECORD_LENGTH))
    got = repr(names[first]) if first < len(names) else 'nothing'
    want = repr(FIELD_NAMES[first]) if first < RECORD_LENGTH else 'nothing'
    detail = [f'field {first} is {got}, expected {want}']
    missing = [n for n in FIELD_NAMES if n not in names]
    unknown = [n for n in names if n not in FIELD_NAMES]
    for what, found in (('missing', missing), ('unknown', unknown)):
        if found:
            more = f' and {len(found) - 5} more' if len(found) > 5 else ''
            detail.append(f'{what}: {", ".join(found[:5])}{more}')
    raise ValueError(f'loop record label has {len(names)} names that do not match the '
                     f'/loop_closures field names ({"; ".join(detail)})')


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
    """
    Validate a (4, 4) nearly rigid transform and return its nearest rigid transform, float64.

    Poses composed or printed in floating point are repaired (``geometry.rigid``: silently up
    to an orthonormality error of 1e-4, with a warning up to 1e-2); ValueError ('not a rigid
    transform') for a non-finite pose, a reflection, a worse rotation or a wrong last row.
    """
    pose = np.asarray(pose, dtype=np.float64)
    if pose.shape != (4, 4):
        raise ValueError(f'{name} must be 4x4, got shape {pose.shape}')
    return rigid_poses(pose[None], lambda _: name)[0]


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

    yaw_deg: predicted yaw of the query sensor in the matched scan's frame (index 3), the
    convention of ``pose``; ``record_yaw_deg`` turns the network's yaw into it.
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
    def from_array(cls, values, label: str | None = None) -> 'LoopClosure':
        """
        Decode a 48-value record; ValueError for a wrong length or invalid contents.

        label: the layout's field names if the record came with any (``check_label``); None
        or '' for a record without layout.
        """
        if label is not None:
            check_label(label)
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
