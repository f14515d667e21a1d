"""Umeyama alignment, ATE, RPE and the KITTI / TUM trajectory files."""

import numpy as np
from overlapnet_ros.core.geometry import lie
from overlapnet_ros.core.mapping.trajectory import (align, ate_rmse, read_kitti, read_tum, rpe,
                                                    umeyama, write_kitti, write_trajectory,
                                                    write_tum)
import pytest
from scipy.spatial.transform import Rotation


def pose(yaw=0.0, xyz=(0.0, 0.0, 0.0), rotvec=None):
    out = np.eye(4)
    rot = Rotation.from_rotvec(rotvec) if rotvec is not None else Rotation.from_euler('z', yaw)
    out[:3, :3] = rot.as_matrix()
    out[:3, 3] = xyz
    return out


def spiral(n=60):
    """Return a 3-D trajectory that is not degenerate for alignment."""
    s = np.linspace(0, 4 * np.pi, n)
    return np.array([pose(a + np.pi / 2, (10 * np.cos(a), 10 * np.sin(a), 0.3 * a)) for a in s])


def test_umeyama_recovers_a_known_similarity():
    rng = np.random.default_rng(0)
    src = rng.normal(0, 3, (50, 3))
    rot = Rotation.from_rotvec([0.3, -0.5, 1.2]).as_matrix()
    trans = np.array([4.0, -2.0, 7.5])
    r, t, s = umeyama(src, 2.5 * src @ rot.T + trans, with_scale=True)
    np.testing.assert_allclose(r, rot, atol=1e-10)
    np.testing.assert_allclose(t, trans, atol=1e-9)
    assert s == pytest.approx(2.5, abs=1e-12)
    r, t, s = umeyama(src, src @ rot.T + trans)
    np.testing.assert_allclose(r, rot, atol=1e-10)
    assert s == 1.0


def test_umeyama_returns_a_rotation_not_a_reflection():
    rng = np.random.default_rng(1)
    src = rng.normal(0, 1, (30, 3))
    mirrored = src * [1.0, 1.0, -1.0]
    r, _, _ = umeyama(src, mirrored)
    assert np.linalg.det(r) == pytest.approx(1.0)


def test_umeyama_rejects_bad_input():
    with pytest.raises(ValueError, match='at least 3'):
        umeyama(np.zeros((2, 3)), np.zeros((2, 3)))
    with pytest.raises(ValueError, match='two \\(N, 3\\) arrays'):
        umeyama(np.zeros((5, 3)), np.zeros((4, 3)))


def test_ate_is_zero_for_a_rigidly_moved_copy_and_recovers_a_known_error():
    gt = spiral()
    moved = pose(rotvec=[0.1, 0.2, 2.0], xyz=(100.0, -50.0, 3.0)) @ gt
    assert ate_rmse(moved, gt) == pytest.approx(0.0, abs=1e-9)
    np.testing.assert_allclose(align(moved, gt), gt, atol=1e-9)
    # Alternating +-0.2 m along the local x: zero mean, so alignment cannot remove it.
    noisy = moved.copy()
    signs = np.where(np.arange(len(gt)) % 2 == 0, 1.0, -1.0)
    noisy[:, :3, 3] += 0.2 * signs[:, None] * moved[:, :3, 0]
    assert ate_rmse(noisy, gt) == pytest.approx(0.2, rel=0.02)


def test_sim3_alignment_removes_scale_that_se3_keeps():
    gt = spiral()
    scaled = gt.copy()
    scaled[:, :3, 3] *= 1.1
    assert ate_rmse(scaled, gt) > 0.3
    assert ate_rmse(scaled, gt, with_scale=True) == pytest.approx(0.0, abs=1e-9)


def test_rpe_measures_a_known_per_step_error():
    gt = spiral(40)
    extra = pose(yaw=np.radians(1.0), xyz=(0.1, 0.0, 0.0))
    steps = lie.inverse(gt[:-1]) @ gt[1:]
    est = [gt[0]]
    for step in steps:
        est.append(est[-1] @ step @ extra)
    trans, rot_deg = rpe(np.array(est), gt, delta=1)
    assert trans == pytest.approx(0.1, rel=1e-6)
    assert rot_deg == pytest.approx(1.0, rel=1e-6)
    with pytest.raises(ValueError, match='delta'):
        rpe(gt, gt, delta=40)


def test_kitti_and_tum_round_trip(tmp_path):
    gt = spiral(7)
    stamps = 1700000000.0 + 0.1 * np.arange(7)
    write_kitti(tmp_path / 'k.txt', gt)
    write_tum(tmp_path / 't.txt', stamps, gt)
    lines = (tmp_path / 'k.txt').read_text().splitlines()
    assert len(lines) == 7 and all(len(line.split()) == 12 for line in lines)
    np.testing.assert_allclose(read_kitti(tmp_path / 'k.txt'), gt, atol=1e-8)
    back_stamps, back = read_tum(tmp_path / 't.txt')
    np.testing.assert_allclose(back_stamps, stamps, atol=1e-9)
    np.testing.assert_allclose(back, gt, atol=1e-8)


def test_file_formats_are_the_standard_ones(tmp_path):
    kitti, tum = write_trajectory(tmp_path / 'out', np.array([12.5]), pose(xyz=(1, 2, 3))[None])
    assert [float(v) for v in kitti.read_text().split()] == [1, 0, 0, 1, 0, 1, 0, 2, 0, 0, 1, 3]
    assert [float(v) for v in tum.read_text().split()] == [12.5, 1, 2, 3, 0, 0, 0, 1]
    (tmp_path / 'bad.txt').write_text('1 2 3\n')
    with pytest.raises(ValueError, match='12 values'):
        read_kitti(tmp_path / 'bad.txt')
    with pytest.raises(ValueError, match='8 values'):
        read_tum(tmp_path / 'bad.txt')


def test_tum_quaternions_printed_with_few_digits_are_normalised(tmp_path):
    gt = spiral(20)
    stamps = 0.1 * np.arange(20)
    quats = Rotation.from_matrix(gt[:, :3, :3]).as_quat()
    rows = np.column_stack([stamps, gt[:, :3, 3], quats])
    np.savetxt(tmp_path / 't.txt', rows, fmt='%.6g', header='t x y z qx qy qz qw')
    _, back = read_tum(tmp_path / 't.txt')
    assert np.abs(np.linalg.norm(rows[:, 4:], axis=1) - 1).max() < 1e-4
    rot = back[:, :3, :3]
    np.testing.assert_allclose(np.swapaxes(rot, 1, 2) @ rot, np.broadcast_to(np.eye(3), rot.shape),
                               atol=1e-14)
    np.testing.assert_allclose(back, gt, atol=1e-5)


@pytest.mark.parametrize('line, reason', [
    ('0.3 1 2 3 0 0 0 0', r'quaternion \[0.0, 0.0, 0.0, 0.0\] is not unit norm'),
    ('0.3 1 2 nan 0 0 0 1', 'non-finite values'),
    ('0.3 1 2 3 0 0 0.5 0.5', r'quaternion .* is not unit norm \(\|q\| = 0.707107\)'),
])
def test_a_tum_line_that_is_no_pose_is_an_error_naming_file_and_line(tmp_path, line, reason):
    path = tmp_path / 't.txt'
    # Line 4 counts the comment and the blank line before it.
    path.write_text(f'# t x y z qx qy qz qw\n0.1 0 0 0 0 0 0 1\n\n{line}\n0.4 0 0 0 0 0 0 1\n')
    with pytest.raises(ValueError, match=f'{path}, line 4: {reason}'):
        read_tum(path)


def test_a_kitti_line_that_is_no_pose_is_an_error_naming_file_and_line(tmp_path):
    path = tmp_path / 'k.txt'
    identity = '1 0 0 0 0 1 0 0 0 0 1 0'
    path.write_text(f'{identity}\n{identity}\n0 1 0 0 1 0 0 0 0 0 1 0\n')
    with pytest.raises(ValueError, match=f'{path}, line 3: not a rigid transform '
                                         r'\(a reflection, det -1\)'):
        read_kitti(path)
