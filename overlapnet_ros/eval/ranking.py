"""
Ranking: each method's ordered candidates per query, from the scores of the pass.

(a) ``ours_no_prior``: by predicted overlap; (b) ``ours_prior``: the selector's gate on the
pass's odometry (``add_prior``), then its ranking (CovNearestOfTop10); the baselines: by
descriptor distance. Every method ranks the same candidates of the same queries and is
scored against all of them: a true loop that the gate leaves out is a miss of (b), not a
query that drops out of its recall.
"""

from dataclasses import dataclass
import time

import numpy as np
from overlapnet_ros.core.detection.selector import gate_distances, rank_candidates, SelectorConfig
from overlapnet_ros.eval.scoring import ScoringPass

OURS = ('ours_no_prior', 'ours_prior')
# the two-stage k the evaluators report when the node itself heads every candidate
# (descriptor_top_k 0, the paper's search)
TWO_STAGE_K = 25


@dataclass
class Ranking:
    """One method's ranked candidates: per query (Q lists) scan indices, best first; scores."""

    ranked: list
    scores: np.ndarray
    eligible: list  # per query, the candidates it is scored against (scan indices): all


def prior_selector(detector_config) -> SelectorConfig:
    """Return the selector settings of (b): the configured ones, the default gate if none."""
    selector = detector_config.selector
    if selector.gate != 'none':
        return selector
    return selector.model_copy(update={'gate': SelectorConfig.model_fields['gate'].default})


def add_prior(scoring: ScoringPass, selector: SelectorConfig) -> None:
    """
    Fill ``scoring.mahalanobis``: each candidate's distance along the odometry chain.

    The selector's own distance (``selector.gate_distances``: its gate type and place
    radius), without the gate radius, on the poses and cumulative covariances of the pass.
    """
    scoring.mahalanobis = []
    for q, cand in zip(scoring.queries, scoring.candidates):
        dist = np.full(len(cand), np.nan)
        if len(cand):
            dist = gate_distances(selector.gate, scoring.poses[q], scoring.covariances[q],
                                  scoring.poses[cand], scoring.covariances[cand],
                                  selector.place_radius_m)
        scoring.mahalanobis.append(dist)


def gated_positions(scoring: ScoringPass, k: int, selector: SelectorConfig) -> np.ndarray:
    """Positions into query k's candidates inside the prior gate (``add_prior`` first)."""
    return np.flatnonzero(scoring.mahalanobis[k] <= selector.gate_radius)


def two_stage_k(selector: SelectorConfig) -> int:
    """Return how many descriptor candidates the heads score in ``selector``'s two-stage."""
    return selector.descriptor_top_k or TWO_STAGE_K


def descriptor_similarity(scoring: ScoringPass, k: int, selector: SelectorConfig):
    """
    Query k's candidates' descriptor cosines (K_k,) for the node's ranking, or None.

    None where the node ranks by overlap alone: no descriptor head, or the selector does not
    weigh descriptors (``SelectorConfig.weighs_descriptors``, as ``CandidateSelector.similarity``).
    """
    d = scoring.model_descriptors
    if d is None or not selector.weighs_descriptors:
        return None
    return d[scoring.candidates[k]] @ d[scoring.queries[k]]


def rank_ours(scoring: ScoringPass, selector: SelectorConfig, n_keep: int) -> dict:
    """
    Rankings of (a) no prior (overlap order) and (b) the gate + the configured ranking.

    (b) orders the gated candidates as the node does with min_overlap 0 (CovNearestOfTop10:
    the top_k scores, overlap + ``descriptor_weight`` x cosine, by Mahalanobis distance),
    then the other gated ones by overlap; the candidates outside the gate are never ranked,
    but (b) is scored against all of them.
    """
    out = {name: Ranking([], np.full(len(scoring.queries), np.nan), []) for name in OURS}
    for k, (cand, overlap) in enumerate(zip(scoring.candidates, scoring.overlaps)):
        order = np.argsort(-overlap, kind='stable')
        a = out['ours_no_prior']
        a.ranked.append(cand[order[:n_keep]])
        a.eligible.append(cand)
        if len(order):
            a.scores[k] = overlap[order[0]]
        dist = scoring.mahalanobis[k]
        gated = gated_positions(scoring, k, selector)
        similarity = descriptor_similarity(scoring, k, selector)
        head = gated[rank_candidates(
            overlap[gated], dist[gated], selector.mode, selector.top_k, 0.0,
            None if similarity is None else similarity[gated], selector.descriptor_weight)]
        rest = gated[np.argsort(-overlap[gated], kind='stable')]
        order_b = np.concatenate([head, rest[~np.isin(rest, head)]])
        b = out['ours_prior']
        b.ranked.append(cand[order_b[:n_keep]])
        b.eligible.append(cand)
        if len(order_b):
            b.scores[k] = overlap[order_b[0]]
    return out


def rank_baseline(baseline, descriptors: np.ndarray, scoring: ScoringPass, n_keep: int,
                  timings: list) -> Ranking:
    """Rank each query's candidates by a baseline's distance (score: minus the distance)."""
    ranking = Ranking([], np.full(len(scoring.queries), np.nan), [])
    for k, (q, cand) in enumerate(zip(scoring.queries, scoring.candidates)):
        tick = time.perf_counter()
        dist = baseline.distances(descriptors[q], descriptors[cand]) if len(cand) else []
        timings.append(1e3 * (time.perf_counter() - tick))
        order = np.argsort(np.asarray(dist), kind='stable')
        ranking.ranked.append(cand[order[:n_keep]])
        ranking.eligible.append(cand)
        if len(order):
            ranking.scores[k] = -float(dist[order[0]])
    return ranking


def rank_two_stage(scoring: ScoringPass, k: int, n_keep: int, timings: list,
                   descriptor_weight: float = 0.0) -> dict:
    """
    Rank by the descriptor alone (cosine) and by the two-stage search, from the same pass.

    Two-stage: the descriptor's top ``k`` candidates ranked as the node ranks them (the heads'
    overlap, scored in the pass, plus ``descriptor_weight`` x the cosine), then the rest in
    descriptor order; its score is the top one's overlap. timings gets the descriptor stage's
    time per query (one matrix product), ms.
    """
    out = {name: Ranking([], np.full(len(scoring.queries), np.nan), [])
           for name in ('ours_descriptor', 'ours_two_stage')}
    d = scoring.model_descriptors
    for i, (q, cand, overlap) in enumerate(zip(scoring.queries, scoring.candidates,
                                               scoring.overlaps)):
        tick = time.perf_counter()
        similarity = d[cand] @ d[q] if len(cand) else np.zeros(0)
        by_descriptor = np.argsort(-similarity, kind='stable')
        timings.append(1e3 * (time.perf_counter() - tick))
        top = by_descriptor[:k]
        fused = overlap[top] + descriptor_weight * similarity[top]
        order = np.concatenate([top[np.argsort(-fused, kind='stable')], by_descriptor[k:]])
        for name, ranked, score in (('ours_descriptor', by_descriptor, similarity),
                                    ('ours_two_stage', order, overlap)):
            r = out[name]
            r.ranked.append(cand[ranked[:n_keep]])
            r.eligible.append(cand)
            if len(ranked):
                r.scores[i] = score[ranked[0]]
    return out
