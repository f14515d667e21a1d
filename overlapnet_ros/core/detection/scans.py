"""
What a scan becomes on its way through the detector: embedded, tracked, searched.

``EmbeddedScan`` leaves the intake (images and leg); ``TrackedScan`` has its odometry and
its place in the feature cache (every scan, in order); ``SearchResult`` is what the loop
search made of it.
"""

from dataclasses import dataclass, field

import numpy as np
from overlapnet_ros.core.detection.loop_record import LoopClosure
from overlapnet_ros.core.detection.odometry import OdometryEstimate
import torch


@dataclass
class EmbeddedScan:
    """
    A scan after intake: its points, stamp and (128, W') leg embedding.

    point_times: (N,) per-point times normalised to [0, 1] for KISS-ICP deskewing, or None.
    descriptor: (D,) float32 global descriptor, None without a descriptor head.
    """

    index: int
    stamp: float
    points: np.ndarray
    feature: torch.Tensor
    embed_ms: float
    point_times: np.ndarray | None = None
    descriptor: np.ndarray | None = None


@dataclass
class TrackedScan:
    """
    An embedded scan after the odometry, already in the feature cache.

    pose (4, 4), cov (6, 6): the odometry pose and its cumulative covariance (None without
    odometry); odometry_ms: the odometry's wall time. rejected: why the odometry did not
    trust the scan's registration (then it is neither cached nor searched), else None.
    """

    scan: EmbeddedScan
    odometry: OdometryEstimate | None
    pose: np.ndarray | None
    cov: np.ndarray | None
    odometry_ms: float
    rejected: str | None = None


@dataclass
class SearchResult:
    """
    What the search did for one scan.

    loop: the verified constraint, or None. odometry: the estimate (None without odometry).
    n_gated / n_evaluated: candidates past the gate and scored by the heads. When
    ``keep_scores``: candidate scan indices, overlaps, yaws and Mahalanobis distances.
    verifications: ICP outcomes tried, best candidate first. timings_ms: per stage.
    followed: the loop came from following the last one (``tracking``), not a full search.
    """

    index: int
    stamp: float
    loop: LoopClosure | None = None
    odometry: OdometryEstimate | None = None
    n_gated: int = 0
    n_evaluated: int = 0
    candidate_indices: np.ndarray | None = None
    overlaps: np.ndarray | None = None
    yaws_deg: np.ndarray | None = None
    mahalanobis: np.ndarray | None = None
    match_index: int | None = None
    verifications: list = field(default_factory=list)
    timings_ms: dict = field(default_factory=dict)
    followed: bool = False
