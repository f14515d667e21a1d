"""
Ground truth of the demos (``overlapnet demo``, ``--sessions 2``): scans, revisits, scores.

``Recorded`` keeps each simulated scan as first read (and its labels), so the bag and the
scoring see the same points; ``true_loop_queries`` finds the revisits by ground-truth
overlap; ``score_loops`` scores each published loop against the simulator.
"""

import numpy as np
from tqdm import tqdm


class Recorded:
    """
    A simulated sequence whose scans are kept in memory as first read (for ground truth).

    Their semantic ids are kept too (uint16: the simulator's instance bits are 0), so the bag
    carries the label field an all-cues model needs. t0: seconds added to every stamp.
    """

    def __init__(self, sequence, t0: float = 0.0):
        self.sequence, self.scans, self.labels = sequence, {}, {}
        self.poses, self.timestamps = sequence.poses, sequence.timestamps + t0

    def __len__(self):
        return len(self.sequence)

    def __getitem__(self, index):
        return self.labelled(index)[0]

    def labelled(self, index):
        """Return scan ``index`` and its SemanticKITTI labels (uint32)."""
        if index not in self.scans:
            points, labels = self.sequence.labelled(index)
            self.scans[index], self.labels[index] = points, labels.astype(np.uint16)
        return self.scans[index], self.labels[index].astype(np.uint32)


def true_loop_queries(sequence, exclude_recent: int, radius_m: float) -> tuple:
    """Ground-truth overlaps of revisit candidates; the queries that have a true loop."""
    from overlapnet_ros.core.images.ground_truth import sequence_pair_overlaps
    positions = sequence.poses[:, :3, 3]
    current, reference = np.tril_indices(len(sequence), k=-(exclude_recent + 1))
    near = np.linalg.norm(positions[current] - positions[reference], axis=1) <= radius_m
    pairs = np.stack([current[near], reference[near]], axis=1)
    with tqdm(total=len(pairs), desc='ground truth', unit='pair') as bar:
        overlap = sequence_pair_overlaps(sequence, sequence.poses, pairs, progress=bar.update,
                                         workers=2)
    return set(pairs[overlap > 0.3, 0].tolist()), pairs, overlap


def score_loops(loops, sequence, index_of) -> list:
    """Each published loop with its scan indices, GT overlap and pose error."""
    from overlapnet_ros.core.geometry.poses import pose_error, relative_pose
    from overlapnet_ros.core.images.ground_truth import overlap_and_yaw
    rows = []
    for loop in loops:
        q, m = index_of(loop.t_query), index_of(loop.t_match)
        shift, angle = pose_error(loop.pose, relative_pose(sequence.poses[m], sequence.poses[q]))
        overlap = overlap_and_yaw(sequence[q], sequence.poses[q], sequence[m],
                                  sequence.poses[m])[0]
        rows.append({'query': q, 'match': m, 'predicted_overlap': round(loop.overlap, 3),
                     'gt_overlap': round(overlap, 3), 'true': bool(overlap > 0.3),
                     'yaw_deg': round(loop.yaw_deg, 1),
                     'translation_error_m': round(shift, 3),
                     'rotation_error_deg': round(angle, 2)})
    return rows
