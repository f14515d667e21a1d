"""
KISS-ICP in a worker process, so that its registration does not hold the node's GIL.

``core.detection.remote`` runs it; same interface and results as ``KissOdometry``: the child
runs exactly it.
"""

import numpy as np
from overlapnet_ros.core.detection.odometry.config import OdometryConfig
from overlapnet_ros.core.detection.remote import Remote


class ProcessOdometry:
    """``KissOdometry`` in a child process; ``update`` blocks (GIL released) until it answers."""

    def __init__(self, config: OdometryConfig):
        self.config = config
        self._remote = Remote('overlapnet_ros.core.detection.odometry.kiss:KissOdometry',
                              (config,), name='odometry process')

    def update(self, points_xyz: np.ndarray, stamp: float, point_times=None):
        """Register one scan in the child; returns its OdometryEstimate (or raises its error)."""
        points = np.ascontiguousarray(np.asarray(points_xyz)[:, :3], dtype=np.float32)
        return self._remote.call('update', points, float(stamp), point_times)

    @property
    def pid(self) -> int | None:
        """Return the child's process id (None once stopped), for its memory apart."""
        return self._remote.pid

    def close(self):
        """Stop the child (idempotent)."""
        self._remote.close()
