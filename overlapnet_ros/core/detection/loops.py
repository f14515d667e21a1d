"""
From scored candidates to a loop: rank, verify the best few with ICP, emit a LoopClosure.

The one definition of the detector's decision after the heads, shared by ``LoopDetector``
(online) and the offline evaluation (``eval.loops``), so the loops the evaluation feeds its
pose graph are exactly the ones the node would publish.
"""

from dataclasses import dataclass, field
from typing import Callable

import numpy as np
from overlapnet_ros.core.detection.loop_record import LoopClosure, record_yaw_deg
from overlapnet_ros.core.detection.verification import Verification


@dataclass
class LoopSearch:
    """
    The outcome of ``verify_ranked`` for one query.

    loop: the accepted constraint or None; match_index: its candidate's scan index;
    verifications: [(candidate scan index, Verification)] in the order tried.
    """

    loop: LoopClosure | None = None
    match_index: int | None = None
    verifications: list = field(default_factory=list)


def verify_ranked(ranked, scan_indices, stamps, overlaps, yaws_deg, query_stamp: float,
                  verify: Callable[[int, float], Verification], verify_top: int) -> LoopSearch:
    """
    Verify the ranked candidates in order until ICP accepts one; stop after ``verify_top``.

    ranked: positions into the (K,) candidate arrays, best first (a selector's ``rank``);
    scan_indices, stamps (s), overlaps, yaws_deg: the gated candidates' (K,) values;
    verify(scan index, seed yaw in degrees) -> Verification of the query against it.
    The accepted candidate becomes a LoopClosure: its stamp, the heads' overlap and yaw
    (turned into the record's convention, the query in the candidate's frame:
    ``record_yaw_deg``), and ICP's fitness, pose (query in the candidate's frame) and
    covariance.
    """
    search = LoopSearch()
    for position in np.asarray(ranked, dtype=np.int64)[:verify_top]:
        match, yaw = int(scan_indices[position]), float(yaws_deg[position])
        verification = verify(match, yaw)
        search.verifications.append((match, verification))
        if verification.accepted:
            search.loop = LoopClosure(
                t_query=float(query_stamp), t_match=float(stamps[position]),
                overlap=float(overlaps[position]), yaw_deg=record_yaw_deg(yaw),
                fitness=float(verification.fitness), pose=verification.pose,
                cov=verification.covariance_ros)
            search.match_index = match
            break
    return search
