"""
Ground truth of the pairs that matter: which (query, candidate) pairs, and their overlaps.

GT overlap (eq. 3) costs a ray-cast comparison per pair, so it is computed only for the
pairs the metrics need (``ground_truth_pairs``); ``PairTruth`` looks them up, NaN for any
other pair (which the metrics count as a non-loop).
"""

import numpy as np
from overlapnet_ros.core.images.ground_truth import sequence_pair_overlaps
from overlapnet_ros.eval.config import EvaluationConfig
from overlapnet_ros.eval.scoring import ScoringPass
from tqdm import tqdm


class PairTruth:
    """Ground-truth overlaps of the computed (query, candidate) pairs; others are NaN."""

    def __init__(self, pairs: np.ndarray, overlaps: np.ndarray, n_scans: int):
        self.n = int(n_scans)
        keys = pairs[:, 0].astype(np.int64) * self.n + pairs[:, 1]
        order = np.argsort(keys)
        self.keys, self.values = keys[order], np.asarray(overlaps, np.float64)[order]
        self.pairs = pairs[order]

    def lookup(self, query: int, candidates) -> np.ndarray:
        """(K,) GT overlaps of (query, candidates) pairs, NaN where not computed."""
        keys = int(query) * self.n + np.asarray(candidates, np.int64)
        at = np.minimum(np.searchsorted(self.keys, keys), max(len(self.keys) - 1, 0))
        found = (self.keys[at] == keys) if len(self.keys) else np.zeros(len(keys), bool)
        return np.where(found, self.values[at] if len(self.keys) else np.nan, np.nan)


def overlap_map_query(scoring: ScoringPass, gt_poses, radius_m: float) -> int | None:
    """Pick the query with the most candidates within ``radius_m`` (a revisit) to plot."""
    counts = [int((np.linalg.norm(gt_poses[c, :3, 3] - gt_poses[q, :3, 3], axis=1)
                   <= radius_m).sum()) for q, c in zip(scoring.queries, scoring.candidates)]
    return int(scoring.queries[int(np.argmax(counts))]) if counts else None


def ground_truth_pairs(scoring: ScoringPass, rankings: dict, gt_poses: np.ndarray,
                       radius_m: float, extra_query: int | None = None) -> np.ndarray:
    """
    List the (query, candidate) pairs whose GT overlap the metrics need: (M, 2) unique.

    Every scored candidate within ``radius_m`` of the query (by GT position: the pairs that
    decide whether a query has a true loop), every method's kept top-N, and all candidates
    of ``extra_query`` (the overlap map of one query).
    """
    parts = []
    for k, (q, cand) in enumerate(zip(scoring.queries, scoring.candidates)):
        near = np.linalg.norm(gt_poses[cand, :3, 3] - gt_poses[q, :3, 3], axis=1) <= radius_m
        chosen = [cand[near]] + [r.ranked[k] for r in rankings.values()]
        if extra_query is not None and q == extra_query:
            chosen.append(cand)
        js = np.unique(np.concatenate(chosen))
        parts.append(np.stack([np.full(len(js), q), js], axis=1))
    pairs = np.concatenate(parts) if parts else np.zeros((0, 2), np.int64)
    return pairs.astype(np.int64).reshape(-1, 2)


def compute_truth(sequence, gt_poses: np.ndarray, pairs: np.ndarray,
                  config: EvaluationConfig) -> PairTruth:
    """GT overlaps (eq. 3) of the (M, 2) pairs on ``config.workers`` processes."""
    with tqdm(total=len(pairs), desc='ground truth', unit='pair',
              disable=not config.progress) as bar:
        overlaps = sequence_pair_overlaps(sequence, gt_poses, pairs, config.ground_truth,
                                          progress=bar.update, workers=config.workers)
    return PairTruth(pairs, overlaps, len(sequence))
