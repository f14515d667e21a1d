"""``PoseGraphConfig``: the pose graph's settings (kernel, noise, loop tests, iSAM2); counters."""

from dataclasses import asdict, dataclass
from typing import Literal

import numpy as np
from overlapnet_ros.core.geometry.covariance import Sigmas6
from overlapnet_ros.core.geometry.drift import DriftRates
from pydantic import BaseModel, ConfigDict, Field, field_validator


class PoseGraphConfig(BaseModel):
    """Pose-graph settings; sigmas are in ROS order (m, m, m, rad, rad, rad)."""

    model_config = ConfigDict(extra='forbid', frozen=True)

    robust_kernel: Literal['cauchy', 'huber'] = Field(
        'huber', description='M-estimator on loop factors (cauchy redescends, huber is convex)')
    robust_kernel_width: float = Field(
        1.345, gt=0, description='kernel width k, in standard deviations of the loop noise')
    stamp_tolerance_s: float = Field(
        0.05, gt=0, description='max |loop stamp - node stamp| for a match, seconds')
    odometry_covariance: Literal['accumulated', 'increment', 'fixed', 'drift'] = Field(
        'accumulated', description='what the message covariance is: accumulated (the pose '
        'covariance, growing along the trajectory; a step is the difference of two), '
        'increment (the covariance of the step since the previous message), fixed (ignored: '
        'odometry_sigmas per step) or drift (ignored: the drift model); accumulated and '
        'increment fall back to the drift model on a step whose covariance is unusable')
    odometry_sigmas: Sigmas6 = Field(
        (0.05, 0.05, 0.05, 0.005, 0.005, 0.005), description='step sigmas for fixed mode')
    drift: DriftRates = Field(default_factory=DriftRates,
                              description='drift model of the fallback (core.geometry.drift)')
    prior_sigmas: Sigmas6 = Field(
        (1e-3, 1e-3, 1e-3, 1e-4, 1e-4, 1e-4), description='prior on the first pose')
    min_sigma: float = Field(
        1e-4, gt=0, description='floor on step and loop covariance eigenvalues and on the '
        'drift model (sigma, m or rad)')
    outlier_rejection: bool = Field(True, description='chi-square gate and residual test')
    loop_consistency: Literal['pcm', 'none'] = Field(
        'pcm', description='pcm: keep only the largest set of mutually consistent loops '
        '(pairwise consistency maximisation), which also catches groups of wrong loops that '
        'agree with each other; none: the chi-square tests alone')
    pcm_window: int = Field(
        1000, ge=0, description='PCM weighs a new loop against the latest this many loops; '
        'older ones leave its graph, those in use stay in the pose graph for good (0: all '
        'loops, a cost per loop that grows without bound)')
    outlier_quantile: float = Field(
        0.999, gt=0, lt=1, description='chi-square (6 dof) quantile for both loop tests')
    relinearize_rotation_rad: float = Field(
        0.02, gt=0, description='iSAM2 relinearises a pose whose update turns it by more '
        'than this (rad, any axis)')
    relinearize_translation_m: float = Field(
        2.0, gt=0, description='... or moves it by more than this (m). A between factor '
        'depends on relative poses only, so a loop that shifts a whole stretch of the '
        "trajectory needs little relinearising; GTSAM's 0.1 for both re-eliminated all 4,900 "
        'poses after a loop (the worst step after one 85 ms at 5,000 nodes, 10 ms with these)')
    max_pending_loops: int = Field(
        1000, gt=0, description='loops waiting for their odometry; oldest dropped beyond')
    session_gap_s: float = Field(
        30.0, ge=0, description='no odometry for longer starts a new session (sessions.py): '
        'its first node is tied to the last by session_link_sigmas only; 0: never')
    session_max_speed_mps: float = Field(
        60.0, ge=0, description='an odometry step faster than this (a restarted odometry, '
        'another drive) starts a new session too; 0: never')
    session_link_sigmas: Sigmas6 = Field(
        (30.0, 30.0, 30.0, 1.0, 1.0, 1.0), description='the weak link between sessions, '
        'until loops between them place the new one (the first loops between two sessions '
        'skip the chi-square gate: no odometry joins them; 1000 m made iSAM2 indeterminate '
        'beside the 1 mm prior)')

    @field_validator('odometry_sigmas', 'prior_sigmas', 'session_link_sigmas')
    @classmethod
    def _positive(cls, sigmas):
        if not all(np.isfinite(s) and s > 0 for s in sigmas):
            raise ValueError(f'sigmas must be positive and finite, got {list(sigmas)}')
        return sigmas


@dataclass
class PoseGraphStats:
    """
    Counters. received = added + rejected + dropped_unknown_stamp + invalid + pending.

    odometry_drift_steps: odometry factors that took the drift model; solver_failures: iSAM2
    updates that could not be solved (the graph stayed as it was).
    """

    odometry_nodes: int = 0
    sessions: int = 0  # chains of odometry (sessions.py); 1 once the first node is in
    loops_between_sessions: int = 0  # of the active loops, those joining two sessions
    odometry_drift_steps: int = 0
    solver_failures: int = 0
    loops_received: int = 0
    loops_added: int = 0
    loops_rejected: int = 0
    loops_dropped_unknown_stamp: int = 0
    loops_invalid: int = 0
    loops_pending: int = 0
    loops_readmitted: int = 0  # rejected by consistency, then part of the largest clique

    def as_dict(self) -> dict:
        """Return the counters by name."""
        return asdict(self)
