"""
The offline evaluation of loop-closure detection by the paper's protocol (Sec. IV).

``EvaluationPipeline(sequence, detector_config, config).run()`` makes one pass of the
detector pipeline (``core.detection.detector.LoopDetector``, the object the node runs) over
a sequence with ground-truth poses, scoring every query against every candidate (the scans
older than ``exclude_recent``), so that the same head evaluations serve both:

- (a) ``ours_no_prior``: no odometry prior, the best predicted overlap per query;
- (b) ``ours_prior``: the 3-sigma Mahalanobis gate of the propagated odometry covariance,
  computed from the pass's odometry with the selector's own gate function, then
  CovNearestOfTop10 (``selector.rank_candidates``) among the gated candidates;
- with a descriptor head, (c) ``ours_descriptor``: the global descriptor alone (cosine), and
  (d) ``ours_two_stage``: the descriptor's top ``descriptor_top_k`` ranked by overlap, as
  the detector searches without a prior;
- ``ours_no_prior_icp`` and ``ours_two_stage_icp``: the loop the node publishes from (a)
  and (d), the detector's yaw-seeded ICP on the best ``verify_top`` until one is accepted
  (``eval.loops.published_ranking``).

The baselines (Scan Context, M2DP, range histogram) describe the same scans in the same pass
and rank the same candidates; other models (``compare``, e.g. geometry only vs all cues)
get their own pass over the same queries and candidates (``eval.compare``). Ground-truth
overlap (eq. 3) is computed only for the pairs that matter (``truth.ground_truth_pairs``).
Then ICP seeded with the predicted yaw vs the identity, the pose graph fed with the loops
the node would have verified, and ATE. Each step lives in its own module: scoring, drift,
ranking, truth, accuracy, icp, loops, compare; this one orders them and assembles
metrics.json.
"""

import math
import time

import numpy as np
from overlapnet_ros.core.geometry import lie
from overlapnet_ros.eval import accuracy
from overlapnet_ros.eval.compare import compared_rankings, overlap_error, score_compared
from overlapnet_ros.eval.config import EvaluationConfig
from overlapnet_ros.eval.drift import drift_odometry
from overlapnet_ros.eval.icp import icp_experiment, Verifications
from overlapnet_ros.eval.loops import node_loops, optimise, published_ranking
from overlapnet_ros.eval.metrics import icp_summary, RECALL_N, runtime_summary, yaw_summary
from overlapnet_ros.eval.ranking import (add_prior, gated_positions, prior_selector,
                                         rank_baseline, rank_ours, rank_two_stage,
                                         two_stage_k)
from overlapnet_ros.eval.scoring import detector_for_evaluation, query_indices, score_sequence
from overlapnet_ros.eval.truth import compute_truth, ground_truth_pairs, overlap_map_query


class EvaluationPipeline:
    """
    One evaluation run: a sequence with ground truth, the detector's and the protocol's config.

    sequence: the dataset contract (``len``, ``[i]`` -> (N, 4) points, ``poses``,
    ``timestamps``). ``run()`` returns what metrics.json holds and, with ``out_dir``, writes
    metrics.json, config.yaml, details.npz, the plots and report.md there.
    """

    def __init__(self, sequence, detector_config=None, config: EvaluationConfig | None = None,
                 model=None, out_dir=None):
        self.config = config or EvaluationConfig()
        if sequence.poses is None:
            raise ValueError('the sequence has no ground-truth poses (KITTI: poses.txt or '
                             '--poses)')
        self.sequence, self.detector_config, self.model = sequence, detector_config, model
        self.out_dir = out_dir
        self.gt_poses = np.asarray(sequence.poses)
        self.stamps = np.asarray(sequence.timestamps)
        self.n_scans = len(sequence)
        self.queries = query_indices(self.n_scans, self.config.exclude_recent,
                                     self.config.query_stride)
        if not len(self.queries):
            raise ValueError(f'{self.n_scans} scans leave no query with exclude_recent '
                             f'{self.config.exclude_recent}')
        self.n_1pct = max(1, math.ceil(0.01 * self.n_scans))
        self.clock = {}

    def run(self) -> dict:
        """Score, rank, look up ground truth, verify; return (and write) the metrics."""
        self._score()
        self._rank_and_ground_truth()
        self._publish()
        self._accuracy()
        self._verify_and_optimise()
        metrics = self._metrics()
        if self.out_dir is not None:
            self._write(metrics)
        return metrics

    def _score(self):
        """Run the pipeline pass; swap in the drift odometry if asked; add the prior distances."""
        from overlapnet_ros.eval.baselines import get_baseline
        config, tick = self.config, time.perf_counter()
        self.detector, self.used = detector_for_evaluation(self.detector_config, config,
                                                           self.queries, self.model)
        self.baselines = {name: get_baseline(name, **config.baseline_options.get(name, {}))
                          for name in config.baselines}
        scoring = score_sequence(self.detector, self.sequence, self.queries, self.baselines,
                                 config.progress)
        if config.odometry == 'drift':
            scoring.poses, scoring.covariances = drift_odometry(self.gt_poses, config.drift)
            scoring.pose_covariances_ros = lie.world_to_ros(scoring.covariances, scoring.poses)
            del scoring.timings_ms['odometry']  # the pass ran none
        self.selector = prior_selector(self.used)
        add_prior(scoring, self.selector)
        self.scoring = scoring
        self.compared = score_compared(self) if config.compare else {}
        self.clock['pipeline_s'] = time.perf_counter() - tick

    def _rank_and_ground_truth(self):
        """Every method's ranking, then GT overlaps of the pairs the metrics need."""
        scoring, config, tick = self.scoring, self.config, time.perf_counter()
        n_keep = max(max(RECALL_N), self.n_1pct)
        self.rankings = rank_ours(scoring, self.selector, n_keep)
        if scoring.model_descriptors is not None:  # a model with a descriptor head
            scoring.timings_ms['descriptor_search'] = []
            self.rankings.update(rank_two_stage(
                scoring, two_stage_k(self.used.selector), n_keep,
                scoring.timings_ms['descriptor_search'], self.used.selector.descriptor_weight))
        self.rankings.update(compared_rankings(self.compared, self.selector, n_keep,
                                               self.used.selector))
        for name, baseline in self.baselines.items():
            scoring.timings_ms[f'{name}_match'] = []
            self.rankings[name] = rank_baseline(baseline, scoring.descriptors[name], scoring,
                                                n_keep, scoring.timings_ms[f'{name}_match'])
        self.map_query = overlap_map_query(scoring, self.gt_poses, config.loop_radius_m)
        pairs = ground_truth_pairs(scoring, self.rankings, self.gt_poses, config.loop_radius_m,
                                   self.map_query)
        self.truth = compute_truth(self.sequence, self.gt_poses, pairs, config)
        self.clock['ground_truth_s'] = time.perf_counter() - tick

    def _publish(self):
        """Add the loops the node publishes without a prior: ICP on (a) and (d)'s best."""
        tick = time.perf_counter()
        self.verify = Verifications(self.detector, self.sequence)
        for name, stage in (('ours_no_prior', 'icp_no_prior'),
                            ('ours_two_stage', 'icp_two_stage')):
            if name in self.rankings:
                self.scoring.timings_ms[stage] = []
                self.rankings[f'{name}_icp'] = published_ranking(
                    self.rankings[name], self.scoring, self.used.selector,
                    self.used.verify_top, self.verify, self.stamps,
                    self.scoring.timings_ms[stage])
        self.clock['published_icp_s'] = time.perf_counter() - tick

    def _accuracy(self):
        """Per-method PR / recall numbers and the yaw errors of the true loops."""
        n_values = list(RECALL_N) + [self.n_1pct]
        self.methods = {name: accuracy.method_metrics(r, self.scoring, self.truth,
                                                      self.config.loop_overlap, n_values)
                        for name, r in self.rankings.items()}
        self.yaw = accuracy.yaw_errors(self.scoring, self.truth, self.gt_poses,
                                       self.config.loop_overlap)
        self.models = {'main': {'weights': str(self.used.weights or 'default'),
                                'channels': list(self.detector.model_config.channels),
                                'yaw_error_deg': yaw_summary(*self.yaw),
                                'overlap_error': overlap_error(self.scoring, self.truth)}}
        for name, scoring in self.compared.items():
            self.models[name] = {
                'weights': self.config.compare[name],
                'channels': list(scoring.channels),
                'yaw_error_deg': yaw_summary(*accuracy.yaw_errors(
                    scoring, self.truth, self.gt_poses, self.config.loop_overlap)),
                'overlap_error': overlap_error(scoring, self.truth)}

    def _verify_and_optimise(self):
        """Run the ICP seed experiment, find the node's loops, optimise the pose graph."""
        config, tick, verify = self.config, time.perf_counter(), self.verify
        self.icp = icp_experiment(self.scoring, self.rankings['ours_prior'], self.truth,
                                  self.gt_poses, verify, config, config.progress)
        self.loops = node_loops(self.scoring, self.selector, self.used.verify_top, verify,
                                self.stamps, config.progress)
        self.graph = optimise(self.scoring, self.loops, self.stamps, config.pose_graph)
        self.optimised = self.graph.poses()
        self.scoring.timings_ms['verify'] = verify.times_ms
        self.clock['icp_and_pose_graph_s'] = time.perf_counter() - tick

    def _metrics(self) -> dict:
        """Assemble metrics.json (strict JSON: NaN and inf become null)."""
        from overlapnet_ros.core.mapping.trajectory import ate_rmse
        from overlapnet_ros.eval.report import strict_json
        config, scoring, truth, graph = self.config, self.scoring, self.truth, self.graph
        loop_truth = np.array([truth.lookup(q, [j])[0] for q, j, _ in self.loops])
        return strict_json({
            'sequence': {'scans': self.n_scans, 'queries': int(len(self.queries)),
                         'database_1pct': self.n_1pct, 'exclude_recent': config.exclude_recent,
                         'query_stride': config.query_stride,
                         'max_candidates': config.max_candidates,
                         'ground_truth_pairs': int(len(truth.pairs)),
                         'true_loop_pairs': int((truth.values > config.loop_overlap).sum())},
            'methods': {name: accuracy.method_entry(m, self.n_1pct)
                        for name, m in self.methods.items()},
            'prior_gate': accuracy.gate_diagnostics(scoring, truth, self.selector,
                                                    config.loop_overlap),
            'yaw_error_deg': yaw_summary(*self.yaw),
            'models': self.models,
            'icp_error_m': icp_summary(self.icp['pairs']),
            'ate_m': {'odometry': ate_rmse(scoring.poses, self.gt_poses),
                      'pose_graph': ate_rmse(self.optimised, self.gt_poses),
                      'odometry_source': config.odometry},
            'loops': {'verified': len(self.loops),
                      'true': int(np.sum(loop_truth > config.loop_overlap)),
                      'in_graph': graph.stats.loops_added,
                      'rejected_by_graph': graph.stats.loops_rejected},
            'runtime_ms': runtime_summary(self._timings_with_gated_heads()),
            'wall_time_s': {k: round(v, 2) for k, v in self.clock.items()},
            'config': {'detector': self.used.model_dump(mode='json'),
                       'evaluation': config.model_dump(mode='json'),
                       'prior_selector': self.selector.model_dump(mode='json')},
        })

    def _timings_with_gated_heads(self) -> dict:
        """Add the head time the node would spend on the gated candidates (estimated)."""
        timings = dict(self.scoring.timings_ms)
        per_candidate = (np.median(timings['heads_per_candidate'])
                         if timings.get('heads_per_candidate') else np.nan)
        gated = [len(gated_positions(self.scoring, k, self.selector))
                 for k in range(len(self.scoring.queries))]
        timings['heads_no_prior'] = timings.pop('heads')
        timings['heads_gated_estimate'] = [per_candidate * g for g in gated]
        if 'descriptor_search' in timings:  # the two-stage search scores only the top k
            k = two_stage_k(self.used.selector)
            timings['heads_two_stage_estimate'] = [
                per_candidate * min(k, len(c)) for c in self.scoring.candidates]
        return timings

    def _write(self, metrics: dict):
        from overlapnet_ros.eval.report import write_outputs
        write_outputs(self.out_dir, metrics, self.methods, self.scoring, self.truth,
                      self.gt_poses, self.optimised, self.loops, self.yaw, self.icp['pairs'],
                      self.map_query)


def evaluate_sequence(sequence, detector_config=None, config: EvaluationConfig | None = None,
                      model=None, out_dir=None) -> dict:
    """
    Run the whole protocol on a sequence with ground-truth ``poses``; return metrics.json.

    sequence: the dataset contract (``len``, ``[i]`` -> (N, 4) points, ``poses``,
    ``timestamps``). With ``out_dir``, also writes metrics.json, config.yaml, details.npz,
    the plots and report.md there. The returned dict is what metrics.json holds.
    """
    return EvaluationPipeline(sequence, detector_config, config, model, out_dir).run()
