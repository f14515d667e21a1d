"""
Settings of the odometry sources: KISS-ICP (internal), a nav_msgs/Odometry topic, or none.

Every increment covariance, whatever the source, gets the drift model (``drift``: a random
walk in distance travelled and angle turned) plus the tiny per-scan ``min_increment_sigmas``:
eq. 13 covariances of KISS-ICP are far smaller than its real drift, and a topic may publish
none. Per metre and per radian, the floor neither grows while the robot stands still nor
shrinks when scans are dropped.
"""

from typing import Literal, Optional

from overlapnet_ros.core.geometry.covariance import Sigmas6
from overlapnet_ros.core.geometry.drift import DriftRates
from pydantic import BaseModel, ConfigDict, Field


class InternalOdometryConfig(BaseModel):
    """KISS-ICP settings (its own names in brackets)."""

    model_config = ConfigDict(extra='forbid')

    max_range_m: float = Field(100.0, gt=0, description='points beyond are dropped (max_range)')
    min_range_m: float = Field(0.0, ge=0, description='points closer are dropped (min_range)')
    voxel_size_m: Optional[float] = Field(
        None, gt=0, description='map voxel (voxel_size); None: max_range_m / 100')
    max_points_per_voxel: int = Field(20, gt=0)
    deskew: bool = Field(False, description='needs per-point times (0-1) passed to update()')
    max_iterations: int = Field(500, gt=0)
    convergence_criterion: float = Field(
        2e-3, gt=0, description='ICP stops when a step is below it (KISS-ICP: 1e-4; over the '
        'demo drive 1e-3 took 30 % less CPU for 3 % more ATE, 2e-3 15 % less again for 2 %)')
    max_threads: int = Field(
        0, ge=0, description='threads of the registration; 0: all cores (on 2 busy cores, 1 '
        'thread made it slower than 10 Hz)')
    initial_threshold_m: float = Field(2.0, gt=0)
    min_motion_m: float = Field(0.1, ge=0)
    max_speed_mps: float = Field(
        60.0, gt=0, description='a registration implying more speed since the last scan is '
        'rejected (the chain goes on from the last good pose)')
    max_turn_rate_dps: float = Field(
        360.0, gt=0, description='... or more turn rate, degrees per second')
    min_inlier_fraction: float = Field(
        0.5, ge=0, lt=1, description="... or fewer of its points within KISS-ICP's adaptive "
        'threshold sigma of the map (real KITTI scans: 0.97-1.0; a cloud of noise: 0.18)')
    reset_after: int = Field(
        10, ge=1, description='this many rejected scans in a row (1 s at 10 Hz: kidnapped, '
        'or a bag started over) start a new map at the last good pose, with a large step '
        'covariance')
    map_tree_every: int = Field(
        5, ge=1, description='rebuild the k-d tree of the map (final correspondences: eq. 13 '
        'and the inlier fraction) every this many scans; 1: every scan')
    worker_process: bool = Field(
        False, description='run KISS-ICP in a child process, off the GIL of intake and search '
        '(the node does by default)')


class TopicOdometryConfig(BaseModel):
    """Matching a nav_msgs/Odometry stream to scans, and reading its covariance."""

    model_config = ConfigDict(extra='forbid')

    stamp_tolerance_s: float = Field(
        0.05, gt=0, description='max |scan stamp - odometry stamp| for the nearest message')
    interpolate: bool = Field(
        True, description='between two messages at most 2 x tolerance apart, interpolate')
    covariance: Literal['accumulated', 'increment', 'drift'] = Field(
        'accumulated', description='accumulated: the message covariance is the pose '
        'covariance (nav_msgs semantics); increment: it is the step since the previous '
        'message, in the sensor frame; drift: ignore it, the drift model alone. A missing, '
        'all-zero, non-finite, non-PSD, constant or shrinking covariance falls back to the '
        'drift model for that step (logged once per kind)')
    max_messages: int = Field(10000, gt=1, description='odometry messages kept for matching')


class OdometryConfig(BaseModel):
    """Which odometry feeds the gate, and how increment covariances are shaped."""

    model_config = ConfigDict(extra='forbid')

    source: Literal['internal', 'topic', 'none'] = Field(
        'internal', description='internal: KISS-ICP on the scans; topic: nav_msgs/Odometry; '
        'none: no poses, no gate (place recognition)')
    internal: InternalOdometryConfig = InternalOdometryConfig()
    topic: TopicOdometryConfig = TopicOdometryConfig()
    drift: DriftRates = DriftRates()
    covariance_scale: float = Field(
        1.0, gt=0, description='multiplies eq. 13 increment covariances and message '
        'covariances (before the drift model is added)')
    min_increment_sigmas: Sigmas6 = Field(
        (1e-4, 1e-4, 1e-4, 1e-5, 1e-5, 1e-5),
        description='constant floor added per scan, body frame, x y z roll pitch yaw (m, '
        'rad): keeps covariances positive definite; the drift model does the rest')
