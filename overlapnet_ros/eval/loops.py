"""
What the node would do with the pass's scores: its verified loops, and the pose graph.

``node_loops`` gates each query's candidates with the prior, then runs the detector's own
decision (``core.detection.loops.verify_ranked``: rank, yaw-seeded ICP until accepted);
``optimise`` feeds the odometry and those loops, in stream order, to a PoseGraph.
"""

import numpy as np
from overlapnet_ros.core.detection.loops import verify_ranked
from overlapnet_ros.core.detection.selector import CandidateSelector, SelectorConfig
from overlapnet_ros.core.mapping.pose_graph import PoseGraph, PoseGraphConfig
from overlapnet_ros.eval.ranking import gated_positions
from overlapnet_ros.eval.scoring import ScoringPass
from tqdm import tqdm


def node_loops(scoring: ScoringPass, selector: SelectorConfig, verify_top: int, verify,
               stamps, progress=True) -> list:
    """
    Find the loops the node would publish for the queries: gate, rank, yaw-seeded ICP.

    Per query, the gated candidates ranked as the selector does (with its min_overlap), the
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
        found = verify_ranked(
            ranking.rank(overlaps, scoring.mahalanobis[k][gated]), candidates,
            stamps[candidates], overlaps, scoring.yaws_deg[k][gated], float(stamps[q]),
            lambda j, yaw, q=q: verify(q, j, yaw), verify_top)
        if found.loop is not None:
            loops.append((q, found.match_index, found.loop))
    return loops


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
