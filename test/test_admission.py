"""
What may enter the odometry and the cache: stamps in order, registrations that make sense.

The odometry check runs KISS-ICP on real KITTI 00 scans with a cloud of noise and scans of
other sequences slipped in between them.
"""

import numpy as np
from overlapnet_ros.core.detection.admission import ScanRefused, StampGuard
from overlapnet_ros.core.detection.odometry.config import OdometryConfig
from overlapnet_ros.core.detection.odometry.estimate import OdometryEstimate, OdometryRejected
from overlapnet_ros.core.detection.odometry.kiss import KissOdometry
import pytest


def refused(guard, stamp):
    try:
        guard.check(stamp)
    except ScanRefused as error:
        return error.kind
    return None


def test_stamps_must_increase_and_a_jump_waits_for_three_in_a_row():
    guard = StampGuard(max_jump_s=30.0, confirm=3)
    kinds = [refused(guard, t) for t in (
        10.0, 10.1, 10.1, 10.05, float('nan'), 10.2,  # duplicate, late, NaN
        1e9, 10.3,  # one far-future stamp: refused, and it does not shut out the next
        500.0, 500.1, 500.2, 500.3, 10.4)]  # a new time line, taken at its third scan
    assert kinds == [None, None, 'stale_stamp', 'stale_stamp', 'bad_stamp', None,
                     'stamp_jump', None, 'stamp_jump', 'stamp_jump', None, None, 'stale_stamp']
    assert guard.timeline_changes == 1 and guard.last == 500.3


def test_odometry_rejects_noise_and_foreign_scans_and_goes_on(kitti_root):
    def scan(seq, i):
        return np.fromfile(kitti_root / seq / 'velodyne' / f'{i:06d}.bin',
                           np.float32).reshape(-1, 4)
    odometry = KissOdometry(OdometryConfig())
    poses = []
    rng = np.random.default_rng(0)
    for i in range(10):
        if i == 6:
            noise = rng.uniform(-40, 40, (120_000, 3)) * (1, 1, 0.075)
            strays = [noise] + [scan(seq, 5)[:, :3] for seq in ('01', '02', '05', '08')]
            for j, cloud in enumerate(strays):
                out = odometry.update(cloud, 0.55 + 0.01 * j)
                assert isinstance(out, OdometryRejected), f'stray cloud {j} was registered'
                assert 'min_inlier_fraction' in out.reason
        out = odometry.update(scan('00', i)[:, :3], 0.1 * i)
        assert isinstance(out, OdometryEstimate)
        poses.append(out.pose)
    # the chain went on from the last good pose: ~0.7-0.8 m per scan, straight on
    steps = np.linalg.norm(np.diff(np.array(poses)[:, :3, 3], axis=0), axis=1)
    assert np.all((steps > 0.5) & (steps < 1.1)), steps


def test_odometry_rejects_implausible_motion(kitti_dir):
    def scan(i):
        return np.fromfile(kitti_dir / 'velodyne' / f'{i:06d}.bin', np.float32).reshape(-1, 4)
    odometry = KissOdometry(OdometryConfig.model_validate({'internal': {'max_speed_mps': 5.0}}))
    assert isinstance(odometry.update(scan(0)[:, :3], 0.0), OdometryEstimate)
    out = odometry.update(scan(1)[:, :3], 0.1)  # the car's 0.7 m in 0.1 s: 7 m/s > 5
    assert isinstance(out, OdometryRejected) and 'max_speed_mps' in out.reason
    out = odometry.update(scan(1)[:, :3], 0.3)  # the same scan, stamped 0.3 s: 2.3 m/s
    assert isinstance(out, OdometryEstimate)
    assert 0.5 < np.linalg.norm(out.pose[:3, 3]) < 1.0


def test_ten_rejections_in_a_row_start_a_new_map(kitti_root):
    def scan(seq, i):
        return np.fromfile(kitti_root / seq / 'velodyne' / f'{i:06d}.bin',
                           np.float32).reshape(-1, 4)[:, :3]
    odometry = KissOdometry(OdometryConfig())
    for i in range(5):
        last = odometry.update(scan('00', i), 0.1 * i)
    # kidnapped: the scans of other drives, one after the other
    foreign = [(seq, i) for seq in ('01', '02', '05') for i in (0, 5, 9)] + [('08', 0)]
    outs = [odometry.update(scan(*s), 0.5 + 0.1 * k) for k, s in enumerate(foreign)]
    assert all(isinstance(o, OdometryRejected) for o in outs[:9])
    reset = outs[9]  # the 10th: a new map where the last good pose was
    assert isinstance(reset, OdometryEstimate) and reset.reset and odometry.resets == 1
    np.testing.assert_allclose(reset.pose, last.pose)
    assert np.sqrt(reset.increment_cov[0, 0]) == 5.0
    assert isinstance(odometry.update(scan('08', 5), 1.5), OdometryEstimate)


def test_a_reset_starts_a_new_cache_session_so_the_gate_lets_the_old_scans_through(
        kitti_root):
    from overlapnet_ros.core.detection.detector import DetectorConfig, LoopDetector
    detector = LoopDetector(DetectorConfig.model_validate(
        {'selector': {'exclude_recent': 0}, 'odometry': {'internal': {'reset_after': 2}},
         'cache': {'keyframe_distance_m': 0.0, 'keyframe_angle_deg': 0.0}}))

    def track(seq, i, stamp):
        cloud = np.fromfile(kitti_root / seq / 'velodyne' / f'{i:06d}.bin',
                            np.float32).reshape(-1, 4)
        return detector.track(detector.embed(cloud, stamp))
    for i in range(3):
        track('00', i, 0.1 * i)
    assert track('08', 0, 0.3).rejected and detector.cache.session == 0
    after = track('08', 5, 0.4)  # the 2nd rejection in a row: a reset, a new session
    assert after.odometry.reset and detector.cache.session == 1
    assert detector.counters['odometry_resets'] == 1
    gate = detector.selector.gate(detector.cache, after.scan.index + 1, after.pose, after.cov)
    old = detector.cache.sessions[gate.rows] == 0
    assert old.sum() == 3 and np.isnan(gate.mahalanobis[old]).all()  # ungated


@pytest.fixture
def kitti_root(kitti_dir):
    return kitti_dir.parent
