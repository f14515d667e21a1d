"""Candidate selection: recency window, Mahalanobis gate (calibrated, place extent), ranking."""

import numpy as np
from overlapnet_ros.core.detection.feature_cache import FeatureCache, FeatureCacheConfig
from overlapnet_ros.core.detection.selector import (CandidateSelector, gate_candidates,
                                                    gate_distances, rank_candidates, select_best,
                                                    SelectorConfig)
from overlapnet_ros.core.geometry import lie
from overlapnet_ros.core.geometry.covariance import chain_increment, relative_covariance
import pytest
from scipy.stats import chi2
import torch

STEP_COV = np.diag([0.02, 0.02, 0.01, 1e-3, 1e-3, 2e-3]) ** 2  # body frame, per step


def _loop_trajectory(n=400, radius=20.0):
    """Drive a drift-free circle once; scan n-1 is back at scan 0."""
    angle = 2 * np.pi * np.arange(n) / (n - 1)
    xi = np.zeros((n, 6))
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, 0, 3], poses[:, 1, 3] = radius * np.sin(angle), radius * (1 - np.cos(angle))
    xi[:, 5] = angle
    poses[:, :3, :3] = lie.exp(xi)[:, :3, :3]
    cums = np.zeros((n, 6, 6))
    for k in range(1, n):
        cums[k] = chain_increment(cums[k - 1], poses[k], STEP_COV)
    return poses, cums


def _brute_force_distance(poses, j, i, gate):
    """Compose eq. 15 step by step from j to i, then eq. 16 (or its position form)."""
    cov = np.zeros((6, 6))
    for k in range(j + 1, i + 1):
        step = lie.inverse(poses[k - 1]) @ poses[k]
        cov = lie.transport(cov, lie.adjoint(lie.inverse(step))) + STEP_COV
    t_ij = lie.inverse(poses[i]) @ poses[j]
    if gate == 'se3':
        xi = lie.log(t_ij)
        return float(np.sqrt(xi @ np.linalg.solve(cov, xi)))
    jac = np.hstack([-np.eye(3), lie.hat(t_ij[:3, 3])])
    pos_cov = jac @ cov @ jac.T
    return float(np.sqrt(t_ij[:3, 3] @ np.linalg.solve(pos_cov, t_ij[:3, 3])))


def test_recency_window_and_no_odometry_means_no_gate():
    config = SelectorConfig(exclude_recent=100)
    gate = gate_candidates(config, 250, np.arange(251))
    assert gate.rows.max() == 149 and len(gate.rows) == 150  # 250 - j > 100
    assert np.isnan(gate.mahalanobis).all()
    assert gate.rows[0] == 149  # ungated rows: newest first
    assert len(gate_candidates(config, 100, np.arange(101)).rows) == 0


@pytest.mark.parametrize('gate_kind', ['se3', 'position'])
def test_gate_matches_brute_force_chain_on_a_loop(gate_kind):
    poses, cums = _loop_trajectory()
    i = len(poses) - 1
    config = SelectorConfig(exclude_recent=100, gate=gate_kind, place_radius_m=0.0)
    gate = gate_candidates(config, i, np.arange(i + 1), poses[i], cums[i], poses, cums)
    assert 0 < len(gate.rows) < 100
    dof = {'se3': 6, 'position': 3}[gate_kind]
    assert config.gate_radius == pytest.approx(np.sqrt(chi2.ppf(0.997, dof)))
    assert np.all(np.diff(gate.mahalanobis) >= 0)
    assert np.all(gate.mahalanobis <= config.gate_radius)
    # Passing rows are the start of the loop (near the query), never the far side.
    assert gate.rows.max() < 50 or gate.rows.min() > 350
    assert 0 in gate.rows
    # The vectorised distances equal eq. 15 composed step by step, for passing and failing.
    every = gate_distances(gate_kind, poses[i], cums[i], poses, cums)
    for j in (0, 5, 20, 150, 290):
        assert every[j] == pytest.approx(_brute_force_distance(poses, j, i, gate_kind),
                                         rel=1e-6)
    assert every[150] > config.gate_radius  # the far side of the circle
    np.testing.assert_allclose(gate.mahalanobis, every[gate.rows])


@pytest.mark.parametrize('gate_kind', ['se3', 'position'])
def test_the_gate_solves_only_rows_it_may_keep_and_keeps_the_same(gate_kind):
    # A longer drive (3 laps, 1,200 scans) with a place extent: most rows are far away.
    poses, cums = _loop_trajectory(n=1200, radius=60.0)
    i = len(poses) - 1
    config = SelectorConfig(exclude_recent=100, gate=gate_kind)
    every = gate_distances(gate_kind, poses[i], cums[i], poses, cums, config.place_radius_m)
    cut = gate_distances(gate_kind, poses[i], cums[i], poses, cums, config.place_radius_m,
                         cutoff=config.gate_radius)
    solved = np.isfinite(cut)
    assert 0 < solved.sum() < len(poses) // 2  # most rows skipped
    np.testing.assert_array_equal(cut[solved], every[solved])
    assert np.all(every[~solved] > config.gate_radius)  # a skipped row was never kept
    assert np.all(solved[every <= config.gate_radius])
    gate = gate_candidates(config, i, np.arange(i + 1), poses[i], cums[i], poses, cums)
    assert len(gate.rows) and np.all(np.isfinite(gate.mahalanobis))
    np.testing.assert_array_equal(gate.mahalanobis, every[gate.rows])


def _relative_samples(rng, n, cov):
    """Query at the origin; n candidates whose true pose is the query's: T_ji = exp(eps)."""
    eps = rng.multivariate_normal(np.zeros(6), cov, size=n)
    return lie.exp(-eps), np.zeros((n, 6, 6))  # candidate poses T_j = exp(eps)^-1, P_j = 0


@pytest.mark.parametrize('gate_kind', ['se3', 'position'])
@pytest.mark.parametrize('probability', [0.997, 0.9])
def test_calibrated_gate_keeps_the_configured_share_of_true_matches(gate_kind, probability):
    """
    Monte Carlo: a true match whose odometry error follows the chain covariance passes.

    The covariance is a real chain's (100 steps of STEP_COV around the circle: position and
    heading correlated), the query at the origin, 40,000 candidates at the query's true
    place seen through sampled odometry errors. The share inside the gate is the configured
    probability (chi-square radius: 4.45 for se3, 3.73 for position at 0.997), where a
    radius of 3 would keep only P(chi2_dof <= 9): 82.6 % (se3), 97.1 % (position).
    """
    poses, cums = _loop_trajectory()
    cov = relative_covariance(poses[100], cums[100], cums[:1])[0]
    rng = np.random.default_rng(7)
    n = 40000
    cand_poses, cand_cums = _relative_samples(rng, n, cov)
    config = SelectorConfig(exclude_recent=0, gate=gate_kind, gate_probability=probability,
                            place_radius_m=0.0)
    gate = gate_candidates(config, n, np.arange(n), np.eye(4), cov, cand_poses, cand_cums)
    kept = len(gate.rows) / n
    dist = gate_distances(gate_kind, np.eye(4), cov, cand_poses, cand_cums)
    at_three = float(np.mean(dist <= 3.0))
    print(f'{gate_kind} p={probability}: kept {kept:.4f} (radius '
          f'{config.gate_radius:.2f}); a radius of 3 keeps {at_three:.4f}')
    tolerance = 4 * np.sqrt(probability * (1 - probability) / n) + 1e-3
    assert kept == pytest.approx(probability, abs=tolerance)
    dof = {'se3': 6, 'position': 3}[gate_kind]
    assert at_three == pytest.approx(chi2.cdf(9.0, dof), abs=0.01)


def test_place_extent_lets_a_few_metres_pass_under_a_tiny_covariance():
    # Millimetre odometry (1 mm, 0.01 mrad): the gate is a ~4 mm ball without a place extent.
    cov = np.diag([1e-3] * 3 + [1e-5] * 3) ** 2
    offsets = np.array([5.0, 7.0, 9.0])
    cand = np.tile(np.eye(4), (3, 1, 1))
    cand[:, 0, 3] = offsets  # the candidates 5, 7, 9 m ahead of the query
    cand[:, :3, :3] = lie.exp(np.array([0, 0, 0, 0, 0, 0.3]))[:3, :3]  # and turned
    default = SelectorConfig(exclude_recent=0)
    assert default.gate == 'position' and default.place_radius_m == 7.5
    for config, passing in ((default, [0, 1]),
                            (default.model_copy(update={'place_radius_m': 0.0}), []),
                            (default.model_copy(update={'gate': 'se3'}), [])):
        gate = gate_candidates(config, 3, np.arange(3), np.eye(4), cov, cand, np.zeros((3, 6, 6)))
        # Both inside the place radius (distance 0): the nearer in metres first.
        assert gate.rows.tolist() == passing, config
    # Inside the radius the distance is 0; beyond, the metres past it in sigmas (1.5 m / 1 mm).
    dist = gate_distances('position', np.eye(4), cov, cand, np.zeros((3, 6, 6)), 7.5)
    assert dist[0] == dist[1] == 0.0
    assert dist[2] == pytest.approx(1.5 / 1e-3, rel=1e-3)
    # se3 with an aligned candidate: the place extent applies to it too.
    aligned = np.eye(4)[None].copy()
    aligned[0, 0, 3] = 5.0
    assert gate_distances('se3', np.eye(4), cov, aligned, np.zeros((1, 6, 6)), 7.5)[0] == 0.0


def test_position_gate_accepts_a_reversed_revisit_that_se3_rejects():
    # Out 20 m along x, turn around on the spot, drive back: scan n-1 faces the other way.
    n = 80
    poses = np.tile(np.eye(4), (n, 1, 1))
    x = np.r_[np.linspace(0, 20, n // 2), np.linspace(20, 0, n // 2)]
    poses[:, 0, 3] = x
    poses[:, 1, 3] = np.r_[np.zeros(n // 2), np.full(n // 2, 3.5)]  # back in the other lane
    poses[n // 2:, :3, :3] = lie.exp(np.array([0, 0, 0, 0, 0, np.pi]))[:3, :3]
    cums = np.zeros((n, 6, 6))
    for k in range(1, n):
        cums[k] = chain_increment(cums[k - 1], poses[k], STEP_COV)
    i = n - 1
    results = {}
    for kind in ('se3', 'position'):
        config = SelectorConfig(exclude_recent=10, gate=kind)
        results[kind] = gate_candidates(config, i, np.arange(n), poses[i], cums[i], poses, cums)
    assert 0 in results['position'].rows
    assert 0 not in results['se3'].rows
    # The default gate is the position gate: reverse revisits pass by default.
    default = gate_candidates(SelectorConfig(exclude_recent=10), i, np.arange(n), poses[i],
                              cums[i], poses, cums)
    assert 0 in default.rows and default.mahalanobis[default.rows == 0][0] == 0.0


def test_other_sessions_and_missing_poses_pass_ungated():
    poses, cums = _loop_trajectory(200)
    sessions = np.zeros(200, np.int64)
    sessions[:50] = 0
    sessions[50:] = 1
    poses = poses.copy()
    poses[60] = np.nan
    config = SelectorConfig(exclude_recent=10)
    gate = gate_candidates(config, 199, np.arange(200), poses[199], cums[199], poses, cums,
                           sessions=sessions, query_session=1)
    ungated = gate.rows[np.isnan(gate.mahalanobis)]
    assert set(range(50)) <= set(ungated.tolist()) and 60 in ungated
    assert len(gate.rows) == 51 + int(np.sum(~np.isnan(gate.mahalanobis)))


def test_max_candidates_keeps_the_nearest():
    poses, cums = _loop_trajectory()
    i = len(poses) - 1
    full = gate_candidates(SelectorConfig(), i, np.arange(i + 1), poses[i], cums[i], poses, cums)
    capped = gate_candidates(SelectorConfig(max_candidates=3), i, np.arange(i + 1), poses[i],
                             cums[i], poses, cums)
    np.testing.assert_array_equal(capped.rows, full.rows[:3])


def test_max_candidates_caps_the_gated_and_leaves_other_sessions_to_the_shortlist():
    # A restored cache (session 0) under a new session 1: the new drive is elsewhere in its
    # own frame, so a cap that took the newest ungated rows would keep session 0's last
    # scans, not the place the query revisits.
    poses, cums = _loop_trajectory(200)
    sessions = (np.arange(200) >= 100).astype(np.int64)
    config = SelectorConfig(exclude_recent=10, max_candidates=3, descriptor_top_k=5)
    gate = gate_candidates(config, 199, np.arange(200), poses[199], cums[199], poses, cums,
                           sessions=sessions, query_session=1)
    gated = np.isfinite(gate.mahalanobis)
    assert gated.sum() <= 3 and set(gate.rows[~gated].tolist()) == set(range(100))
    cache = FeatureCache((4, 6), descriptor_dim=8)
    rng = np.random.default_rng(4)
    descriptors = rng.normal(size=(200, 8))
    descriptors /= np.linalg.norm(descriptors, axis=1, keepdims=True)
    for i, d in enumerate(descriptors):
        cache.append(float(i), torch.rand(4, 6), scan_index=i, descriptor=d)
    selector = CandidateSelector(config)
    kept = gate.rows[selector.shortlist(cache, gate.rows, descriptors[20])]
    assert len(kept) == 5 and 20 in kept  # found among all of session 0 by its descriptor
    # Without a descriptor the cap holds for all: the gated nearest first.
    assert np.array_equal(selector.shortlist(cache, gate.rows, None), np.arange(3))


def test_ranking_modes():
    overlaps = np.array([0.9, 0.2, 0.5, 0.8, 0.35, 0.7])
    distances = np.array([2.5, 0.1, 1.0, 0.5, 0.2, np.nan])
    np.testing.assert_array_equal(
        rank_candidates(overlaps, distances, 'best_overlap', top_k=10, min_overlap=0.3),
        [0, 3, 5, 2, 4])
    # Nearest first among the top-k overlaps above the threshold; NaN (ungated) last.
    np.testing.assert_array_equal(
        rank_candidates(overlaps, distances, 'cov_nearest_of_top_k', top_k=10,
                        min_overlap=0.3), [4, 3, 2, 0, 5])
    # top_k = 3 keeps overlaps 0.9, 0.8, 0.7: the nearest of those is row 3.
    assert select_best(overlaps, distances, top_k=3, min_overlap=0.3) == 3
    # min_overlap = 0: the paper's CovNearestOfTop10 pick, row 1 (overlap 0.2, distance 0.1).
    assert select_best(overlaps, distances, top_k=10, min_overlap=0.0) == 1
    assert select_best(overlaps, None, min_overlap=0.3) == 0  # no odometry: best overlap
    assert select_best(overlaps * 0.1, distances) is None
    assert select_best(np.zeros(0), np.zeros(0)) is None
    with pytest.raises(ValueError):
        rank_candidates(overlaps, distances, 'nearest')


def test_ranking_adds_the_weighted_descriptor_similarity_to_the_overlap():
    overlaps = np.array([0.60, 0.55, 0.25, 0.50])
    similarity = np.array([0.1, 0.4, 0.9, 0.3])  # scores at weight 0.5: .65, .75, .70, .65
    np.testing.assert_array_equal(
        rank_candidates(overlaps, None, 'best_overlap', 10, 0.3, similarity, 0.5), [1, 0, 3])
    # min_overlap is on the overlap: row 2 (score 0.70, overlap 0.25) is dropped
    np.testing.assert_array_equal(  # weight 0 or no similarity: the overlap alone
        rank_candidates(overlaps, None, 'best_overlap', 10, 0.3, similarity, 0.0), [0, 1, 3])
    np.testing.assert_array_equal(
        rank_candidates(overlaps, None, 'best_overlap', 10, 0.3), [0, 1, 3])
    # top_k is taken on the score: with k 2 the nearest of rows 1 and 2 (2 then fails 0.3)
    distances = np.array([0.1, 2.0, 1.0, 0.2])
    np.testing.assert_array_equal(
        rank_candidates(overlaps, distances, 'cov_nearest_of_top_k', 2, 0.3, similarity,
                        0.5), [1])


def test_selector_reads_a_feature_cache():
    poses, cums = _loop_trajectory()
    cache = FeatureCache((2, 3), FeatureCacheConfig(keyframe_distance_m=0.0,
                                                    keyframe_angle_deg=0.0))  # every scan
    for k in range(len(poses) - 1):
        cache.append(0.1 * k, torch.zeros(2, 3), pose=poses[k], cumulative_cov=cums[k])
    selector = CandidateSelector(SelectorConfig())
    i = len(poses) - 1
    gate = selector.gate(cache, i, poses[i], cums[i])
    expected = gate_candidates(SelectorConfig(), i, np.arange(i), poses[i], cums[i],
                               poses[:i], cums[:i])
    np.testing.assert_array_equal(gate.rows, expected.rows)
    overlaps = np.linspace(0.9, 0.4, len(gate.rows))
    best = selector.rank(overlaps, gate.mahalanobis)[0]
    assert gate.mahalanobis[best] == gate.mahalanobis[:10].min()


def test_position_gate_covariance_matches_sampling():
    """The 3-dof form: the candidate's position in the query frame under T_ji exp(eps)."""
    rng = np.random.default_rng(4)
    poses, cums = _loop_trajectory(100)
    i, j = 99, 40
    cov = relative_covariance(poses[i], cums[i], cums[j:j + 1])[0]
    t_ji = lie.inverse(poses[j]) @ poses[i]
    eps = rng.multivariate_normal(np.zeros(6), cov, size=20000)
    positions = lie.inverse(t_ji[None] @ lie.exp(eps))[:, :3, 3]
    empirical = np.cov(positions.T)
    d_empirical = np.sqrt(positions.mean(0) @ np.linalg.solve(empirical, positions.mean(0)))
    d_gate = gate_distances('position', poses[i], cums[i], poses[j:j + 1], cums[j:j + 1])[0]
    assert d_gate == pytest.approx(d_empirical, rel=0.05)


def test_descriptor_shortlist_keeps_the_most_similar_and_survives_save_and_load(tmp_path):
    rng = np.random.default_rng(3)
    cache = FeatureCache((4, 6), descriptor_dim=8)
    descriptors = rng.normal(size=(40, 8))
    descriptors /= np.linalg.norm(descriptors, axis=1, keepdims=True)
    for i, d in enumerate(descriptors):
        cache.append(float(i), torch.rand(4, 6), scan_index=i, descriptor=d)
    query = descriptors[7] + 0.05 * rng.normal(size=8)
    selector = CandidateSelector(SelectorConfig(descriptor_top_k=5))
    rows = np.arange(3, 40)[::-1]  # gated rows in any order (e.g. nearest first)
    kept = selector.shortlist(cache, rows, query)
    best = np.argsort(-(descriptors[rows] @ query))[:5]
    assert np.array_equal(kept, np.sort(best)) and rows[kept[0]] != rows[0]
    assert 7 in rows[kept]
    # no descriptor, k 0, or fewer rows than k: every row (no max_candidates)
    assert np.array_equal(selector.shortlist(cache, rows, None), np.arange(len(rows)))
    assert len(CandidateSelector(SelectorConfig(descriptor_top_k=0)).shortlist(
        cache, rows, query)) == len(rows)
    assert np.array_equal(selector.shortlist(cache, rows[:4], query), np.arange(4))
    # the ranking's similarities: the kept rows' cosines; None where the ranking skips them
    np.testing.assert_allclose(selector.similarity(cache, rows[kept], query),
                               descriptors[rows[kept]] @ query, rtol=1e-5)
    assert selector.similarity(cache, rows, None) is None
    for off in ({'descriptor_top_k': 0}, {'descriptor_weight': 0.0}):
        assert CandidateSelector(SelectorConfig(**off)).similarity(cache, rows, query) is None
    loaded = FeatureCache.load(cache.save(tmp_path / 'cache'))
    assert loaded.descriptor_dim == 8
    np.testing.assert_array_equal(loaded.descriptors, cache.descriptors)
    np.testing.assert_allclose(cache.descriptors.astype(float), descriptors, atol=1e-3)
