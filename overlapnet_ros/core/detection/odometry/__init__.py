"""
Odometry with covariance for the loop-closure gate (paper eq. 13-15).

Sources: KISS-ICP on the scans (``internal``, kiss.py; in a worker process: process.py), a
SLAM stack's ``nav_msgs/Odometry`` stream matched to scans by stamp (``topic``, topic.py), or
none (place recognition). Every source has ``update(points, stamp, point_times) ->
OdometryEstimate | None``. Every increment covariance includes the drift model (drift.py), a
random walk per metre and per radian.
"""

from overlapnet_ros.core.detection.odometry.config import (InternalOdometryConfig, OdometryConfig,
                                                           TopicOdometryConfig)
from overlapnet_ros.core.detection.odometry.estimate import NoOdometry, OdometryEstimate

__all__ = ['get_odometry', 'InternalOdometryConfig', 'NoOdometry',
           'OdometryConfig', 'OdometryEstimate', 'TopicOdometryConfig']


def get_odometry(config: OdometryConfig | None = None):
    """Build the source named by ``config.source``: KissOdometry, TopicOdometry or NoOdometry."""
    config = config or OdometryConfig()
    if config.source == 'internal' and config.internal.worker_process:
        from overlapnet_ros.core.detection.odometry.process import ProcessOdometry
        return ProcessOdometry(config)
    if config.source == 'internal':
        from overlapnet_ros.core.detection.odometry.kiss import KissOdometry
        return KissOdometry(config)
    if config.source == 'topic':
        from overlapnet_ros.core.detection.odometry.topic import TopicOdometry
        return TopicOdometry(config)
    return NoOdometry()
