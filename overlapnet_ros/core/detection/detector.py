"""
The online loop-closure pipeline, ROS-free: what the ``detector`` node runs on every scan.

Three stages, so a node can keep scan intake and odometry off the loop search:

- ``embed(points, stamp)``: range/normal(/intensity) images, the leg embedding and the global
  descriptor (fast, every scan);
- ``track(embedded)``: odometry (and its covariance), then the scan's entry in the feature
  cache; every scan, in order;
- ``search(tracked)``: first the last verified loop followed to this scan with the odometry
  (``tracking``: the heads on one predicted keyframe, the finest ICP stage); when there is
  none or it fails, the Mahalanobis gate over the feature cache, the global-descriptor
  shortlist of the gated candidates (``descriptor_top_k``), the delta and correlation heads
  on those in batches, the ranking (best overlap or
  CovNearestOfTopK), yaw-seeded ICP on the best candidates. Returns a ``SearchResult``
  with the loop, if any. A node may skip it under load; ``track`` and ``search`` may run
  on two threads (a lock guards the cache).

``process(points, stamp)`` runs all three. Offline evaluation uses the same object.
"""

import threading
import time
from typing import Literal

import numpy as np
from overlapnet_ros.core.detection import heap
from overlapnet_ros.core.detection.admission import StampGuard
from overlapnet_ros.core.detection.checkpoints import model_fingerprint
from overlapnet_ros.core.detection.feature_cache import FeatureCache, FeatureCacheConfig
from overlapnet_ros.core.detection.heads import Heads
from overlapnet_ros.core.detection.loops import LoopSearch, verify_ranked
from overlapnet_ros.core.detection.odometry import get_odometry, OdometryConfig
from overlapnet_ros.core.detection.odometry.estimate import OdometryRejected
from overlapnet_ros.core.detection.persistence import DetectorPersistence
from overlapnet_ros.core.detection.scan_store import ScanStore
from overlapnet_ros.core.detection.scans import EmbeddedScan, SearchResult, TrackedScan
from overlapnet_ros.core.detection.selector import CandidateSelector, SelectorConfig
from overlapnet_ros.core.detection.threads import limit_blas
from overlapnet_ros.core.detection.tracking import LoopTracker, LoopTrackingConfig
from overlapnet_ros.core.detection.verification import make_verifier, VerificationConfig
from overlapnet_ros.core.images.projection import ProjectionConfig
from pydantic import BaseModel, ConfigDict, Field
import torch


class DetectorConfig(BaseModel):
    """Every setting of the pipeline; the node's parameters mirror these dotted names."""

    model_config = ConfigDict(extra='forbid')

    weights: str | None = Field(None, description='checkpoint, or a shipped model: all_cues; '
                                'None: the shipped default')
    device: Literal['cpu', 'cuda'] = 'cpu'
    threads: int = Field(0, ge=0, description="torch threads; 0 leaves torch's default")
    blas_threads: int = Field(1, ge=0, description="numpy's BLAS threads (threads.limit_blas: "
                              'idle ones spin beside the registration); 0: its default')
    head_batch: int = Field(32, gt=0, description='candidates per head call')
    verify_top: int = Field(2, ge=1, description='ranked candidates tried with ICP')
    keep_scores: bool = Field(False, description='return every candidate score (evaluation)')
    persistence_dir: str | None = Field(
        None, description='folder of the checkpoints (cache + stored scans) to resume from')
    checkpoint_every_scans: int = Field(
        200, ge=0, description='with persistence_dir: checkpoint after this many new scans '
        '(0: only at shutdown)')
    checkpoint_every_s: float = Field(
        60.0, ge=0, description='... or after this many seconds with new scans (0: never)')
    max_stamp_jump_s: float = Field(
        600.0, gt=0, description='a scan stamped further after the last accepted one is '
        'refused until 3 in a row agree on the new time line (clock glitch vs restart)')
    heap_trim_period_s: float = Field(
        10.0, ge=0, description="seconds between giving the C heap's free pages back to the "
        'system (malloc_trim; glibc), from the odometry thread: freed temporaries otherwise '
        'stay resident; 0: never')
    projection: ProjectionConfig = ProjectionConfig()
    odometry: OdometryConfig = OdometryConfig()
    cache: FeatureCacheConfig = FeatureCacheConfig()
    selector: SelectorConfig = SelectorConfig()
    verification: VerificationConfig = VerificationConfig()
    tracking: LoopTrackingConfig = LoopTrackingConfig()


class LoopDetector(DetectorPersistence):
    """The pipeline with its state: odometry, feature cache, stored scans for ICP, counters."""

    def __init__(self, config: DetectorConfig | None = None, model=None):
        from overlapnet_ros.core.network.checkpoint import load_checkpoint, weights_path
        self.config = config or DetectorConfig()
        c = self.config
        if c.threads:
            torch.set_num_threads(c.threads)
        limit_blas(c.blas_threads)
        if c.device == 'cuda' and not torch.cuda.is_available():
            raise ValueError('device is cuda but no CUDA device is available')
        if model is None:
            model = load_checkpoint(weights_path(c.weights))
        self.model_config = model.config
        if (model.config.height, model.config.width) != (c.projection.height,
                                                         c.projection.width):
            raise ValueError(f'the model expects {model.config.height}x{model.config.width} '
                             f'images, the projection makes {c.projection.height}x'
                             f'{c.projection.width}')
        self.heads = Heads(model, c.device)
        self.odometry = get_odometry(c.odometry)
        self.selector = CandidateSelector(c.selector)
        self.verifier = make_verifier(c.verification)
        self.tracker = LoopTracker(c.tracking)
        shape = (128, model.config.feature_width)
        self.cache = FeatureCache(shape, c.cache, model.config.descriptor_dim)
        self.scans = ScanStore()
        self._restore(shape, model_fingerprint(model))
        self.n_offered = int(self.cache.scan_indices.max()) + 1 if len(self.cache) else 0
        self.stamps = StampGuard(c.max_stamp_jump_s)
        self._trimmer = heap.Trimmer(c.heap_trim_period_s or float('inf'))
        self.counters = {'tracked': 0, 'scans': 0, 'no_odometry': 0, 'odometry_rejected': 0,
                         'odometry_resets': 0, 'checkpoints': 0, 'checkpoint_errors': 0,
                         'gated': 0, 'evaluated': 0, 'loops': 0, 'rejected': 0,
                         'followed': 0, 'follow_failed': 0}
        self._lock = threading.Lock()  # the cache and stored clouds: tracker vs search

    @property
    def needs_semantics(self) -> bool:
        """Whether the model's input has the semantic channel (``embed`` needs semantics)."""
        return 'semantic' in self.model_config.channels

    def embed(self, points: np.ndarray, stamp: float, point_times: np.ndarray | None = None,
              semantics: np.ndarray | None = None) -> EmbeddedScan:
        """
        Images and leg embedding of one (N, 4) scan; cheap enough for the intake thread.

        point_times: (N,) per-point times in [0, 1], used by the odometry when it deskews.
        semantics: (N, K) class probabilities or (N,) class indices
        (``semantics.point_semantics``), for a model with the semantic channel.
        """
        from overlapnet_ros.core.images.channels import scan_input
        start = time.perf_counter()
        self.stamps.check(float(stamp))  # ScanRefused: never reaches odometry or cache
        image = scan_input(points, self.model_config, semantics if self.needs_semantics
                           else None, projection=self.config.projection)
        feature = self.heads.embed(image)
        descriptor = self.heads.describe(feature)
        index = self.n_offered
        self.n_offered += 1
        return EmbeddedScan(index, float(stamp), points, feature,
                            1e3 * (time.perf_counter() - start), point_times, descriptor)

    def track(self, scan: EmbeddedScan) -> TrackedScan:
        """
        Odometry of one embedded scan, then its entry in the feature cache.

        Every scan, in order: a node runs it apart from ``search``, which may skip scans
        under load without leaving a gap in the odometry or the cache.
        """
        tick = time.perf_counter()
        estimate = self.odometry.update(scan.points[:, :3], scan.stamp, scan.point_times)
        odometry_ms = 1e3 * (time.perf_counter() - tick)
        if isinstance(estimate, OdometryRejected):  # noise, or a cloud from elsewhere
            self.counters['odometry_rejected'] += 1
            return TrackedScan(scan, None, None, None, odometry_ms, estimate.reason)
        if estimate is None and self.config.odometry.source != 'none':
            self.counters['no_odometry'] += 1
        pose = None if estimate is None else estimate.pose
        cov = None if estimate is None else estimate.cumulative_cov
        if estimate is not None and estimate.reset:  # relocalise: no gate to the scans before
            with self._lock:
                self.cache.session += 1
            self.counters['odometry_resets'] += 1
        # A keyframe's cloud is prepared outside the lock (~8 ms for 124k points), which the
        # search's gate would wait on; only this thread appends, so the rule cannot change.
        cloud = self.verifier.prepare_scan(scan.points) if self.cache.is_keyframe(pose) else None
        with self._lock:
            self._remember(scan, pose, cov, cloud)
        self.counters['tracked'] += 1
        # per-scan clouds and tensors of varying size leave freed heap pages behind:
        # after 700 scans of a drive, RSS 637 MB without, 476-509 MB with (README)
        self._trimmer.maybe()
        return TrackedScan(scan, estimate, pose, cov, odometry_ms)

    def search(self, scan: EmbeddedScan | TrackedScan, full_search: bool = True
               ) -> SearchResult:
        """
        Search one scan for a loop (``track`` first if not yet tracked).

        The last verified loop followed to this scan first (``tracking``); when there is
        none or it fails, the gate, the shortlist, the heads, the ranking and ICP. With
        ``full_search`` False (a node whose odometry is behind) only the followed loop is
        tried: one head and the finest ICP stage (``n_evaluated`` 1), or nothing (0).
        """
        tracked = scan if isinstance(scan, TrackedScan) else self.track(scan)
        scan = tracked.scan
        result = SearchResult(scan.index, scan.stamp, odometry=tracked.odometry)
        result.timings_ms.update(embed=scan.embed_ms, odometry=tracked.odometry_ms)
        if tracked.rejected:  # not in the cache: nothing to search with
            return result
        found = self._follow(tracked, result)
        if full_search and (found is None or found.loop is None):
            tried = [] if found is None else found.verifications
            found = self._search_all(tracked, result)
            found.verifications[:0] = tried
        if found is not None:
            result.loop, result.match_index = found.loop, found.match_index
            result.verifications = found.verifications
        if result.loop is not None:
            match_pose, match_session = self._cached_pose(result.match_index)
            self.tracker.accept(scan.index, tracked.pose, match_pose, result.loop.pose,
                                self.cache.session, match_session)
        self._count(result)
        checkpoint_ms = self._maybe_checkpoint()
        if checkpoint_ms is not None:
            result.timings_ms['checkpoint'] = checkpoint_ms
        return result

    def _follow(self, tracked: TrackedScan, result: SearchResult) -> LoopSearch | None:
        """Try the keyframe the last loop predicts (``tracking``); None: nothing to follow."""
        scan, tock = tracked.scan, time.perf_counter()
        with self._lock:
            followed = self.tracker.predict(self.cache, scan.index, tracked.pose,
                                            self.selector.config.exclude_recent)
            if followed is None:
                return None
            encoded = self.cache.encoded(np.array([followed.row]))
        overlaps, yaws = self.heads.match(scan.feature, self.cache.codec.decode(encoded))
        found = verify_ranked(
            self.selector.rank(overlaps), [followed.scan_index], [followed.stamp], overlaps,
            yaws, scan.stamp,
            lambda match, yaw: self.verifier.verify(
                scan.points, self._cloud(match), yaw, initial_guess=followed.guess,
                query_key=(scan.index, scan.stamp), refine=True), 1)
        result.n_evaluated += 1
        result.followed = found.loop is not None
        result.timings_ms['follow'] = 1e3 * (time.perf_counter() - tock)
        self.counters['followed'] += 1
        if found.loop is None:
            self.counters['follow_failed'] += 1
            self.tracker.forget()
        return found

    def _search_all(self, tracked: TrackedScan, result: SearchResult) -> LoopSearch:
        """Run the full search: gate, descriptor shortlist, heads in batches, ranking, ICP."""
        c, scan = self.config, tracked.scan
        tock = time.perf_counter()
        with self._lock:  # rows shift when the tracker appends: read them together
            gate = self.selector.gate(self.cache, scan.index, tracked.pose, tracked.cov)
            kept = self.selector.shortlist(self.cache, gate.rows, scan.descriptor)
            rows, distances = gate.rows[kept], gate.mahalanobis[kept]
            similarity = self.selector.similarity(self.cache, rows, scan.descriptor)
            # still encoded (uint8: a quarter of float32); decoded one batch at a time below
            batches = [self.cache.encoded(rows[i:i + c.head_batch])
                       for i in range(0, len(rows), c.head_batch)]
            indices = self.cache.scan_indices[rows] if len(rows) else np.zeros(0, int)
            stamps = self.cache.stamps[rows]
        result.n_gated = len(gate.rows)
        overlaps, yaws = np.zeros(0), np.zeros(0)
        if len(rows):
            parts = [self.heads.match(scan.feature, self.cache.codec.decode(batch))
                     for batch in batches]
            overlaps = np.concatenate([p[0] for p in parts])
            yaws = np.concatenate([p[1] for p in parts])
        result.n_evaluated += len(overlaps)
        tick = time.perf_counter()
        result.timings_ms['heads'] = 1e3 * (tick - tock)
        if c.keep_scores:
            result.candidate_indices, result.overlaps = indices, overlaps
            result.yaws_deg, result.mahalanobis = yaws, distances
        found = verify_ranked(
            self.selector.rank(overlaps, distances, similarity), indices, stamps, overlaps,
            yaws, scan.stamp,
            lambda match, yaw: self.verifier.verify(scan.points, self._cloud(match), yaw,
                                                    query_key=(scan.index, scan.stamp)),
            c.verify_top)
        result.timings_ms['verify'] = 1e3 * (time.perf_counter() - tick)
        return found

    def _cloud(self, scan_index: int) -> np.ndarray:
        """Return a stored cloud; empty when the cache dropped it since the gate."""
        with self._lock:
            cloud = self.scans.get(scan_index)
        return np.zeros((0, 3), np.float32) if cloud is None else cloud

    def close(self):
        """Stop the worker processes of the odometry and the verification, if any."""
        for part in (self.odometry, self.verifier):
            getattr(part, 'close', lambda: None)()

    def session_pose(self, scan_index: int) -> np.ndarray | None:
        """Return the odometry pose (4, 4) of a cached scan of this session, or None."""
        pose, session = self._cached_pose(scan_index)
        return pose if session == self.cache.session else None  # else another frame's

    def _cached_pose(self, scan_index: int) -> tuple[np.ndarray | None, int | None]:
        """Return a cached scan's odometry pose (4, 4) and its session; None, None if none."""
        with self._lock:
            rows = np.flatnonzero(self.cache.scan_indices == scan_index)
            if not len(rows):
                return None, None
            pose, session = self.cache.poses[rows[0]], int(self.cache.sessions[rows[0]])
        return (pose, session) if np.all(np.isfinite(pose)) else (None, None)

    def process(self, points: np.ndarray, stamp: float,
                point_times: np.ndarray | None = None) -> SearchResult:
        """Run ``embed`` then ``search`` on one scan."""
        return self.search(self.embed(points, stamp, point_times))

    def _remember(self, scan: EmbeddedScan, pose, cov, cloud):
        # Only a keyframe has a prepared cloud; its bytes count against cache.max_bytes.
        row = self.cache.append(scan.stamp, scan.feature, pose, cov, scan_index=scan.index,
                                extra_bytes=0 if cloud is None else cloud.nbytes,
                                descriptor=scan.descriptor)
        if row is not None:
            self.scans[scan.index] = cloud
        if len(self.scans) > len(self.cache):  # the cache dropped its oldest rows
            self.scans.retain(self.cache.scan_indices)

    def _count(self, result: SearchResult):
        self.counters['scans'] += 1
        self.counters['gated'] += result.n_gated
        self.counters['evaluated'] += result.n_evaluated
        self.counters['loops'] += result.loop is not None
        self.counters['rejected'] += sum(not v.accepted for _, v in result.verifications)
