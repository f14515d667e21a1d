"""
The evaluation pipeline: its steps on constructed cases with known answers, then real runs.

The constructed cases (seconds): scans on a path whose ground-truth overlap is a known
function of distance, so an oracle scorer must score AUC 1 / recall@1 1 and an inverted one
AUC 0; the drift simulator against Monte Carlo; the prior gate on a calibrated drift; the
node's loop decision with a scripted verifier. The real runs (``overlapnet evaluate`` on a
small simulated loop with random weights, the KITTI sample, ``sim:SEED``) check what the
wiring promises: the baselines find the revisits, metrics.json agrees with details.npz and
with a direct ground-truth computation, the drift is the configured one.
"""

import json

import numpy as np
from overlapnet_ros.cli import main
from overlapnet_ros.cli.evaluate import load_configs
from overlapnet_ros.core.detection.selector import SelectorConfig
from overlapnet_ros.core.detection.verification import Verification
from overlapnet_ros.core.geometry import lie
from overlapnet_ros.eval.accuracy import gate_diagnostics, method_entry, method_metrics
from overlapnet_ros.eval.config import DriftConfig, EvaluationConfig
from overlapnet_ros.eval.drift import drift_odometry
from overlapnet_ros.eval.icp import icp_experiment
from overlapnet_ros.eval.loops import node_loops, published_ranking
from overlapnet_ros.eval.ranking import add_prior, rank_baseline, rank_ours, Ranking
from overlapnet_ros.eval.scoring import ScoringPass, ScoringSelector
from overlapnet_ros.eval.truth import ground_truth_pairs, PairTruth
import pytest
from scipy.stats import chi2
import yaml

# the two-stage methods: the checkpoints here have a descriptor head (ModelConfig's default)
METHODS = ('ours_no_prior', 'ours_prior', 'ours_descriptor', 'ours_two_stage',
           'ours_no_prior_icp', 'ours_two_stage_icp', 'scan_context', 'm2dp', 'histogram')
PLOTS = ('pr_curves.png', 'recall_at_n.png', 'overlap_map.png', 'trajectories.png',
         'yaw_error.png', 'icp_error.png')
LOOP_OVERLAP = 0.3


# --- Constructed cases -------------------------------------------------------------------

def _out_and_back(n=60, spacing_m=2.0):
    """
    Drive n/2 scans out along x, then back on a line 1 m to the side: (n, 4, 4) poses.

    Out: scan k at x = 2k m; back: scan n/2 + k at x = 2 (n/2 - 1 - k) + 0.5, y = 1, about
    1.1 m from scan n/2 - 1 - k, so the way back revisits every scan of the way out.
    """
    half = n // 2
    x = np.r_[spacing_m * np.arange(half), spacing_m * (half - 1 - np.arange(half)) + 0.5]
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, 0, 3], poses[half:, 1, 3] = x, 1.0
    return poses


def _overlap_of_distance(d_m):
    """Return the constructed world's GT overlap: 1 at the same place, 0 from 20 m."""
    return np.clip(1.0 - np.asarray(d_m) / 20.0, 0.0, 1.0)


def _scoring(poses, queries, exclude_recent, scorer):
    """Make a ScoringPass whose head overlaps are ``scorer(GT overlap)`` of each older scan."""
    candidates, overlaps = [], []
    for q in queries:
        cand = np.arange(q - exclude_recent, dtype=np.int64)
        gt = _overlap_of_distance(np.linalg.norm(poses[cand, :3, 3] - poses[q, :3, 3],
                                                 axis=1))
        candidates.append(cand)
        overlaps.append(scorer(gt))
    zeros = [np.zeros(len(c)) for c in candidates]
    n = len(poses)
    return ScoringPass(np.asarray(queries, np.int64), candidates, overlaps, zeros, poses,
                       np.zeros((n, 6, 6)), np.zeros((n, 6, 6)),
                       {'position': poses[:, :3, 3]}, mahalanobis=[z + 1.0 for z in zeros])


def _truth(scoring, rankings, poses, radius_m=20.0):
    """Build the PairTruth the pipeline would: its pair list, the world's overlaps."""
    pairs = ground_truth_pairs(scoring, rankings, poses, radius_m)
    d = np.linalg.norm(poses[pairs[:, 0], :3, 3] - poses[pairs[:, 1], :3, 3], axis=1)
    return PairTruth(pairs, _overlap_of_distance(d), len(poses))


class _EuclideanBaseline:
    """A baseline whose descriptor is the GT position: it ranks by true distance."""

    def distances(self, query, candidates):
        return np.linalg.norm(candidates - query, axis=1)


def _entries(scorer, mode='best_overlap'):
    """Rank and score every method on the out-and-back drive; metrics.json entries by name."""
    poses = _out_and_back()
    queries = np.arange(11, 60)
    scoring = _scoring(poses, queries, 10, scorer)
    selector = SelectorConfig(gate='se3', mode=mode)
    rankings = rank_ours(scoring, selector, n_keep=25)
    rankings['oracle_baseline'] = rank_baseline(_EuclideanBaseline(),
                                                scoring.descriptors['position'], scoring, 25,
                                                [])
    truth = _truth(scoring, rankings, poses)
    n_values = [1, 5, 25, 1]
    return {name: method_entry(method_metrics(r, scoring, truth, LOOP_OVERLAP, n_values), 1)
            for name, r in rankings.items()}, scoring, truth


def _queries_with_a_loop(scoring):
    """Count by brute force the queries with a candidate above the loop overlap."""
    poses = scoring.poses
    return sum(bool((_overlap_of_distance(np.linalg.norm(
        poses[c, :3, 3] - poses[q, :3, 3], axis=1)) > LOOP_OVERLAP).any())
        for q, c in zip(scoring.queries, scoring.candidates))


def test_an_oracle_scorer_is_perfect_and_an_inverted_one_hopeless():
    entries, scoring, _ = _entries(lambda gt: gt)
    # The way out (queries 11..29) and the first of the way back have no candidate within
    # 14 m (GT overlap 0.3); the rest of the way back has: mixed data, 28 of 49 queries.
    n_loop = _queries_with_a_loop(scoring)
    assert 0 < n_loop < len(scoring.queries)
    for name in ('ours_no_prior', 'ours_prior', 'oracle_baseline'):
        m = entries[name]
        assert m['n_with_loop'] == n_loop, name
        assert (m['auc'], m['f1max'], m['recall_at_1']) == pytest.approx((1, 1, 1)), name
    # The best F1 is where the loops end: the threshold is the weakest loop's overlap.
    assert entries['ours_no_prior']['f1max_threshold'] > LOOP_OVERLAP
    inverted, _, _ = _entries(lambda gt: 1.0 - gt)
    for name in ('ours_no_prior', 'ours_prior'):
        m = inverted[name]
        # Its best candidate is always the farthest, never a loop: precision 0 throughout.
        assert m['auc'] == 0.0 and m['f1max'] == 0.0 and m['recall_at_1'] == 0.0, name
        assert m['n_with_loop'] == n_loop and m['recall_at_n'][2] < 1.0


def test_a_partly_informative_scorer_scores_between():
    # An oracle for queries 45.. (35+ candidates), inverted before: of the 28 queries with
    # a loop, the 15 from 45 on choose one, the 13 before never do.
    def scorer(gt):
        return gt if len(gt) >= 35 else 1.0 - gt
    entries, scoring, _ = _entries(scorer)
    m = entries['ours_no_prior']
    assert m['n_with_loop'] == _queries_with_a_loop(scoring) == 28
    assert m['recall_at_1'] == pytest.approx(15 / 28)
    assert 0.0 < m['recall_at_1'] < 1.0 and 0.0 < m['auc'] < 1.0


def test_prior_ranking_gates_then_takes_the_nearest_of_the_top_k():
    poses = _out_and_back(n=20)
    scoring = _scoring(poses, [15], 10, lambda gt: gt)
    # Candidates 0..4: 3 has no distance (NaN) and 4 is outside the gate.
    scoring.overlaps[0] = np.array([0.9, 0.8, 0.7, 0.6, 0.95])
    scoring.mahalanobis[0] = np.array([2.0, 0.5, 1.0, np.nan, 4.0])
    selector = SelectorConfig(top_k=2)  # position gate at 0.997: radius 3.73
    rankings = rank_ours(scoring, selector, n_keep=5)
    np.testing.assert_array_equal(rankings['ours_no_prior'].ranked[0], [4, 0, 1, 2, 3])
    # Gated: 0, 1, 2 (NaN and 4.0 are out); top 2 by overlap (0, 1) by distance, then 2.
    np.testing.assert_array_equal(rankings['ours_prior'].ranked[0], [1, 0, 2])
    # Scored against every candidate, as the other methods are.
    np.testing.assert_array_equal(rankings['ours_prior'].eligible[0], [0, 1, 2, 3, 4])
    assert rankings['ours_prior'].scores[0] == 0.8


def test_two_stage_ranking_takes_the_descriptor_top_k_by_overlap_and_the_weight():
    from overlapnet_ros.eval.ranking import rank_two_stage
    poses = _out_and_back(n=20)
    scoring = _scoring(poses, [15], 10, lambda gt: gt)
    scoring.overlaps[0] = np.array([0.9, 0.8, 0.7, 0.6, 0.95])
    # descriptors: the query (15) is most like candidates 2, 1, 3, then 0, 4
    d = np.zeros((20, 2))
    d[:, 0] = 1.0
    d[15] = [1.0, 0.0]
    for scan, angle in zip(range(5), (1.0, 0.3, 0.1, 0.5, 1.4)):
        d[scan] = [np.cos(angle), np.sin(angle)]
    scoring.model_descriptors = d
    times = []
    rankings = rank_two_stage(scoring, k=3, n_keep=5, timings=times)
    np.testing.assert_array_equal(rankings['ours_descriptor'].ranked[0], [2, 1, 3, 0, 4])
    # the top 3 by the descriptor (2, 1, 3) ordered by overlap, then the rest by descriptor
    np.testing.assert_array_equal(rankings['ours_two_stage'].ranked[0], [1, 2, 3, 0, 4])
    assert rankings['ours_two_stage'].scores[0] == 0.8
    assert rankings['ours_descriptor'].scores[0] == pytest.approx(np.cos(0.1))
    assert len(times) == 1
    # with a descriptor weight: overlap + 5 x cosine puts 2 (0.7 + 4.98) before 1 (0.8 + 4.78)
    fused = rank_two_stage(scoring, k=3, n_keep=5, timings=[], descriptor_weight=5.0)
    np.testing.assert_array_equal(fused['ours_two_stage'].ranked[0], [2, 1, 3, 0, 4])
    assert fused['ours_two_stage'].scores[0] == 0.7  # the score stays the overlap
    # the prior method ranks the gated candidates as the node does: the weight counts too
    scoring.mahalanobis = [np.zeros(5)]
    by_overlap = SelectorConfig(mode='best_overlap', descriptor_weight=0.0)
    assert list(rank_ours(scoring, by_overlap, 5)['ours_prior'].ranked[0]) == [4, 0, 1, 2, 3]
    weighed = by_overlap.model_copy(update={'descriptor_weight': 5.0})
    assert list(rank_ours(scoring, weighed, 5)['ours_prior'].ranked[0]) == [2, 1, 3, 0, 4]


def test_a_true_loop_outside_the_gate_is_a_miss_of_the_prior_method():
    """
    Fair scoring: the prior method's recall counts every query with a true loop.

    Out and back: queries 45 and 55 have true loops. The gate keeps query 45's (distance 1)
    but not query 55's (every distance 9): 55 stays in the denominator as a miss, so the
    prior method's recall@1 is 1/2 over the same 2 queries as the method without prior.
    """
    poses = _out_and_back()
    scoring = _scoring(poses, [45, 55], 10, lambda gt: gt)
    scoring.mahalanobis[1] = np.full(len(scoring.candidates[1]), 9.0)
    selector = SelectorConfig()
    rankings = rank_ours(scoring, selector, n_keep=25)
    truth = _truth(scoring, rankings, poses)
    metrics = {name: method_metrics(r, scoring, truth, LOOP_OVERLAP, [1, 25])
               for name, r in rankings.items()}
    prior, no_prior = metrics['ours_prior'], metrics['ours_no_prior']
    assert no_prior['n_with_loop'] == prior['n_with_loop'] == 2
    assert no_prior['recall_at_n'] == [1.0, 1.0]
    assert prior['recall_at_n'] == [0.5, 0.5]
    assert np.isnan(prior['scores'][1])  # nothing inside the gate: no prediction
    assert prior['auc'] < no_prior['auc'] == 1.0
    diagnostics = gate_diagnostics(scoring, truth, selector, LOOP_OVERLAP)
    assert (diagnostics['queries_with_loop'], diagnostics['queries_keeping_a_loop']) == (2, 1)


def test_ground_truth_pairs_cover_the_near_and_every_ranked_candidate():
    poses = _out_and_back()
    scoring = _scoring(poses, [45, 59], 10, lambda gt: gt)
    ranked = Ranking([np.array([0, 3]), np.array([1])], np.zeros(2), [])
    pairs = ground_truth_pairs(scoring, {'a': ranked}, poses, radius_m=5.0, extra_query=59)
    near_45 = np.flatnonzero(np.linalg.norm(poses[:35, :3, 3] - poses[45, :3, 3],
                                            axis=1) <= 5.0)
    expected = [(45, j) for j in sorted(set(near_45) | {0, 3})] + [(59, j) for j in range(49)]
    np.testing.assert_array_equal(pairs, expected)


def test_pair_truth_lookup():
    truth = PairTruth(np.array([[5, 1], [3, 0], [5, 2]]), np.array([0.4, 0.9, 0.1]), 6)
    np.testing.assert_allclose(truth.lookup(5, [2, 1, 0]), [0.1, 0.4, np.nan])
    np.testing.assert_allclose(truth.lookup(3, [0]), [0.9])
    assert np.isnan(truth.lookup(4, [0, 1, 2])).all()  # a query without computed pairs
    assert np.isnan(truth.lookup(5, [5])).all()  # past the last key
    assert truth.lookup(5, np.zeros(0, int)).shape == (0,)
    assert np.isnan(PairTruth(np.zeros((0, 2), int), np.zeros(0), 6).lookup(1, [0])).all()


def test_scoring_selector_thins_the_database_and_skips_non_queries():
    from overlapnet_ros.core.detection.feature_cache import FeatureCache
    cache = FeatureCache((2, 3))
    for i in range(50):
        cache.append(0.1 * i, np.zeros((2, 3)), scan_index=i)
    selector = ScoringSelector(exclude_recent=10, queries=[45, 30], max_candidates=12)
    rows = selector.gate(cache, 45).rows
    # 35 eligible scans (0..34) thinned by a stride of ceil(35 / 12) = 3, oldest first.
    np.testing.assert_array_equal(cache.scan_indices[rows], np.arange(0, 35, 3))
    np.testing.assert_array_equal(cache.scan_indices[selector.gate(cache, 30).rows],
                                  np.arange(0, 20, 2))
    assert len(selector.gate(cache, 40).rows) == 0  # not a query: no head evaluations
    assert len(selector.rank(np.ones(3))) == 0  # and the pass verifies nothing
    assert len(ScoringSelector(10, [45]).gate(cache, 45).rows) == 35


def test_drift_covariance_matches_the_spread_of_the_drift():
    # 500 drives of 60 one-metre steps with a turn: the final error, in the left (world)
    # perturbation the cumulative covariance describes, whitened by the reported
    # covariance, must have identity covariance (Wishart spread at n=500: about +-25 %).
    step = lie.exp(np.array([1.0, 0.0, 0.0, 0.0, 0.0, 0.01]))
    gt = np.stack([np.linalg.matrix_power(step, k) for k in range(61)])
    errors = []
    for seed in range(500):
        poses, covs = drift_odometry(gt, DriftConfig(seed=seed))
        errors.append(lie.log(poses[-1] @ lie.inverse(gt[-1])))
    errors = np.array(errors)
    whitened = np.linalg.solve(np.linalg.cholesky(covs[-1]), errors.T).T
    assert np.abs(whitened.mean(0)).max() < 0.2  # unbiased
    eig = np.linalg.eigvalsh(np.cov(whitened.T))
    assert 0.7 < eig.min() and eig.max() < 1.3, eig
    np.testing.assert_allclose(errors.std(0), np.sqrt(np.diag(covs[-1])), rtol=0.15)
    poses, _ = drift_odometry(gt, DriftConfig(seed=0, translation_per_m=0.0,
                                              rotation_rad_per_m=0.0))
    assert np.abs(poses[-1] - gt[-1]).max() < 0.2  # only the floor (1 mm, 0.1 mrad) remains


def _two_laps(n_lap=60, radius_m=10.0):
    """Two laps of a circle: scan k + n_lap is exactly at scan k."""
    angle = 2 * np.pi * np.arange(2 * n_lap) / n_lap
    xi = np.zeros((len(angle), 6))
    xi[:, 5] = angle
    poses = lie.exp(xi)
    poses[:, 0, 3], poses[:, 1, 3] = radius_m * np.sin(angle), radius_m * (1 - np.cos(angle))
    return poses


@pytest.mark.parametrize('gate, dof', [('se3', 6), ('position', 3)])
def test_the_prior_gate_keeps_true_loops_at_the_calibrated_rate(gate, dof):
    # Drift odometry on two laps; the second lap's revisit of the exact same place is
    # inside the gate with its probability (0.9 here: chi-square radius 3.26 for se3, 2.50
    # for position; without a place extent), and half a lap away (20 m) never is.
    n_lap, queries = 60, np.array([95, 105, 119])
    gt = _two_laps(n_lap)
    selector = SelectorConfig(gate=gate, gate_probability=0.9, place_radius_m=0.0)
    assert selector.gate_radius == pytest.approx(np.sqrt(chi2.ppf(0.9, dof)))
    loop_d, far_d, kept = [], [], 0
    for seed in range(100):
        poses, covs = drift_odometry(gt, DriftConfig(seed=seed, translation_per_m=0.02,
                                                     rotation_rad_per_m=2e-3))
        cands = [np.arange(q - 50) for q in queries]
        scoring = ScoringPass(queries, cands, [np.zeros(len(c)) for c in cands],
                              [np.zeros(len(c)) for c in cands], poses, covs, None, {})
        add_prior(scoring, selector)
        loop_d += [d[q - n_lap] for q, d in zip(queries, scoring.mahalanobis)]
        far_d += [d[q - n_lap - n_lap // 2] for q, d in zip(queries, scoring.mahalanobis)]
        truth = PairTruth(np.stack([queries, queries - n_lap], 1), np.ones(len(queries)),
                          len(gt))
        diagnostics = gate_diagnostics(scoring, truth, selector, LOOP_OVERLAP)
        assert diagnostics['queries_with_loop'] == len(queries)
        kept += diagnostics['queries_keeping_a_loop']
    loop_d = np.array(loop_d)
    assert np.mean(loop_d ** 2) == pytest.approx(dof, rel=0.15)
    assert np.mean(loop_d <= selector.gate_radius) == pytest.approx(0.9, abs=0.06)
    assert kept == int((loop_d <= selector.gate_radius).sum())
    assert np.min(far_d) > selector.gate_radius


class _ScriptedVerifier:
    """Accept the listed (query, candidate) pairs; record every call."""

    def __init__(self, accept):
        self.accept, self.calls = set(accept), []

    def __call__(self, query, candidate, yaw_deg):
        self.calls.append((query, candidate, yaw_deg))
        pose = np.eye(4)
        pose[0, 3] = candidate  # recognisable
        return Verification((query, candidate) in self.accept, pose, 0.9, 0.1,
                            np.eye(6) * 1e-2, 'scripted')


def _three_queries(third_overlaps, **kwargs):
    """Return queries 20, 30, 35 of a 40-scan drive over candidates 0-4, and its stamps."""
    n, cand = 40, np.array([0, 1, 2, 3, 4])
    return ScoringPass(
        np.array([20, 30, 35]), [cand] * 3,
        [np.array([0.9, 0.8, 0.2, 0.7, 0.95]), np.array([0.9, 0.8, 0.6, 0.1, 0.0]),
         np.array(third_overlaps)],
        [np.array([10.0, 20.0, 30.0, 40.0, 50.0])] * 3, np.tile(np.eye(4), (n, 1, 1)),
        np.zeros((n, 6, 6)), np.zeros((n, 6, 6)), {}, **kwargs), 0.5 * np.arange(n)


def test_node_loops_verify_the_ranked_gated_candidates_until_one_is_accepted():
    scoring, stamps = _three_queries(
        [0.9, 0.8, 0.7, 0.6, 0.5],
        mahalanobis=[np.array([1.0, 1.0, 1.0, 1.0, 5.0]), np.ones(5), np.ones(5)])
    # 20: candidate 4 (best overlap) is outside the gate, 0 is rejected, 1 accepted.
    # 30: only 2 would be accepted, but it is third and verify_top is 2: no loop.
    # 35: the first one tried is accepted; nothing else is verified.
    verify = _ScriptedVerifier({(20, 1), (20, 4), (30, 2), (35, 0), (35, 1)})
    selector = SelectorConfig(mode='best_overlap', min_overlap=0.3)  # radius 3.73
    loops = node_loops(scoring, selector, 2, verify, stamps, progress=False)
    assert [(q, j) for q, j, _ in loops] == [(20, 1), (35, 0)]
    assert [c[:2] for c in verify.calls] == [(20, 0), (20, 1), (30, 0), (30, 1), (35, 0)]
    assert verify.calls[1][2] == 20.0  # seeded with the head's yaw of that candidate
    loop = loops[0][2]
    # The record's yaw is the query in the match's frame: the heads' yaw negated.
    assert (loop.t_query, loop.t_match, loop.overlap, loop.yaw_deg) == (10.0, 0.5, 0.8, -20.0)
    assert loop.pose[0, 3] == 1 and loop.fitness == pytest.approx(0.9)
    # min_overlap drops the weak ones before verification.
    verify = _ScriptedVerifier({(30, 2)})
    strict = selector.model_copy(update={'min_overlap': 0.85})
    assert node_loops(scoring, strict, 5, verify, stamps, progress=False) == []
    assert [c[:2] for c in verify.calls] == [(20, 0), (30, 0), (35, 0)]


def test_the_published_loop_is_the_first_accepted_of_the_best_verify_top():
    """Without a prior the node publishes at most one loop: the ranking, then its ICP."""
    scoring, stamps = _three_queries([0.2, 0.1, 0.25, 0.05, 0.0])
    cand = scoring.candidates[0]
    by_overlap = Ranking([np.array([4, 0, 1, 3, 2]), np.array([0, 1, 2, 3, 4]),
                          np.array([2, 0, 1, 3, 4])], np.zeros(3), [cand] * 3)
    selector = SelectorConfig(min_overlap=0.3)
    # 20: 4 (best) rejected, 0 accepted. 30: 2 would be, but it is third with verify_top 2.
    # 35: no candidate reaches min_overlap, so none is tried.
    verify, timings = _ScriptedVerifier({(20, 0), (20, 1), (30, 2), (35, 2)}), []
    published = published_ranking(by_overlap, scoring, selector, 2, verify, stamps, timings)
    assert [list(r) for r in published.ranked] == [[0], [], []]
    np.testing.assert_array_equal(published.scores, [0.9, np.nan, np.nan])
    assert [c[:2] for c in verify.calls] == [(20, 4), (20, 0), (30, 0), (30, 1)]
    assert verify.calls[1][2] == 10.0 and len(timings) == 3
    assert all(e is cand for e in published.eligible)  # scored against every candidate
    # Only the ranking's first top_k are tried, in its order: a shortlist of 1, 3, 2.
    shortlist = Ranking([np.array([1, 3, 2, 4, 0])], np.zeros(1), [cand])
    verify = _ScriptedVerifier({(20, 0), (20, 3)})
    one = ScoringPass(scoring.queries[:1], scoring.candidates[:1], scoring.overlaps[:1],
                      scoring.yaws_deg[:1], scoring.poses, scoring.covariances,
                      scoring.pose_covariances_ros, {})
    narrow = selector.model_copy(update={'top_k': 3})
    published = published_ranking(shortlist, one, narrow, 5, verify, stamps, [])
    assert [c[:2] for c in verify.calls] == [(20, 1), (20, 3)]
    assert list(published.ranked[0]) == [3] and published.scores[0] == 0.7
    # ... the two-stage's order (the descriptor weighed in) too, not the overlap's: 3 first
    verify = _ScriptedVerifier({(20, 1), (20, 3)})
    fused = Ranking([np.array([3, 1, 2, 4, 0])], np.zeros(1), [cand])
    published = published_ranking(fused, one, narrow, 5, verify, stamps, [])
    assert [c[:2] for c in verify.calls] == [(20, 3)] and list(published.ranked[0]) == [3]


def test_icp_experiment_measures_each_seed_on_the_true_loops_only():
    poses = _out_and_back()
    scoring = _scoring(poses, [20, 45, 50, 55], 10, lambda gt: gt)
    for k in range(len(scoring.queries)):
        scoring.yaws_deg[k] = np.full(len(scoring.candidates[k]), 7.0)
    rankings = rank_ours(scoring, SelectorConfig(), n_keep=3)
    truth = _truth(scoring, rankings, poses)

    retries = []

    def verify(q, j, yaw_deg, retry=True):
        # The yaw seed converges to the truth; the identity ends 2 m off in x.
        retries.append(retry)
        pose = lie.inverse(poses[j]) @ poses[q]
        if yaw_deg == 0.0:
            pose[0, 3] += 2.0
        return Verification(True, pose, 1.0, 0.0, np.eye(6), 'accepted')

    config = EvaluationConfig(max_icp=2)
    rows = icp_experiment(scoring, rankings['ours_prior'], truth, poses, verify, config,
                          progress=False)['pairs']
    # Queries 45, 50, 55 choose true loops (20 has none); at most 2, spread evenly.
    np.testing.assert_array_equal(rows[:, 0], [45, 55])
    assert (rows[:, 2] > LOOP_OVERLAP).all()
    np.testing.assert_allclose(rows[:, 3], 2.0)
    np.testing.assert_allclose(rows[:, 4], 0.0, atol=1e-12)
    assert retries == [False] * 4  # each seed alone: no reverse retry


# --- Real runs -----------------------------------------------------------------------------

@pytest.fixture(scope='session')
def loop_kitti(tmp_path_factory):
    """Write a KITTI folder of a small simulated loop, a random checkpoint, a config YAML."""
    import torch
    from overlapnet_ros.core.network.checkpoint import save_checkpoint
    from overlapnet_ros.core.network.model import ModelConfig, OverlapNet
    from overlapnet_ros.data.kitti import write_kitti_sequence
    from overlapnet_ros.data.lidar_sim import LidarConfig
    from overlapnet_ros.data.route import RouteConfig
    from overlapnet_ros.data.simulator import SimulatedSequence, SimulatorConfig
    from overlapnet_ros.data.town import TownConfig
    root = tmp_path_factory.mktemp('evaluate')
    config = SimulatorConfig(
        seed=0, town=TownConfig(blocks_x=2, blocks_y=2, block_size_m=(40.0, 48.0)),
        route=RouteConfig(waypoints=[(0, 0), (1, 0), (1, 1), (0, 1), (0, 0), (1, 0)],
                          lanes=[0] * 5),
        lidar=LidarConfig(rate_hz=2.5, n_columns=1024))
    write_kitti_sequence(SimulatedSequence(config), root / 'loop', progress=False)
    torch.manual_seed(0)
    weights = save_checkpoint(root / 'random.pt', OverlapNet(ModelConfig(width=300)))
    # The scans are ~3 m apart, so the nearest revisit can be 1.5 m off and a few degrees
    # turned: the position gate with 3 % per metre of drift holds it (the se(3) gate of
    # this short drive's tight covariance would not). M2DP on 5,000 points keeps it fast.
    # One torch thread: on a busy 2-core machine two spinning threads run the leg and heads
    # 5-10x slower than one.
    settings = root / 'evaluation.yaml'
    settings.write_text(yaml.safe_dump({
        'detector': {'selector': {'gate': 'position'}, 'threads': 1},
        'evaluation': {'drift': {'translation_per_m': 0.03},
                       'baseline_options': {'m2dp': {'max_points': 5000}}}}))
    (root / 'one_thread.yaml').write_text(yaml.safe_dump({'detector': {'threads': 1}}))
    return root / 'loop', weights, settings


def evaluate(argv) -> int:
    """Run ``overlapnet evaluate``; restore torch's thread count, which the detector sets."""
    import torch
    threads = torch.get_num_threads()
    try:
        return main(['evaluate'] + [str(a) for a in argv])
    finally:
        torch.set_num_threads(threads)


@pytest.fixture(scope='session')
def loop_report(loop_kitti, tmp_path_factory):
    """Evaluate the loop once; returns (report folder, metrics)."""
    folder, weights, settings = loop_kitti
    out = tmp_path_factory.mktemp('report')
    rc = evaluate([folder, '--out', out, '--weights', weights, '--config', settings,
                   '--exclude-recent', 20, '--query-stride', 3, '--max-candidates', 0,
                   '--max-icp', 6, '--odometry', 'drift', '--quiet'])
    assert rc == 0
    return out, json.loads((out / 'metrics.json').read_text())


def check_structure(metrics, methods=METHODS):
    """Assert the metrics.json contract (README) and the invariants of its numbers."""
    assert set(metrics) == {'sequence', 'methods', 'prior_gate', 'yaw_error_deg',
                            'icp_error_m', 'ate_m', 'loops', 'runtime_ms', 'wall_time_s',
                            'config', 'models'}
    assert metrics['models']['main']['yaw_error_deg'] == metrics['yaw_error_deg']
    assert set(metrics['methods']) == set(methods)
    for name, m in metrics['methods'].items():
        recall = np.array([np.nan if v is None else v for v in m['recall_at_n']])
        assert len(recall) == 25
        if m['n_with_loop']:
            assert recall[0] == m['recall_at_1']
            low, high = m['recall_at_1_ci95']
            assert 0.0 <= low <= m['recall_at_1'] <= high <= 1.0, name
            assert np.all(np.diff(recall) >= 0), f'{name}: recall@N must not decrease'
        assert m['n_predicted'] <= m['n_queries'] == metrics['sequence']['queries']
    top_k = metrics['config']['detector']['selector']['top_k']
    for base in ('ours_no_prior', 'ours_two_stage'):
        published = metrics['methods'].get(f'{base}_icp')
        if published and published['n_with_loop']:
            # one published loop (or none) a query, from the base ranking's first top_k
            assert set(published['recall_at_n']) == {published['recall_at_1']}
            assert published['recall_at_1'] <= metrics['methods'][base]['recall_at_n'][top_k - 1]
    for stage, t in metrics['runtime_ms'].items():
        assert 0 <= t['median'] <= t['p95'] <= t['max'], stage
    stages = {'embed', 'heads_no_prior', 'heads_per_candidate'}
    if metrics['ate_m']['odometry_source'] == 'internal':
        stages.add('odometry')
    assert stages <= set(metrics['runtime_ms'])
    assert set(metrics['config']) == {'detector', 'evaluation', 'prior_selector'}


def test_loop_metrics_agree_with_the_ground_truth_they_were_computed_from(loop_report):
    out, metrics = loop_report
    check_structure(metrics)
    details = np.load(out / 'details.npz')
    seq = metrics['sequence']
    assert seq['scans'] == 71 and seq['queries'] == len(range(21, 71, 3))
    np.testing.assert_array_equal(details['queries'], np.arange(21, 71, 3))
    pairs, overlaps = details['gt_pairs'], details['gt_overlaps']
    assert seq['ground_truth_pairs'] == len(pairs)
    assert seq['true_loop_pairs'] == int((overlaps > LOOP_OVERLAP).sum())
    # Without prior every candidate is eligible: a query has a loop iff a computed pair does.
    with_loop = sum(bool((overlaps[pairs[:, 0] == q] > LOOP_OVERLAP).any())
                    for q in details['queries'])
    ours, prior = metrics['methods']['ours_no_prior'], metrics['methods']['ours_prior']
    assert ours['n_with_loop'] == with_loop
    # The second pass over the first block starts at scan ~55: those queries have loops.
    assert 5 <= with_loop < seq['queries']
    gate = metrics['prior_gate']
    assert gate['queries_with_loop'] == with_loop == prior['n_with_loop']  # fair scoring
    assert 0 < gate['queries_keeping_a_loop'] <= with_loop
    # recall@1 is the share of queries with a loop whose first choice is one.
    first_hit = details['ours_no_prior_first_hit']
    assert ours['recall_at_1'] == pytest.approx((first_hit == 1).sum() / with_loop)
    assert metrics['runtime_ms']['embed']['n'] == seq['scans']
    assert metrics['runtime_ms']['heads_no_prior']['n'] == seq['queries']


def test_baselines_find_the_revisits(loop_report):
    _, metrics = loop_report
    for name in ('scan_context', 'm2dp', 'histogram'):
        m = metrics['methods'][name]
        assert m['recall_at_1'] >= 0.6, (name, m)
        assert m['recall_at_n'][-1] == 1.0, (name, m)
        # Picking at random scores an AUC of ~0.01 here (a few loops among ~40 candidates).
        assert m['auc'] >= 0.3 and m['f1max'] >= 0.4, (name, m)
        assert metrics['runtime_ms'][f'{name}_describe']['n'] == metrics['sequence']['scans']
    # Scan Context on a same-direction revisit is near perfect.
    assert metrics['methods']['scan_context']['auc'] >= 0.8


def test_drift_icp_and_pose_graph(loop_report):
    from overlapnet_ros.core.mapping.trajectory import ate_rmse
    out, metrics = loop_report
    details = np.load(out / 'details.npz')
    # The odometry is exactly the configured drift of the ground truth.
    poses, _ = drift_odometry(details['gt_poses'], DriftConfig(translation_per_m=0.03))
    np.testing.assert_allclose(details['odometry_poses'], poses)
    ate = metrics['ate_m']
    assert ate['odometry_source'] == 'drift'
    assert ate['odometry'] == pytest.approx(ate_rmse(poses, details['gt_poses']))
    # ICP runs on the prior method's true-loop choices only, at most --max-icp of them.
    icp = details['icp']
    assert 1 <= len(icp) == metrics['icp_error_m']['n'] <= 6
    assert (icp[:, 2] > LOOP_OVERLAP).all()
    loops = metrics['loops']
    assert len(details['loops']) == loops['verified']
    assert loops['true'] <= loops['verified'] and loops['in_graph'] <= loops['verified']
    if loops['verified']:
        assert metrics['runtime_ms']['verify']['n'] >= loops['verified']


def test_ground_truth_pairs_match_a_direct_computation(loop_report, loop_kitti):
    from overlapnet_ros.core.images.ground_truth import overlap_and_yaw
    from overlapnet_ros.data.kitti import KittiSequence
    out, _ = loop_report
    details = np.load(out / 'details.npz')
    sequence = KittiSequence(loop_kitti[0])
    pairs, overlaps = details['gt_pairs'], details['gt_overlaps']
    for row in (int(np.argmax(overlaps)), len(pairs) // 2):
        q, j = pairs[row]
        expected, _ = overlap_and_yaw(sequence[q], sequence.poses[q], sequence[j],
                                      sequence.poses[j])
        assert overlaps[row] == pytest.approx(expected, abs=1e-6)
    assert overlaps.max() > 0.5  # revisits of the same lane overlap well


def test_outputs_plots_report_and_config_round_trip(loop_report):
    from overlapnet_ros.core.detection.detector import DetectorConfig
    out, metrics = loop_report
    for name in PLOTS:
        data = (out / name).read_bytes()
        assert data[:8] == b'\x89PNG\r\n\x1a\n' and len(data) > 10_000, name
    report = (out / 'report.md').read_text()
    assert '| Scan Context |' in report and '![pr_curves.png](pr_curves.png)' in report
    detector, evaluation = load_configs(out / 'config.yaml')
    assert DetectorConfig.model_validate(detector).projection.width == 300
    assert EvaluationConfig.model_validate(evaluation).exclude_recent == 20
    assert metrics['config']['evaluation']['drift']['translation_per_m'] == 0.03
    assert metrics['config']['prior_selector']['gate'] == 'position'


def test_real_kitti_sample_with_kiss_icp(kitti_dir, loop_kitti, tmp_path):
    # 10 real scans: with exclude_recent 3 every candidate is a few metres back, so every
    # pair is a true loop; what this run measures is KISS-ICP inside the pipeline.
    _, weights, settings = loop_kitti
    out = tmp_path / 'kitti'
    assert evaluate([kitti_dir, '--out', out, '--weights', weights, '--config',
                     settings.parent / 'one_thread.yaml', '--exclude-recent', 3,
                     '--query-stride', 1, '--baselines', 'scan_context,histogram',
                     '--max-icp', 2, '--quiet']) == 0
    metrics = json.loads((out / 'metrics.json').read_text())
    check_structure(metrics, ('ours_no_prior', 'ours_prior', 'ours_descriptor', 'ours_two_stage',
                              'ours_no_prior_icp', 'ours_two_stage_icp', 'scan_context',
                              'histogram'))
    assert metrics['sequence']['queries'] == 6
    assert metrics['methods']['ours_no_prior']['n_with_loop'] == 6
    assert metrics['ate_m']['odometry'] < 0.5  # KISS-ICP tracks the real drive
    assert metrics['config']['detector']['odometry']['source'] == 'internal'


def test_compared_models_are_scored_on_the_same_queries_and_truth(loop_kitti, tmp_path,
                                                                  capsys):
    """An all-cues copy of the geometric model (new channels at zero weight) scores alike."""
    import torch
    from overlapnet_ros.core.images.channels import SemanticPCA
    from overlapnet_ros.core.network.checkpoint import load_checkpoint, save_checkpoint
    from overlapnet_ros.training.inputs import widen_model
    folder, weights, settings = loop_kitti
    channels = ('range', 'normal', 'semantic', 'intensity')
    pca = SemanticPCA.fit(np.eye(20)[np.arange(100) % 20])
    save_checkpoint(tmp_path / 'wide.pt', widen_model(load_checkpoint(weights), channels, pca))
    torch.set_num_threads(1)
    out = tmp_path / 'compare'
    assert evaluate([folder, '--out', out, '--weights', weights, '--config', settings,
                     '--compare', f'wide={tmp_path / "wide.pt"}', '--exclude-recent', 20,
                     '--query-stride', 6, '--baselines', '', '--odometry', 'drift',
                     '--max-icp', 1, '--quiet']) == 0
    metrics = json.loads((out / 'metrics.json').read_text())
    methods = metrics['methods']
    assert {'ours_no_prior@wide', 'ours_prior@wide', 'ours_two_stage@wide'} <= set(methods)
    for name in ('ours_no_prior', 'ours_prior', 'ours_two_stage'):
        for key in ('auc', 'f1max', 'recall_at_1', 'n_with_loop'):
            assert methods[f'{name}@wide'][key] == pytest.approx(methods[name][key],
                                                                 abs=1e-6), (name, key)
    models = metrics['models']
    assert models['wide']['channels'] == list(channels)
    assert models['wide']['overlap_error']['pairs'] == models['main']['overlap_error'][
        'pairs'] > 0
    assert models['wide']['overlap_error']['mae'] == pytest.approx(
        models['main']['overlap_error']['mae'], abs=1e-5)
    # The yaw is an argmax over 1-degree bins: the zero-weight channels change the order of
    # the float sums, which flips a near-tie bin on one of ~300 pairs on some CPUs (AVX2).
    assert models['wide']['yaw_error_deg']['mean'] == pytest.approx(
        models['main']['yaw_error_deg']['mean'], abs=0.02)
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert set(summary['models']) == {'main', 'wide'}
    assert evaluate([folder, '--out', out, '--compare', 'broken']) == 2


def test_simulated_spec_and_errors(tmp_path, loop_kitti, capsys):
    _, weights, settings = loop_kitti
    out = tmp_path / 'sim'
    assert evaluate(['sim:0:14', '--out', out, '--weights', weights, '--config',
                     settings.parent / 'one_thread.yaml', '--exclude-recent', 8,
                     '--query-stride', 3, '--baselines', 'histogram', '--odometry', 'drift',
                     '--max-icp', 1, '--quiet']) == 0
    metrics = json.loads((out / 'metrics.json').read_text())
    assert metrics['sequence']['scans'] == 14 and metrics['sequence']['queries'] == 2
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert set(summary['methods']) == {'ours_no_prior', 'ours_prior', 'ours_descriptor',
                                       'ours_two_stage', 'ours_no_prior_icp',
                                       'ours_two_stage_icp', 'histogram'}
    assert evaluate(['sim:x', '--out', out]) == 2
    assert evaluate(['sim:0:5', '--out', out, '--weights', weights, '--baselines',
                     'sift']) == 2
    assert 'unknown baseline' in capsys.readouterr().err


def test_simulator_spec_parsing():
    from overlapnet_ros.data.simulator import parse_simulator_spec
    config = parse_simulator_spec('sim:3')
    assert (config.seed, config.n_scans) == (3, None)
    assert parse_simulator_spec('sim:3:40').n_scans == 40
    assert parse_simulator_spec('sim:3:40', n_scans=7).n_scans == 7  # --scans wins
    for bad in ('sim:', 'sim:x', 'sim:1:2:3', 'sim:-1', '3', 'sim:1:'):
        with pytest.raises(ValueError, match='a simulated sequence is sim:'):
            parse_simulator_spec(bad)
