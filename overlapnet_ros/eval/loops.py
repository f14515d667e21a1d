"""
What the node would do with the pass's scores: its verified loops, and the pose graph.

``node_loops`` gates each query's candidates with the prior, then runs the detector's own
decision (``core.detection.loops.verify_ranked``: rank, yaw-seeded ICP until accepted);
``published_ranking`` runs the same decision on a ranking without a prior (what the node
publishes with ``gate: none``); ``optimise`` feeds the odometry and the loops, in stream
order, to a PoseGraph.
"""

import numpy as np
from overlapnet_ros.core.detection.loops import verify_ranked
from overlapnet_ros.core.detection.selector import CandidateSelector, SelectorConfig
from overlapnet_ros.core.mapping.pose_graph import PoseGraph, PoseGraphConfig
from overlapnet_ros.eval.ranking import descriptor_similarity, gated_positions, Ranking
from overlapnet_ros.eval.scoring import ScoringPass
from tqdm import tqdm


def node_loops(scoring: ScoringPass, selector: SelectorConfig, verify_top: int, verify,
               stamps, progress=True) -> list:
    """
    Find the loops the node would publish for the queries: gate, rank, yaw-seeded ICP.

    Per query, the gated candidates ranked as the selector does (with its min_overlap and,
    with the pass's descriptors, its descriptor weight), the
    first ``verify_top`` verified with ``verify(query, candidate, yaw_deg)`` (e.g. an
    ``icp.Verifications``) until one is accepted. Returns [(query, candidate,
    LoopClosure)].
    """
    ranking, stamps = CandidateSelector(selector), np.asarray(stamps)
    loops = []
    for k in tqdm(range(len(scoring.queries)), desc='verify', unit='query',
                  disable=not progress):
        q = int(scoring.queries[k])
        gated = gated_positions(scoring, k, selector)
        overlaps, candidates = scoring.overlaps[k][gated], scoring.candidates[k][gated]
        similarity = descriptor_similarity(scoring, k, selector)
        found = verify_ranked(
            ranking.rank(overlaps, scoring.mahalanobis[k][gated],
                         None if similarity is None else similarity[gated]), candidates,
            stamps[candidates], overlaps, scoring.yaws_deg[k][gated], float(stamps[q]),
            lambda j, yaw, q=q: verify(q, j, yaw), verify_top)
        if found.loop is not None:
            loops.append((q, found.match_index, found.loop))
    return loops


def published_ranking(ranking: Ranking, scoring: ScoringPass, selector: SelectorConfig,
                      verify_top: int, verify, stamps, timings: list) -> Ranking:
    """
    Return the loops the node publishes from a ranking without a prior: one a query, or none.

    The ranking's first ``selector.top_k`` candidates (ordered as the node orders them: by the
    heads' overlap for ``ours_no_prior``, by overlap + descriptor_weight x cosine within the
    descriptor top k for ``ours_two_stage``), those with at least ``min_overlap`` tried in
    the ranking's order with ``verify(query, candidate, yaw_deg)`` until one is accepted, at
    most ``verify_top`` (``verify_ranked``, the node's decision).
    The accepted candidate is the query's only ranked entry and its overlap the score; a
    query with none ranks nothing (NaN score, a miss). So recall@N is, for every N, the
    share of the queries with a true loop whose published loop is true. timings gets each
    query's ICP time (ms).
    """
    stamps = np.asarray(stamps)
    out = Ranking([], np.full(len(scoring.queries), np.nan), [])
    for k, q in enumerate(scoring.queries):
        cand = scoring.candidates[k]
        # positions of the ranking's first top_k, in its order
        position = {int(j): i for i, j in enumerate(cand)}
        top = np.array([position[int(j)] for j in ranking.ranked[k][:selector.top_k]], int)
        overlaps = scoring.overlaps[k][top]
        found = verify_ranked(
            np.flatnonzero(overlaps >= selector.min_overlap), cand[top], stamps[cand[top]],
            overlaps, scoring.yaws_deg[k][top], float(stamps[q]),
            lambda j, yaw, q=int(q): verify(q, j, yaw), verify_top)
        timings.append(1e3 * sum(v.time_s for _, v in found.verifications))
        out.eligible.append(cand)
        out.ranked.append(cand[:0] if found.loop is None else np.array([found.match_index]))
        if found.loop is not None:
            out.scores[k] = found.loop.overlap
    return out


def optimise(scoring: ScoringPass, loops: list, stamps, config: PoseGraphConfig) -> PoseGraph:
    """Feed odometry and loops (in stream order) to a PoseGraph; return it."""
    graph = PoseGraph(config)
    by_query = {}
    for q, _, loop in loops:
        by_query.setdefault(q, []).append(loop)
    for i in range(len(scoring.poses)):
        graph.add_odometry(float(stamps[i]), scoring.poses[i], scoring.pose_covariances_ros[i])
        for loop in by_query.get(i, []):
            graph.add_loop(loop)
    return graph
