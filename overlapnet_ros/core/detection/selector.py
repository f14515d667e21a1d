"""
Loop-candidate selection: recency window, Mahalanobis gate, ranking of predicted overlaps.

The gate is eq. 16 with a calibrated radius; with a descriptor head, the shortlist keeps
the gated candidates whose global descriptors are most similar to the query's (the first
stage of the two-stage search); the ranking 'best_overlap' or the paper's CovNearestOfTop10,
on the predicted overlap plus ``descriptor_weight`` times that similarity (the heads and the
descriptor err on different candidates; the weight was chosen on the validation drives).

The gate tests the hypothesis "the query is at the candidate's place": with the odometry's
relative pose ``T_ji = T_j^-1 T_i`` and its chain covariance (covariance.py), the distance
of the candidate's position in the query frame under its covariance (gate 'position', 3 dof,
the default: a street driven again in the other direction is 180 deg away in yaw, and a
rotation test would reject it), or of ``xi = log(T_ji^-1)`` (gate 'se3', 6 dof, as in the
paper). A place has an extent: scans ``place_radius_m`` apart still overlap, so the distance
is taken to the nearest offset within that radius (``covariance.mahalanobis_to_ball``). The
radius is the chi-square quantile of ``gate_probability`` for the gate's degrees of freedom,
so a calibrated covariance keeps that share of the true matches whatever the gate. Entries
without a pose, or from another session (another odometry frame), pass ungated with a NaN
distance.
"""

from dataclasses import dataclass
from typing import Literal, Optional

import numpy as np
from overlapnet_ros.core.geometry import lie
from overlapnet_ros.core.geometry.covariance import (chi_square_radius, mahalanobis_to_ball,
                                                     relative_covariance)
from pydantic import BaseModel, ConfigDict, Field


GATE_DOF = {'position': 3, 'se3': 6}


class SelectorConfig(BaseModel):
    """Candidate selection settings."""

    model_config = ConfigDict(extra='forbid')

    exclude_recent: int = Field(
        100, ge=0, description='scans right before the query that are never candidates')
    gate: Literal['position', 'se3', 'none'] = Field(
        'position', description='position: 3 dof on the candidate position in the query '
        'frame (any heading passes: reverse revisits too); se3: eq. 16 on log(T), 6 dof, '
        'yaw included; none: no gate (place recognition)')
    gate_probability: float = Field(
        0.997, gt=0, lt=1, description='share of true matches the gate keeps under a '
        'calibrated covariance: the radius is the chi-square quantile for the gate dof '
        '(0.997: 3.73 position, 4.45 se3)')
    place_radius_m: float = Field(
        7.5, ge=0, description='place extent: the gate tests the distance to the nearest '
        'position within this radius of the candidate (scans metres apart still overlap)')
    max_candidates: Optional[int] = Field(
        None, gt=0, description='keep at most this many gated candidates, nearest first; '
        'ungated ones (another session, no odometry) are left to the descriptor shortlist '
        '(without a descriptor head: at most this many candidates in all)')
    descriptor_top_k: int = Field(
        25, ge=0, description='with a model that has a descriptor head: only the gated '
        'candidates with the most similar global descriptors (cosine) go to the heads; '
        '0: all of them (the paper)')
    descriptor_weight: float = Field(
        0.5, ge=0, description='with the shortlist: candidates are ranked by predicted '
        'overlap + this x their descriptor cosine similarity (0: overlap alone, the paper); '
        'min_overlap still applies to the overlap')
    mode: Literal['best_overlap', 'cov_nearest_of_top_k'] = 'cov_nearest_of_top_k'
    top_k: int = Field(10, gt=0)
    min_overlap: float = Field(0.3, ge=0, le=1, description='predicted overlap to accept')

    @property
    def weighs_descriptors(self) -> bool:
        """Whether the ranking adds the descriptor cosine (a shortlist and a weight above 0)."""
        return bool(self.descriptor_top_k and self.descriptor_weight)

    @property
    def gate_radius(self) -> float:
        """Mahalanobis radius of the gate: sqrt of the chi-square quantile (inf: no gate)."""
        if self.gate == 'none':
            return float('inf')
        return chi_square_radius(self.gate_probability, GATE_DOF[self.gate])


@dataclass
class Gate:
    """Gated candidates: rows (K,) int64 into the cache arrays, distances (K,) (NaN: ungated)."""

    rows: np.ndarray
    mahalanobis: np.ndarray


def gate_candidates(config: SelectorConfig, query_scan_index: int, scan_indices: np.ndarray,
                    query_pose: np.ndarray | None = None, query_cov: np.ndarray | None = None,
                    poses: np.ndarray | None = None, covariances: np.ndarray | None = None,
                    sessions: np.ndarray | None = None, query_session: int = 0) -> Gate:
    """
    Rows of earlier scans that may close a loop with the query.

    scan_indices (N,): stream index per entry; a row is eligible when
    ``query_scan_index - scan_index > exclude_recent``. query_pose (4, 4), query_cov (6, 6):
    the query's odometry pose and cumulative world covariance P; poses (N, 4, 4),
    covariances (N, 6, 6): the entries' (NaN rows: no odometry). sessions (N,): rows of
    another session are not gated. Without a query pose, or with gate 'none', every eligible
    row passes. Returns rows sorted by distance (ties: by odometry distance in metres;
    ungated rows last, newest first).
    """
    scan_indices = np.asarray(scan_indices)
    rows = np.flatnonzero(query_scan_index - scan_indices > config.exclude_recent)
    dist, metres = np.full(len(rows), np.nan), np.full(len(rows), np.inf)
    if (config.gate != 'none' and query_pose is not None and query_cov is not None
            and poses is not None and len(rows)):
        poses_r, covs_r = np.asarray(poses)[rows], np.asarray(covariances)[rows]
        gated = np.isfinite(poses_r).all((1, 2)) & np.isfinite(covs_r).all((1, 2))
        if sessions is not None:
            gated &= np.asarray(sessions)[rows] == query_session
        if gated.any():
            dist[gated] = gate_distances(config.gate, query_pose, query_cov, poses_r[gated],
                                         covs_r[gated], config.place_radius_m,
                                         cutoff=config.gate_radius)
            metres[gated] = np.linalg.norm(poses_r[gated][:, :3, 3] - query_pose[:3, 3], axis=1)
        keep = ~gated | (dist <= config.gate_radius)
        rows, dist, metres = rows[keep], dist[keep], metres[keep]
    # Nearest first (ties inside the place radius: by odometry distance in metres); ungated
    # rows (NaN) after them, the newest first among those.
    order = np.lexsort((-scan_indices[rows], metres, np.nan_to_num(dist, nan=np.inf)))
    rows, dist = rows[order], dist[order]
    if config.max_candidates is not None:  # of the gated; ungated ones: the shortlist's job
        keep = ~np.isfinite(dist)
        keep[:config.max_candidates] = True
        rows, dist = rows[keep], dist[keep]
    return Gate(rows.astype(np.int64), dist)


def gate_distances(gate: str, query_pose, query_cov, poses, covs,
                   place_radius_m: float = 0.0, cutoff: float = np.inf) -> np.ndarray:
    """
    Mahalanobis distances (K,) of the query to K candidates along the odometry chain.

    gate 'se3' or 'position'; query_pose (4, 4), query_cov (6, 6) P of the query; poses
    (K, 4, 4), covs (K, 6, 6) of the candidates. The distance is to the nearest pure offset
    of at most ``place_radius_m`` from the candidate (0: the candidate's pose itself).
    cutoff: candidates provably beyond it get inf unsolved (``mahalanobis_to_ball``).
    """
    cov = relative_covariance(query_pose, query_cov, covs)  # of T_ji, body frame of i
    t_ij = lie.inverse(query_pose)[None] @ poses  # candidate j in the query frame
    if gate == 'se3':
        return mahalanobis_to_ball(lie.log(t_ij), cov, place_radius_m, cutoff=cutoff)
    # The position of j in frame i under T_ji exp(eps): dt = -rho + [t_ij]x phi.
    jac = np.concatenate([-np.broadcast_to(np.eye(3), (len(poses), 3, 3)),
                          lie.hat(t_ij[:, :3, 3])], axis=2)
    return mahalanobis_to_ball(t_ij[:, :3, 3], lie.transport(cov, jac), place_radius_m,
                               cutoff=cutoff)


def rank_candidates(overlaps, mahalanobis_distances=None,
                    mode: str = 'cov_nearest_of_top_k', top_k: int = 10,
                    min_overlap: float = 0.3, similarity=None,
                    descriptor_weight: float = 0.0) -> np.ndarray:
    """
    Order candidates for verification, best first: positions into the input arrays.

    overlaps (K,): predicted overlaps; mahalanobis_distances (K,) or None (NaN: ungated);
    similarity (K,): descriptor cosine similarities or None. The score is the overlap plus
    ``descriptor_weight`` x the similarity (the overlap alone without one). The top_k scores
    are kept, then those with an overlap below min_overlap dropped; 'best_overlap' orders
    them by score, 'cov_nearest_of_top_k' by Mahalanobis distance (NaN last, ties and NaNs
    by score). With min_overlap=0 and no similarity the first entry is exactly the paper's
    CovNearestOfTop10 choice, whose overlap an evaluator then thresholds.
    """
    overlaps = np.asarray(overlaps, dtype=np.float64)
    score = overlaps
    if similarity is not None and descriptor_weight:
        score = overlaps + descriptor_weight * np.asarray(similarity, dtype=np.float64)
    top = np.argsort(-score, kind='stable')[:top_k]
    top = top[overlaps[top] >= min_overlap]
    if mode == 'best_overlap' or mahalanobis_distances is None:
        return top
    if mode != 'cov_nearest_of_top_k':
        raise ValueError(f'unknown ranking mode {mode!r}')
    dist = np.asarray(mahalanobis_distances, dtype=np.float64)[top]
    return top[np.argsort(np.nan_to_num(dist, nan=np.inf), kind='stable')]


def select_best(overlaps, mahalanobis_distances=None, mode: str = 'cov_nearest_of_top_k',
                top_k: int = 10, min_overlap: float = 0.3) -> Optional[int]:
    """Position of the chosen candidate (``rank_candidates``' first), or None."""
    ranked = rank_candidates(overlaps, mahalanobis_distances, mode, top_k, min_overlap)
    return int(ranked[0]) if len(ranked) else None


class CandidateSelector:
    """The gate and the ranking bound to one SelectorConfig, reading a FeatureCache."""

    def __init__(self, config: SelectorConfig | None = None):
        self.config = config or SelectorConfig()

    def gate(self, cache, query_scan_index: int, query_pose=None, query_cov=None) -> Gate:
        """Gate the rows of a FeatureCache for a query of the current session."""
        return gate_candidates(self.config, query_scan_index, cache.scan_indices, query_pose,
                               query_cov, cache.poses, cache.covariances, cache.sessions,
                               cache.session)

    def shortlist(self, cache, rows: np.ndarray, descriptor) -> np.ndarray:
        """
        Return the positions in ``rows`` of the descriptor top k (the two-stage first stage).

        descriptor: the query's (D,) global descriptor, or None (no head: every position).
        The positions are in increasing order.
        """
        k, most = self.config.descriptor_top_k, self.config.max_candidates
        if not k or descriptor is None or not cache.descriptor_dim:
            # No descriptor: the first max_candidates rows, the gated nearest first.
            return np.arange(len(rows) if most is None else min(len(rows), most))
        if len(rows) <= k:
            return np.arange(len(rows))
        descriptors, query = cache.descriptors, np.asarray(descriptor, np.float32)
        # All rows at once when most are candidates (no prior): no gathered copy.
        similarity = ((descriptors @ query)[rows] if 4 * len(rows) > len(descriptors)
                      else descriptors[rows] @ query)
        return np.sort(np.argpartition(-similarity, k - 1)[:k])

    def similarity(self, cache, rows: np.ndarray, descriptor):
        """
        Cosine similarities (K,) of the rows' descriptors to the query's, for the ranking.

        None when the ranking does not use them: no descriptor, no shortlist
        (``descriptor_top_k`` 0: the paper's search) or ``descriptor_weight`` 0.
        """
        if descriptor is None or not cache.descriptor_dim or not self.config.weighs_descriptors:
            return None
        return cache.descriptors[rows] @ np.asarray(descriptor, np.float32)

    def rank(self, overlaps, mahalanobis_distances=None, similarity=None) -> np.ndarray:
        """Order head outputs of the gated rows (see ``rank_candidates``)."""
        c = self.config
        return rank_candidates(overlaps, mahalanobis_distances, c.mode, c.top_k,
                               c.min_overlap, similarity, c.descriptor_weight)
