"""
End to end over real DDS: a rosbag2 replayed into the ``detector`` and ``pose_graph`` nodes.

The same path as ``overlapnet demo`` (``ros.demo_run.run_nodes_on_bag``): both nodes run as
their own processes, ``overlapnet replay`` publishes the bag, and what comes out on
``/loop_closures`` is checked against the ground truth: the real KITTI 00 sample with scans
of other KITTI sequences in between, which must close no loop.
"""

import numpy as np
from overlapnet_ros.core.geometry.poses import pose_error, relative_pose
from overlapnet_ros.core.images.ground_truth import overlap_and_yaw
from overlapnet_ros.core.mapping.trajectory import read_tum
from overlapnet_ros.core.network.checkpoint import default_weights_path
from overlapnet_ros.data.kitti import KittiSequence
from overlapnet_ros.data.rosbag import write_sequence_bag
from overlapnet_ros.data.scan_files import read_scan
import pytest

# Inserted before these KITTI 00 scans: a scan of another sequence, far from KITTI 00's
# first 10 (the frames of 01-10 the shipped model scored highest against them).
FOREIGN_BEFORE = {2: '01/velodyne/000000.bin', 4: '04/velodyne/000005.bin',
                  6: '08/velodyne/000009.bin', 8: '10/velodyne/000009.bin'}


class MixedSequence:
    """
    KITTI 00 scans 0-9 with scans of other sequences in between, 0.1 s apart.

    ``source[i]`` is ('00', scan) or ('foreign', file). A foreign scan's ground-truth pose
    is 10 km away from KITTI 00 and from every other foreign scan: it overlaps nothing.
    """

    def __init__(self, kitti_dir):
        kitti = KittiSequence(kitti_dir)
        self.scans, poses, self.source = [], [], []
        for scan in range(len(kitti)):
            if scan in FOREIGN_BEFORE:
                self.scans.append(read_scan(kitti_dir.parent / FOREIGN_BEFORE[scan]))
                far = np.eye(4)
                far[0, 3] = 10_000.0 * (len(self.source) + 1)
                poses.append(far)
                self.source.append(('foreign', FOREIGN_BEFORE[scan]))
            self.scans.append(kitti[scan])
            poses.append(kitti.poses[scan])
            self.source.append(('00', scan))
        self.poses = np.array(poses)
        self.timestamps = 0.1 * np.arange(len(self.scans))

    def __len__(self):
        return len(self.scans)

    def __getitem__(self, index):
        return self.scans[index]


def test_bag_replay_into_the_nodes_closes_true_loops_and_no_false_one(kitti_dir, tmp_path):
    """
    14 scans (10 of KITTI 00, 6.7 m of road, and 4 foreign) replayed at 0.25x, no gate.

    exclude_recent 5: the KITTI 00 scans 4-9 may close loops to KITTI 00 scans 2.8 m or
    more back; with no gate every foreign scan is a candidate of every scan more than 5
    after it and a query against those more than 5 before it. At least 3 true loops
    (ground-truth overlap > 0.3, relative pose within 0.3 m / 2 deg of the ground truth)
    and no other loop must come out; both nodes exit 0 on SIGINT and the pose graph writes
    a pose for every scan searched.
    """
    if not default_weights_path().is_file():
        pytest.skip(f'default model not trained yet ({default_weights_path()} missing)')
    from overlapnet_ros.ros.demo_run import run_nodes_on_bag
    sequence = MixedSequence(kitti_dir)
    n = len(sequence)
    bag = write_sequence_bag(sequence, tmp_path / 'bag', progress=False)
    params = {'weights': str(default_weights_path()), 'cloud_reliability': 'reliable',
              'exclude_recent': 5, 'gate': 'none', 'threads': 1,
              'queue_size': n,  # a slow search on a busy machine must not drop a scan
              'search_yield_backlog': 0,
              # every scan cached (no keyframe rule) and fully searched (no loop followed
              # to a single candidate), so that every pair is counted below
              'cache.keyframe_distance_m': 0.0, 'cache.keyframe_angle_deg': 0.0,
              'tracking.enabled': False,
              # let the foreign scans into the cache, so that the heads and the verification
              # must refuse them (the odometry would: test_admission.py)
              'odometry.internal.min_inlier_fraction': 0.0}
    result = run_nodes_on_bag(bag, tmp_path, params, rate=0.25, n_scans=n)

    assert result['exit_codes'] == {'detector': 0, 'pose_graph': 0}
    diagnostics = result['diagnostics']
    received = int(diagnostics['scans_received'])
    print(f"\nreceived {received}, missed upstream {diagnostics['scans_missed_upstream']}")
    # A search that holds the GIL for seconds on a busy machine can starve the intake until
    # the reader's history (5) overflows: such a loss must show as a stamp gap.
    assert received + int(diagnostics['scans_missed_upstream']) == n, diagnostics
    assert diagnostics['scans_searched'] == str(received), diagnostics
    eligible = sum(max(0, k - 5) for k in range(received))  # the foreign scans' pairs too
    assert diagnostics['heads_evaluated'] == str(eligible), diagnostics
    index = {round(float(s), 6): i for i, s in enumerate(sequence.timestamps)}
    true_loops = []
    for loop in result['loops']:
        q, m = index[round(loop.t_query, 6)], index[round(loop.t_match, 6)]
        assert q - m > 5
        pair = (sequence.source[q], sequence.source[m])
        assert pair[0][0] == pair[1][0] == '00', f'false loop {pair}'
        overlap = overlap_and_yaw(sequence[q], sequence.poses[q], sequence[m],
                                  sequence.poses[m])[0]
        assert overlap > 0.3, (pair, overlap)
        shift, angle = pose_error(loop.pose, relative_pose(sequence.poses[m], sequence.poses[q]))
        assert shift < 0.3 and angle < 2.0, (pair, shift, angle)
        true_loops.append(pair)
    print(f'\n{len(true_loops)} loops, all true: {true_loops}')
    assert len(true_loops) >= 3, f'too few loops: {true_loops}; diagnostics {diagnostics}'
    stamps, poses = read_tum(tmp_path / 'pose_graph' / 'trajectory_tum.txt')
    assert len(stamps) == received and np.isfinite(poses).all()
