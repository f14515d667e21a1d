"""
Rigid transforms from floating-point input: the nearest rotation, validation and repair.

Pose files print their rotations with 6-7 significant digits (KITTI's poses.txt: off
orthonormal by up to 1.6e-6) and every composition adds rounding, so a pose read or composed
is only nearly rigid. ``rigid_poses`` replaces each one by the nearest rigid transform and
rejects what no rounding explains. Orthonormality error: ``max |R^T R - I|`` over entries.

- up to ``REPAIR_TOLERANCE`` (1e-4): repaired silently. 7 digits give ~2e-6, 6 digits
  ~2e-5, thousands of float64 compositions ~1e-13: five times the worst printing left;
- up to ``REJECT_TOLERANCE`` (1e-2): repaired with an ``ImprecisePoseWarning``: 3-5
  printed digits, still a usable pose (the repair moves it by well under a degree) but
  coarser than the data should be;
- beyond, a reflection (det < 0) or a non-finite value: ValueError naming the pose. A 0.5 %
  scale, a shear, a projection matrix or columns out of order are no rotation.
"""

from typing import Callable
import warnings

import numpy as np
from scipy.spatial.transform import Rotation

REPAIR_TOLERANCE = 1e-4
REJECT_TOLERANCE = 1e-2
_LAST_ROW_TOLERANCE = 1e-9


class ImprecisePoseWarning(UserWarning):
    """A pose was repaired whose rotation is farther from orthonormal than printing explains."""


def orthonormality_error(rotations: np.ndarray) -> np.ndarray:
    """Return ``max |R^T R - I|`` of (..., 3, 3) matrices (or (..., 4, 4) poses): (...,)."""
    rot = np.asarray(rotations, dtype=np.float64)[..., :3, :3]
    gram = np.swapaxes(rot, -1, -2) @ rot
    return np.abs(gram - np.eye(3)).max(axis=(-2, -1))


def nearest_rotation(matrices: np.ndarray) -> np.ndarray:
    """
    Nearest rotations (Frobenius norm) of (..., 3, 3) matrices: the SVD polar factor, det +1.

    ``U diag(1, 1, det(U V^T)) V^T`` for ``M = U S V^T``; exact for a rotation up to
    rounding. A matrix with det < 0 has no nearby rotation: check before.
    """
    u, _, vt = np.linalg.svd(np.asarray(matrices, dtype=np.float64))
    fix = np.ones(u.shape[:-1])
    fix[..., -1] = np.sign(np.linalg.det(u @ vt))
    return (u * fix[..., None, :]) @ vt


def rigid_poses(poses: np.ndarray, where: Callable[[int], str] | None = None) -> np.ndarray:
    """
    Validate (N, 4, 4) nearly rigid poses and return their nearest rigid transforms, float64.

    where(i) names pose i in messages (e.g. ``'poses.txt, line 3'``; default ``'pose i'``).
    Raises ValueError for the first pose that is non-finite, a reflection, off orthonormal by
    more than ``REJECT_TOLERANCE`` or whose last row is not 0 0 0 1; warns once
    (``ImprecisePoseWarning``) when some needed more repair than ``REPAIR_TOLERANCE``.
    """
    poses = np.array(poses, dtype=np.float64)
    where = where or (lambda i: f'pose {i}')
    if poses.ndim != 3 or poses.shape[1:] != (4, 4):
        raise ValueError(f'poses must be (N, 4, 4), got shape {poses.shape}')
    if not len(poses):
        return poses
    finite = np.isfinite(poses).all(axis=(1, 2))
    rot = np.where(finite[:, None, None], poses[:, :3, :3], np.eye(3))
    det, error = np.linalg.det(rot), orthonormality_error(rot)
    last_row = np.abs(np.where(finite[:, None], poses[:, 3], 0) - [0, 0, 0, 1]).max(axis=1)
    reasons = [(~finite, lambda i: 'non-finite values'),
               (det < 0, lambda i: f'a reflection, det {det[i]:.3g}'),
               (error > REJECT_TOLERANCE,
                lambda i: f'rotation off orthonormal by {error[i]:.2g}, more than '
                          f'{REJECT_TOLERANCE:g}'),
               (last_row > _LAST_ROW_TOLERANCE, lambda i: 'last row is not 0 0 0 1')]
    bad = [(int(np.flatnonzero(mask)[0]), reason) for mask, reason in reasons if mask.any()]
    if bad:
        first, reason = min(bad, key=lambda item: item[0])
        raise ValueError(f'{where(first)}: not a rigid transform ({reason(first)})')
    coarse = np.flatnonzero(error > REPAIR_TOLERANCE)
    if len(coarse):
        warnings.warn(f'{where(int(coarse[0]))}: rotation off orthonormal by '
                      f'{error[coarse[0]]:.2g} (more than {REPAIR_TOLERANCE:g}, '
                      f'{len(coarse)} pose(s) like it); replaced by the nearest rotation',
                      ImprecisePoseWarning, stacklevel=2)
    poses[:, :3, :3] = nearest_rotation(rot)
    poses[:, 3] = [0.0, 0.0, 0.0, 1.0]
    return poses


def quaternion_rotations(quats_xyzw: np.ndarray,
                         where: Callable[[int], str] | None = None) -> np.ndarray:
    """
    (N, 4) quaternions x, y, z, w printed in floating point -> (N, 3, 3) rotations.

    The same policy as ``rigid_poses`` on ``| |q| - 1 |``: normalised silently up to
    ``REPAIR_TOLERANCE``, with a warning up to ``REJECT_TOLERANCE``; beyond (a zero or
    non-finite quaternion, a wrong column) ValueError naming ``where(i)``.
    """
    quats = np.asarray(quats_xyzw, dtype=np.float64).reshape(-1, 4)
    where = where or (lambda i: f'quaternion {i}')
    norm = np.linalg.norm(quats, axis=1)
    error = np.where(np.isfinite(norm), np.abs(norm - 1.0), np.inf)
    wrong = np.flatnonzero(error > REJECT_TOLERANCE)
    if len(wrong):
        i = int(wrong[0])
        raise ValueError(f'{where(i)}: quaternion {quats[i].tolist()} is not unit norm '
                         f'(|q| = {norm[i]:.6g})')
    coarse = np.flatnonzero(error > REPAIR_TOLERANCE)
    if len(coarse):
        warnings.warn(f'{where(int(coarse[0]))}: quaternion norm {norm[coarse[0]]:.6g} (off '
                      f'by more than {REPAIR_TOLERANCE:g}, {len(coarse)} like it); normalised',
                      ImprecisePoseWarning, stacklevel=2)
    if not len(quats):
        return np.zeros((0, 3, 3))
    return Rotation.from_quat(quats / norm[:, None]).as_matrix()
