"""
The offline evaluation of loop-closure detection by the paper's protocol (Sec. IV).

One pass of the detector pipeline (``core.detection.detector.LoopDetector``, the object the
node runs) over a sequence with ground-truth poses scores every query against every candidate (the
scans older than ``exclude_recent``), so that the same head evaluations serve both:

- (a) ``ours_no_prior``: no odometry prior, the best predicted overlap per query;
- (b) ``ours_prior``: the 3-sigma Mahalanobis gate of the propagated odometry covariance,
  computed here from the pass's odometry with the selector's own gate function, then
  CovNearestOfTop10 (``selector.rank_candidates``) among the gated candidates.

The baselines (Scan Context, M2DP, range histogram) describe the same scans in the same pass
and rank the same candidates. Ground-truth overlap (eq. 3) is computed only for the pairs
that matter (see ``ground_truth_pairs``). Then ICP seeded with the predicted yaw vs the
identity, the pose graph fed with the loops the node would have verified, and ATE.
"""

from dataclasses import dataclass, field
import math
import time
from typing import Literal, Optional

import numpy as np
from overlapnet_ros.core.detection.selector import (Gate, gate_candidates, rank_candidates,
                                                    SelectorConfig)
from overlapnet_ros.core.geometry import lie
from overlapnet_ros.core.geometry.covariance import chain_increment
from overlapnet_ros.core.geometry.poses import relative_pose, relative_yaw_deg, wrap_deg
from overlapnet_ros.core.images.ground_truth import GroundTruthConfig, sequence_pair_overlaps
from overlapnet_ros.core.mapping.pose_graph import PoseGraphConfig
from overlapnet_ros.eval.metrics import (first_hit_rank, icp_summary, RECALL_N, runtime_summary,
                                         summarise, yaw_summary)
from pydantic import BaseModel, ConfigDict, Field
from tqdm import tqdm

OURS = ('ours_no_prior', 'ours_prior')


class DriftConfig(BaseModel):
    """Odometry made from ground truth with injected random-walk drift (m, rad per metre)."""

    model_config = ConfigDict(extra='forbid')

    translation_per_m: float = Field(0.01, ge=0, description='sigma per axis per metre driven')
    rotation_rad_per_m: float = Field(1e-3, ge=0, description='yaw sigma per metre driven '
                                      '(roll and pitch: a tenth of it)')
    seed: int = Field(0, ge=0)


class EvaluationConfig(BaseModel):
    """Protocol settings; the detector's own settings live in its DetectorConfig."""

    model_config = ConfigDict(extra='forbid')

    exclude_recent: int = Field(100, ge=0, description='latest scans that are no candidates')
    query_stride: int = Field(10, ge=1, description='every k-th scan is a query (protocol: 1)')
    max_candidates: Optional[int] = Field(
        200, gt=0, description='thin each query database to at most this many candidates, '
        'evenly by scan index (None: all, the protocol)')
    loop_overlap: float = Field(0.3, ge=0, le=1, description='true loop: GT overlap above it')
    loop_radius_m: float = Field(
        20.0, gt=0, description='GT is computed for every candidate within this distance of '
        'the query; farther pairs count as non-loops unless some method ranks them')
    baselines: tuple[str, ...] = ('scan_context', 'm2dp', 'histogram')
    baseline_options: dict[str, dict] = Field(
        default_factory=dict, description='per baseline, its config fields, e.g. '
        '{m2dp: {max_points: 20000}}')
    max_icp: int = Field(50, ge=0, description='true loops for the ICP seed comparison')
    odometry: Literal['internal', 'drift'] = Field(
        'internal', description="internal: the pipeline's KISS-ICP; drift: ground truth with "
        'injected drift (no odometry cost)')
    drift: DriftConfig = DriftConfig()
    ground_truth: GroundTruthConfig = GroundTruthConfig()
    pose_graph: PoseGraphConfig = PoseGraphConfig()
    workers: int = Field(2, ge=1, description='processes for ground truth')
    progress: bool = True


@dataclass
class ScoringPass:
    """
    What one pipeline pass over the sequence produced.

    queries (Q,): scan indices; per query: candidates (K_q,) scan indices, overlaps and
    yaws_deg (K_q,) of the heads. poses (N, 4, 4), covariances (N, 6, 6) world-frame
    cumulative P and pose_covariances_ros (N, 6, 6): the odometry. descriptors: baseline
    name -> (N, ...). timings_ms: stage -> list of per-scan or per-query times. mahalanobis:
    per query (K_q,) distances of the candidates (``add_prior``).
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


class ScoringSelector:
    """
    The detector's selector during evaluation: no gate, an optionally thinned database.

    Only queries get candidates (every eligible scan, or every k-th by scan index so that at
    most ``max_candidates`` remain); ``rank`` returns nothing, so the pass runs no ICP; the
    evaluator ranks the kept scores itself, with and without the gate.
    """

    def __init__(self, exclude_recent: int, queries, max_candidates: int | None = None):
        self.config = SelectorConfig(exclude_recent=exclude_recent, gate='none')
        self.queries = {int(q) for q in queries}
        self.max_candidates = max_candidates

    def gate(self, cache, query_scan_index: int, query_pose=None, query_cov=None) -> Gate:
        """Rows of all eligible cache entries of a query, oldest first (none for non-queries)."""
        if query_scan_index not in self.queries:
            return Gate(np.zeros(0, np.int64), np.zeros(0))
        rows = gate_candidates(self.config, query_scan_index, cache.scan_indices).rows
        rows = rows[np.argsort(cache.scan_indices[rows], kind='stable')]
        if self.max_candidates and len(rows) > self.max_candidates:
            rows = rows[::math.ceil(len(rows) / self.max_candidates)]
        return Gate(rows, np.full(len(rows), np.nan))

    def rank(self, overlaps, mahalanobis_distances=None) -> np.ndarray:
        """Verify nothing during the pass."""
        return np.zeros(0, np.int64)


def query_indices(n_scans: int, exclude_recent: int, stride: int) -> np.ndarray:
    """Scan indices of the queries: every ``stride``-th scan that has a candidate at all."""
    return np.arange(exclude_recent + 1, n_scans, stride, dtype=np.int64)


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
    for i in tqdm(range(n), desc='pipeline', unit='scan', disable=not progress):
        points = sequence[i]
        result = detector.process(points, float(sequence.timestamps[i]))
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
                       kept['yaws_deg'], poses, covs, covs_ros, descriptors, timings)


def drift_odometry(gt_poses: np.ndarray, config: DriftConfig):
    """
    Odometry from ground truth with a random walk whose covariance is the one reported.

    Each increment U_k of the (N, 4, 4) ground truth becomes ``U_k exp(xi_k)``, xi_k ~ N(0,
    C_k) in the scan's frame, C_k = diag(sigmas^2) growing with the step length. Returns
    (poses (N, 4, 4) from identity, cumulative world covariances (N, 6, 6)).
    """
    rng = np.random.default_rng(config.seed)
    increments = lie.inverse(gt_poses[:-1]) @ gt_poses[1:]
    step = np.linalg.norm(increments[:, :3, 3], axis=1)[:, None]
    t, r = config.translation_per_m, config.rotation_rad_per_m
    sigmas = np.hstack([t * step] * 3 + [0.1 * r * step] * 2 + [r * step])
    sigmas = np.sqrt(sigmas ** 2 + np.array([1e-3] * 3 + [1e-4] * 3) ** 2)
    noisy = increments @ lie.exp(rng.standard_normal(sigmas.shape) * sigmas)
    poses = np.tile(np.eye(4), (len(gt_poses), 1, 1))
    covs = np.zeros((len(gt_poses), 6, 6))
    for k in range(1, len(gt_poses)):
        poses[k] = poses[k - 1] @ noisy[k - 1]
        covs[k] = chain_increment(covs[k - 1], poses[k], np.diag(sigmas[k - 1] ** 2))
    return poses, covs


@dataclass
class Ranking:
    """One method's ranked candidates: per query (Q lists) scan indices, best first; scores."""

    ranked: list
    scores: np.ndarray
    eligible: list  # per query, the candidate set the method chose from (scan indices)


def add_prior(scoring: ScoringPass, selector: SelectorConfig) -> None:
    """
    Fill ``scoring.mahalanobis``: each candidate's distance along the odometry chain.

    The selector's own gate function (its gate type, eq. 16 for 'se3'), without a radius, on
    the poses and cumulative covariances of the pass.
    """
    every = selector.model_copy(update={'sigma': float('inf'), 'max_candidates': None,
                                        'exclude_recent': 0})
    scoring.mahalanobis = []
    for q, cand in zip(scoring.queries, scoring.candidates):
        dist = np.full(len(cand), np.nan)
        if len(cand):
            gate = gate_candidates(every, int(q), cand, scoring.poses[q],
                                   scoring.covariances[q], scoring.poses[cand],
                                   scoring.covariances[cand])
            dist[gate.rows] = gate.mahalanobis
        scoring.mahalanobis.append(dist)


def rank_ours(scoring: ScoringPass, selector: SelectorConfig, n_keep: int) -> dict:
    """
    Rankings of (a) no prior (overlap order) and (b) the gate + the configured ranking.

    (b) orders the gated candidates as the node does with min_overlap 0 (CovNearestOfTop10:
    the top_k overlaps by Mahalanobis distance), then the other gated ones by overlap.
    """
    out = {name: Ranking([], np.full(len(scoring.queries), np.nan), []) for name in OURS}
    for k, (cand, overlap) in enumerate(zip(scoring.candidates, scoring.overlaps)):
        order = np.argsort(-overlap, kind='stable')
        a = out['ours_no_prior']
        a.ranked.append(cand[order[:n_keep]])
        a.eligible.append(cand)
        if len(order):
            a.scores[k] = overlap[order[0]]
        dist = scoring.mahalanobis[k]
        gated = np.flatnonzero(dist <= selector.sigma)
        head = gated[rank_candidates(overlap[gated], dist[gated], selector.mode,
                                     selector.top_k, min_overlap=0.0)]
        rest = gated[np.argsort(-overlap[gated], kind='stable')]
        order_b = np.concatenate([head, rest[~np.isin(rest, head)]])
        b = out['ours_prior']
        b.ranked.append(cand[order_b[:n_keep]])
        b.eligible.append(cand[gated])
        if len(order_b):
            b.scores[k] = overlap[order_b[0]]
    return out


def rank_baseline(baseline, descriptors: np.ndarray, scoring: ScoringPass, n_keep: int,
                  timings: list) -> Ranking:
    """Rank each query's candidates by a baseline's distance (score: minus the distance)."""
    ranking = Ranking([], np.full(len(scoring.queries), np.nan), [])
    for k, (q, cand) in enumerate(zip(scoring.queries, scoring.candidates)):
        tick = time.perf_counter()
        dist = baseline.distances(descriptors[q], descriptors[cand]) if len(cand) else []
        timings.append(1e3 * (time.perf_counter() - tick))
        order = np.argsort(np.asarray(dist), kind='stable')
        ranking.ranked.append(cand[order[:n_keep]])
        ranking.eligible.append(cand)
        if len(order):
            ranking.scores[k] = -float(dist[order[0]])
    return ranking


class PairTruth:
    """Ground-truth overlaps of the computed (query, candidate) pairs; others are NaN."""

    def __init__(self, pairs: np.ndarray, overlaps: np.ndarray, n_scans: int):
        self.n = int(n_scans)
        keys = pairs[:, 0].astype(np.int64) * self.n + pairs[:, 1]
        order = np.argsort(keys)
        self.keys, self.values = keys[order], np.asarray(overlaps, np.float64)[order]
        self.pairs = pairs[order]

    def lookup(self, query: int, candidates) -> np.ndarray:
        """(K,) GT overlaps of (query, candidates) pairs, NaN where not computed."""
        keys = int(query) * self.n + np.asarray(candidates, np.int64)
        at = np.minimum(np.searchsorted(self.keys, keys), max(len(self.keys) - 1, 0))
        found = (self.keys[at] == keys) if len(self.keys) else np.zeros(len(keys), bool)
        return np.where(found, self.values[at] if len(self.keys) else np.nan, np.nan)


def ground_truth_pairs(scoring: ScoringPass, rankings: dict, gt_poses: np.ndarray,
                       radius_m: float, extra_query: int | None = None) -> np.ndarray:
    """
    List the (query, candidate) pairs whose GT overlap the metrics need: (M, 2) unique.

    Every scored candidate within ``radius_m`` of the query (by GT position: the pairs that
    decide whether a query has a true loop), every method's kept top-N, and all candidates
    of ``extra_query`` (the overlap map of one query).
    """
    parts = []
    for k, (q, cand) in enumerate(zip(scoring.queries, scoring.candidates)):
        near = np.linalg.norm(gt_poses[cand, :3, 3] - gt_poses[q, :3, 3], axis=1) <= radius_m
        chosen = [cand[near]] + [r.ranked[k] for r in rankings.values()]
        if extra_query is not None and q == extra_query:
            chosen.append(cand)
        js = np.unique(np.concatenate(chosen))
        parts.append(np.stack([np.full(len(js), q), js], axis=1))
    pairs = np.concatenate(parts) if parts else np.zeros((0, 2), np.int64)
    return pairs.astype(np.int64).reshape(-1, 2)


def method_metrics(ranking: Ranking, scoring: ScoringPass, truth: PairTruth,
                   loop_overlap: float, n_values) -> dict:
    """Compute the protocol's numbers of one method (see ``metrics.summarise``)."""
    ranked_loops, has_loop = [], np.zeros(len(scoring.queries), bool)
    for k, q in enumerate(scoring.queries):
        ranked_loops.append(truth.lookup(q, ranking.ranked[k]) > loop_overlap)
        has_loop[k] = bool((truth.lookup(q, ranking.eligible[k]) > loop_overlap).any())
    first_hit = first_hit_rank(ranked_loops)
    return summarise(ranking.scores, first_hit, has_loop, n_values) | {
        'first_hit': first_hit, 'has_loop': has_loop, 'scores': ranking.scores}


def yaw_errors(scoring: ScoringPass, truth: PairTruth, gt_poses: np.ndarray,
               loop_overlap: float):
    """
    Absolute yaw errors (degrees, wrapped) over every computed true-loop pair.

    Returns (GT overlaps (M,), errors (M,)) of the (query, scored candidate) pairs whose
    computed GT overlap exceeds ``loop_overlap``.
    """
    overlaps, errors = [], []
    for q, cand, yaws in zip(scoring.queries, scoring.candidates, scoring.yaws_deg):
        gt = truth.lookup(q, cand)
        loop = gt > loop_overlap
        if loop.any():
            true_yaw = relative_yaw_deg(gt_poses[q][None], gt_poses[cand[loop]])
            errors.append(np.abs(wrap_deg(yaws[loop] - true_yaw)))
            overlaps.append(gt[loop])
    if not errors:
        return np.zeros(0), np.zeros(0)
    return np.concatenate(overlaps), np.concatenate(errors)


def gate_diagnostics(scoring: ScoringPass, truth: PairTruth, selector: SelectorConfig,
                     loop_overlap: float) -> dict:
    """
    Check how the prior gate treats the true loops (is it too tight for the odometry?).

    Returns the queries with a true loop among all candidates, those keeping one inside the
    gate, and quantiles of the Mahalanobis distance of every computed true-loop pair.
    """
    with_loop = kept = 0
    distances = []
    for q, cand, dist in zip(scoring.queries, scoring.candidates, scoring.mahalanobis):
        loop = truth.lookup(q, cand) > loop_overlap
        if loop.any():
            with_loop += 1
            kept += bool((dist[loop] <= selector.sigma).any())
            distances.append(dist[loop])
    d = np.concatenate(distances) if distances else np.zeros(0)
    d = d[np.isfinite(d)]
    stats = {name: float(np.percentile(d, p)) if len(d) else None
             for name, p in (('min', 0), ('median', 50), ('p90', 90))}
    return {'gate': selector.gate, 'sigma': selector.sigma,
            'queries_with_loop': with_loop, 'queries_keeping_a_loop': kept,
            'true_loop_mahalanobis': stats | {'n': int(len(d))}}


class Verifications:
    """ICP runs of the detector's verifier, memoised by (query, candidate, seed yaw)."""

    def __init__(self, detector, sequence):
        self.detector, self.sequence = detector, sequence
        self.done = {}
        self.times_ms = []

    def __call__(self, query: int, candidate: int, yaw_deg: float):
        """Verify query against candidate from a seed of ``yaw_deg`` (0: the identity)."""
        key = (int(query), int(candidate), float(yaw_deg))
        if key not in self.done:
            reference = self.detector.scans.get(int(candidate))
            if reference is None:
                reference = self.sequence[int(candidate)]
            result = self.detector.verifier.verify(self.sequence[int(query)], reference,
                                                   yaw_deg=float(yaw_deg))
            self.times_ms.append(1e3 * result.time_s)
            self.done[key] = result
        return self.done[key]


def icp_experiment(scoring: ScoringPass, prior: Ranking, truth: PairTruth, gt_poses,
                   verify: Verifications, config: EvaluationConfig, progress=True) -> dict:
    """
    Measure ICP's translation error from the identity vs the predicted yaw, on true loops.

    The pairs: each query's (b) choice when it is a true loop, at most ``max_icp`` of them
    evenly spread. The error is |t_icp - t_gt| of the query in the candidate's frame (m).
    """
    picks = [(k, int(prior.ranked[k][0])) for k, q in enumerate(scoring.queries)
             if len(prior.ranked[k])
             and truth.lookup(q, prior.ranked[k][:1])[0] > config.loop_overlap]
    if len(picks) > config.max_icp:
        picks = [picks[i] for i in np.linspace(0, len(picks) - 1, config.max_icp).astype(int)]
    rows = []
    for k, j in tqdm(picks, desc='icp seeds', unit='pair', disable=not progress):
        q = int(scoring.queries[k])
        yaw = float(scoring.yaws_deg[k][np.flatnonzero(scoring.candidates[k] == j)[0]])
        t_gt = relative_pose(gt_poses[j], gt_poses[q])[:3, 3]
        errors = [float(np.linalg.norm(verify(q, j, seed).pose[:3, 3] - t_gt))
                  for seed in (0.0, yaw)]
        rows.append((q, j, float(truth.lookup(q, [j])[0]), *errors))
    return {'pairs': np.array(rows, dtype=np.float64).reshape(-1, 5)}


def node_loops(scoring: ScoringPass, selector: SelectorConfig, verify_top: int,
               verify: Verifications, stamps, progress=True) -> list:
    """
    Find the loops the node would publish for the queries: gate, rank, yaw-seeded ICP.

    Per query, the gated candidates ranked as the selector does (with its min_overlap), the
    first ``verify_top`` verified until one is accepted. Returns [(query, candidate,
    LoopClosure)].
    """
    from overlapnet_ros.core.detection.loop_record import LoopClosure
    loops = []
    for k in tqdm(range(len(scoring.queries)), desc='verify', unit='query',
                  disable=not progress):
        q, cand, overlap = int(scoring.queries[k]), scoring.candidates[k], scoring.overlaps[k]
        dist = scoring.mahalanobis[k]
        gated = np.flatnonzero(dist <= selector.sigma)
        ranked = gated[rank_candidates(overlap[gated], dist[gated], selector.mode,
                                       selector.top_k, selector.min_overlap)]
        for position in ranked[:verify_top]:
            j, yaw = int(cand[position]), float(scoring.yaws_deg[k][position])
            result = verify(q, j, yaw)
            if result.accepted:
                loops.append((q, j, LoopClosure(
                    t_query=float(stamps[q]), t_match=float(stamps[j]),
                    overlap=float(overlap[position]), yaw_deg=yaw, fitness=result.fitness,
                    pose=result.pose, cov=result.covariance_ros)))
                break
    return loops


def optimise(scoring: ScoringPass, loops: list, stamps, config: PoseGraphConfig):
    """Feed odometry and loops (in stream order) to a PoseGraph; return it."""
    from overlapnet_ros.core.mapping.pose_graph import PoseGraph
    graph = PoseGraph(config)
    by_query = {}
    for q, _, loop in loops:
        by_query.setdefault(q, []).append(loop)
    for i in range(len(scoring.poses)):
        graph.add_odometry(float(stamps[i]), scoring.poses[i], scoring.pose_covariances_ros[i])
        for loop in by_query.get(i, []):
            graph.add_loop(loop)
    return graph


def detector_for_evaluation(detector_config, config: EvaluationConfig, queries, model=None):
    """
    Build the pipeline as the node does, set up for one scoring pass.

    keep_scores on; the protocol's exclude_recent; odometry internal (KISS-ICP) or none for
    'drift'; the projection takes the model's image size unless the config sets one; the
    selector is a ScoringSelector. Returns (detector, the DetectorConfig used).
    """
    from overlapnet_ros.core.network.checkpoint import default_weights_path, load_checkpoint
    from overlapnet_ros.core.detection.detector import DetectorConfig, LoopDetector
    detector_config = detector_config or DetectorConfig()
    if model is None:
        model = load_checkpoint(detector_config.weights or default_weights_path())
    data = detector_config.model_dump(mode='json')
    data['keep_scores'] = True
    data['selector']['exclude_recent'] = config.exclude_recent
    data['odometry']['source'] = 'internal' if config.odometry == 'internal' else 'none'
    if 'projection' not in detector_config.model_fields_set:
        data['projection'].update(height=model.config.height, width=model.config.width)
    used = DetectorConfig.model_validate(data)
    detector = LoopDetector(used, model=model)
    detector.selector = ScoringSelector(config.exclude_recent, queries, config.max_candidates)
    return detector, used


def prior_selector(detector_config) -> SelectorConfig:
    """Return the selector settings of (b): the configured ones, se3 gate if none is set."""
    selector = detector_config.selector
    return selector if selector.gate != 'none' else selector.model_copy(update={'gate': 'se3'})


def overlap_map_query(scoring: ScoringPass, gt_poses, radius_m: float) -> int | None:
    """Pick the query with the most candidates within ``radius_m`` (a revisit) to plot."""
    counts = [int((np.linalg.norm(gt_poses[c, :3, 3] - gt_poses[q, :3, 3], axis=1)
                   <= radius_m).sum()) for q, c in zip(scoring.queries, scoring.candidates)]
    return int(scoring.queries[int(np.argmax(counts))]) if counts else None


def evaluate_sequence(sequence, detector_config=None, config: EvaluationConfig | None = None,
                      model=None, out_dir=None) -> dict:
    """
    Run the whole protocol on a sequence with ground-truth ``poses``; return metrics.json.

    sequence: the dataset contract (``len``, ``[i]`` -> (N, 4) points, ``poses``,
    ``timestamps``). With ``out_dir``, also writes metrics.json, config.yaml, details.npz,
    the plots and report.md there. The returned dict is what metrics.json holds.
    """
    from overlapnet_ros.core.mapping.trajectory import ate_rmse
    from overlapnet_ros.eval.baselines import get_baseline
    from overlapnet_ros.eval.report import strict_json, write_outputs
    config = config or EvaluationConfig()
    if sequence.poses is None:
        raise ValueError('the sequence has no ground-truth poses (KITTI: poses.txt or --poses)')
    gt_poses, stamps = np.asarray(sequence.poses), np.asarray(sequence.timestamps)
    n_scans = len(sequence)
    queries = query_indices(n_scans, config.exclude_recent, config.query_stride)
    if not len(queries):
        raise ValueError(f'{n_scans} scans leave no query with exclude_recent '
                         f'{config.exclude_recent}')
    clock = {}
    tick = time.perf_counter()
    detector, used = detector_for_evaluation(detector_config, config, queries, model)
    baselines = {name: get_baseline(name, **config.baseline_options.get(name, {}))
                 for name in config.baselines}
    scoring = score_sequence(detector, sequence, queries, baselines, config.progress)
    if config.odometry == 'drift':
        scoring.poses, scoring.covariances = drift_odometry(gt_poses, config.drift)
        scoring.pose_covariances_ros = lie.world_to_ros(scoring.covariances, scoring.poses)
        del scoring.timings_ms['odometry']  # the pass ran none
    selector = prior_selector(used)
    add_prior(scoring, selector)
    clock['pipeline_s'] = time.perf_counter() - tick

    tick = time.perf_counter()
    n_1pct = max(1, math.ceil(0.01 * n_scans))
    n_keep = max(max(RECALL_N), n_1pct)
    rankings = rank_ours(scoring, selector, n_keep)
    for name, baseline in baselines.items():
        scoring.timings_ms[f'{name}_match'] = []
        rankings[name] = rank_baseline(baseline, scoring.descriptors[name], scoring, n_keep,
                                       scoring.timings_ms[f'{name}_match'])
    map_query = overlap_map_query(scoring, gt_poses, config.loop_radius_m)
    pairs = ground_truth_pairs(scoring, rankings, gt_poses, config.loop_radius_m, map_query)
    with tqdm(total=len(pairs), desc='ground truth', unit='pair',
              disable=not config.progress) as bar:
        overlaps = sequence_pair_overlaps(sequence, gt_poses, pairs, config.ground_truth,
                                          progress=bar.update, workers=config.workers)
    truth = PairTruth(pairs, overlaps, n_scans)
    clock['ground_truth_s'] = time.perf_counter() - tick

    n_values = list(RECALL_N) + [n_1pct]
    methods = {name: method_metrics(r, scoring, truth, config.loop_overlap, n_values)
               for name, r in rankings.items()}
    yaw_overlap, yaw_error = yaw_errors(scoring, truth, gt_poses, config.loop_overlap)

    tick = time.perf_counter()
    verify = Verifications(detector, sequence)
    icp = icp_experiment(scoring, rankings['ours_prior'], truth, gt_poses, verify, config,
                         config.progress)
    loops = node_loops(scoring, selector, used.verify_top, verify, stamps, config.progress)
    graph = optimise(scoring, loops, stamps, config.pose_graph)
    scoring.timings_ms['verify'] = verify.times_ms
    clock['icp_and_pose_graph_s'] = time.perf_counter() - tick

    optimised = graph.poses()
    loop_truth = np.array([truth.lookup(q, [j])[0] for q, j, _ in loops])
    metrics = {
        'sequence': {'scans': n_scans, 'queries': int(len(queries)),
                     'database_1pct': n_1pct, 'exclude_recent': config.exclude_recent,
                     'query_stride': config.query_stride,
                     'max_candidates': config.max_candidates,
                     'ground_truth_pairs': int(len(pairs)),
                     'true_loop_pairs': int((overlaps > config.loop_overlap).sum())},
        'methods': {name: _method_entry(m, n_1pct) for name, m in methods.items()},
        'prior_gate': gate_diagnostics(scoring, truth, selector, config.loop_overlap),
        'yaw_error_deg': yaw_summary(yaw_overlap, yaw_error),
        'icp_error_m': icp_summary(icp['pairs']),
        'ate_m': {'odometry': ate_rmse(scoring.poses, gt_poses),
                  'pose_graph': ate_rmse(optimised, gt_poses),
                  'odometry_source': config.odometry},
        'loops': {'verified': len(loops), 'true': int(np.sum(loop_truth > config.loop_overlap)),
                  'in_graph': graph.stats.loops_added,
                  'rejected_by_graph': graph.stats.loops_rejected},
        'runtime_ms': runtime_summary(_with_gated_heads(scoring, selector)),
        'wall_time_s': {k: round(v, 2) for k, v in clock.items()},
        'config': {'detector': used.model_dump(mode='json'),
                   'evaluation': config.model_dump(mode='json'),
                   'prior_selector': selector.model_dump(mode='json')},
    }
    metrics = strict_json(metrics)
    if out_dir is not None:
        write_outputs(out_dir, metrics, methods, scoring, truth, gt_poses, optimised, loops,
                      (yaw_overlap, yaw_error), icp['pairs'], map_query)
    return metrics


def _method_entry(m: dict, n_1pct: int) -> dict:
    recall = m['recall_at_n']
    return {'auc': m['auc'], 'f1max': m['f1max'], 'recall_at_1': recall[0],
            'recall_at_1pct': recall[-1], 'recall_at_n': recall[:-1],
            'f1max_threshold': m['f1max_threshold'], 'f1max_precision': m['f1max_precision'],
            'f1max_recall': m['f1max_recall'], 'n_queries': m['n_queries'],
            'n_predicted': m['n_predicted'], 'n_with_loop': m['n_with_loop'],
            'one_percent_n': n_1pct}


def _with_gated_heads(scoring: ScoringPass, selector: SelectorConfig) -> dict:
    """Add the head time the node would spend on the gated candidates (estimated)."""
    timings = dict(scoring.timings_ms)
    per_candidate = np.median(timings['heads_per_candidate']) if timings.get(
        'heads_per_candidate') else np.nan
    gated = [int((d <= selector.sigma).sum()) for d in scoring.mahalanobis]
    timings['heads_no_prior'] = timings.pop('heads')
    timings['heads_gated_estimate'] = [per_candidate * g for g in gated]
    return timings
