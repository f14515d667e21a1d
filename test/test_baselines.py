"""Scan Context, M2DP and the range histogram on the real KITTI sample."""

import time

import numpy as np
from overlapnet_ros.core.geometry.poses import relative_pose, relative_yaw_deg, transform_points
from overlapnet_ros.data.kitti import KittiSequence
from overlapnet_ros.eval.baselines import BASELINES, get_baseline
import pytest
from scipy.spatial.transform import Rotation
from scipy.stats import spearmanr, wasserstein_distance

NAMES = sorted(BASELINES)


def pair_distance(baseline, desc_a, desc_b) -> float:
    """Distance through the common batched interface."""
    return float(baseline.distances(desc_a, desc_b[None])[0])


def yaw_pose(yaw_deg):
    pose = np.eye(4)
    pose[:3, :3] = Rotation.from_euler('z', yaw_deg, degrees=True).as_matrix()
    return pose


def seen_from(points, pose):
    """Express a scan's points in the frame of a sensor at (4, 4) ``pose`` in the scan's frame."""
    out = points.copy()
    out[:, :3] = transform_points(np.linalg.inv(pose), points[:, :3].astype(np.float64))
    return out


def box_world(half=(20.0, 7.0), centre=(5.0, 1.0), sensor_height=1.73, wall_top=4.0):
    """Ray-cast a 64-beam, 0.2 deg sensor inside a walled box: a scene unlike KITTI 00."""
    elevation, azimuth = np.meshgrid(np.radians(np.linspace(-24.8, 2.0, 64)),
                                     np.radians(np.arange(0.0, 360.0, 0.2)), indexing='ij')
    elevation, azimuth = elevation.ravel(), azimuth.ravel()
    ray = np.stack([np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth),
                    np.sin(elevation)], axis=1)
    low, high = np.subtract(centre, half), np.add(centre, half)
    with np.errstate(divide='ignore', invalid='ignore'):
        t_floor = np.where(ray[:, 2] < 0, -sensor_height / ray[:, 2], np.inf)
        t_x = np.where(ray[:, 0] > 0, high[0], low[0]) / ray[:, 0]
        t_y = np.where(ray[:, 1] > 0, high[1], low[1]) / ray[:, 1]
        t_wall = np.minimum(np.where(t_x > 0, t_x, np.inf), np.where(t_y > 0, t_y, np.inf))
        t_wall = np.where(ray[:, 2] * t_wall <= wall_top - sensor_height, t_wall, np.inf)
    t = np.minimum(t_floor, t_wall)
    hit = t < 80.0
    points = np.zeros((hit.sum(), 4), np.float32)
    points[:, :3] = ray[hit] * t[hit, None]
    return points


@pytest.fixture(scope='module')
def kitti(kitti_dir):
    sequence = KittiSequence(kitti_dir)
    return [sequence[i] for i in range(len(sequence))], sequence.poses


@pytest.fixture(scope='module')
def described(kitti):
    """Descriptors of the 10 scans for every baseline (computed once)."""
    scans, _ = kitti
    return {name: get_baseline(name).describe_many(scans) for name in NAMES}


@pytest.mark.parametrize('name', NAMES)
def test_self_rotation_and_separation(kitti, described, name):
    scans, _ = kitti
    baseline, descriptors = get_baseline(name), described[name]
    along = baseline.distances(descriptors[0], descriptors)
    assert along.shape == (10,) and along[0] == pytest.approx(0.0, abs=1e-9)
    assert (along[1:] > 0).all()
    # Scan 0 against 1..9 (0.7 m steps): distance grows with separation.
    assert spearmanr(np.arange(9), along[1:]).statistic > 0.9
    assert along[9] > 2 * along[1]
    turned = baseline.describe(seen_from(scans[0], yaw_pose(90.0)))
    assert pair_distance(baseline, descriptors[0], turned) == pytest.approx(0.0, abs=1e-4)
    # A box world is farther from scan 0 than scan 9 (7 m down the road) is.
    box = baseline.describe(box_world())
    assert pair_distance(baseline, descriptors[0], box) > 1.2 * along[9]


@pytest.mark.parametrize('name', ['scan_context', 'histogram'])
def test_sensor_moved_30_m_is_far(kitti, described, name):
    scans, _ = kitti
    baseline, descriptors = get_baseline(name), described[name]
    moved = np.eye(4)
    moved[0, 3] = 30.0  # the scan's points seen from 30 m down the road
    far = pair_distance(baseline, descriptors[0], baseline.describe(seen_from(scans[0], moved)))
    assert far > 1.5 * pair_distance(baseline, descriptors[0], descriptors[9])


def test_m2dp_ignores_any_rigid_motion_of_the_whole_cloud(kitti, described):
    scans, _ = kitti
    m2dp = get_baseline('m2dp')
    motion = np.eye(4)
    motion[:3, :3] = Rotation.from_euler('zyx', [37.0, 12.0, -20.0], degrees=True).as_matrix()
    motion[:3, 3] = [30.0, -4.0, 2.0]
    moved = m2dp.describe(seen_from(scans[0], motion))
    assert m2dp.distance(described['m2dp'][0], moved) < 1e-4
    signature = m2dp.signature(scans[0])
    assert signature.shape == (64, 128)
    assert np.allclose(signature.sum(axis=1), 1.0)  # each point falls in one bin per plane
    descriptor = described['m2dp'][0]
    assert descriptor.shape == (192,)
    assert np.linalg.norm(descriptor[:64]) == pytest.approx(1.0)
    assert np.linalg.norm(descriptor[64:]) == pytest.approx(1.0)
    assert descriptor[:64].min() >= -1e-9  # the sign-fixed singular vector of counts


@pytest.mark.parametrize('turn_deg', [-120.0, -33.0, 90.0, 175.0])
def test_scan_context_yaw_matches_relative_yaw(kitti, described, turn_deg):
    scans, poses = kitti
    sc = get_baseline('scan_context')
    # Scan 5 as seen by a sensor turned turn_deg counter-clockwise at the same place.
    reference_pose = poses[5] @ yaw_pose(turn_deg)
    reference = seen_from(scans[5], relative_pose(poses[5], reference_pose))
    truth = float(relative_yaw_deg(poses[0], reference_pose))
    distance, yaw = sc.distance(described['scan_context'][0], sc.describe(reference))
    assert abs((yaw - truth + 180.0) % 360.0 - 180.0) <= 6.0
    assert distance < described['scan_context'][0].size  # finite and defined
    # The same scan turned, without translation: the error stays within a sector.
    _, yaw_self = sc.distance(described['scan_context'][5], sc.describe(reference))
    assert abs((yaw_self - turn_deg + 180.0) % 360.0 - 180.0) <= 3.0


def test_scan_context_bins_and_search(kitti, described):
    sc = get_baseline('scan_context')
    one = sc.describe(np.array([[10.0, 10.0, 0.5, 0.0], [100.0, 0.0, 1.0, 0.0]]))
    assert one.shape == (20, 60) and np.count_nonzero(one) == 1
    assert one[3, 7] == pytest.approx(2.5)  # 14.1 m -> ring 3, 45 deg -> sector 7, z + 2 m
    assert sc.ring_keys(one)[3] == pytest.approx(1 / 60)
    scans, _ = kitti
    database = described['scan_context']
    query = sc.describe(seen_from(scans[3], yaw_pose(-48.0)))
    index, distance, yaw = sc.search(query, database, num_candidates=5)
    assert len(index) == 5 and index[0] == 3 and (np.diff(distance) >= 0).all()
    assert abs(yaw[0] - 48.0) <= 3.0


def test_histogram_is_wasserstein_in_metres():
    histogram = get_baseline('histogram')
    near = np.array([[10.0, 0.0, 0.0, 0.0]] * 3 + [[0.0, 20.4, 0.0, 0.0]])
    far = np.array([[0.0, 0.0, 20.4, 0.0]] * 3 + [[0.0, 0.0, 90.0, 0.0]])  # 90 m is cut
    a, b = histogram.describe(near), histogram.describe(far)
    assert a.sum() == pytest.approx(1.0) and b.sum() == pytest.approx(1.0)
    assert histogram.distance(a, b) == pytest.approx(0.75 * 10.4)
    centres = (np.arange(100) + 0.5) * histogram.bin_width_m
    assert histogram.distance(a, b) == pytest.approx(wasserstein_distance(centres, centres, a, b))


def test_registry_and_config_errors():
    assert get_baseline('scan_context', num_rings=10).describe(np.ones((5, 4))).shape == (10, 60)
    assert get_baseline('m2dp', num_elevation=8).size == 4 * 8 + 128
    with pytest.raises(ValueError, match='unknown baseline'):
        get_baseline('nope')
    with pytest.raises(ValueError, match='num_bin'):
        get_baseline('histogram', num_bin=3)
    with pytest.raises(ValueError, match=r'\(N, 3\) or \(N, 4\)'):
        get_baseline('histogram').describe(np.ones(5))
    with pytest.raises(ValueError, match='descriptors must be'):
        get_baseline('m2dp').distances(np.ones(192), np.ones((3, 100)))


@pytest.mark.benchmark
@pytest.mark.parametrize('name', NAMES)
def test_benchmark_baselines(kitti, name):
    scans, _ = kitti
    baseline = get_baseline(name)
    start = time.perf_counter()
    descriptors = baseline.describe_many(scans)
    describe_ms = (time.perf_counter() - start) / len(scans) * 1e3
    database = np.repeat(descriptors, 500, axis=0)
    start = time.perf_counter()
    baseline.distances(descriptors[0], database)
    per_candidate_us = (time.perf_counter() - start) / len(database) * 1e6
    print(f'\n{name}: describe {describe_ms:.1f} ms/scan, distance {per_candidate_us:.2f} '
          f'us/candidate ({len(database)} candidates, {len(scans[0])} points/scan)')
