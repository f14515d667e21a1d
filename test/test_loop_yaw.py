"""
The sign of the loop record's yaw (index 3) on real KITTI 00 scans turned by a known yaw.

DESIGN.md: index 3 is counter-clockwise positive, the convention of the pose at 5-11 (the
query in the matched scan's frame). The network predicts the opposite (the match seen from
the query), so the record must carry its negation.
"""

import numpy as np
from overlapnet_ros.core.detection.loop_record import LoopClosure, record_yaw_deg
from overlapnet_ros.core.detection.loops import verify_ranked
from overlapnet_ros.core.detection.verification import Verifier, yaw_pose
from overlapnet_ros.core.geometry.poses import relative_pose, relative_yaw_deg, wrap_deg, yaw_deg
from overlapnet_ros.core.network.checkpoint import default_weights_path
from overlapnet_ros.data.kitti import KittiSequence
from overlapnet_ros.ros.messages import loop_closure_from_message, loop_closure_to_message
import pytest
from scipy.spatial.transform import Rotation


@pytest.fixture(scope='module')
def kitti(kitti_dir):
    return KittiSequence(kitti_dir)


def turned(seq, index, yaw):
    """Scan ``index`` seen by its sensor turned ``yaw`` deg counter-clockwise; its true pose."""
    points = seq[index].copy()
    points[:, :3] = points[:, :3] @ yaw_pose(-yaw)[:3, :3].T
    return points, seq.poses[index] @ yaw_pose(yaw)


def record_yaws(values):
    """Index 3 and the yaw of the pose at 5-11 (its quaternion at 8-11) of a record."""
    pose = np.eye(4)
    pose[:3, :3] = Rotation.from_quat(values[8:12]).as_matrix()
    return float(values[3]), float(yaw_deg(pose))


def test_record_yaw_is_the_negated_network_yaw():
    assert record_yaw_deg(-30.0) == 30.0 and record_yaw_deg(50.0) == -50.0
    assert record_yaw_deg(-180.0) == -180.0 and record_yaw_deg(0.0) == 0.0


@pytest.mark.parametrize('query_scan, yaw', [(0, 30.0), (5, 30.0), (5, -50.0), (9, 150.0)])
def test_record_yaw_has_the_sign_of_its_pose_and_of_the_ground_truth(kitti, query_scan, yaw):
    """The heads' yaw is the ground-truth label; ICP refines; the record goes over a message."""
    query, pose_query = turned(kitti, query_scan, yaw)
    truth = float(yaw_deg(relative_pose(kitti.poses[0], pose_query)))  # query in match frame
    heads_yaw = float(relative_yaw_deg(pose_query, kitti.poses[0]))  # the network's label
    assert abs(wrap_deg(truth + heads_yaw)) < 0.1  # opposite conventions, near-planar motion
    verifier = Verifier()
    found = verify_ranked([0], [0], [kitti.timestamps[0]], [0.8], [heads_yaw],
                          float(kitti.timestamps[query_scan]),
                          lambda match, seed: verifier.verify(query, kitti[match], seed), 1)
    assert found.loop is not None, found.verifications
    msg = loop_closure_to_message(found.loop)
    values = np.asarray(msg.data)
    index_3, pose_yaw = record_yaws(values)
    print(f'scan {query_scan} turned {yaw:+.0f}: truth {truth:+.2f}, index 3 {index_3:+.2f}, '
          f'pose {pose_yaw:+.2f} deg')
    assert abs(wrap_deg(index_3 - pose_yaw)) < 1.0
    assert abs(wrap_deg(index_3 - truth)) < 1.0 and abs(wrap_deg(pose_yaw - truth)) < 1.0
    assert np.sign(index_3) == np.sign(yaw)
    back = loop_closure_from_message(msg)
    assert back.yaw_deg == index_3
    np.testing.assert_allclose(back.pose, found.loop.pose, atol=1e-12)


def test_worked_example_a_scan_turned_30_degrees(kitti):
    """README: a query sensor turned +30 deg from the match gives +30 and qz = sin(15 deg)."""
    query, _ = turned(kitti, 0, 30.0)
    verification = Verifier().verify(query, kitti[0], -30.0)
    found = verify_ranked([0], [0], [0.0], [0.9], [-30.0], 1.0,
                          lambda match, seed: verification, 1)
    values = found.loop.to_array()
    assert values[3] == pytest.approx(30.0)
    np.testing.assert_allclose(values[8:12], [0, 0, np.sin(np.radians(15)),
                                              np.cos(np.radians(15))], atol=2e-3)
    np.testing.assert_allclose(values[5:8], 0.0, atol=0.05)


def test_the_detector_publishes_the_pose_convention_with_the_shipped_network(kitti):
    """The whole pipeline: the network's own yaw, ranking, ICP, the record."""
    from overlapnet_ros.core.detection.detector import DetectorConfig, LoopDetector
    if not default_weights_path().is_file():
        pytest.skip(f'default model not trained yet ({default_weights_path()} missing)')
    config = DetectorConfig.model_validate({
        'threads': 1, 'odometry': {'source': 'none'}, 'keep_scores': True,
        'selector': {'exclude_recent': 0, 'gate': 'none'}})
    detector = LoopDetector(config)
    query, pose_query = turned(kitti, 3, -30.0)
    truth = float(yaw_deg(relative_pose(kitti.poses[0], pose_query)))
    detector.process(kitti[0], float(kitti.timestamps[0]))
    result = detector.process(query, float(kitti.timestamps[3]))
    assert result.loop is not None, (result.overlaps, result.yaws_deg, result.verifications)
    index_3, pose_yaw = record_yaws(LoopClosure.from_array(result.loop.to_array()).to_array())
    print(f'network {result.yaws_deg[0]:+.1f}, index 3 {index_3:+.1f}, pose {pose_yaw:+.2f}, '
          f'truth {truth:+.2f} deg')
    # The shipped network's yaw is off by several degrees; a flipped sign is off by ~60.
    assert abs(wrap_deg(index_3 - pose_yaw)) < 15.0 and abs(wrap_deg(index_3 - truth)) < 15.0
    assert abs(wrap_deg(pose_yaw - truth)) < 1.0
