"""
ICP in the evaluation: the detector's verifier run on chosen pairs, and the seed experiment.

``Verifications`` memoises the verifier by (query, candidate, seed yaw), so the seed
experiment and the node's loops (``eval.loops``) share runs; ``icp_experiment`` measures
ICP's translation error seeded with the identity vs the predicted yaw on true loops.
"""

import numpy as np
from overlapnet_ros.core.detection.verification import yaw_pose
from overlapnet_ros.core.geometry.poses import relative_pose
from overlapnet_ros.eval.config import EvaluationConfig
from overlapnet_ros.eval.ranking import Ranking
from overlapnet_ros.eval.scoring import ScoringPass
from overlapnet_ros.eval.truth import PairTruth
from tqdm import tqdm


class Verifications:
    """ICP runs of the detector's verifier, memoised by (query, candidate, seed yaw)."""

    def __init__(self, detector, sequence):
        self.detector, self.sequence = detector, sequence
        self.done = {}
        self.times_ms = []

    def __call__(self, query: int, candidate: int, yaw_deg: float, retry: bool = True):
        """
        Verify query against candidate from a seed of ``yaw_deg`` (0: the identity).

        retry False: that seed alone, without the verifier's ``retry_yaw_offsets_deg`` (the
        seed experiment compares single seeds).
        """
        key = (int(query), int(candidate), float(yaw_deg), bool(retry))
        if key not in self.done:
            reference = self.detector.scans.get(int(candidate))
            if reference is None:
                reference = self.sequence[int(candidate)]
            # the same seed as an initial guess: what a guess gets, without the retry
            seed = {} if retry else {'initial_guess': yaw_pose(-float(yaw_deg))}
            result = self.detector.verifier.verify(self.sequence[int(query)], reference,
                                                   yaw_deg=float(yaw_deg),
                                                   query_key=int(query), **seed)
            self.times_ms.append(1e3 * result.time_s)
            self.done[key] = result
        return self.done[key]


def icp_experiment(scoring: ScoringPass, prior: Ranking, truth: PairTruth, gt_poses,
                   verify: Verifications, config: EvaluationConfig, progress=True) -> dict:
    """
    Measure ICP's translation error from the identity vs the predicted yaw, on true loops.

    Each from that seed alone (``retry=False``: no reverse retry). The pairs: each query's
    (b) choice when it is a true loop, at most ``max_icp`` of them evenly spread. The error
    is |t_icp - t_gt| of the query in the candidate's frame (m).
    Returns {'pairs': (M, 5) rows (query, candidate, GT overlap, identity error, yaw error)}.
    """
    picks = [(k, int(prior.ranked[k][0])) for k, q in enumerate(scoring.queries)
             if len(prior.ranked[k])
             and truth.lookup(q, prior.ranked[k][:1])[0] > config.loop_overlap]
    if len(picks) > config.max_icp:
        picks = [picks[i] for i in np.linspace(0, len(picks) - 1, config.max_icp).astype(int)]
    rows = []
    for k, j in tqdm(picks, desc='icp seeds', unit='pair', disable=not progress):
        q = int(scoring.queries[k])
        yaw = float(scoring.yaws_deg[k][np.flatnonzero(scoring.candidates[k] == j)[0]])
        t_gt = relative_pose(gt_poses[j], gt_poses[q])[:3, 3]
        errors = [float(np.linalg.norm(verify(q, j, seed, retry=False).pose[:3, 3] - t_gt))
                  for seed in (0.0, yaw)]
        rows.append((q, j, float(truth.lookup(q, [j])[0]), *errors))
    return {'pairs': np.array(rows, dtype=np.float64).reshape(-1, 5)}
