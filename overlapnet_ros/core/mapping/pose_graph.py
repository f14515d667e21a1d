"""
Robust incremental pose graph (GTSAM iSAM2 over Pose3) for odometry and loop closures.

Node k is the k-th odometry pose (nodes.py): a prior on node 0, a ``BetweenFactorPose3``
(k-1, k) per message, its noise from the message covariance or, where that is unusable, the
drift model (odometry_noise.py). A loop record, once both stamps are matched to nodes,
becomes a robust (Huber or Cauchy) ``BetweenFactorPose3`` (match, query; loop_factors.py).
Wrong loops are screened beyond the kernel: first a chi-square gate on the innovation
against loop noise + odometry-chain covariance before the loop enters (outliers.py); then,
by default, the graph holds only the largest set of mutually consistent loops (PCM,
consistency.py), or, with ``loop_consistency: none``, a chi-square test of every loop's
residual after the update removes the worst offender while one fails (loop_upkeep.py).
A message that starts a new session (another drive, a restarted odometry: sessions.py) is
tied to the last node by a weak link only, until loops between the sessions place it.
iSAM2 runs behind guarded_isam.py: an update it cannot solve leaves graph and estimate as
they were; the loop is left out, an odometry step is retried with the drift
model. What the user should know is in ``notices``.

Covariances arrive in ROS order (x, y, z, roll, pitch, yaw), expressed in the pose's parent
frame as in ``geometry_msgs/PoseWithCovariance`` (``t' = t + dt``, ``R' = exp(dphi) R``).
GTSAM's Pose3 tangent is (rotation, translation) in the pose's own frame, so both the order
and the frame are converted (gtsam_tangent.py, over core/geometry/lie.py).
"""

from typing import Optional

import gtsam
import numpy as np
from overlapnet_ros.core.detection.loop_record import check_pose, LoopClosure
from overlapnet_ros.core.geometry import lie
from overlapnet_ros.core.mapping.config import PoseGraphConfig, PoseGraphStats
from overlapnet_ros.core.mapping.consistency import PairwiseConsistency
from overlapnet_ros.core.mapping.gtsam_tangent import (ros_to_tangent_covariance,
                                                       tangent_to_ros_covariance)
from overlapnet_ros.core.mapping.guarded_isam import (GuardedISAM2, isam2_params,
                                                      SolverError)
from overlapnet_ros.core.mapping.loop_factors import LoopFactor
from overlapnet_ros.core.mapping.loop_upkeep import LoopUpkeep
from overlapnet_ros.core.mapping.nodes import OdometryNodes
from overlapnet_ros.core.mapping.odometry_noise import (drift_covariance, message_covariance,
                                                        OdometryNoise)
from overlapnet_ros.core.mapping.outliers import chi2_threshold, gate_chi2, Rejection
from overlapnet_ros.core.mapping.sessions import session_break, Sessions

# Extra iSAM2 iterations after the first loop between two sessions moves one of them.
SETTLE_ITERATIONS = 20


class PoseGraph(LoopUpkeep):
    """iSAM2 pose graph; feed ``add_odometry`` and ``add_loop``, read ``poses()``."""

    def __init__(self, config: Optional[PoseGraphConfig] = None):
        self.config = config or PoseGraphConfig()
        self._isam = GuardedISAM2(isam2_params(self.config.relinearize_rotation_rad,
                                               self.config.relinearize_translation_m))
        self.chi2_threshold = chi2_threshold(self.config.outlier_quantile)
        self._nodes = OdometryNodes()
        self.sessions = Sessions()
        self._latest = None  # gtsam.Pose3 estimate of the newest node
        self._loops: dict[int, LoopFactor] = {}  # active loop factors by iSAM2 factor index
        self._to_robust: list[int] = []  # Gaussian loop factors to swap on the next update
        self._pending: list[LoopClosure] = []
        self._pcm = (PairwiseConsistency(self.chi2_threshold, self.config.pcm_window)
                     if self.config.outlier_rejection and self.config.loop_consistency == 'pcm'
                     else None)
        self._vertices: dict[int, LoopFactor] = {}  # PCM vertices by key
        self._poses_cache = None
        self.stats = PoseGraphStats()
        self.rejected: list[Rejection] = []
        self.notices: list[str] = []  # one-line warnings for the user, oldest first
        self._noise = OdometryNoise(self.config, self.notices.append)

    @property
    def stamps(self) -> np.ndarray:
        """(N,) node stamps, seconds."""
        return self._nodes.stamps.copy()

    def add_odometry(self, stamp: float, pose: np.ndarray, cov: Optional[np.ndarray] = None,
                     frame: str = ''):
        """
        Add the odometry pose (4, 4) at ``stamp`` (s) with its ROS-order covariance (6, 6).

        Returns the new node's index. A covariance that is missing, NaN or unusable in the
        configured mode does not lose the pose: its step takes the drift model (see
        odometry_noise.py and ``notices``). frame: the message's frame id; a new one, a gap
        or a jump starts a new session (sessions.py, told in ``notices``). Raises ValueError
        on a bad pose or a stamp that does not increase, SolverError when iSAM2 cannot take
        the node (graph unchanged).
        """
        pose = check_pose(pose, 'odometry pose')
        cov = message_covariance(cov)
        k = len(self._nodes)
        if not np.isfinite(stamp) or (k and stamp <= self._nodes.stamps[k - 1]):
            raise ValueError(f'odometry stamp {stamp} does not increase')
        body_cov = ros_to_tangent_covariance(cov, pose)
        step_cov, drift, delta, why = None, False, None, None
        if k:
            delta = lie.inverse(self._nodes.odometry(k - 1)) @ pose
            why = session_break(stamp, pose, frame, self._nodes.stamps[k - 1],
                                self._nodes.odometry(k - 1), self.sessions.frame, self.config)
            if why:  # no odometry between the sessions: a weak link, until loops place it
                step_cov = ros_to_tangent_covariance(
                    np.diag(np.square(self.config.session_link_sigmas)), delta)
            else:
                step_cov, drift = self._noise.step(delta, cov, body_cov,
                                                   self._nodes.body_covariance(k - 1))
        for first in (True, False):
            try:
                self._add_to_isam(k, pose, delta, step_cov)
                break
            except SolverError as error:
                retry = first and k > 0 and not drift
                self._failed(f'the odometry pose at {stamp:.3f} s', error,
                             'trying again with the drift model' if retry else 'pose left out')
                if not retry:
                    raise
                step_cov, drift = drift_covariance(delta, self.config), True
        self._nodes.add(stamp, pose, body_cov, step_cov)
        self.sessions.frame = frame or self.sessions.frame
        if k == 0 or why:
            self.sessions.starts.append(k)
            self.stats.sessions = len(self.sessions)
        if why:
            self.notices.append(f'session {self.stats.sessions} starts at {stamp:.3f} s: '
                                f'{why}; it is placed by the loops to earlier sessions')
        self.stats.odometry_nodes = len(self._nodes)
        self.stats.odometry_drift_steps += drift
        self._refresh()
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
        """(N, 4, 4) optimised poses of all nodes (one per stamp), in the map frame."""
        if self.stats.odometry_nodes == 0:  # nodes are keys 0..N-1, committed once in iSAM2
            return np.zeros((0, 4, 4))
        if self._poses_cache is None:
            flat = gtsam.utilities.extractPose3(self._isam.estimate())
            poses = np.tile(np.eye(4), (len(flat), 1, 1))
            poses[:, :3, :3] = flat[:, :9].reshape(-1, 3, 3)
            poses[:, :3, 3] = flat[:, 9:]
            self._poses_cache = poses
        return self._poses_cache

    def latest_pose(self) -> np.ndarray:
        """(4, 4) optimised pose of the newest node."""
        if self._latest is None:
            raise ValueError('the pose graph has no node yet')
        return self._latest.matrix()

    def latest_covariance(self) -> np.ndarray:
        """(6, 6) marginal covariance of the newest node, ROS order, parent frame."""
        cov = self._isam.marginal_covariance(self.stats.odometry_nodes - 1)
        return tangent_to_ros_covariance(cov, self.latest_pose())

    def map_to_odom(self) -> np.ndarray:
        """
        (4, 4) correction ``T_map_odom = T_map_base T_odom_base^-1`` at the newest node.

        REP 105's map -> odom transform: the optimised pose of the newest node times the
        inverse of its odometry pose. The map frame is the odometry frame of node 0 (the
        prior holds node 0 at its odometry pose), so it is near identity until loops close.
        """
        return self.latest_pose() @ lie.inverse(self._nodes.odometry(len(self._nodes) - 1))

    def active_loops(self) -> list[LoopClosure]:
        """Loop records whose factors are in the graph now."""
        return [loop.record for loop in self._loops.values()]

    def _add_to_isam(self, k, pose, delta, step_cov):
        """Add node k with its prior (k = 0) or odometry factor to iSAM2, not to the nodes."""
        graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        if k == 0:
            prior = ros_to_tangent_covariance(np.diag(np.square(self.config.prior_sigmas)), pose)
            graph.add(gtsam.PriorFactorPose3(
                0, gtsam.Pose3(pose), gtsam.noiseModel.Gaussian.Covariance(prior)))
            values.insert(0, gtsam.Pose3(pose))
        else:
            graph.add(gtsam.BetweenFactorPose3(k - 1, k, gtsam.Pose3(delta),
                                               gtsam.noiseModel.Gaussian.Covariance(step_cov)))
            values.insert(k, self._latest.compose(gtsam.Pose3(delta)))
        self._update(graph, values)

    def _refresh(self):
        n = self.stats.odometry_nodes
        self._latest = self._isam.estimate_pose3(n - 1) if n else None
        self._poses_cache = None

    def _place(self, loop):
        query, match = (self._nodes.node_for(t, self.config.stamp_tolerance_s)
                        for t in (loop.t_query, loop.t_match))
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
        loop = LoopFactor.create(record, match, query, self.config.min_sigma)
        # Between sessions no loop joins yet, no odometry says where the loop may land.
        if self.config.outlier_rejection and self.sessions.gated(match, query):
            score = self._gate_chi2(loop)
            if score > self.chi2_threshold:
                return self._reject(Rejection(record, 'gate', score))
        if self._pcm is not None:
            self._consistent_set(loop)
        elif not self._add_loops([loop]):
            return 'rejected'
        if self.config.outlier_rejection and self._pcm is None:  # PCM: the clique decides
            self._prune()
        self.stats.loops_between_sessions, placed = self.sessions.rejoin(self._loops.values())
        if placed:  # a session placed by loops for the first time: let it get there
            self._settle()
        # Identity, not index: a swap to the robust factor during pruning renumbers it.
        return 'added' if self._is_active(loop) else 'rejected'

    def _settle(self):
        """
        Iterate iSAM2 until the newest pose stops moving (a session placed by its loops).

        One update is one linear step from where the weak link left the session, which
        may be hundreds of metres and a half turn away.
        """
        for _ in range(SETTLE_ITERATIONS):
            before = self._latest
            try:
                self._update()
            except SolverError as error:
                self._failed('a session placed by a loop', error, 'estimate kept')
                return
            if before is not None and np.linalg.norm(
                    before.localCoordinates(self._latest)) < 1e-4:
                return

    def _update(self, graph=None, values=None, remove=()):
        """
        Run one iSAM2 update; swap waiting Gaussian loops for robust ones in the same step.

        Returns the index of the first new factor (or None). Raises SolverError with the
        graph unchanged.
        """
        graph = graph if graph is not None else gtsam.NonlinearFactorGraph()
        values = values if values is not None else gtsam.Values()
        first_swap = graph.size()
        swaps = [i for i in self._to_robust if i in self._loops and i not in remove]
        self._to_robust = []  # now: should the update fail, they stay Gaussian (maybe the cause)
        with_swaps = gtsam.NonlinearFactorGraph()
        c = self.config
        for factor in [graph.at(i) for i in range(first_swap)] + [
                self._loops[i].robust(c.robust_kernel, c.robust_kernel_width) for i in swaps]:
            with_swaps.add(factor)
        new = self._isam.update(with_swaps, values, list(remove) + swaps)
        for old, index in zip(swaps, new[first_swap:]):
            self._loops[index] = self._loops.pop(old)
        self._refresh()
        return new[0] if first_swap else None

    def _innovation(self, loop):
        est_m = self._isam.estimate_pose3(loop.match)
        est_q = self._isam.estimate_pose3(loop.query)
        return est_m, est_q, loop.measured.localCoordinates(est_m.between(est_q))

    def _gate_chi2(self, loop):
        """Chi-square of the innovation against loop noise + odometry-chain covariance."""
        _, _, err = self._innovation(loop)
        return gate_chi2(err, self._nodes.chain_covariance(loop.match, loop.query), loop.cov)

    def _failed(self, what, error, outcome):
        """Count a failed iSAM2 update; tell the 1st, 10th, 100th, ... in ``notices``."""
        self._refresh()  # iSAM2 was rebuilt at the last good estimate
        self.stats.solver_failures += 1
        n = self.stats.solver_failures
        if str(n).rstrip('0') == '1':
            self.notices.append(f'iSAM2 could not solve the graph with {what} ({error}): '
                                f'{outcome}, last good estimate kept (failure #{n})')

    def _reject(self, rejection):
        self.stats.loops_rejected += 1
        self.rejected.append(rejection)
        return 'rejected'
