"""
Benchmarks of the data layer (opt-in: ``pytest -m benchmark -s``); they print numbers.

- preprocessing: decode a 124k-point KITTI PointCloud2 and build all three images;
- ground truth: pairs per second on the real scans, and the size of the KITTI 00 problem.
"""

import time

import numpy as np
from overlapnet_ros.core.images.ground_truth import (GroundTruthConfig, make_pairs,
                                                     sequence_pair_overlaps)
from overlapnet_ros.core.images.pointcloud import decode_pointcloud2
from overlapnet_ros.core.images.projection import project
from overlapnet_ros.data.kitti import KittiSequence, read_calib_tr, read_poses
from overlapnet_ros.data.rosbag import pointcloud2_message
import pytest


def timed(function, repeats):
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        function()
        times.append(time.perf_counter() - start)
    return 1e3 * np.asarray(times)


@pytest.mark.benchmark
def test_benchmark_preprocessing(kitti_scan):
    msg = pointcloud2_message(kitti_scan, 0.0)
    decode = timed(lambda: decode_pointcloud2(msg), 50)
    images = timed(lambda: project(kitti_scan), 50)
    both = timed(lambda: project(decode_pointcloud2(msg).points), 50)
    print(f'\npreprocessing, {len(kitti_scan)} points, median (p90) of 50 runs:')
    print(f'  decode PointCloud2   {np.median(decode):6.2f} ms ({np.percentile(decode, 90):.2f})')
    print(f'  range+normal+inten.  {np.median(images):6.2f} ms ({np.percentile(images, 90):.2f})')
    print(f'  decode + images      {np.median(both):6.2f} ms ({np.percentile(both, 90):.2f})')


@pytest.mark.benchmark
def test_benchmark_ground_truth(kitti_dir):
    sequence = KittiSequence(kitti_dir)
    scans = [sequence[i] for i in range(len(sequence))]
    pairs = make_pairs(len(scans), 'all')
    sequence_pair_overlaps(scans, sequence.poses, pairs[:4])  # warm-up
    start = time.perf_counter()
    sequence_pair_overlaps(scans, sequence.poses, pairs)
    rate = len(pairs) / (time.perf_counter() - start)
    poses = read_poses(kitti_dir / 'poses.txt', read_calib_tr(kitti_dir / 'calib.txt'))
    n = len(poses)
    positions = poses[:, :3, 3]
    cap = 2 * GroundTruthConfig().max_range_m
    reachable = 0
    for i in range(1, n):  # count pairs within reach, without projecting
        reachable += int((np.linalg.norm(positions[:i] - positions[i], axis=1) <= cap).sum())
    total = n * (n - 1) // 2
    print(f'\nground truth: {rate:.0f} pairs/s on 124k-point KITTI scans (in memory)')
    print(f'KITTI 00: {n} scans, {total:,} pairs, {reachable:,} within {cap:.0f} m '
          f'({100 * reachable / total:.1f} %), estimated {reachable / rate / 3600:.1f} h')
