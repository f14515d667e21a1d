"""
Loop tracking: a verified loop followed to the next scans of a revisit with the odometry.

The prediction on a synthetic drive out and back with a drifted odometry (it must undo the
drift exactly, also from a second session's own odometry frame into the first's), then the
detector on the real KITTI revisit of test_detector_topic_odometry: the scans after the
first loop are followed (one head evaluation, the finest ICP stage), their loops true and
equal to the full search's; a followed candidate that fails gives the scan the full search,
unless the node's odometry is behind (``full_search=False``): then a scan is given its
followed loop alone, or nothing.
"""

import numpy as np
from overlapnet_ros.core.detection.detector import DetectorConfig, LoopDetector
from overlapnet_ros.core.detection.feature_cache import FeatureCache, FeatureCacheConfig
from overlapnet_ros.core.detection.odometry import OdometryConfig, TopicOdometryConfig
from overlapnet_ros.core.detection.selector import SelectorConfig
from overlapnet_ros.core.detection.tracking import LoopTracker, LoopTrackingConfig
from overlapnet_ros.core.detection.verification import yaw_pose
from overlapnet_ros.core.geometry.poses import pose_error, relative_pose
from overlapnet_ros.core.images.ground_truth import overlap_and_yaw
from overlapnet_ros.core.network.checkpoint import default_weights_path, load_checkpoint
from overlapnet_ros.data.kitti import KittiSequence
import pytest
from test_detector_topic_odometry import CONSTANT_COV as COV, ORDER, T0
import torch


def _pose(x, y, yaw_deg):
    pose = yaw_pose(yaw_deg)
    pose[:2, 3] = x, y
    return pose


@pytest.fixture
def drive():
    """50 scans out along +x (1 m apart), then back 3.5 m to the side, odometry drifted."""
    cache = FeatureCache((128, 8), FeatureCacheConfig(keyframe_distance_m=0,
                                                      keyframe_angle_deg=0))
    for k in range(50):
        cache.append(0.1 * k, torch.zeros(128, 8), _pose(k, 0, 0), COV, scan_index=k)
    truth = {50 + k: _pose(49.2 - k, 3.5, 180) for k in range(50)}  # the way back
    drift = _pose(0.8, -0.5, 3.0)  # what the odometry got wrong by then
    odometry = {i: drift @ pose for i, pose in truth.items()}
    return cache, truth, odometry


def test_the_prediction_undoes_the_odometry_drift(drive):
    cache, truth, odometry = drive
    tracker = LoopTracker()
    # query 60 closed a loop with scan 39: its verified pose in 39's frame is the true one
    tracker.accept(60, odometry[60], cache.poses[39], relative_pose(cache.poses[39], truth[60]),
                   cache.session)
    for query in (61, 70, 90):
        followed = tracker.predict(cache, query, odometry[query], exclude_recent=5)
        offsets = np.linalg.norm(cache.poses[:, :3, 3] - truth[query][:3, 3], axis=1)
        nearest = int(np.argmin(offsets))
        assert followed.scan_index == nearest
        expected = relative_pose(cache.poses[nearest], truth[query])
        np.testing.assert_allclose(followed.guess, expected, atol=1e-9)
        assert followed.offset_m == pytest.approx(np.hypot(0.2, 3.5))


def test_a_loop_into_an_earlier_session_is_followed_in_its_frame(drive):
    """A second session (a resumed cache) with its own odometry frame, no link between."""
    cache, truth, odometry = drive
    cache.session += 1  # what a load does; the drive's way out is now session 0
    frame = _pose(-40.0, 25.0, 70.0)  # where the new session's odometry started
    second = {i: frame @ pose for i, pose in odometry.items()}
    tracker = LoopTracker()
    loop = relative_pose(cache.poses[39], truth[60])
    tracker.accept(60, second[60], cache.poses[39], loop, cache.session, match_session=0)
    for query in (61, 70, 90):
        followed = tracker.predict(cache, query, second[query], exclude_recent=5)
        nearest = int(np.argmin(np.linalg.norm(cache.poses[:, :3, 3] - truth[query][:3, 3],
                                               axis=1)))
        assert followed.scan_index == nearest
        np.testing.assert_allclose(followed.guess, relative_pose(cache.poses[nearest],
                                                                 truth[query]), atol=1e-9)
    # session 0's rows only: the match's session is the one searched
    tracker.accept(60, second[60], cache.poses[39], loop, cache.session, match_session=1)
    assert tracker.predict(cache, 61, second[61], 5) is None
    # an odometry reset after the loop (a third session) ends it
    tracker.accept(60, second[60], cache.poses[39], loop, cache.session, match_session=0)
    cache.session += 1
    assert tracker.predict(cache, 61, second[61], 5) is None


def test_nothing_is_followed_past_its_limits(drive):
    cache, truth, odometry = drive
    tracker = LoopTracker(LoopTrackingConfig(max_gap_scans=30, max_offset_m=5.0))
    assert tracker.predict(cache, 61, odometry[61], exclude_recent=5) is None  # no loop yet
    tracker.accept(60, odometry[60], cache.poses[39], relative_pose(cache.poses[39], truth[60]),
                   cache.session)
    assert tracker.predict(cache, 90, odometry[90], 5) is not None
    assert tracker.predict(cache, 91, odometry[91], 5) is None  # 31 scans after the loop
    # only scans more than exclude_recent before the query are candidates: here 0..20,
    # the nearest of them (20) 28 m from the predicted position
    assert tracker.predict(cache, 61, odometry[61], exclude_recent=40) is None
    far = LoopTracker(LoopTrackingConfig(max_offset_m=100.0))
    far.accept(60, odometry[60], cache.poses[39], relative_pose(cache.poses[39], truth[60]),
               cache.session)
    assert far.predict(cache, 61, odometry[61], exclude_recent=40).scan_index == 20
    assert far.predict(cache, 61, odometry[61], exclude_recent=61) is None
    # a query the old drive never passed near
    assert tracker.predict(cache, 62, odometry[62] @ _pose(0, -9, 0), 5) is None
    cache.session += 1  # the odometry reset: another frame
    assert tracker.predict(cache, 61, odometry[61], 5) is None
    cache.session -= 1
    tracker.forget()
    assert tracker.predict(cache, 61, odometry[61], 5) is None
    # a loop without an odometry pose (odometry_source none) replaces the one followed so far
    tracker.accept(60, odometry[60], cache.poses[39], relative_pose(cache.poses[39], truth[60]),
                   cache.session)
    assert tracker.predict(cache, 61, odometry[61], 5) is not None
    tracker.accept(60, odometry[60], None, relative_pose(cache.poses[39], truth[60]),
                   cache.session)
    assert tracker.predict(cache, 61, odometry[61], 5) is None
    assert tracker.predict(cache, 61, None, 5) is None
    off = LoopTracker(LoopTrackingConfig(enabled=False))
    off.accept(60, odometry[60], cache.poses[39], relative_pose(cache.poses[39], truth[60]),
               cache.session)
    assert off.predict(cache, 61, odometry[61], 5) is None


# KITTI 00: the even scans out, the odd ones back (test_detector_topic_odometry's ORDER),
# with the odometry from the turn (scan 8) on drifted by 1 m and 2 degrees
DRIFT = _pose(0.3, 1.0, 2.0)


@pytest.fixture(scope='module')
def kitti_run(kitti_dir):
    if not default_weights_path().is_file():
        pytest.skip(f'default model not trained yet ({default_weights_path()} missing)')
    kitti = KittiSequence(kitti_dir)
    model = load_checkpoint(default_weights_path())
    poses = [kitti.poses[s] if k < 4 else DRIFT @ kitti.poses[s] for k, s in enumerate(ORDER)]
    stamps = T0 + 0.1 * np.arange(len(ORDER))
    return kitti, model, poses, stamps


def _detector(model, tracking: bool) -> LoopDetector:
    return LoopDetector(DetectorConfig(
        threads=1, odometry=OdometryConfig(source='topic',
                                           topic=TopicOdometryConfig(covariance='drift')),
        selector=SelectorConfig(exclude_recent=3), tracking=LoopTrackingConfig(enabled=tracking)),
        model=model)


def _run(detector, kitti_run, spoil=None, behind=None) -> dict:
    """
    Search the drive; returns {query scan: SearchResult} of the scans with a loop.

    behind: a dict, the node's odometry backlog from the first loop on: no full search
    then; it gets {query scan: SearchResult} of the scans left without a loop so.
    """
    kitti, _, poses, stamps = kitti_run
    for pose, stamp in zip(poses, stamps):
        assert detector.odometry.add_message(stamp, pose, COV)
    found = {}
    for k, (scan, stamp) in enumerate(zip(ORDER, stamps)):
        full = behind is None or not found
        result = detector.search(detector.embed(kitti[scan], stamp), full_search=full)
        if not full and result.loop is None:
            behind[scan] = result
        if result.loop is None:
            continue
        query, match = scan, ORDER[result.match_index]
        overlap, _ = overlap_and_yaw(kitti[query], kitti.poses[query], kitti[match],
                                     kitti.poses[match])
        shift, angle = pose_error(result.loop.pose,
                                  relative_pose(kitti.poses[match], kitti.poses[query]))
        assert overlap > 0.3 and shift < 0.3 and angle < 2.0, (query, match, shift, angle)
        found[query] = result
        if spoil is not None and len(found) == 1:  # the first loop's pose, 90 degrees off
            detector.tracker.accept(k, poses[k], poses[result.match_index],
                                    result.loop.pose @ yaw_pose(90.0), detector.cache.session)
    return found


def test_a_real_revisit_is_followed_after_its_first_loop(kitti_run):
    model = kitti_run[1]
    followed = _run(_detector(model, True), kitti_run)
    full = _run(_detector(model, False), kitti_run)
    print(f'\nfollowed: {[(q, r.followed, r.n_evaluated) for q, r in followed.items()]}; '
          f'full search: {[(q, r.n_evaluated) for q, r in full.items()]}')
    first, *rest = followed
    assert not followed[first].followed and len(rest) >= 2
    # scan 9's nearest candidate (scan 2; 4 and 6 are too recent) is 5.3 m away, beyond
    # max_offset_m: the full search
    assert [q for q in rest if not followed[q].followed] == [9]
    assert all(followed[q].n_evaluated == 1 for q in rest if q != 9)
    assert sum(r.n_evaluated for r in followed.values()) < sum(r.n_evaluated
                                                               for r in full.values())
    same = [q for q in followed if q in full
            and followed[q].match_index == full[q].match_index]
    assert len(same) >= 2
    for q in same:  # the finest stage from the prediction: the full search's pose
        shift, angle = pose_error(followed[q].loop.pose, full[q].loop.pose)
        assert shift < 0.05 and angle < 0.5, (q, shift, angle)


def test_a_failed_follow_gives_the_scan_the_full_search(kitti_run):
    detector = _detector(kitti_run[1], True)
    found = _run(detector, kitti_run, spoil=True)
    first, second, *_ = found
    assert detector.counters['follow_failed'] == 1
    assert not found[second].followed  # found by the full search after the failed follow
    tried = found[second].verifications
    assert len(tried) >= 2 and not tried[0][1].accepted and tried[-1][1].accepted


def test_with_the_odometry_behind_only_the_followed_loop_is_tried(kitti_run):
    model = kitti_run[1]
    full = _run(_detector(model, True), kitti_run)
    yielded = {}
    detector = _detector(model, True)
    found = _run(detector, kitti_run, behind=yielded)
    first, *rest = found
    # after the first loop the followed scans close the same loops as with the full search;
    # scan 9, which needs the full search (test_a_real_revisit_is_followed_after_its_first_
    # loop), is given nothing: no gate, no head, no verification
    assert rest == [q for q in full if q not in (first, 9)] and 9 in yielded
    assert all(found[q].followed and found[q].n_evaluated == 1 for q in rest)
    assert yielded[9].n_evaluated == 0 and yielded[9].n_gated == 0
    assert not yielded[9].verifications
    # the same keyframes as with the full search, up to a near-tie: the scans of the way
    # back lie between two of the way out (3 is 0.71 m from 2 and 0.73 m from 4), and which
    # one the followed prediction lands nearer to depends on ICP's last digits (the full
    # run follows from scan 9's loop, this one from 8's)
    kitti = kitti_run[0]
    for q in rest:
        a, b = ORDER[found[q].match_index], ORDER[full[q].match_index]
        d = [np.linalg.norm(kitti.poses[m][:3, 3] - kitti.poses[q][:3, 3]) for m in (a, b)]
        assert a == b or abs(d[0] - d[1]) < 0.1, (q, a, b, d)
