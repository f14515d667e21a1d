"""The 48-value ``/loop_closures`` record: layout, round trip and rejection of bad input."""

import numpy as np
from overlapnet_ros.core.detection.loop_record import (check_label, check_pose, FIELD_NAMES, LABEL,
                                                       LoopClosure, RECORD_LENGTH)
from overlapnet_ros.core.geometry.rigid import ImprecisePoseWarning, orthonormality_error
import pytest
from scipy.spatial.transform import Rotation


def make_loop(seed=0) -> LoopClosure:
    rng = np.random.default_rng(seed)
    pose = np.eye(4)
    pose[:3, :3] = Rotation.from_rotvec(rng.normal(0, 0.5, 3)).as_matrix()
    pose[:3, 3] = rng.normal(0, 5, 3)
    root = rng.normal(0, 0.1, (6, 6))
    return LoopClosure(t_query=1700000123.25, t_match=1700000001.5, overlap=0.62,
                       yaw_deg=-12.5, fitness=0.91, pose=pose, cov=root @ root.T)


def test_field_names_follow_the_contract():
    assert len(FIELD_NAMES) == RECORD_LENGTH == 48
    assert len(set(FIELD_NAMES)) == 48
    assert LABEL.split(',') == list(FIELD_NAMES)
    assert FIELD_NAMES[:12] == ('t_query', 't_match', 'overlap', 'yaw', 'fitness',
                                'x', 'y', 'z', 'qx', 'qy', 'qz', 'qw')
    assert FIELD_NAMES[12] == 'cov_x_x'
    assert FIELD_NAMES[12 + 1] == 'cov_x_y'
    assert FIELD_NAMES[12 + 6 * 5 + 4] == 'cov_yaw_pitch'
    assert FIELD_NAMES[47] == 'cov_yaw_yaw'


def test_to_array_layout():
    loop = make_loop()
    values = loop.to_array()
    assert values.shape == (48,) and values.dtype == np.float64
    assert values[0] == 1700000123.25 and values[1] == 1700000001.5
    assert values[2:5].tolist() == [0.62, -12.5, 0.91]
    np.testing.assert_array_equal(values[5:8], loop.pose[:3, 3])
    quat = values[8:12]
    np.testing.assert_allclose(np.linalg.norm(quat), 1.0, atol=1e-12)
    np.testing.assert_allclose(Rotation.from_quat(quat).as_matrix(), loop.pose[:3, :3],
                               atol=1e-12)
    np.testing.assert_array_equal(values[12:].reshape(6, 6), loop.cov)


def test_round_trip_is_exact_up_to_quaternion_rounding():
    loop = make_loop(3)
    back = LoopClosure.from_array(loop.to_array())
    for name in ('t_query', 't_match', 'overlap', 'yaw_deg', 'fitness'):
        assert getattr(back, name) == getattr(loop, name)
    np.testing.assert_allclose(back.pose, loop.pose, atol=1e-12)
    np.testing.assert_array_equal(back.cov, loop.cov)


def test_slightly_unnormalised_quaternion_is_accepted_and_normalised():
    values = make_loop().to_array()
    values[8:12] *= 1.0 + 1e-5
    pose = LoopClosure.from_array(values).pose
    np.testing.assert_allclose(pose[:3, :3] @ pose[:3, :3].T, np.eye(3), atol=1e-12)


def bad(index_value_pairs):
    values = make_loop().to_array()
    for index, value in index_value_pairs:
        values[index] = value
    return values


@pytest.mark.parametrize('values, message', [
    (np.zeros(47), 'has 48 values, got 47'),
    (np.zeros(50), 'has 48 values, got 50'),
    (bad([(0, np.nan)]), 'non-finite values in t_query'),
    (bad([(20, np.inf)]), 'cov_y_z'),
    (bad([(8, 0.0), (9, 0.0), (10, 0.0), (11, 0.0)]), 'not unit norm'),
    (bad([(8, 2.0)]), 'not unit norm'),
    (bad([(12, -1.0)]), 'not positive semi-definite'),
    (bad([(13, 0.5)]), 'not symmetric'),
])
def test_bad_records_raise_clear_errors(values, message):
    with pytest.raises(ValueError, match=message):
        LoopClosure.from_array(values)


def test_constructor_validates_pose_and_covariance():
    loop = make_loop()
    with pytest.raises(ValueError, match='not a rigid transform'):
        LoopClosure(0.0, 1.0, 0.5, 0.0, 0.5, 2.0 * np.eye(4), loop.cov)
    with pytest.raises(ValueError, match='6x6'):
        LoopClosure(0.0, 1.0, 0.5, 0.0, 0.5, np.eye(4), np.eye(3))
    with pytest.raises(ValueError, match='overlap is not finite'):
        LoopClosure(0.0, 1.0, np.nan, 0.0, 0.5, np.eye(4), loop.cov)


def test_nearly_rigid_poses_are_repaired_and_wrong_ones_rejected():
    """A pose printed with 7 digits is repaired silently, one with 4 with a warning."""
    pose = make_loop().pose
    printed = np.array([[float(f'{v:.7g}') for v in row] for row in pose])
    assert orthonormality_error(printed) > 1e-8
    repaired = check_pose(printed)
    assert orthonormality_error(repaired) < 1e-14 and np.linalg.det(repaired[:3, :3]) > 0
    np.testing.assert_allclose(repaired, pose, atol=1e-6)
    coarse = np.array([[float(f'{v:.3f}') for v in row] for row in pose])
    assert 1e-4 < orthonormality_error(coarse) < 1e-2
    with pytest.warns(ImprecisePoseWarning, match='loop pose: rotation off orthonormal'):
        loop = LoopClosure(0.0, 1.0, 0.5, 0.0, 0.5, coarse, np.eye(6))
    assert orthonormality_error(loop.pose) < 1e-14
    reflected = pose @ np.diag([1.0, 1.0, -1.0, 1.0])
    with pytest.raises(ValueError, match=r'not a rigid transform \(a reflection, det -1'):
        check_pose(reflected)
    with pytest.raises(ValueError, match='odometry pose: not a rigid transform .*off orthonormal'):
        check_pose(np.diag([1.02, 1.0, 1.0, 1.0]), 'odometry pose')
    with pytest.raises(ValueError, match='non-finite'):
        check_pose(np.where(np.eye(4) > 0, np.nan, 0.0))


@pytest.mark.parametrize('label', ['', '   ', LABEL, ', '.join(FIELD_NAMES),
                                   '\n'.join(FIELD_NAMES).replace('\n', ' ,\n'),
                                   f' {LABEL} '])
def test_a_label_with_the_field_names_is_accepted_whatever_its_whitespace(label):
    check_label(label)
    back = LoopClosure.from_array(make_loop().to_array(), label)
    assert back.yaw_deg == -12.5


@pytest.mark.parametrize('label, message', [
    (LABEL.replace(',yaw,', ',heading,'), r"field 3 is 'heading', expected 'yaw'.*"
                                          r'missing: yaw; unknown: heading'),
    (','.join(FIELD_NAMES[:47]), "has 47 names.*field 47 is nothing, expected 'cov_yaw_yaw'"),
    ('t_cur,t_prev', "has 2 names.*field 0 is 't_cur', expected 't_query'.*and 43 more"),
    (','.join(FIELD_NAMES[:3] + FIELD_NAMES[4:5] + FIELD_NAMES[3:4] + FIELD_NAMES[5:]),
     "field 3 is 'fitness', expected 'yaw'"),
])
def test_a_label_with_other_names_is_an_error_naming_the_difference(label, message):
    with pytest.raises(ValueError, match=message):
        check_label(label)
    with pytest.raises(ValueError, match='do not match the /loop_closures field names'):
        LoopClosure.from_array(make_loop().to_array(), label)
