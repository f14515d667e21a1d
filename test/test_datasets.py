"""Readers and writers of the real formats: KITTI folders, Ford Campus .mat, rosbag2."""

import warnings

import numpy as np
from overlapnet_ros.core.geometry.rigid import orthonormality_error
from overlapnet_ros.core.mapping.trajectory import read_kitti
from overlapnet_ros.data.datasets import open_sequence
from overlapnet_ros.data.ford import FordCampusSequence, pose_from_x_wv
from overlapnet_ros.data.kitti import (KittiSequence, read_calib_tr, read_poses,
                                       write_kitti_sequence)
from overlapnet_ros.data.rosbag import (BagSequence, iter_bag_messages, odometry_message,
                                        pose_of_odometry, write_sequence_bag)
from overlapnet_ros.data.scan_files import read_scan
import pytest
from scipy.io import savemat


def test_kitti_lidar_poses_are_conjugated_by_tr(kitti_dir):
    sequence = KittiSequence(kitti_dir)
    assert len(sequence) == 10 and sequence[0].shape[1] == 4
    tr = read_calib_tr(kitti_dir / 'calib.txt')
    camera = np.loadtxt(kitti_dir / 'poses.txt', max_rows=10).reshape(-1, 3, 4)
    expected = np.eye(4)
    expected[:3] = camera[9]
    # Exact conjugation by the printed Tr, then the nearest rigid transform: within printing.
    np.testing.assert_allclose(sequence.poses[9], np.linalg.inv(tr) @ expected @ tr, atol=1e-6)
    assert orthonormality_error(sequence.poses).max() < 1e-14
    # In the LiDAR frame KITTI 00 drives forward along +x at the start.
    step = sequence.poses[9, :3, 3] - sequence.poses[0, :3, 3]
    assert step[0] > 6.0 and abs(step[2]) < 0.5
    assert sequence.timestamps[1] == pytest.approx(0.1037359)


def test_kitti_write_then_read_round_trip(kitti_dir, tmp_path):
    source = KittiSequence(kitti_dir)
    write_kitti_sequence(source, tmp_path / 'seq', progress=False)
    copy = KittiSequence(tmp_path / 'seq')
    np.testing.assert_array_equal(copy[3], source[3])
    np.testing.assert_allclose(copy.poses, source.poses, atol=1e-8)
    np.testing.assert_allclose(copy.timestamps, source.timestamps, atol=1e-6)


def write_ford_scans(folder, n=3):
    (folder / 'SCANS').mkdir(parents=True)
    rng = np.random.default_rng(1)
    truth = []
    for i in range(n):
        xyz = rng.uniform(-20, 20, size=(3, 500))
        x_wv = np.array([2.0 * i, 0.5 * i, 0.1, 0.01, -0.02, 0.3 * i])
        savemat(folder / 'SCANS' / f'Scan{i + 1:04d}.mat',
                {'SCAN': {'XYZ': xyz, 'X_wv': x_wv, 'timestamp_laser': 1.2e15 + 1e5 * i}})
        truth.append((xyz, x_wv))
    return truth


def test_ford_campus_reader(tmp_path):
    truth = write_ford_scans(tmp_path / 'ford')
    sequence = open_sequence(tmp_path / 'ford')
    assert isinstance(sequence, FordCampusSequence) and len(sequence) == 3
    xyz, x_wv = truth[2]
    points = sequence[2]
    # Ford's z-down vehicle frame becomes z-up: y and z flip sign.
    np.testing.assert_allclose(points[:, :3], (xyz * [[1], [-1], [-1]]).T, atol=1e-5)
    assert (points[:, 3] == 0).all()
    flip = np.diag([1.0, -1, -1, 1])
    np.testing.assert_allclose(sequence.poses[2], flip @ pose_from_x_wv(x_wv) @ flip)
    # World points agree in both conventions.
    world_ford = (pose_from_x_wv(x_wv) @ np.vstack([xyz, np.ones(500)]))[:3]
    world_ours = sequence.poses[2][:3, :3] @ points[:, :3].T + sequence.poses[2][:3, 3:]
    np.testing.assert_allclose(world_ours, flip[:3, :3] @ world_ford, atol=1e-4)
    np.testing.assert_allclose(np.diff(sequence.timestamps), 0.1, atol=1e-5)


def test_ford_corrupt_file_is_a_clear_error(tmp_path):
    (tmp_path / 'SCANS').mkdir()
    (tmp_path / 'SCANS' / 'Scan0001.mat').write_bytes(b'not a mat file')
    with pytest.raises(ValueError, match='Scan0001.mat'):
        FordCampusSequence(tmp_path)


@pytest.mark.parametrize('storage', ['mcap', 'sqlite3'])
def test_rosbag_round_trip_is_bit_exact(kitti_dir, tmp_path, storage):
    from rclpy.serialization import deserialize_message
    from nav_msgs.msg import Odometry
    from sensor_msgs.msg import PointCloud2
    from overlapnet_ros.core.images.pointcloud import decode_pointcloud2
    source = KittiSequence(kitti_dir)
    bag = write_sequence_bag(source, tmp_path / 'bag', storage=storage, progress=False)
    copy = open_sequence(bag)
    assert isinstance(copy, BagSequence) and len(copy) == 10
    for i in range(10):
        assert np.array_equal(copy[i], source[i])  # bit for bit
    np.testing.assert_allclose(copy.poses, source.poses, atol=1e-6)
    np.testing.assert_allclose(copy.timestamps, source.timestamps, rtol=0, atol=1e-9)
    # rclpy accepts the bag's raw bytes directly.
    for topic, _, _, raw in iter_bag_messages(bag):
        if topic == '/points':
            assert np.array_equal(decode_pointcloud2(deserialize_message(raw, PointCloud2))
                                  .points, source[0])
        else:
            assert deserialize_message(raw, Odometry).child_frame_id == 'velodyne'
        break


def test_corrupt_bag_is_a_clear_error(kitti_dir, tmp_path):
    bag = write_sequence_bag(KittiSequence(kitti_dir), tmp_path / 'bag', progress=False)
    data = next(bag.glob('*.mcap'))
    data.write_bytes(data.read_bytes()[: data.stat().st_size // 2])
    with pytest.raises(ValueError, match=f'{bag}: cannot read rosbag2'):
        list(iter_bag_messages(bag))
    with pytest.raises(FileNotFoundError):
        open_sequence(tmp_path / 'missing')
    with pytest.raises(ValueError, match='not a KITTI folder'):
        open_sequence(tmp_path)


def test_scan_files(tmp_path, kitti_scan):
    np.save(tmp_path / 'a.npy', kitti_scan[:, :3])
    assert (read_scan(tmp_path / 'a.npy')[:, 3] == 0).all()
    header = ('VERSION .7\nFIELDS x y z intensity\nSIZE 4 4 4 4\nTYPE F F F F\nCOUNT 1 1 1 1\n'
              f'WIDTH {len(kitti_scan)}\nHEIGHT 1\nPOINTS {len(kitti_scan)}\nDATA binary\n')
    (tmp_path / 'b.pcd').write_bytes(header.encode() + kitti_scan.tobytes())
    np.testing.assert_array_equal(read_scan(tmp_path / 'b.pcd'), kitti_scan)
    ascii_header = header.replace('binary', 'ascii').replace(str(len(kitti_scan)), '2')
    body = '\n'.join(' '.join(f'{v:.6f}' for v in p) for p in kitti_scan[:2])
    (tmp_path / 'c.pcd').write_text(ascii_header + body + '\n')
    np.testing.assert_allclose(read_scan(tmp_path / 'c.pcd'), kitti_scan[:2], atol=1e-5)
    (tmp_path / 'd.bin').write_bytes(b'123')
    with pytest.raises(ValueError, match='multiple of 16'):
        read_scan(tmp_path / 'd.bin')
    with pytest.raises(ValueError, match='unknown scan format'):
        (tmp_path / 'e.las').write_bytes(b'')
        read_scan(tmp_path / 'e.las')


@pytest.mark.parametrize('sequence', ['01', '04', '08', '10'])
def test_kitti_folder_with_some_frames_takes_their_rows(kitti_dir, sequence):
    """The shared 01-10 folders hold frames 0, 5 and 9 with the whole poses.txt / times.txt."""
    folder = kitti_dir.parent / sequence
    seq = KittiSequence(folder)
    assert seq.frames.tolist() == [0, 5, 9]
    every = read_poses(folder / 'poses.txt', read_calib_tr(folder / 'calib.txt'))
    np.testing.assert_array_equal(seq.poses, every[[0, 5, 9]])
    assert orthonormality_error(every).max() < 1e-14
    times = np.loadtxt(folder / 'times.txt')
    np.testing.assert_array_equal(seq.timestamps, times[[0, 5, 9]])


def test_kitti_frames_beyond_the_poses_are_a_clear_error(kitti_dir, tmp_path):
    folder = tmp_path / 'seq'
    (folder / 'velodyne').mkdir(parents=True)
    read_scan(kitti_dir / 'velodyne' / '000000.bin').tofile(folder / 'velodyne' / '000042.bin')
    (folder / 'times.txt').write_text('0.0\n0.1\n')
    with pytest.raises(ValueError, match='frame 42'):
        KittiSequence(folder)


@pytest.mark.parametrize('fmt', ['%.6e', '%.7g', '%.6g'])
def test_kitti_poses_printed_with_6_or_7_digits_read_back_rigid(kitti_dir, tmp_path, fmt):
    """Real KITTI 00 poses reprinted: rigid again, silently, and within printing precision."""
    camera = read_kitti(kitti_dir / 'poses.txt')
    printed = tmp_path / 'poses.txt'
    np.savetxt(printed, camera[:, :3].reshape(-1, 12), fmt=fmt)
    raw = np.loadtxt(printed).reshape(-1, 3, 4)[:, :, :3]
    tr = read_calib_tr(kitti_dir / 'calib.txt')
    with warnings.catch_warnings():
        warnings.simplefilter('error')
        poses = read_poses(printed, tr)
        sequence = KittiSequence(kitti_dir, poses_file=printed)
    print(f'{fmt}: max |R^T R - I| {orthonormality_error(raw).max():.2g} as printed, '
          f'{orthonormality_error(poses).max():.2g} read')
    assert orthonormality_error(raw).max() > 1e-7
    assert orthonormality_error(poses).max() < 1e-14
    assert np.linalg.det(poses[:, :3, :3]).min() > 0
    np.testing.assert_allclose(poses, read_poses(kitti_dir / 'poses.txt', tr), atol=2e-6)
    np.testing.assert_array_equal(sequence.poses, poses[:10])
    # Composed poses (relative poses, a drift chain) stay rigid to float64 rounding.
    steps = np.linalg.inv(poses[:-1]) @ poses[1:]
    chain = np.linalg.multi_dot(list(steps[:500]))
    assert orthonormality_error(steps).max() < 1e-13 and orthonormality_error(chain) < 1e-12


@pytest.mark.parametrize('line, reason', [
    ('nan 0 0 0 0 1 0 0 0 0 1 0', 'non-finite values'),
    ('1 0 0 0 0 1 0 0 0 0 -1 5.0', 'a reflection, det -1'),
    ('1.1 0 0 0 0 1 0 0 0 0 1 0', 'rotation off orthonormal by 0.21'),
    ('1 0 0 0 0 1 0 0 0 0 1', 'a KITTI pose line has 12 values, got 11'),
    ('1 0 0 0 0 1 0 0 0 0 1 x', "could not convert string to float: 'x'"),
])
def test_a_pose_line_that_is_no_pose_is_an_error_naming_file_and_line(kitti_dir, tmp_path,
                                                                      line, reason):
    lines = (kitti_dir / 'poses.txt').read_text().splitlines()[:10]
    lines[3] = line
    bad = tmp_path / 'poses.txt'
    bad.write_text('\n'.join(lines) + '\n')
    with pytest.raises(ValueError, match=f'{bad}, line 4: .*{reason}'):
        KittiSequence(kitti_dir, poses_file=bad)


def test_a_wrong_tr_is_an_error_naming_calib_and_line(kitti_dir, tmp_path):
    lines = (kitti_dir / 'calib.txt').read_text().splitlines()
    assert lines[4].startswith('Tr:')
    values = lines[4].split()[1:]
    values[0] = str(-float(values[0]) - 1.0)  # no longer a rotation
    lines[4] = 'Tr: ' + ' '.join(values)
    calib = tmp_path / 'calib.txt'
    calib.write_text('\n'.join(lines) + '\n')
    with pytest.raises(ValueError, match=f'{calib}, line 5 \\(Tr\\): not a rigid transform'):
        read_calib_tr(calib)
    # The real Tr is kept exactly as printed (its inverse is np.linalg.inv's).
    tr = read_calib_tr(kitti_dir / 'calib.txt')
    assert tr[0, 0] == 4.276802385584e-04 and 1e-8 < orthonormality_error(tr) < 1e-6


def test_ford_and_bag_poses_that_are_no_pose_name_their_source(tmp_path):
    write_ford_scans(tmp_path / 'ford')
    bad = tmp_path / 'ford' / 'SCANS' / 'Scan0002.mat'
    savemat(bad, {'SCAN': {'XYZ': np.zeros((3, 5)), 'X_wv': [0, 0, 0, np.nan, 0, 0],
                           'timestamp_laser': 1.2e15}})
    with pytest.raises(ValueError, match=f'{bad} \\(SCAN.X_wv\\): not a rigid transform'):
        FordCampusSequence(tmp_path / 'ford')
    msg = odometry_message(np.eye(4), 1.0)
    msg.pose.pose.orientation.w = 0.0
    with pytest.raises(ValueError, match='bag: /ground_truth: quaternion .* is not unit norm'):
        pose_of_odometry(msg, 'bag: /ground_truth')
    msg.pose.pose.orientation.w = 1.0 + 1e-6  # printed or float32: normalised
    np.testing.assert_allclose(pose_of_odometry(msg), np.eye(4), atol=1e-15)
