"""The synthetic-town simulator keeps its promises: determinism, route, revisits, geometry."""

import pickle

import numpy as np
from overlapnet_ros.core.geometry.poses import relative_pose, wrap_deg, yaw_deg
from overlapnet_ros.core.images.ground_truth import overlap_and_yaw
from overlapnet_ros.data.lidar_sim import (beam_elevations_deg, LidarConfig, RaycastScene,
                                           SpinningLidar)
from overlapnet_ros.data.route import RouteConfig
from overlapnet_ros.data.simulator import SimulatedSequence, SimulatorConfig
from overlapnet_ros.data.town import generate_town
import pytest


@pytest.fixture(scope='module')
def sequence():
    """Build the default simulated drive (seed 0, whole route); scans cast when indexed."""
    return SimulatedSequence(SimulatorConfig(seed=0))


def test_default_sequence_size_and_timestamps(sequence):
    assert 600 <= len(sequence) <= 1200
    assert sequence.poses.shape == (len(sequence), 4, 4)
    assert sequence.poses.dtype == np.float64
    np.testing.assert_allclose(np.diff(sequence.timestamps), 0.1)
    assert sequence.timestamps[0] == 0.0


def test_same_seed_gives_identical_data_and_random_access_equals_sequential(sequence):
    again = SimulatedSequence(SimulatorConfig(seed=0, n_scans=60))
    np.testing.assert_array_equal(again.poses, sequence.poses[:60])
    sequential = [again[i] for i in (40, 41, 42)]
    for i, scan in zip((42, 40, 41), [sequence[42], sequence[40], sequence[41]]):
        np.testing.assert_array_equal(scan, sequential[i - 40])
    assert sequence[40].dtype == np.float32 and sequence[40].shape[1] == 4
    assert not np.array_equal(sequence[40], sequence[41])


def test_different_seed_gives_a_different_town():
    a, b = generate_town(seed=0), generate_town(seed=1)
    assert not np.allclose(a.streets.nodes, b.streets.nodes)
    assert len(a.mesh.faces) != len(b.mesh.faces)
    other = SimulatedSequence(SimulatorConfig(seed=1, n_scans=5))
    assert not np.allclose(other.poses[:, :3, 3], SimulatedSequence(
        SimulatorConfig(seed=0, n_scans=5)).poses[:, :3, 3])


def test_pickled_sequence_scans_the_same(sequence):
    clone = pickle.loads(pickle.dumps(sequence))
    np.testing.assert_array_equal(clone[7], sequence[7])


def test_poses_follow_the_route(sequence):
    positions = sequence.poses[:, :3, 3]
    step = np.linalg.norm(np.diff(positions, axis=0), axis=1)
    # 36 km/h cruise is 1 m per scan; curves are driven at >= ~4.5 m/s.
    assert step.max() < 1.01 and step.min() > 0.4
    assert abs(np.median(step) - 1.0) < 0.01
    rotations = sequence.poses[:, :3, :3]
    np.testing.assert_allclose(rotations @ rotations.transpose(0, 2, 1),
                               np.broadcast_to(np.eye(3), rotations.shape), atol=1e-9)

    town, route = sequence.town, sequence.route
    nodes = town.streets.nodes
    a = nodes[route.street[:, 0, 0], route.street[:, 0, 1]]
    b = nodes[route.street[:, 1, 0], route.street[:, 1, 1]]
    direction = (b - a) / np.linalg.norm(b - a, axis=1, keepdims=True)
    far_from_corners = np.linalg.norm(
        positions[:, None, :2] - nodes.reshape(1, -1, 2), axis=2).min(axis=1) > 25.0
    assert far_from_corners.sum() > 0.3 * len(sequence)
    street_yaw = np.degrees(np.arctan2(direction[:, 1], direction[:, 0]))
    heading_error = np.abs(wrap_deg(yaw_deg(sequence.poses) - street_yaw))[far_from_corners]
    assert np.percentile(heading_error, 95) < 2.0 and heading_error.max() < 6.0
    # Right of the centre line by the lane offset, and 1.73 m above the road.
    rel = positions[:, :2] - a
    right = rel[:, 0] * direction[:, 1] - rel[:, 1] * direction[:, 0]
    np.testing.assert_allclose(right[far_from_corners],
                               route.lane_offset_m[far_from_corners], atol=0.05)
    above = positions[:, 2] - town.terrain.height(positions[:, :2])
    np.testing.assert_allclose(above, sequence.config.lidar.mount_height_m, atol=0.01)


def _revisits(sequence, min_gap=100, radius_m=4.0):
    """Query -> nearest earlier scan at least ``min_gap`` scans back within ``radius_m``."""
    xy = sequence.poses[:, :2, 3]
    distance = np.linalg.norm(xy[:, None] - xy[None], axis=-1)
    index = np.arange(len(xy))
    distance[index[:, None] - index[None] < min_gap] = np.inf
    reference = distance.argmin(axis=1)
    query = np.flatnonzero(distance[index, reference] < radius_m)
    return query, reference[query]


def test_revisits_reverse_and_lane_change_have_overlap(sequence):
    query, reference = _revisits(sequence)
    rel = relative_pose(sequence.poses[query], sequence.poses[reference])
    yaw = yaw_deg(rel)
    reverse = np.flatnonzero(np.abs(yaw) > 160)
    same = np.flatnonzero((np.abs(yaw) < 20) & (np.abs(rel[:, 1, 3]) > 2.5))
    lane = sequence.town.streets.lane_width_m
    assert len(reverse) > 150 and len(same) > 50
    # Pick the middle of each revisit run: two reverse drives and the lane change.
    picks = {'reverse_a': reverse[len(reverse) // 4], 'reverse_b': reverse[3 * len(reverse) // 4],
             'lane_change': same[len(same) // 2]}
    assert sequence.route.street[query[picks['reverse_a']]].tolist() != \
        sequence.route.street[query[picks['reverse_b']]].tolist()
    for name, k in picks.items():
        i, j = query[k], reference[k]
        assert i - j >= 100
        overlap, yaw_ij = overlap_and_yaw(sequence[i], sequence.poses[i], sequence[j],
                                          sequence.poses[j])
        assert overlap > 0.3, (name, i, j, overlap)
        if name.startswith('reverse'):
            assert abs(abs(yaw_ij) - 180.0) < 20.0
        else:
            assert abs(yaw_ij) < 5.0
            assert abs(abs(rel[k, 1, 3]) - lane) < 0.5, rel[k, :3, 3]


def _box_world():
    """Build a flat ground z = 0 (reflectivity 0.2) and a wall x = 10 m (reflectivity 0.8)."""
    vertices = np.array([[-200, -200, 0], [200, -200, 0], [200, 200, 0], [-200, 200, 0],
                         [10, -50, -1], [10, 50, -1], [10, 50, 30], [10, -50, 30]], float)
    faces = np.array([[0, 1, 2], [0, 2, 3], [4, 5, 6], [4, 6, 7]])
    reflectivity = np.array([0.2, 0.2, 0.8, 0.8], np.float32)
    return RaycastScene(vertices, faces, reflectivity, np.zeros(4, bool), lambda xy: None)


def _pose_at(height):
    pose = np.eye(4)
    pose[2, 3] = height
    return pose


def test_ranges_match_known_ground_and_wall():
    config = LidarConfig(self_occlusion=[], dropout=0.0, range_noise_m=0.02,
                         intensity_noise=0.0)
    scan = SpinningLidar(config).scan(_box_world(), _pose_at(config.mount_height_m),
                                      np.random.default_rng(0))
    points, wall = scan.points, scan.face >= 2
    assert wall.sum() > 1000 and (~wall).sum() > 50000
    # Noise is along the ray: depth residuals ~ 2 cm, never metres.
    assert np.abs(points[wall, 0] - 10.0).max() < 0.1
    assert 0.01 < np.std(points[wall, 0] - 10.0) < 0.03
    ground_z = points[~wall, 2]
    assert np.abs(np.median(ground_z) + config.mount_height_m) < 0.005
    assert np.linalg.norm(points[:, :3], axis=1).max() <= config.max_range_m
    # Upward beams see only the wall; everything else above the horizon is a miss.
    assert (points[~wall, 2] > -0.5).sum() == 0
    # Intensity = reflectivity x incidence term x long-range falloff, from the geometry.
    ray = points[:, :3] - [0.0, 0.0, config.laser_height_m]
    distance = np.linalg.norm(ray, axis=1)
    cos_incidence = np.where(wall, np.abs(ray[:, 0]), np.abs(ray[:, 2])) / distance
    floor = config.intensity_floor
    expected = np.where(wall, 0.8, 0.2) * (floor + (1 - floor) * cos_incidence) * np.exp(
        np.minimum(0.0, config.intensity_falloff_start_m - distance) / config.intensity_falloff_m)
    np.testing.assert_allclose(points[:, 3], expected, atol=2e-3)
    assert np.median(points[wall, 3]) > 3.0 * np.median(points[~wall, 3])


def test_town_points_lie_on_the_mesh(sequence):
    scan = sequence.scan(300)
    pose = sequence.poses[300]
    world = scan.points[:, :3].astype(np.float64) @ pose[:3, :3].T + pose[:3, 3]
    mesh = sequence.town.mesh
    solid = ~sequence.scene.porous[scan.face]
    v0 = mesh.vertices[mesh.faces[scan.face[solid], 0]]
    residual = np.abs(((world[solid] - v0) * mesh.face_normals[scan.face[solid]]).sum(axis=1))
    assert np.median(residual) < 0.02 and np.percentile(residual, 99.9) < 0.1


def test_intensity_in_unit_range_with_kitti_like_mean(sequence):
    intensity = np.concatenate([sequence[i][:, 3] for i in (100, 600)])
    assert intensity.min() >= 0.0 and intensity.max() <= 1.0
    assert 0.2 < intensity.mean() < 0.4


def test_beam_angles_and_columns_follow_the_config(sequence):
    config = sequence.config.lidar
    points = sequence[500]
    elevation = np.degrees(np.arctan2(points[:, 2] - config.laser_height_m,
                                      np.linalg.norm(points[:, :2], axis=1)))
    beams = beam_elevations_deg(config)
    assert len(beams) == 64 and beams[0] == 2.0 and beams[-1] == pytest.approx(-24.8)
    nearest = np.abs(elevation[:, None] - beams[None]).argmin(axis=1)
    assert np.abs(elevation - beams[nearest]).max() < 0.01
    assert len(np.unique(nearest)) == 64
    assert len(points) < 64 * config.n_columns

    small = LidarConfig(n_beams=16, beam_layout='uniform', fov_up_deg=10.0, fov_down_deg=-20.0,
                        n_columns=360, self_occlusion=[], dropout=0.0)
    scan = SpinningLidar(small).scan(_box_world(), _pose_at(1.73), np.random.default_rng(1))
    azimuth = np.degrees(np.arctan2(scan.points[:, 1], scan.points[:, 0]))
    columns = np.unique(np.round(azimuth[scan.beam == 15], 3))
    assert len(columns) == 360 and np.allclose(np.diff(columns), 1.0, atol=1e-3)
    assert set(np.unique(scan.beam)) <= set(range(16))


def test_bad_configs_fail_loudly():
    with pytest.raises(ValueError, match='exceeds the route'):
        SimulatedSequence(SimulatorConfig(n_scans=100000))
    with pytest.raises(ValueError, match='exactly one grid index'):
        RouteConfig(waypoints=[(0, 0), (1, 1)], lanes=[0])
    with pytest.raises(ValueError, match='does not exist'):
        SimulatedSequence(SimulatorConfig(route=RouteConfig(waypoints=[(0, 0), (0, 2)],
                                                            lanes=[1])))
    with pytest.raises(ValueError):
        LidarConfig(fov_up_deg=-30.0)


def test_map_png(sequence, tmp_path):
    sequence.plot_map(tmp_path / 'map.png')
    data = (tmp_path / 'map.png').read_bytes()
    assert data[:8] == b'\x89PNG\r\n\x1a\n' and len(data) > 20000


def test_cli_writes_kitti_folder_that_reads_back(tmp_path):
    from overlapnet_ros.cli import main
    from overlapnet_ros.data.kitti import KittiSequence
    import yaml

    out = tmp_path / 'sim'
    assert main(['simulate', '--out', str(out), '--seed', '3', '--scans', '4']) == 0
    for name in ('poses.txt', 'times.txt', 'calib.txt', 'map.png', 'simulator.yaml'):
        assert (out / name).is_file(), name
    assert sorted(p.name for p in (out / 'velodyne').iterdir()) == [
        f'{i:06d}.bin' for i in range(4)]
    used = SimulatorConfig.model_validate(yaml.safe_load((out / 'simulator.yaml').read_text()))
    assert used.seed == 3 and used.n_scans == 4
    expected = SimulatedSequence(used)
    kitti = KittiSequence(out)
    np.testing.assert_array_equal(kitti.tr, np.eye(4))
    np.testing.assert_allclose(kitti.poses, expected.poses, atol=1e-6)
    np.testing.assert_allclose(kitti.timestamps, expected.timestamps)
    np.testing.assert_array_equal(kitti[3], expected[3])
    # A second run does not silently mix with the first, unless asked to.
    assert main(['simulate', '--out', str(out), '--scans', '2']) == 2
    assert main(['simulate', '--out', str(out), '--scans', '2', '--overwrite']) == 0
    assert len(list((out / 'velodyne').iterdir())) == 2


def test_cli_writes_rosbag2_that_reads_back(tmp_path):
    from overlapnet_ros.cli import main
    from overlapnet_ros.data.rosbag import BagSequence

    out = tmp_path / 'bag'
    assert main(['simulate', '--out', str(out), '--scans', '3', '--format', 'rosbag2',
                 '--storage', 'sqlite3']) == 0
    assert (out / 'metadata.yaml').is_file() and (out / 'map.png').is_file()
    bag = BagSequence(out)
    expected = SimulatedSequence(SimulatorConfig(n_scans=3))
    assert len(bag) == 3
    np.testing.assert_allclose(bag.poses, expected.poses, atol=1e-9)
    np.testing.assert_array_equal(bag[2], expected[2])


def test_forked_worker_scans_the_same(sequence):
    import os
    expected = sequence[9]
    pid = os.fork()
    if pid == 0:  # a DataLoader-style worker that inherits the built scene
        os._exit(0 if np.array_equal(sequence[9], expected) else 3)
    _, status = os.waitpid(pid, 0)
    assert os.waitstatus_to_exitcode(status) == 0
