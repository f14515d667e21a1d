"""``PoseGraphConfig``: the pose graph's settings (robust kernel, noise, outlier tests, iSAM2)."""

from typing import Literal

import numpy as np
from overlapnet_ros.core.geometry.covariance import Sigmas6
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
    odometry_covariance: Literal['accumulated', 'increment', 'fixed'] = Field(
        'accumulated', description='accumulated: pose covariance grows along the trajectory '
        '(the step covariance is the difference); increment: it is the step covariance; '
        'fixed: use odometry_sigmas')
    odometry_sigmas: Sigmas6 = Field(
        (0.05, 0.05, 0.05, 0.005, 0.005, 0.005),
        description='step sigmas for fixed mode and for messages with zero covariance')
    prior_sigmas: Sigmas6 = Field(
        (1e-3, 1e-3, 1e-3, 1e-4, 1e-4, 1e-4), description='prior on the first pose')
    min_sigma: float = Field(
        1e-4, gt=0, description='floor on covariance eigenvalues (sigma, m or rad)')
    outlier_rejection: bool = Field(True, description='chi-square gate and residual test')
    outlier_quantile: float = Field(
        0.999, gt=0, lt=1, description='chi-square (6 dof) quantile for both loop tests')
    relinearize_threshold: float = Field(
        0.01, gt=0, description='iSAM2 relinearises a variable whose update exceeds this')
    max_pending_loops: int = Field(
        1000, gt=0, description='loops waiting for their odometry; oldest dropped beyond')

    @field_validator('odometry_sigmas', 'prior_sigmas')
    @classmethod
    def _positive(cls, sigmas):
        if not all(np.isfinite(s) and s > 0 for s in sigmas):
            raise ValueError(f'sigmas must be positive and finite, got {list(sigmas)}')
        return sigmas
