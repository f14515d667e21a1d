"""Ground-truth overlap (eq. 3) and relative yaw on real KITTI scans."""

import numpy as np
from overlapnet_ros.core.geometry.poses import relative_yaw_deg, wrap_deg
from overlapnet_ros.core.images.ground_truth import (GroundTruthConfig, make_pairs,
                                                     overlap_and_yaw, sequence_pair_overlaps)
from overlapnet_ros.data.kitti import KittiSequence
import pytest
from scipy.spatial.transform import Rotation


@pytest.fixture(scope='module')
def kitti(kitti_dir):
    return KittiSequence(kitti_dir)


def yaw_pose(yaw_deg, xyz=(0.0, 0.0, 0.0)):
    pose = np.eye(4)
    pose[:3, :3] = Rotation.from_euler('z', yaw_deg, degrees=True).as_matrix()
    pose[:3, 3] = xyz
    return pose


def test_scans_0_and_9_overlap_as_documented(kitti):
    # shared/data/README.md: 6.7 m apart, overlap about 0.52 (current 9, reference 0).
    overlap, yaw = overlap_and_yaw(kitti[9], kitti.poses[9], kitti[0], kitti.poses[0])
    assert overlap == pytest.approx(0.52, abs=0.02)
    assert abs(yaw) < 5.0


def test_scan_with_itself_overlaps_fully_and_rotation_is_recovered(kitti):
    scan = kitti[0]
    assert overlap_and_yaw(scan, np.eye(4), scan, np.eye(4))[0] == pytest.approx(1.0)
    # The same scan seen by a sensor turned by +40 degrees: the points expressed in the
    # turned frame are R^T p, and with the right poses the overlap stays full.
    turned = scan.copy()
    turned[:, :3] = scan[:, :3] @ Rotation.from_euler('z', 40, degrees=True).as_matrix()
    overlap, yaw = overlap_and_yaw(scan, np.eye(4), turned, yaw_pose(40))
    assert overlap > 0.97
    assert yaw == pytest.approx(40.0)
    # With wrong poses (identity for both) the overlap collapses.
    assert overlap_and_yaw(scan, np.eye(4), turned, np.eye(4))[0] < 0.5


def test_far_pairs_are_zero_and_skipped_without_projecting(kitti):
    poses = np.stack([np.eye(4), yaw_pose(0, (151.0, 0, 0)), yaw_pose(0, (149.0, 0, 0))])
    calls = []

    class Counting:
        def __getitem__(self, index):
            calls.append(index)
            return kitti[0]

    overlaps = sequence_pair_overlaps(Counting(), poses, np.array([[1, 0], [2, 0]]))
    assert overlaps[0] == 0.0
    assert 1 not in calls and 2 in calls


def test_min_normalisation_is_never_below_current(kitti):
    current = overlap_and_yaw(kitti[9], kitti.poses[9], kitti[0], kitti.poses[0])[0]
    minimum = overlap_and_yaw(kitti[9], kitti.poses[9], kitti[0], kitti.poses[0],
                              GroundTruthConfig(normalization='min'))[0]
    assert minimum >= current and minimum <= 1.0


def test_sequence_overlaps_decrease_with_distance(kitti):
    pairs = make_pairs(len(kitti), 'all')
    overlaps = sequence_pair_overlaps(kitti, kitti.poses, pairs)
    assert len(pairs) == 45
    gap = pairs[:, 0] - pairs[:, 1]
    means = [overlaps[gap == g].mean() for g in range(1, 10)]
    assert all(a > b for a, b in zip(means, means[1:]))
    parallel = sequence_pair_overlaps(kitti, kitti.poses, pairs, workers=2)
    np.testing.assert_array_equal(parallel, overlaps)
    single = overlap_and_yaw(kitti[9], kitti.poses[9], kitti[0], kitti.poses[0])[0]
    assert overlaps[(pairs[:, 0] == 9) & (pairs[:, 1] == 0)][0] == pytest.approx(single)


def test_pair_specs():
    assert make_pairs(4, 'all').tolist() == [[1, 0], [2, 0], [2, 1], [3, 0], [3, 1], [3, 2]]
    assert make_pairs(4, 'window:1').tolist() == [[1, 0], [2, 1], [3, 2]]
    for bad in ('window:x', 'window:0', 'some'):
        with pytest.raises(ValueError, match='pair spec'):
            make_pairs(4, bad)


def test_yaw_sign_and_wrapping():
    assert relative_yaw_deg(yaw_pose(10), yaw_pose(30)) == pytest.approx(20.0)
    assert relative_yaw_deg(yaw_pose(170), yaw_pose(-170)) == pytest.approx(20.0)
    assert wrap_deg(180.0) == -180.0 and wrap_deg(-190.0) == pytest.approx(170.0)


def test_no_pairs_is_an_empty_result_in_every_mode(kitti):
    for workers in (1, 2):
        out = sequence_pair_overlaps(kitti, kitti.poses, np.zeros((0, 2), np.int64),
                                     workers=workers)
        assert out.shape == (0,)
