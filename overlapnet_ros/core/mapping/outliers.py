"""
The chi-square tests that keep wrong loop closures out of the pose graph.

The gate, before a loop enters, compares its innovation with the loop noise plus the
odometry-chain covariance between its two nodes; the residual test, after each update,
compares every loop's residual with its own noise. Both use one 6-dof chi-square quantile.
Covariances are GTSAM Pose3 tangent covariances, (rotation, translation) order.
"""

from dataclasses import dataclass
from typing import Literal

import numpy as np
from overlapnet_ros.core.detection.loop_record import LoopClosure
from overlapnet_ros.core.geometry import lie
from overlapnet_ros.core.mapping.gtsam_tangent import adjoint
from scipy.special import gammaincinv

DOF = 6


@dataclass
class Rejection:
    """
    A loop kept out: by the gate, its residual, a failed solve, or by consistency.

    'consistency': outside the largest set of mutually consistent loops (consistency.py).

    'solver' and 'consistency' have chi2 NaN.
    """

    record: LoopClosure
    reason: Literal['gate', 'residual', 'solver', 'consistency']
    chi2: float  # the test statistic (6 dof) that exceeded the threshold


def chi2_threshold(quantile: float) -> float:
    """Return the 6-dof chi-square quantile, without importing all of scipy.stats (~1 s)."""
    return float(2.0 * gammaincinv(DOF / 2.0, quantile))


def chain_covariance(odometry: np.ndarray, chain_sums: np.ndarray, match: int,
                     query: int) -> np.ndarray:
    """
    Odometry-chain covariance (6, 6) of the relative pose from node ``match`` to ``query``.

    odometry: (N, 4, 4) odometry poses; chain_sums: (N, 6, 6) running sums of the step
    covariances moved to the odometry frame (``Ad(T_k) S_k Ad(T_k)^T``). The chain
    covariance ignores the loops on purpose: it asks only whether the loop is possible given
    odometry drift, so an earlier wrong loop cannot shut out the true ones; consistency among
    loops is the residual test's job.
    """
    lo, hi = sorted((match, query))
    # Step i perturbs the end of the chain through Ad(inv(T_hi) T_i) = Ad(inv(T_hi)) Ad(T_i)
    # (T from odometry), so the sum over steps lo+1..hi is one difference of running sums.
    to_hi = adjoint(lie.inverse(odometry[hi]))
    cov = lie.transport(chain_sums[hi] - chain_sums[lo], to_hi)
    if query == lo:  # the loop's pose is the inverse of the chain's
        cov = lie.transport(cov, adjoint(lie.inverse(odometry[lo]) @ odometry[hi]))
    return cov


def chain_covariances(odometry: np.ndarray, chain_sums: np.ndarray, match: np.ndarray,
                      query: np.ndarray) -> np.ndarray:
    """``chain_covariance`` for (K,) arrays of node pairs at once: (K, 6, 6)."""
    lo, hi = np.minimum(match, query), np.maximum(match, query)
    cov = lie.transport(chain_sums[hi] - chain_sums[lo], adjoint(lie.inverse(odometry[hi])))
    flip = query == lo
    if flip.any():
        cov[flip] = lie.transport(cov[flip], adjoint(
            lie.inverse(odometry[lo[flip]]) @ odometry[hi[flip]]))
    return cov


def gate_chi2(innovation: np.ndarray, chain_cov: np.ndarray, loop_cov: np.ndarray) -> float:
    """Chi-square of a (6,) innovation against loop noise + odometry-chain covariance."""
    return float(innovation @ np.linalg.solve(chain_cov + loop_cov, innovation))


def residual_chi2(residual: np.ndarray, information: np.ndarray) -> float:
    """Chi-square of a loop's (6,) residual under its own (6, 6) information matrix."""
    return float(residual @ information @ residual)
