"""
The noise of each odometry factor, and the drift model it falls back on.

``odometry_covariance`` (config.py) says what a message's covariance is. Many stacks publish
one that is none of that: constant (the kiss-icp ROS wrapper, several LIO systems), all
zeros, NaN, or one that shrinks (a reset). A step whose covariance is unusable gets the drift
model instead, sigmas in proportion to the distance travelled and the angle turned, and each
kind of problem is reported once. The drift model is a random walk in distance and angle,
the detector's too (core/geometry/drift.py): variances per step in proportion to its
length and turn, so a stretch gets the same sigma however many scans cut it. Every step
covariance is floored positive definite before it becomes a factor. Covariances here are
GTSAM Pose3 tangent, (rotation, translation).
"""

from typing import Callable

import numpy as np
from overlapnet_ros.core.detection.loop_record import check_covariance
from overlapnet_ros.core.geometry import lie
from overlapnet_ros.core.geometry.drift import drift_variances
from overlapnet_ros.core.mapping.config import PoseGraphConfig
from overlapnet_ros.core.mapping.gtsam_tangent import adjoint, ros_to_tangent_covariance

# Growth below this fraction of the covariances differenced is rounding (float32 stacks too).
_RELATIVE_TOLERANCE = 1e-6
_MAX_CONDITION_INV = 1e-6
_PROBLEMS = {
    'missing': 'odometry covariance is all zeros (missing)',
    'invalid': 'odometry covariance is unusable (non-finite, asymmetric or not positive '
               'semi-definite)',
    'not_growing': 'odometry covariance does not grow from one message to the next (constant '
                   'or shrinking), so it is not the accumulated pose covariance that '
                   'odometry_covariance: accumulated expects',
}


def floored(cov: np.ndarray, min_sigma: float) -> np.ndarray:
    """
    Symmetrise a (6, 6) covariance and raise its eigenvalues to a floor.

    The floor is min_sigma^2 and 1e-6 of the largest eigenvalue: a factor whose sigmas span
    more than 1:1000 makes iSAM2 find the system indeterminate beside a loose prior.
    """
    vals, vecs = np.linalg.eigh(0.5 * (cov + cov.T))
    return (vecs * np.maximum(vals, max(min_sigma ** 2, _MAX_CONDITION_INV * vals[-1]))) @ vecs.T


def drift_covariance(delta: np.ndarray, config: PoseGraphConfig) -> np.ndarray:
    """
    Drift-model tangent covariance (6, 6) of a step ``delta`` (4, 4), rotation first.

    ``core.geometry.drift`` (the detector's model too), each variance plus min_sigma^2.
    """
    var_t, var_r = drift_variances(delta, config.drift)
    floor = config.min_sigma ** 2
    return np.diag([var_r + floor] * 3 + [var_t + floor] * 3)


def message_covariance(cov) -> np.ndarray:
    """
    Check a message's (6, 6) ROS-order covariance: zeros for None, NaN when unusable.

    Raises ValueError only for a wrong shape.
    """
    if cov is None:
        return np.zeros((6, 6))
    cov = np.asarray(cov, dtype=np.float64)
    if cov.shape != (6, 6):
        raise ValueError(f'odometry covariance must be 6x6, got shape {cov.shape}')
    try:
        return check_covariance(cov, 'odometry covariance')
    except ValueError:
        return np.full((6, 6), np.nan)


class OdometryNoise:
    """
    Step covariances from messages as ``odometry_covariance`` says; the drift model as fallback.

    report: called with a warning (one line) the first time each kind of problem makes a
    step fall back to the drift model.
    """

    def __init__(self, config: PoseGraphConfig, report: Callable[[str], None]):
        self.config = config
        self._report = report
        self._reported: set = set()

    def step(self, delta: np.ndarray, cov: np.ndarray, body_cov: np.ndarray,
             previous: np.ndarray):
        """
        Return (floored (6, 6) tangent covariance of the step, whether it is the drift model).

        delta: (4, 4) step from the previous node; cov: the message's checked ROS-order
        covariance (``message_covariance``); body_cov and previous: the tangent forms of
        this message's and the previous message's covariances, at their poses.
        """
        c = self.config
        if c.odometry_covariance == 'fixed':
            sigmas = np.diag(np.square(c.odometry_sigmas))
            return floored(ros_to_tangent_covariance(sigmas, delta), c.min_sigma), False
        if c.odometry_covariance == 'drift':
            return drift_covariance(delta, c), True
        increment = c.odometry_covariance == 'increment'
        if not (np.isfinite(body_cov).all() and (increment or np.isfinite(previous).all())):
            problem, step_cov = 'invalid', None
        elif not np.any(cov):
            problem, step_cov = 'missing', None
        elif increment:
            problem, step_cov = None, ros_to_tangent_covariance(cov, delta)
        else:
            # Right-perturbation propagation: S_k = Ad(delta^-1) S_k-1 Ad(delta^-1)^T + S_step.
            carried = lie.transport(previous, adjoint(lie.inverse(delta)))
            step_cov = body_cov - carried
            vals = np.linalg.eigvalsh(0.5 * (step_cov + step_cov.T))
            tolerance = _RELATIVE_TOLERANCE * max(np.abs(body_cov).max(), np.abs(carried).max())
            problem = 'not_growing' if vals[0] < -tolerance or vals[-1] <= tolerance else None
        if problem is None:
            return floored(step_cov, c.min_sigma), False
        if problem not in self._reported:
            self._reported.add(problem)
            self._report(f'{_PROBLEMS[problem]}: using the drift model for such steps instead '
                         f'(sigma {c.drift.translation_m_per_sqrt_m:g} m per sqrt(m) travelled, '
                         f'{c.drift.rotation_rad_per_sqrt_m:g} rad per sqrt(m) and '
                         f'{c.drift.rotation_rad_per_sqrt_rad:g} rad per sqrt(rad) turned); '
                         'reported once. Set odometry_covariance: drift to use it always, or '
                         'increment if each message holds the covariance of its own step')
        return drift_covariance(delta, c), True
