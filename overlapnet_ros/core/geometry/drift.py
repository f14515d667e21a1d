"""
The drift model of odometry: a random walk in distance travelled and angle turned.

One definition for the detector's gate (``detection.odometry``) and the pose graph's fallback
(``mapping.odometry_noise``): variances per step in proportion to its length and turn, so a
stretch of road gets the same uncertainty however many scans cut it.
"""

import numpy as np
from overlapnet_ros.core.geometry import lie
from pydantic import BaseModel, ConfigDict, Field


class DriftRates(BaseModel):
    """
    Odometry drift as a random walk in distance travelled and angle turned.

    A step of L metres turning A radians gets the body-frame variances
    ``translation^2 L`` (x, y, z) and ``rotation_per_m^2 L + rotation_per_rad^2 A`` (roll,
    pitch, yaw): after any number of scans over L metres, sigma = rate x sqrt(L). The
    defaults fit KISS-ICP on KITTI-like drives (0.5-1 % of the distance: 0.6 m after
    100 m, 9 m after 1 km with the heading's share). The detector's odometry and the pose graph
    both use these rates.
    """

    model_config = ConfigDict(extra='forbid', frozen=True)

    translation_m_per_sqrt_m: float = Field(
        0.05, ge=0, description='translation sigma (m, per axis) after 1 m travelled; grows '
        'with sqrt(distance): 0.5 m after 100 m')
    rotation_rad_per_sqrt_m: float = Field(
        5e-4, ge=0, description='rotation sigma (rad, per axis) after 1 m travelled; grows '
        'with sqrt(distance): 0.29 deg after 100 m')
    rotation_rad_per_sqrt_rad: float = Field(
        0.01, ge=0, description='rotation sigma (rad, per axis) after turning 1 rad; grows '
        'with sqrt(angle): 0.72 deg per 90 deg turn')


def drift_variances(increment: np.ndarray, rates: DriftRates) -> tuple[float, float]:
    """
    Return the translation and rotation variances (per axis; m^2, rad^2) of one (4, 4) step.

    ``translation^2 L`` and ``rotation_per_m^2 L + rotation_per_rad^2 A`` for a step of L
    metres turning A radians.
    """
    increment = np.asarray(increment, dtype=np.float64)
    length = float(np.linalg.norm(increment[:3, 3]))
    angle = float(np.linalg.norm(lie.log(increment)[3:]))
    return (rates.translation_m_per_sqrt_m ** 2 * length,
            rates.rotation_rad_per_sqrt_m ** 2 * length
            + rates.rotation_rad_per_sqrt_rad ** 2 * angle)
