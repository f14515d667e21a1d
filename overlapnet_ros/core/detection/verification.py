"""
Geometric verification of a loop candidate: yaw-seeded registration with a fitness test.

The query and candidate scans are registered starting from the predicted yaw. The candidate
is a stored cloud (``prepare_scan``: coarse voxels, float16), so it is the side ICP samples
sparsely: its points move, the live query scan (dense) is the map and the reference of the
score; a stored cloud as fine as the finest points ICP samples from it (1.5 x the finest
stage voxel) gives the result the full scan gives. The stages (registration.py): an x-y
translation search at the seeded yaw, then small_gicp's VGICP (default) or kiss-icp from
coarse to fine voxels. The result is accepted when the inlier fraction (fitness) and the
inlier RMSE pass; its covariance comes from the final correspondences (eq. 13,
covariance.py). A rejected one is tried again from the predicted yaw plus an offset
(``retry_yaw_offsets_deg``: 180, 90, -90 degrees; the correlation head's yaw is sometimes that
of the street seen in reverse, or across at a crossing), the offsets whose translation search
agrees best with the query first, ``retry_registrations`` of them. Settings:
verification_config.py.
"""

from dataclasses import dataclass, field
import time

import numpy as np
from overlapnet_ros.core.detection.registration import (kiss_icp_stages, QueryMap,
                                                        small_gicp_refine, small_gicp_stages,
                                                        translation_search, within_range)
from overlapnet_ros.core.detection.remote import Remote
from overlapnet_ros.core.detection.verification_config import VerificationConfig
from overlapnet_ros.core.geometry import lie
from overlapnet_ros.core.geometry.covariance import covariance_ros, floor_covariance


@dataclass
class Verification:
    """
    Outcome of one verification.

    pose: (4, 4) query scan in the candidate's frame (``T_match^-1 T_query``); fitness:
    inlier fraction of the candidate's points (at 1.5 x the finest stage voxel) within
    ``inlier_distance_m`` of the query's; rmse: inlier RMSE (m); covariance_ros: (6, 6)
    of ``pose``, x y z roll pitch yaw about the candidate's axes (m^2, rad^2); reason:
    'accepted', 'fitness', 'rmse' or 'too_few_points'; time_s: wall time (every seed tried);
    yaw_offset_deg: the ``retry_yaw_offsets_deg`` entry of the seed it reports (0: the
    predicted yaw).
    """

    accepted: bool
    pose: np.ndarray
    fitness: float
    rmse: float
    covariance_ros: np.ndarray
    reason: str
    time_s: float = 0.0
    yaw_offset_deg: float = 0.0


@dataclass
class VerificationStats:
    """Counters over all verifications: accepted + rejected_* = verified."""

    verified: int = 0
    accepted: int = 0
    accepted_on_retry: int = 0  # of those, from a retried yaw (``retry_yaw_offsets_deg``)
    rejected_fitness: int = 0
    rejected_rmse: int = 0
    rejected_too_few_points: int = 0
    total_time_s: float = field(default=0.0)


def yaw_pose(yaw_deg: float) -> np.ndarray:
    """(4, 4) rotation about +z by ``yaw_deg`` degrees."""
    a = np.radians(yaw_deg)
    pose = np.eye(4)
    pose[:2, :2] = [[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]
    return pose


class Verifier:
    """Yaw-seeded ICP verification; keeps ``stats``. One instance per detector."""

    def __init__(self, config: VerificationConfig | None = None):
        from kiss_icp.registration import Registration
        self.config = config or VerificationConfig()
        c = self.config
        self._registration = (Registration(c.max_iterations, c.convergence_criterion,
                                           c.max_threads) if c.backend == 'kiss_icp' else None)
        self.stats = VerificationStats()
        self._query = None  # (key, QueryMap) of the last keyed query

    def prepare_scan(self, points: np.ndarray) -> np.ndarray:
        """
        Crop to ``max_range_m`` and voxelise at ``candidate_voxel_m``: (M, 3) candidate_dtype.

        What to keep per scan for later verification (~6 k points, 36 kB for a KITTI 00
        scan at 0.75 m in float16). Rounded to the dtype before the crop and the voxels, so
        preparing a prepared cloud gives the same points.
        """
        dtype = np.dtype(self.config.candidate_dtype)
        return self._crop_voxelise(np.asarray(points)[:, :3].astype(dtype),
                                   self.config.candidate_voxel_m).astype(dtype)

    def _crop_voxelise(self, xyz: np.ndarray, voxel: float) -> np.ndarray:
        """(M, 3) float64 points within max_range_m, one per voxel."""
        from kiss_icp.voxelization import voxel_down_sample
        return voxel_down_sample(within_range(xyz.astype(np.float64), self.config.max_range_m),
                                 voxel)

    def verify(self, query_points: np.ndarray | None, candidate_points: np.ndarray,
               yaw_deg: float = 0.0, initial_guess: np.ndarray | None = None,
               query_key=None, refine: bool = False) -> Verification:
        """
        Register the query scan to the candidate scan and test the result.

        query_points: (N, 3+) live scan; candidate_points: (N, 3+) stored (``prepare_scan``)
        or raw, each in its sensor frame. yaw_deg: predicted yaw in OverlapNet's convention,
        the candidate's yaw seen from the query (``geometry.relative_yaw_deg(T_query,
        T_candidate)``), so ICP starts from a rotation of -yaw_deg. initial_guess: (4, 4)
        query-in-candidate guess replacing it (the translation search is centred on it).
        query_key: any hashable naming the query scan (e.g. its stamp): the query's map is
        then built once and reused while the key stays the same (query_points may then be
        None after the first call). refine: ``initial_guess`` is already close (a followed
        loop, ``tracking``): the finest stage alone, no translation search; the same test.
        A rejection from the predicted yaw (no ``initial_guess``) is retried from the yaw
        plus the ``retry_registrations`` of the ``retry_yaw_offsets_deg`` whose translation
        search agrees best with the query, until one passes; the last tried is returned.
        """
        start = time.perf_counter()
        c = self.config
        query = self._query_map(query_points, query_key)
        candidate = self.prepare_scan(candidate_points).astype(np.float64)
        guess = yaw_pose(-yaw_deg) if initial_guess is None else np.array(initial_guess, float)
        if min(len(query), len(candidate)) < 10:
            return self._record(self._finish(False, guess, 0.0, np.inf,
                                             np.full((6, 6), np.nan), 'too_few_points', start))
        # The stored candidate moves onto the live query: candidate in the query's frame.
        if refine:
            moving = self._refine(candidate, query, lie.inverse(guess))
            return self._record(self._score(candidate, query, moving, start))
        result = self._register(candidate, query, self._seed(candidate, query, guess, 0.0)[0],
                                0.0, start)
        if not result.accepted and initial_guess is None and c.retry_registrations:
            # the retry's seeds, the best occupancy agreement first (stable: ties in order)
            seeds = sorted(((offset, *self._seed(candidate, query, guess, offset))
                            for offset in c.retry_yaw_offsets_deg), key=lambda s: -s[2])
            for offset, moving, _ in seeds[:c.retry_registrations]:
                result = self._register(candidate, query, moving, offset, start)
                if result.accepted:
                    break
        return self._record(result)

    def _seed(self, candidate, query, guess, offset):
        """Return (moving, agreement): ``guess`` turned by ``offset``, translation-searched."""
        moving = lie.inverse(guess @ yaw_pose(-offset))
        if self.config.translation_search_m <= 0:
            return moving, 0
        return translation_search(candidate, query, moving, self.config)

    def _register(self, candidate, query, moving, offset, start) -> Verification:
        """Run the stages from ``moving`` and test the result, from seed ``offset``."""
        result = self._score(candidate, query, self._icp(candidate, query, moving), start)
        result.yaw_offset_deg = offset
        return result

    def _query_map(self, query_points, query_key) -> QueryMap:
        """Return the query's map: the kept one while ``query_key`` repeats, else a new one."""
        if query_key is None or self._query is None or self._query[0] != query_key:
            if query_points is None:
                raise ValueError(f'no query points for a new query (key {query_key!r})')
            self._query = (query_key, QueryMap(query_points, self.config))
        return self._query[1]

    def _icp(self, source, target, guess):
        """Register ``source`` points to ``target``, coarse to fine: (4, 4)."""
        if self.config.backend == 'small_gicp':
            return small_gicp_stages(source, target, guess, self.config)
        return kiss_icp_stages(self._registration, source, target, guess, self.config)

    def _refine(self, source, target, guess):
        """Polish a close guess (``refine``): the finest stage alone, (4, 4) as ``_icp``."""
        if self.config.backend == 'small_gicp':
            return small_gicp_refine(source, target, guess, self.config)
        return kiss_icp_stages(self._registration, source, target, guess, self.config,
                               fine_only=True)

    def _score(self, source, target, moving, start):
        """Fitness, RMSE and covariance of ``moving`` (source in the target's frame)."""
        from kiss_icp.voxelization import voxel_down_sample
        c = self.config
        pose = lie.inverse(moving)  # what a loop reports: the query in the candidate's frame
        source = voxel_down_sample(source, 1.5 * c.stage_voxels_m[-1])
        moved = source @ moving[:3, :3].T + moving[:3, 3]
        dist, index = target.nearest(moved)
        inlier = dist <= c.inlier_distance_m
        n_in = int(inlier.sum())
        fitness = n_in / len(source)
        if n_in < 10:
            return self._finish(False, pose, fitness, np.inf, np.full((6, 6), np.nan),
                                'too_few_points', start)
        rmse = float(np.sqrt((dist[inlier] ** 2).mean()))
        cov_moving = covariance_ros(moved[inlier], target.points[index[inlier]], moving,
                                    kernel=c.stage_kernels[-1])
        # moving' = moving exp(xi) (body) is pose' = exp(-xi) pose (world): same covariance.
        cov = lie.world_to_ros(lie.ros_to_body(cov_moving, moving), pose)
        cov = floor_covariance(cov, c.min_sigmas)
        reason = ('fitness' if fitness < c.min_fitness
                  else 'rmse' if rmse > c.max_rmse_m else 'accepted')
        return self._finish(reason == 'accepted', pose, fitness, rmse, cov, reason, start)

    def _finish(self, accepted, pose, fitness, rmse, cov, reason, start) -> Verification:
        return Verification(accepted, pose, float(fitness), float(rmse), cov, reason,
                            time.perf_counter() - start)

    def _record(self, result: Verification) -> Verification:
        s = self.stats
        s.verified += 1
        s.total_time_s += result.time_s
        if result.accepted:
            s.accepted += 1
            s.accepted_on_retry += result.yaw_offset_deg != 0.0
        else:
            name = f'rejected_{result.reason}'
            setattr(s, name, getattr(s, name) + 1)
        return result


class ProcessVerifier(Verifier):
    """The same verification with the ICP in a child process (``core.detection.remote``)."""

    def __init__(self, config: VerificationConfig | None = None):
        super().__init__(config)
        self._remote = Remote('overlapnet_ros.core.detection.verification:Verifier',
                              (self.config,), name='verification process',
                              niceness=self.config.process_niceness)
        self._sent_key = None  # the query key the child holds the map of

    def verify(self, query_points: np.ndarray | None, candidate_points: np.ndarray,
               yaw_deg: float = 0.0, initial_guess: np.ndarray | None = None,
               query_key=None, refine: bool = False) -> Verification:
        """``Verifier.verify`` in the child; a repeated query key sends no points again."""
        query = None
        if query_points is not None and (query_key is None or query_key != self._sent_key):
            query = np.ascontiguousarray(np.asarray(query_points)[:, :3], dtype=np.float32)
        self._sent_key = None  # unknown until the child has answered
        result = self._remote.call('verify', query, np.asarray(candidate_points),
                                   float(yaw_deg), initial_guess, query_key, refine)
        self._sent_key = query_key
        return self._record(result)

    @property
    def pid(self) -> int | None:
        """Return the child's process id (None once stopped), for its memory apart."""
        return self._remote.pid

    def close(self):
        """Stop the child (idempotent)."""
        self._remote.close()


def make_verifier(config: VerificationConfig | None = None) -> Verifier:
    """Return a ProcessVerifier when ``config.worker_process``, else a Verifier."""
    config = config or VerificationConfig()
    return ProcessVerifier(config) if config.worker_process else Verifier(config)


def verify(query_points: np.ndarray, candidate_points: np.ndarray, yaw_deg: float = 0.0,
           config: VerificationConfig | None = None) -> Verification:
    """Verify once with a fresh Verifier; a detector keeps one Verifier for its stats."""
    return Verifier(config).verify(query_points, candidate_points, yaw_deg)
