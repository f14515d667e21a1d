"""
Accuracy of the pass against ground truth: per-method PR and recall, yaw error, the gate.

Each function compares what the pass or a ranking produced with ``PairTruth``; the
numbers themselves are defined in ``eval.metrics``.
"""

import numpy as np
from overlapnet_ros.core.detection.selector import SelectorConfig
from overlapnet_ros.core.geometry.poses import relative_yaw_deg, wrap_deg
from overlapnet_ros.eval.metrics import first_hit_rank, summarise, wilson_interval
from overlapnet_ros.eval.ranking import Ranking
from overlapnet_ros.eval.scoring import ScoringPass
from overlapnet_ros.eval.truth import PairTruth


def method_metrics(ranking: Ranking, scoring: ScoringPass, truth: PairTruth,
                   loop_overlap: float, n_values) -> dict:
    """
    Compute the protocol's numbers of one method (see ``metrics.summarise``).

    A query counts as having a loop when any of its candidates (``ranking.eligible``: all
    of them, for every method) is a true loop; what a method did not rank is a miss.
    """
    ranked_loops, has_loop = [], np.zeros(len(scoring.queries), bool)
    for k, q in enumerate(scoring.queries):
        ranked_loops.append(truth.lookup(q, ranking.ranked[k]) > loop_overlap)
        has_loop[k] = bool((truth.lookup(q, ranking.eligible[k]) > loop_overlap).any())
    first_hit = first_hit_rank(ranked_loops)
    return summarise(ranking.scores, first_hit, has_loop, n_values) | {
        'first_hit': first_hit, 'has_loop': has_loop, 'scores': ranking.scores}


def method_entry(m: dict, n_1pct: int) -> dict:
    """One method's metrics.json entry from ``method_metrics`` (recall@N with N = 1 % last)."""
    recall = m['recall_at_n']
    return {'auc': m['auc'], 'f1max': m['f1max'], 'recall_at_1': recall[0],
            'recall_at_1_ci95': wilson_interval(int(np.sum(m['first_hit'][m['has_loop']] == 1)),
                                                m['n_with_loop']),
            'recall_at_1pct': recall[-1], 'recall_at_n': recall[:-1],
            'f1max_threshold': m['f1max_threshold'], 'f1max_precision': m['f1max_precision'],
            'f1max_recall': m['f1max_recall'], 'n_queries': m['n_queries'],
            'n_predicted': m['n_predicted'], 'n_with_loop': m['n_with_loop'],
            'one_percent_n': n_1pct}


def yaw_errors(scoring: ScoringPass, truth: PairTruth, gt_poses: np.ndarray,
               loop_overlap: float):
    """
    Absolute yaw errors (degrees, wrapped) over every computed true-loop pair.

    Returns (GT overlaps (M,), errors (M,), true relative yaws (M,)) of the (query, scored
    candidate) pairs whose computed GT overlap exceeds ``loop_overlap``.
    """
    overlaps, errors, headings = [], [], []
    for q, cand, yaws in zip(scoring.queries, scoring.candidates, scoring.yaws_deg):
        gt = truth.lookup(q, cand)
        loop = gt > loop_overlap
        if loop.any():
            true_yaw = relative_yaw_deg(gt_poses[q][None], gt_poses[cand[loop]])
            errors.append(np.abs(wrap_deg(yaws[loop] - true_yaw)))
            overlaps.append(gt[loop])
            headings.append(true_yaw)
    if not errors:
        return np.zeros(0), np.zeros(0), np.zeros(0)
    return np.concatenate(overlaps), np.concatenate(errors), np.concatenate(headings)


def gate_diagnostics(scoring: ScoringPass, truth: PairTruth, selector: SelectorConfig,
                     loop_overlap: float) -> dict:
    """
    Check how the prior gate treats the true loops (is it too tight for the odometry?).

    Returns the queries with a true loop among all candidates, those keeping one inside the
    gate, and quantiles of the Mahalanobis distance of every computed true-loop pair.
    """
    with_loop = kept = 0
    distances = []
    for q, cand, dist in zip(scoring.queries, scoring.candidates, scoring.mahalanobis):
        loop = truth.lookup(q, cand) > loop_overlap
        if loop.any():
            with_loop += 1
            kept += bool((dist[loop] <= selector.gate_radius).any())
            distances.append(dist[loop])
    d = np.concatenate(distances) if distances else np.zeros(0)
    d = d[np.isfinite(d)]
    stats = {name: float(np.percentile(d, p)) if len(d) else None
             for name, p in (('min', 0), ('median', 50), ('p90', 90))}
    return {'gate': selector.gate, 'gate_probability': selector.gate_probability,
            'gate_radius': selector.gate_radius, 'place_radius_m': selector.place_radius_m,
            'queries_with_loop': with_loop, 'queries_keeping_a_loop': kept,
            'true_loop_mahalanobis': stats | {'n': int(len(d))}}
