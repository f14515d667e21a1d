"""
Drift odometry: ground truth with an injected random walk whose covariance is reported.

The evaluation's ``odometry: drift`` source, for runs that measure the detector rather than
KISS-ICP: the prior gate then sees a drift of known statistics.
"""

import numpy as np
from overlapnet_ros.core.geometry import lie
from overlapnet_ros.core.geometry.covariance import chain_increment
from overlapnet_ros.eval.config import DriftConfig

# Per-step sigma floor (x y z in m, roll pitch yaw in rad): a standing scan stays regular.
SIGMA_FLOOR = np.array([1e-3] * 3 + [1e-4] * 3)


def drift_odometry(gt_poses: np.ndarray, config: DriftConfig):
    """
    Odometry from ground truth with a random walk whose covariance is the one reported.

    Each increment U_k of the (N, 4, 4) ground truth becomes ``U_k exp(xi_k)``, xi_k ~ N(0,
    C_k) in the scan's frame, C_k = diag(sigmas^2) growing with the step length (plus
    ``SIGMA_FLOOR`` in quadrature). Returns (poses (N, 4, 4) from identity, cumulative world
    covariances (N, 6, 6)).
    """
    rng = np.random.default_rng(config.seed)
    increments = lie.inverse(gt_poses[:-1]) @ gt_poses[1:]
    step = np.linalg.norm(increments[:, :3, 3], axis=1)[:, None]
    t, r = config.translation_per_m, config.rotation_rad_per_m
    sigmas = np.hstack([t * step] * 3 + [0.1 * r * step] * 2 + [r * step])
    sigmas = np.sqrt(sigmas ** 2 + SIGMA_FLOOR ** 2)
    noisy = increments @ lie.exp(rng.standard_normal(sigmas.shape) * sigmas)
    poses = np.tile(np.eye(4), (len(gt_poses), 1, 1))
    covs = np.zeros((len(gt_poses), 6, 6))
    for k in range(1, len(gt_poses)):
        poses[k] = poses[k - 1] @ noisy[k - 1]
        covs[k] = chain_increment(covs[k - 1], poses[k], np.diag(sigmas[k - 1] ** 2))
    return poses, covs
