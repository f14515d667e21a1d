"""
Robust incremental pose graph (GTSAM iSAM2 over Pose3) for odometry and loop closures.

Node k is the k-th odometry pose: a prior on node 0, a ``BetweenFactorPose3`` (k-1, k) per
message. A loop record, once both stamps are matched to nodes, becomes a robust (Huber or
Cauchy) ``BetweenFactorPose3`` (match, query). Wrong loops are screened twice beyond the
kernel: a chi-square gate on the innovation against loop noise + odometry-chain covariance
before the loop enters, and a chi-square test of every loop's residual after the update
(the worst offender is removed while one fails). A loop enters with Gaussian noise and is
swapped for its robust factor on the next update, after iSAM2 has relinearised near the
closed solution.

Covariances arrive in ROS order (x, y, z, roll, pitch, yaw), expressed in the pose's parent
frame as in ``geometry_msgs/PoseWithCovariance`` (``t' = t + dt``, ``R' = exp(dphi) R``).
GTSAM's Pose3 tangent is (rotation, translation) in the pose's own frame, so both the order
and the frame are converted (gtsam_tangent.py, over core/geometry/lie.py). Settings live in
config.py, the chi-square tests in outliers.py.
"""

from dataclasses import asdict, dataclass
from typing import Optional

import gtsam
import numpy as np
from overlapnet_ros.core.detection.loop_record import check_covariance, check_pose, LoopClosure
from overlapnet_ros.core.geometry import lie
from overlapnet_ros.core.mapping.config import PoseGraphConfig
from overlapnet_ros.core.mapping.gtsam_tangent import (adjoint, ros_to_tangent_covariance,
                                                       tangent_to_ros_covariance)
from overlapnet_ros.core.mapping.outliers import (chain_covariance, chi2_threshold, gate_chi2,
                                                  Rejection, residual_chi2)


@dataclass
class PoseGraphStats:
    """Counters. received = added + rejected + dropped_unknown_stamp + invalid + pending."""

    odometry_nodes: int = 0
    loops_received: int = 0
    loops_added: int = 0
    loops_rejected: int = 0
    loops_dropped_unknown_stamp: int = 0
    loops_invalid: int = 0
    loops_pending: int = 0

    def as_dict(self) -> dict:
        """Return the counters by name."""
        return asdict(self)


@dataclass
class _Loop:
    record: LoopClosure
    match: int
    query: int
    measured: gtsam.Pose3
    cov: np.ndarray  # (6, 6) tangent covariance, GTSAM order
    information: np.ndarray  # its inverse, for the chi-square tests


class PoseGraph:
    """iSAM2 pose graph; feed ``add_odometry`` and ``add_loop``, read ``poses()``."""

    def __init__(self, config: Optional[PoseGraphConfig] = None):
        self.config = config or PoseGraphConfig()
        params = gtsam.ISAM2Params()
        params.setRelinearizeThreshold(self.config.relinearize_threshold)
        # Check every update: a loop's swap to its robust factor relies on it.
        params.relinearizeSkip = 1
        self._isam = gtsam.ISAM2(params)
        self.chi2_threshold = chi2_threshold(self.config.outlier_quantile)
        # Per node, grown by doubling: stamp (s), odometry pose, the running sum of the step
        # covariances moved to the odometry frame (for the gate: the chain covariance between
        # two nodes is a difference of two sums) and the message's covariance in tangent form.
        self._stamps = np.zeros(1024)
        self._odom = np.zeros((1024, 4, 4))
        self._chain_cov = np.zeros((1024, 6, 6))
        self._body_cov = np.zeros((1024, 6, 6))
        self._latest = None  # gtsam.Pose3 estimate of the newest node
        self._loops: dict[int, _Loop] = {}  # active loop factors by iSAM2 factor index
        self._to_robust: list[int] = []  # Gaussian loop factors to swap on the next update
        self._pending: list[LoopClosure] = []
        self._poses_cache = None
        self.stats = PoseGraphStats()
        self.rejected: list[Rejection] = []

    @property
    def stamps(self) -> np.ndarray:
        """(N,) node stamps, seconds."""
        return self._stamps[:self.stats.odometry_nodes].copy()

    def add_odometry(self, stamp: float, pose: np.ndarray, cov: Optional[np.ndarray] = None):
        """
        Add the odometry pose (4, 4) at ``stamp`` (s) with its ROS-order covariance (6, 6).

        Returns the new node's index. Raises ValueError on a bad pose, covariance or a stamp
        that does not increase.
        """
        pose = check_pose(pose, 'odometry pose')
        cov = None if cov is None else check_covariance(cov, 'odometry covariance')
        k = self.stats.odometry_nodes
        if not np.isfinite(stamp) or (k and stamp <= self._stamps[k - 1]):
            raise ValueError(f'odometry stamp {stamp} does not increase')
        body_cov = np.full((6, 6), np.nan)
        if cov is not None and np.any(cov):
            body_cov = ros_to_tangent_covariance(cov, pose)
        graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        if k == 0:
            prior = np.diag(np.square(self.config.prior_sigmas))
            chain_cov = np.zeros((6, 6))
            noise = gtsam.noiseModel.Gaussian.Covariance(
                ros_to_tangent_covariance(prior, pose))
            graph.add(gtsam.PriorFactorPose3(0, gtsam.Pose3(pose), noise))
            values.insert(0, gtsam.Pose3(pose))
        else:
            delta = lie.inverse(self._odom[k - 1]) @ pose
            step = gtsam.Pose3(delta)
            step_cov = self._regularise(self._step_covariance(delta, cov, body_cov))
            graph.add(gtsam.BetweenFactorPose3(
                k - 1, k, step, gtsam.noiseModel.Gaussian.Covariance(step_cov)))
            values.insert(k, self._latest.compose(step))
            chain_cov = self._chain_cov[k - 1] + lie.transport(step_cov, adjoint(pose))
        if k == len(self._stamps):
            self._stamps, self._odom, self._chain_cov, self._body_cov = (
                np.concatenate([a, np.zeros_like(a)])
                for a in (self._stamps, self._odom, self._chain_cov, self._body_cov))
        self._stamps[k], self._odom[k], self._chain_cov[k], self._body_cov[k] = (
            stamp, pose, chain_cov, body_cov)
        self.stats.odometry_nodes += 1
        self._update(graph, values)
        self._place_pending()
        return k

    def add_loop(self, loop: LoopClosure) -> str:
        """
        Place a loop record; returns its status.

        'added', 'rejected' (outlier), 'pending' (odometry not there yet),
        'dropped_unknown_stamp' or 'invalid' (both stamps on the same node).
        """
        self.stats.loops_received += 1
        return self._place(loop)

    def poses(self) -> np.ndarray:
        """(N, 4, 4) optimised poses of all nodes, in the odometry frame of node 0."""
        if self.stats.odometry_nodes == 0:
            return np.zeros((0, 4, 4))
        if self._poses_cache is None:
            flat = gtsam.utilities.extractPose3(self._isam.calculateEstimate())
            poses = np.tile(np.eye(4), (len(flat), 1, 1))
            poses[:, :3, :3] = flat[:, :9].reshape(-1, 3, 3)
            poses[:, :3, 3] = flat[:, 9:]
            self._poses_cache = poses
        return self._poses_cache

    def latest_pose(self) -> np.ndarray:
        """(4, 4) optimised pose of the newest node."""
        return self._latest.matrix()

    def latest_covariance(self) -> np.ndarray:
        """(6, 6) marginal covariance of the newest node, ROS order, parent frame."""
        cov = self._isam.marginalCovariance(self.stats.odometry_nodes - 1)
        return tangent_to_ros_covariance(cov, self._latest.matrix())

    def active_loops(self) -> list[LoopClosure]:
        """Loop records whose factors are in the graph now."""
        return [loop.record for loop in self._loops.values()]

    def _regularise(self, cov):
        vals, vecs = np.linalg.eigh(0.5 * (cov + cov.T))
        return (vecs * np.maximum(vals, self.config.min_sigma ** 2)) @ vecs.T

    def _step_covariance(self, delta, cov, body_cov):
        mode = self.config.odometry_covariance
        previous = self._body_cov[self.stats.odometry_nodes - 1]
        if mode == 'accumulated' and np.isfinite(body_cov).all() and np.isfinite(previous).all():
            # Right-perturbation propagation: S_k = Ad(delta^-1) S_k-1 Ad(delta^-1)^T + S_step.
            return body_cov - lie.transport(previous, adjoint(lie.inverse(delta)))
        if mode == 'increment' and cov is not None and np.any(cov):
            return ros_to_tangent_covariance(cov, delta)
        return ros_to_tangent_covariance(np.diag(np.square(self.config.odometry_sigmas)), delta)

    def _refresh(self):
        self._latest = self._isam.calculateEstimatePose3(self.stats.odometry_nodes - 1)
        self._poses_cache = None

    def _node_for(self, stamp):
        """Return the node index for a stamp, 'pending' if it is newer, else None."""
        n = self.stats.odometry_nodes
        if n == 0 or stamp > self._stamps[n - 1]:
            return 'pending'
        i = int(np.searchsorted(self._stamps[:n], stamp))
        near = min((j for j in (i - 1, i) if 0 <= j < n),
                   key=lambda j: abs(self._stamps[j] - stamp))
        return near if abs(self._stamps[near] - stamp) <= self.config.stamp_tolerance_s else None

    def _place(self, loop):
        query, match = self._node_for(loop.t_query), self._node_for(loop.t_match)
        if query is None or match is None:
            self.stats.loops_dropped_unknown_stamp += 1
            return 'dropped_unknown_stamp'
        if 'pending' in (query, match):
            self._pending.append(loop)
            if len(self._pending) > self.config.max_pending_loops:
                self._pending.pop(0)
                self.stats.loops_dropped_unknown_stamp += 1
            self.stats.loops_pending = len(self._pending)
            return 'pending'
        if query == match:
            self.stats.loops_invalid += 1
            return 'invalid'
        return self._insert_loop(loop, match, query)

    def _place_pending(self):
        if not self._pending:
            return
        waiting, self._pending = self._pending, []
        for loop in waiting:
            self._place(loop)
        self.stats.loops_pending = len(self._pending)

    def _insert_loop(self, record, match, query):
        measured = gtsam.Pose3(record.pose)
        cov = self._regularise(ros_to_tangent_covariance(record.cov, record.pose))
        loop = _Loop(record, match, query, measured, cov, np.linalg.inv(cov))
        if self.config.outlier_rejection:
            score = self._gate_chi2(loop)
            if score > self.chi2_threshold:
                return self._reject(Rejection(record, 'gate', score))
        # A loop enters with its Gaussian noise and becomes robust on the next update, once
        # iSAM2 has relinearised near the closed solution: a redescending kernel (Cauchy)
        # linearised at the drifted estimate gives a consistent loop almost no weight.
        graph = gtsam.NonlinearFactorGraph()
        graph.add(gtsam.BetweenFactorPose3(
            match, query, measured, gtsam.noiseModel.Gaussian.Covariance(cov)))
        index = self._update(graph)
        self._loops[index] = loop
        self._to_robust.append(index)
        self.stats.loops_added += 1
        if self.config.outlier_rejection:
            self._prune()
        # Identity, not index: a swap to the robust factor during pruning renumbers it.
        return 'added' if any(active is loop for active in self._loops.values()) else 'rejected'

    def _robust_factor(self, loop):
        kernel = {'cauchy': gtsam.noiseModel.mEstimator.Cauchy,
                  'huber': gtsam.noiseModel.mEstimator.Huber}[self.config.robust_kernel]
        noise = gtsam.noiseModel.Robust.Create(
            kernel.Create(self.config.robust_kernel_width),
            gtsam.noiseModel.Gaussian.Covariance(loop.cov))
        return gtsam.BetweenFactorPose3(loop.match, loop.query, loop.measured, noise)

    def _update(self, graph=None, values=None, remove=()):
        """
        Run one iSAM2 update; swap waiting Gaussian loops for robust ones in the same step.

        Returns the index of the first new factor (or None).
        """
        graph = graph if graph is not None else gtsam.NonlinearFactorGraph()
        first_swap = graph.size()
        swaps = [i for i in self._to_robust if i in self._loops and i not in remove]
        for index in swaps:
            graph.add(self._robust_factor(self._loops[index]))
        self._to_robust = []
        values = values if values is not None else gtsam.Values()
        result = self._isam.update(graph, values, list(remove) + swaps)
        new = list(result.getNewFactorsIndices())
        for old, index in zip(swaps, new[first_swap:]):
            self._loops[index] = self._loops.pop(old)
        self._refresh()
        return new[0] if first_swap else None

    def _innovation(self, loop):
        est_m = self._isam.calculateEstimatePose3(loop.match)
        est_q = self._isam.calculateEstimatePose3(loop.query)
        return est_m, est_q, loop.measured.localCoordinates(est_m.between(est_q))

    def _gate_chi2(self, loop):
        """Chi-square of the innovation against loop noise + odometry-chain covariance."""
        _, _, err = self._innovation(loop)
        n = self.stats.odometry_nodes
        chain = chain_covariance(self._odom[:n], self._chain_cov[:n], loop.match, loop.query)
        return gate_chi2(err, chain, loop.cov)

    def _prune(self):
        """Remove the loop with the worst residual chi-square while it exceeds the threshold."""
        relinearised = False
        while self._loops:
            scores = {index: residual_chi2(self._innovation(loop)[2], loop.information)
                      for index, loop in self._loops.items()}
            worst = max(scores, key=scores.get)
            if scores[worst] <= self.chi2_threshold:
                return
            if not relinearised:
                # One linear step from a drifted estimate is not the optimum: iterate once
                # before taking a large residual as evidence against a loop.
                self._update()
                relinearised = True
                continue
            relinearised = False
            self._update(remove=[worst])
            self.stats.loops_added -= 1
            self._reject(Rejection(self._loops.pop(worst).record, 'residual', scores[worst]))

    def _reject(self, rejection):
        self.stats.loops_rejected += 1
        self.rejected.append(rejection)
        return 'rejected'
