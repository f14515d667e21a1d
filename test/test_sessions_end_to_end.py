"""
Two sessions over real DDS: a restarted detector resumes from its cache, the pose graph places it.

Session 1: KITTI 00 scans 0-9. Session 2, a minute later: scans 4-9 again, into a detector
restarted with the same ``persistence_dir``: its KISS-ICP odometry starts again at the
identity, at scan 4, so its frame is 2.8 m of road away from session 1's and nothing but
loop closures tells the pose graph (which runs throughout) where it is.
"""

import numpy as np
from overlapnet_ros.core.geometry.poses import pose_error, relative_pose
from overlapnet_ros.core.mapping.trajectory import read_tum
from overlapnet_ros.core.network.checkpoint import default_weights_path
from overlapnet_ros.data.kitti import KittiSequence
from overlapnet_ros.data.rosbag import write_sequence_bag

GAP_S = 60.0
SECOND = list(range(4, 10))  # the scans session 2 drives again


class Session:
    """Some scans of a KITTI sequence, 0.1 s apart from ``t0``."""

    def __init__(self, kitti, scans, t0):
        self.kitti, self.scans = kitti, list(scans)
        self.poses = kitti.poses[self.scans]
        self.timestamps = t0 + 0.1 * np.arange(len(self.scans))

    def __len__(self):
        return len(self.scans)

    def __getitem__(self, index):
        return self.kitti[self.scans[index]]


def test_a_restarted_detector_closes_loops_to_its_last_session_and_the_graph_places_it(
        kitti_dir, tmp_path):
    from overlapnet_ros.ros.demo_run import run_nodes_on_bags
    kitti = KittiSequence(kitti_dir)
    first = Session(kitti, range(10), 0.0)
    second = Session(kitti, SECOND, first.timestamps[-1] + GAP_S)
    bags = [(write_sequence_bag(s, tmp_path / f'bag_{i}', progress=False), len(s))
            for i, s in enumerate((first, second), 1)]
    params = {'weights': str(default_weights_path()), 'cloud_reliability': 'reliable',
              'persistence_dir': str(tmp_path / 'cache'), 'threads': 1,
              # session 2's scans (indices 10-15) may match session 1's, not each other
              'exclude_recent': 6, 'queue_size': 20, 'search_yield_backlog': 0,
              'cache.keyframe_distance_m': 0.0, 'cache.keyframe_angle_deg': 0.0}
    result = run_nodes_on_bags(bags, tmp_path, params, rate=0.5)

    assert result['exit_codes'] == {'detector': 0, 'pose_graph': 0}
    log = (tmp_path / 'detector_2.log').read_text()
    assert 'restored 10 cached scans' in log, log[-2000:]
    # Loops from session 2 to session 1, each true to the ground truth.
    between = [loop for loop in result['loops'] if loop.t_match < GAP_S <= loop.t_query]
    assert len(between) >= 3, (result['loops'], result['runs'])
    for loop in between:
        q = SECOND[int(round((loop.t_query - second.timestamps[0]) / 0.1))]
        m = int(round(loop.t_match / 0.1))
        shift, angle = pose_error(loop.pose, relative_pose(kitti.poses[m], kitti.poses[q]))
        assert shift < 0.3 and angle < 2.0, (q, m, shift, angle)
    graph = result['graph_diagnostics']
    assert graph['sessions'] == '2' and int(graph['loops_between_sessions']) >= 3, graph
    # Session 2's own odometry starts where session 1's did, 2.8 m off; the graph puts each
    # of its scans where session 1 saw the same scan.
    stamps, poses = read_tum(tmp_path / 'pose_graph' / 'trajectory_tum.txt')
    at = {round(float(s), 6): p for s, p in zip(stamps, poses)}
    odometry, placed = result['odometry'], []
    for k, scan in enumerate(SECOND):
        t1, t2 = round(float(first.timestamps[scan]), 6), round(float(second.timestamps[k]), 6)
        assert np.linalg.norm(odometry[t2][:3, 3] - odometry[t1][:3, 3]) > 2.0
        placed.append(np.linalg.norm(at[t2][:3, 3] - at[t1][:3, 3]))
    print(f'\n{len(between)} loops between the sessions; session 2 placed within '
          f'{max(placed):.3f} m of session 1 at the same scans; graph {graph}')
    assert max(placed) < 0.3, placed
