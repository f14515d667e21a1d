"""
End to end over real DDS: a rosbag2 replayed into the ``detector`` and ``pose_graph`` nodes.

The same path as ``overlapnet demo`` (``ros.demo_run.run_nodes_on_bag``): both nodes run as
their own processes, ``overlapnet replay`` publishes the bag, and what comes out on
``/loop_closures`` is checked against the ground truth of the real KITTI sample.
"""

import numpy as np
from overlapnet_ros.core.geometry.poses import pose_error, relative_pose
from overlapnet_ros.core.images.ground_truth import overlap_and_yaw
from overlapnet_ros.core.mapping.trajectory import read_tum
from overlapnet_ros.core.network.checkpoint import default_weights_path
from overlapnet_ros.data.kitti import KittiSequence
from overlapnet_ros.data.rosbag import write_sequence_bag
import pytest


def test_bag_replay_into_the_nodes_closes_true_loops(kitti_dir, tmp_path):
    """
    The 10 KITTI scans (6.7 m of road) replayed at 0.5x, exclude_recent 5, no gate.

    Scans 6-9 may close loops to scans 0-3. Every published loop must be a true one
    (ground-truth overlap > 0.3) with its relative pose within 0.3 m / 2 deg of the
    ground truth; both nodes exit 0 on SIGINT and the pose graph writes all 10 poses.
    """
    if not default_weights_path().is_file():
        pytest.skip(f'default model not trained yet ({default_weights_path()} missing)')
    from overlapnet_ros.ros.demo_run import run_nodes_on_bag
    sequence = KittiSequence(kitti_dir)
    bag = write_sequence_bag(sequence, tmp_path / 'bag', progress=False)
    params = {'weights': str(default_weights_path()), 'cloud_reliability': 'reliable',
              'exclude_recent': 5, 'gate': 'none', 'threads': 1}
    result = run_nodes_on_bag(bag, tmp_path, params, rate=0.5, n_scans=len(sequence))

    assert result['exit_codes'] == {'detector': 0, 'pose_graph': 0}
    diagnostics = result['diagnostics']
    assert diagnostics['scans_received'] == '10', diagnostics
    assert diagnostics['scans_malformed'] == '0', diagnostics
    assert result['loops'], f'no loop closure published; diagnostics {diagnostics}'
    index = {round(float(s), 6): i for i, s in enumerate(sequence.timestamps)}
    for loop in result['loops']:
        q, m = index[round(loop.t_query, 6)], index[round(loop.t_match, 6)]
        assert q - m > 5
        overlap = overlap_and_yaw(sequence[q], sequence.poses[q], sequence[m],
                                  sequence.poses[m])[0]
        assert overlap > 0.3, (q, m, overlap)
        shift, angle = pose_error(loop.pose, relative_pose(sequence.poses[m], sequence.poses[q]))
        assert shift < 0.3 and angle < 2.0, (q, m, shift, angle)
    stamps, poses = read_tum(tmp_path / 'pose_graph' / 'trajectory_tum.txt')
    assert len(stamps) == 10 and np.isfinite(poses).all()
