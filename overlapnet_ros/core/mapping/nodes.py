"""
The pose graph's nodes: one per odometry message, what it arrived with, looked up by stamp.

Per node, in arrays grown by doubling: the stamp (s), the odometry pose (4, 4), the message
covariance in GTSAM tangent form (NaN when unusable) and the running sum of the step
covariances moved to the odometry frame, from which the gate's chain covariance between any
two nodes is one difference (outliers.chain_covariance).
"""

from typing import Optional

import numpy as np
from overlapnet_ros.core.geometry import lie
from overlapnet_ros.core.mapping.gtsam_tangent import adjoint
from overlapnet_ros.core.mapping.outliers import chain_covariance, chain_covariances


class OdometryNodes:
    """The nodes so far, ``len()`` of them; a node is added only once it is in the graph."""

    def __init__(self, capacity: int = 1024):
        self._stamps = np.zeros(capacity)
        self._odom = np.zeros((capacity, 4, 4))
        self._body_cov = np.zeros((capacity, 6, 6))
        self._chain_cov = np.zeros((capacity, 6, 6))
        self._count = 0

    def __len__(self) -> int:
        """Return the number of nodes."""
        return self._count

    @property
    def stamps(self) -> np.ndarray:
        """(N,) node stamps, seconds (a view)."""
        return self._stamps[:self._count]

    @property
    def poses(self) -> np.ndarray:
        """(N, 4, 4) odometry poses of all nodes (a view)."""
        return self._odom[:self._count]

    def odometry(self, k: int) -> np.ndarray:
        """(4, 4) odometry pose of node k."""
        return self._odom[k]

    def body_covariance(self, k: int) -> np.ndarray:
        """(6, 6) tangent covariance of node k's message, NaN when it was unusable."""
        return self._body_cov[k]

    def add(self, stamp: float, pose: np.ndarray, body_cov: np.ndarray,
            step_cov: Optional[np.ndarray]):
        """Append a node; step_cov: (6, 6) tangent covariance of its factor (None: node 0)."""
        k = self._count
        if k == len(self._stamps):
            self._stamps, self._odom, self._body_cov, self._chain_cov = (
                np.concatenate([a, np.zeros_like(a)])
                for a in (self._stamps, self._odom, self._body_cov, self._chain_cov))
        self._stamps[k], self._odom[k], self._body_cov[k] = stamp, pose, body_cov
        self._chain_cov[k] = 0.0 if step_cov is None else (
            self._chain_cov[k - 1] + lie.transport(step_cov, adjoint(pose)))
        self._count += 1

    def node_for(self, stamp: float, tolerance_s: float):
        """Return the node index for a stamp, 'pending' if it is newer, else None."""
        n = self._count
        if n == 0 or stamp > self._stamps[n - 1]:
            return 'pending'
        i = int(np.searchsorted(self._stamps[:n], stamp))
        near = min((j for j in (i - 1, i) if 0 <= j < n),
                   key=lambda j: abs(self._stamps[j] - stamp))
        return near if abs(self._stamps[near] - stamp) <= tolerance_s else None

    def chain_covariance(self, match: int, query: int) -> np.ndarray:
        """Odometry-chain covariance (6, 6) of the relative pose from match to query."""
        n = self._count
        return chain_covariance(self._odom[:n], self._chain_cov[:n], match, query)

    def chain_covariances(self, match: np.ndarray, query: np.ndarray) -> np.ndarray:
        """(K, 6, 6) ``chain_covariance`` of K node pairs at once."""
        n = self._count
        return chain_covariances(self._odom[:n], self._chain_cov[:n], np.asarray(match),
                                 np.asarray(query))
