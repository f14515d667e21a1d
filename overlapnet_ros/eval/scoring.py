"""
The scoring pass: the detector pipeline run once over a sequence, keeping every score.

``detector_for_evaluation`` builds the ``LoopDetector`` as the node does, with a
``ScoringSelector`` that hands each query its whole (optionally thinned) database and
verifies nothing; ``score_sequence`` feeds it every scan in order, has each baseline
describe each scan, and returns a ``ScoringPass``: per query the candidates with the heads'
overlaps and yaws, the odometry of every scan, the baseline descriptors and the timings.
"""

from dataclasses import dataclass, field
import math
import time

import numpy as np
from overlapnet_ros.core.detection.selector import Gate, gate_candidates, SelectorConfig
from overlapnet_ros.core.images.semantics import labelled_scan, point_semantics
from overlapnet_ros.eval.config import EvaluationConfig
from tqdm import tqdm


@dataclass
class ScoringPass:
    """
    What one pipeline pass over the sequence produced.

    queries (Q,): scan indices; per query: candidates (K_q,) scan indices, overlaps and
    yaws_deg (K_q,) of the heads. poses (N, 4, 4), covariances (N, 6, 6) world-frame
    cumulative P and pose_covariances_ros (N, 6, 6): the odometry. descriptors: baseline
    name -> (N, ...). timings_ms: stage -> list of per-scan or per-query times. mahalanobis:
    per query (K_q,) distances of the candidates (``ranking.add_prior``). model_descriptors:
    (N, D) the network's global descriptors, None without a descriptor head. channels: the
    model's input channels.
    """

    queries: np.ndarray
    candidates: list
    overlaps: list
    yaws_deg: list
    poses: np.ndarray
    covariances: np.ndarray
    pose_covariances_ros: np.ndarray
    descriptors: dict
    timings_ms: dict = field(default_factory=dict)
    mahalanobis: list = field(default_factory=list)
    model_descriptors: np.ndarray | None = None
    channels: tuple = ()


class ScoringSelector:
    """
    The detector's selector during evaluation: no gate, an optionally thinned database.

    Only queries get candidates (every eligible scan, or every k-th by scan index so that at
    most ``max_candidates`` remain; or, with ``fixed``, query -> the scan indices another
    pass scored); ``rank`` returns nothing, so the pass runs no ICP; the evaluator ranks the
    kept scores itself, with and without the gate.
    """

    def __init__(self, exclude_recent: int, queries, max_candidates: int | None = None,
                 fixed: dict | None = None):
        self.config = SelectorConfig(exclude_recent=exclude_recent, gate='none')
        self.queries = {int(q) for q in queries}
        self.max_candidates = max_candidates
        self.fixed = fixed

    def gate(self, cache, query_scan_index: int, query_pose=None, query_cov=None) -> Gate:
        """Rows of all eligible cache entries of a query, oldest first (none for non-queries)."""
        if query_scan_index not in self.queries:
            return Gate(np.zeros(0, np.int64), np.zeros(0))
        if self.fixed is not None:  # the same candidates as another pass, in its order
            wanted = np.asarray(self.fixed[query_scan_index], np.int64)
            rows = np.flatnonzero(np.isin(cache.scan_indices, wanted))
            rows = rows[np.argsort(cache.scan_indices[rows], kind='stable')]
            if len(rows) != len(wanted):
                raise ValueError(f'query {query_scan_index}: {len(wanted) - len(rows)} of the '
                                 'candidates to score are not cached')
            return Gate(rows, np.full(len(rows), np.nan))
        rows = gate_candidates(self.config, query_scan_index, cache.scan_indices).rows
        rows = rows[np.argsort(cache.scan_indices[rows], kind='stable')]
        if self.max_candidates and len(rows) > self.max_candidates:
            rows = rows[::math.ceil(len(rows) / self.max_candidates)]
        return Gate(rows, np.full(len(rows), np.nan))

    def shortlist(self, cache, rows, descriptor) -> np.ndarray:
        """Keep every row: the heads score them all (the two-stage ranking is the ranker's)."""
        return np.arange(len(rows))

    def similarity(self, cache, rows, descriptor) -> None:
        """No descriptor term: the ranker weighs the pass's descriptors itself."""
        return None

    def rank(self, overlaps, mahalanobis_distances=None, similarity=None) -> np.ndarray:
        """Verify nothing during the pass."""
        return np.zeros(0, np.int64)


def query_indices(n_scans: int, exclude_recent: int, stride: int) -> np.ndarray:
    """Scan indices of the queries: every ``stride``-th scan that has a candidate at all."""
    return np.arange(exclude_recent + 1, n_scans, stride, dtype=np.int64)


def detector_for_evaluation(detector_config, config: EvaluationConfig, queries, model=None):
    """
    Build the pipeline as the node does, set up for one scoring pass.

    keep_scores on, loop tracking off (every query's full candidate scores); the protocol's
    exclude_recent; odometry internal (KISS-ICP) or none for 'drift'; the projection takes
    the model's image size unless the config sets one; the selector is a ScoringSelector.
    Returns (detector, the DetectorConfig used).
    """
    from overlapnet_ros.core.detection.detector import DetectorConfig, LoopDetector
    from overlapnet_ros.core.network.checkpoint import load_checkpoint, weights_path
    detector_config = detector_config or DetectorConfig()
    if model is None:
        model = load_checkpoint(weights_path(detector_config.weights))
    data = detector_config.model_dump(mode='json')
    data['keep_scores'] = True
    data['tracking']['enabled'] = False
    data['selector']['exclude_recent'] = config.exclude_recent
    data['odometry']['source'] = 'internal' if config.odometry == 'internal' else 'none'
    if 'projection' not in detector_config.model_fields_set:
        data['projection'].update(height=model.config.height, width=model.config.width)
    used = DetectorConfig.model_validate(data)
    detector = LoopDetector(used, model=model)
    detector.selector = ScoringSelector(config.exclude_recent, queries, config.max_candidates)
    return detector, used


def score_sequence(detector, sequence, queries, baselines: dict,
                   progress: bool = True) -> ScoringPass:
    """
    Run the detector over every scan in order; keep the queries' scores and the odometry.

    baselines: name -> baseline object; each describes every scan (timed). The detector
    must use a ScoringSelector and ``keep_scores``.
    """
    n = len(sequence)
    query_set = {int(q) for q in queries}
    poses = np.tile(np.eye(4), (n, 1, 1))
    covs, covs_ros = np.zeros((n, 6, 6)), np.zeros((n, 6, 6))
    described = {name: [] for name in baselines}
    timings = {k: [] for k in ('embed', 'odometry', 'heads', 'heads_per_candidate')}
    timings.update({f'{name}_describe': [] for name in baselines})
    kept = {'candidates': [], 'overlaps': [], 'yaws_deg': []}
    model_descriptors = []
    for i in tqdm(range(n), desc='pipeline', unit='scan', disable=not progress):
        semantics = None
        if detector.needs_semantics:
            points, labels = labelled_scan(sequence, i)
            semantics = point_semantics(labels, None)
            if semantics is None:
                raise ValueError(f'scan {i} has no semantic labels, which the model '
                                 f'{detector.model_config.channels} needs')
        else:
            points = sequence[i]
        scan = detector.embed(points, float(sequence.timestamps[i]), semantics=semantics)
        model_descriptors.append(scan.descriptor)
        result = detector.search(scan)
        if result.odometry is not None:
            poses[i], covs[i] = result.odometry.pose, result.odometry.cumulative_cov
            covs_ros[i] = result.odometry.pose_covariance_ros()
        timings['embed'].append(result.timings_ms['embed'])
        timings['odometry'].append(result.timings_ms['odometry'])
        if i in query_set:
            kept['candidates'].append(np.asarray(result.candidate_indices, np.int64))
            kept['overlaps'].append(np.asarray(result.overlaps, np.float64))
            kept['yaws_deg'].append(np.asarray(result.yaws_deg, np.float64))
            timings['heads'].append(result.timings_ms['heads'])
            if result.n_evaluated:
                timings['heads_per_candidate'].append(
                    result.timings_ms['heads'] / result.n_evaluated)
        for name, baseline in baselines.items():
            tick = time.perf_counter()
            described[name].append(baseline.describe(points))
            timings[f'{name}_describe'].append(1e3 * (time.perf_counter() - tick))
    descriptors = {name: np.stack(d) for name, d in described.items()}
    return ScoringPass(np.asarray(queries, np.int64), kept['candidates'], kept['overlaps'],
                       kept['yaws_deg'], poses, covs, covs_ros, descriptors, timings,
                       model_descriptors=None if model_descriptors[0] is None
                       else np.stack(model_descriptors),
                       channels=tuple(detector.model_config.channels))
