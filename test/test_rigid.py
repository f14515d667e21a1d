"""Nearest rotations and the repair policy for printed poses, on KITTI 00's real poses.txt."""

import warnings

import numpy as np
from overlapnet_ros.core.geometry.rigid import (ImprecisePoseWarning, nearest_rotation,
                                                orthonormality_error, quaternion_rotations,
                                                REJECT_TOLERANCE, REPAIR_TOLERANCE,
                                                rigid_poses)
import pytest
from scipy.linalg import polar
from scipy.spatial.transform import Rotation


@pytest.fixture(scope='module')
def printed_poses(kitti_dir):
    """KITTI 00's camera poses exactly as printed (7 significant digits), (N, 4, 4)."""
    rows = np.loadtxt(kitti_dir / 'poses.txt')
    poses = np.tile(np.eye(4), (len(rows), 1, 1))
    poses[:, :3] = rows.reshape(-1, 3, 4)
    return poses


def test_nearest_rotation_is_the_polar_factor_with_det_plus_one():
    rng = np.random.default_rng(4)
    rotations = Rotation.random(50, random_state=5).as_matrix()
    perturbed = rotations + rng.normal(0, 1e-3, rotations.shape)
    nearest = nearest_rotation(perturbed)
    for m, r in zip(perturbed, nearest):
        np.testing.assert_allclose(r, polar(m)[0], atol=1e-12)
    assert orthonormality_error(nearest).max() < 1e-14
    np.testing.assert_allclose(np.linalg.det(nearest), 1.0, atol=1e-14)
    # A rotation times a symmetric stretch (the printing error's form) gives back the rotation.
    stretch = np.eye(3) + 1e-5 * np.array([[1.0, 0.3, 0.0], [0.3, -2.0, 0.5], [0.0, 0.5, 1.0]])
    np.testing.assert_allclose(nearest_rotation(rotations @ stretch), rotations, atol=1e-14)


def test_kitti_00_printed_poses_are_repaired_without_moving_them(printed_poses):
    before = orthonormality_error(printed_poses)
    print(f'KITTI 00 poses.txt: max |R^T R - I| {before.max():.3g} before, '
          f'{(before > 1e-6).mean():.0%} over 1e-6')
    assert 1e-6 < before.max() < 1e-5 and (before > 1e-6).mean() > 0.2
    with warnings.catch_warnings():
        warnings.simplefilter('error')  # 7 printed digits: repaired silently
        repaired = rigid_poses(printed_poses)
    after = orthonormality_error(repaired)
    print(f'after: {after.max():.3g}')
    assert after.max() < 1e-14 and np.linalg.det(repaired[:, :3, :3]).min() > 0
    # The repair stays within the printing precision of each entry (5e-7 of 1).
    assert np.abs(repaired[:, :3, :3] - printed_poses[:, :3, :3]).max() < 1e-6
    np.testing.assert_array_equal(repaired[:, :3, 3], printed_poses[:, :3, 3])
    # Chaining 4540 repaired increments keeps the poses rigid to float64 rounding.
    chain = np.eye(4)
    for step in np.linalg.inv(repaired[:-1]) @ repaired[1:]:
        chain = chain @ step
    assert orthonormality_error(chain) < 1e-12
    np.testing.assert_allclose(chain, repaired[-1], atol=1e-6)


def test_the_policy_silent_warned_rejected(printed_poses):
    pose = printed_poses[100]
    for scale, outcome in ((1 + 3e-5, 'silent'), (1 + 2e-3, 'warned'), (1 + 0.02, 'rejected')):
        stretched = pose.copy()
        stretched[:3, 0] *= scale  # a 0.003 %, 0.2 %, 2 % longer first column
        error = orthonormality_error(stretched)
        assert (error <= REPAIR_TOLERANCE, error <= REJECT_TOLERANCE) == {
            'silent': (True, True), 'warned': (False, True), 'rejected': (False, False)}[outcome]
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter('always')
            if outcome == 'rejected':
                with pytest.raises(ValueError, match='line 101: not a rigid transform '
                                                     r'\(rotation off orthonormal by 0.04'):
                    rigid_poses(stretched[None], lambda i: f'poses.txt, line {i + 101}')
                continue
            repaired = rigid_poses(stretched[None])[0]
        assert [w.category for w in caught] == ([ImprecisePoseWarning] * (outcome == 'warned'))
        assert orthonormality_error(repaired) < 1e-14


@pytest.mark.parametrize('entry, value, reason', [
    ((1, 1), np.nan, 'non-finite values'), ((0, 3), np.inf, 'non-finite values'),
    ((2, 2), -1.0, 'a reflection, det -1'), ((3, 0), 0.5, 'last row is not 0 0 0 1')])
def test_wrong_poses_are_named(entry, value, reason):
    poses = np.tile(np.eye(4), (5, 1, 1))
    poses[3][entry] = value
    with pytest.raises(ValueError, match=f'pose 3: not a rigid transform \\({reason}'):
        rigid_poses(poses)


def test_quaternions_follow_the_same_policy():
    quats = Rotation.random(4, random_state=1).as_quat()
    np.testing.assert_allclose(quaternion_rotations(quats * (1 + 1e-6)),
                               Rotation.from_quat(quats).as_matrix(), atol=1e-15)
    with pytest.warns(ImprecisePoseWarning, match='quaternion 2: quaternion norm'):
        quaternion_rotations(quats * [[1], [1], [1.003], [1]])
    for wrong in (np.zeros(4), np.array([np.nan, 0, 0, 1]), np.array([0, 0, 0.5, 0.5])):
        with pytest.raises(ValueError, match='line 7: quaternion .* is not unit norm'):
            quaternion_rotations(wrong, lambda i: 'line 7')
