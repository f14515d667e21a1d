"""
The detector with a SLAM stack's odometry (``odometry_source: topic``) on a real revisit.

KITTI 00: the even scans 0-8 out, the odd scans 9-1 back, each a real cloud 0.7-1.4 m from
the nearest scan of the way out; the odometry is KITTI's ground truth sent as
nav_msgs/Odometry would carry it, with one constant covariance (what many stacks publish).
With the shipped settings the detector must close true loops on the way back, whether it
reads that covariance (``accumulated``: it does not grow, so the drift model stands in) or
ignores it (``drift``); without the place extent the gate refuses every metre-off revisit.
"""

import numpy as np
from overlapnet_ros.core.detection.detector import DetectorConfig, LoopDetector
from overlapnet_ros.core.detection.odometry import OdometryConfig, TopicOdometryConfig
from overlapnet_ros.core.detection.selector import SelectorConfig
from overlapnet_ros.core.geometry.poses import pose_error, relative_pose
from overlapnet_ros.core.images.ground_truth import overlap_and_yaw
from overlapnet_ros.core.network.checkpoint import default_weights_path, load_checkpoint
from overlapnet_ros.data.kitti import KittiSequence
import pytest

ORDER = [0, 2, 4, 6, 8, 9, 7, 5, 3, 1]
CONSTANT_COV = np.diag([0.1, 0.1, 0.1, 0.01, 0.01, 0.01]) ** 2
T0 = 1700000000.0


def _detector(model, covariance: str, **selector) -> LoopDetector:
    config = DetectorConfig(
        threads=1, odometry=OdometryConfig(
            source='topic', topic=TopicOdometryConfig(covariance=covariance)),
        selector=SelectorConfig(exclude_recent=3, **selector))
    return LoopDetector(config, model=model)


def _run(detector, kitti, embedded, stamps) -> dict:
    """Send the odometry, then search the embedded scans; returns {query: match} scans."""
    for scan, stamp in zip(ORDER, stamps):
        assert detector.odometry.add_message(stamp, kitti.poses[scan], CONSTANT_COV)
    loops = {}
    for scan in embedded:
        result = detector.search(scan)
        assert result.odometry is not None
        assert np.linalg.eigvalsh(result.odometry.cumulative_cov).min() >= 0
        if result.loop is not None:
            query, match = ORDER[scan.index], ORDER[result.match_index]
            overlap, _ = overlap_and_yaw(kitti[query], kitti.poses[query], kitti[match],
                                         kitti.poses[match])
            shift, angle = pose_error(result.loop.pose,
                                      relative_pose(kitti.poses[match], kitti.poses[query]))
            assert overlap > 0.3 and shift < 0.3 and angle < 2.0, (query, match, shift, angle)
            loops[query] = match
    return loops


def test_topic_odometry_with_constant_covariance_closes_real_revisits(kitti_dir, caplog):
    if not default_weights_path().is_file():
        pytest.skip(f'default model not trained yet ({default_weights_path()} missing)')
    kitti = KittiSequence(kitti_dir)
    model = load_checkpoint(default_weights_path())
    stamps = T0 + 0.1 * np.arange(len(ORDER))
    first = _detector(model, 'accumulated')
    embedded = [first.embed(kitti[scan], stamp) for scan, stamp in zip(ORDER, stamps)]
    found = {'accumulated': _run(first, kitti, embedded, stamps)}
    assert first.odometry.stats.covariance_fallbacks == {'constant': len(ORDER) - 1}
    assert sum('does not grow' in r.getMessage() for r in caplog.records) == 1
    found['drift'] = _run(_detector(model, 'drift'), kitti, embedded, stamps)
    found['no place extent'] = _run(_detector(model, 'accumulated', place_radius_m=0.0),
                                    kitti, embedded, stamps)
    print(f'\nloops (query scan -> match scan): {found}')
    for mode in ('accumulated', 'drift'):
        assert len(set(found[mode]) & {9, 7, 5, 3, 1}) >= 3, found
    assert not found['no place extent']
