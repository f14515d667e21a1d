"""Precision-recall, AUC, F1max and recall@N against hand-computed cases."""

import numpy as np
from overlapnet_ros.eval.metrics import (f1_max, first_hit_rank, pr_auc, pr_curve, recall_at_n,
                                         summarise, wilson_interval)
import pytest


def test_pr_curve_of_four_predictions():
    # Scores 0.9 .. 0.6 with loops T F T F; 3 queries have a loop (one never predicted true).
    curve = pr_curve([0.6, 0.9, 0.7, 0.8], [False, True, True, False], n_positives=3)
    np.testing.assert_allclose(curve.thresholds, [0.9, 0.8, 0.7, 0.6])
    np.testing.assert_allclose(curve.precision, [1.0, 0.5, 2 / 3, 0.5])
    np.testing.assert_allclose(curve.recall, [1 / 3, 1 / 3, 2 / 3, 2 / 3])
    # Trapezoids from (0, 1): 1/3 * (1 + 1) / 2 + 0 + 1/3 * (1/2 + 2/3) / 2 + 0.
    assert pr_auc(curve) == pytest.approx(1 / 3 + (1 / 2 + 2 / 3) / 6)
    f1, threshold = f1_max(curve)
    assert f1 == pytest.approx(2 / 3) and threshold == 0.7


def test_tied_scores_enter_together_and_nan_is_no_prediction():
    curve = pr_curve([0.5, 0.5, 0.2, np.nan], [True, False, True, False], n_positives=2)
    np.testing.assert_allclose(curve.thresholds, [0.5, 0.2])
    np.testing.assert_allclose(curve.precision, [0.5, 2 / 3])
    np.testing.assert_allclose(curve.recall, [0.5, 1.0])
    # (0, 1) -> (0.5, 0.5) -> (1, 2/3)
    assert pr_auc(curve) == pytest.approx(0.5 * 1.5 / 2 + 0.5 * (0.5 + 2 / 3) / 2)


def test_perfect_and_hopeless_rankings():
    perfect = pr_curve([0.9, 0.8, 0.1, 0.05], [True, True, False, False], n_positives=2)
    assert pr_auc(perfect) == pytest.approx(1.0)
    assert f1_max(perfect) == (pytest.approx(1.0), 0.8)
    hopeless = pr_curve([0.9, 0.8], [False, False], n_positives=2)
    assert pr_auc(hopeless) == 0.0
    assert f1_max(hopeless)[0] == 0.0
    nothing = pr_curve([np.nan, np.nan], [False, False], n_positives=1)
    assert len(nothing.thresholds) == 0 and pr_auc(nothing) == 0.0


def test_without_positives_the_numbers_are_undefined():
    curve = pr_curve([0.9, 0.3], [False, False], n_positives=0)
    assert np.isnan(pr_auc(curve)) and np.isnan(f1_max(curve)[0])


def test_more_true_predictions_than_positives_is_an_error():
    with pytest.raises(ValueError, match='true predictions'):
        pr_curve([0.9, 0.8], [True, True], n_positives=1)
    with pytest.raises(ValueError, match='differ in shape'):
        pr_curve([0.9, 0.8], [True], n_positives=1)


def test_recall_at_n():
    first_hit = first_hit_rank([np.array([True, False]), np.array([False, False, True]),
                                np.array([False] * 30), np.array([], bool)])
    np.testing.assert_array_equal(first_hit, [1, 3, np.inf, np.inf])
    # The 4th query has no loop at all: out of the denominator; the 3rd has one beyond N.
    has_loop = np.array([True, True, True, False])
    np.testing.assert_allclose(recall_at_n(first_hit, has_loop, [1, 2, 3, 25]),
                               [1 / 3, 1 / 3, 2 / 3, 2 / 3])
    np.testing.assert_allclose(recall_at_n(first_hit, [True, True, False, False], [1, 3]),
                               [0.5, 1.0])
    assert np.isnan(recall_at_n([np.inf], [False], [1, 5])).all()
    with pytest.raises(ValueError, match='not in has_loop'):
        recall_at_n([1, np.inf], [False, True], [1])


def test_summarise_ties_recall_at_1_to_the_pr_curve():
    scores = np.array([0.9, 0.2, 0.7, np.nan, 0.4])
    first_hit = np.array([1, 2, np.inf, np.inf, 1])
    has_loop = np.array([True, True, False, True, True])
    s = summarise(scores, first_hit, has_loop, [1, 2, 25])
    assert s['n_queries'] == 5 and s['n_predicted'] == 4 and s['n_with_loop'] == 4
    # Queries 0 and 4 choose a true loop: at the loosest threshold recall is 2/4.
    assert s['recall_at_n'] == pytest.approx([0.5, 0.75, 0.75])
    assert s['curve'].recall[-1] == pytest.approx(s['recall_at_n'][0])
    # Thresholds 0.9 (1/1, R 1/4), 0.7 (1/2, R 1/4), 0.4 (2/3, R 1/2), 0.2 (2/4, R 1/2).
    assert s['f1max'] == pytest.approx(2 * (2 / 3) * 0.5 / (2 / 3 + 0.5))
    assert s['f1max_threshold'] == 0.4
    assert (s['f1max_precision'], s['f1max_recall']) == (pytest.approx(2 / 3), 0.5)
    expected_auc = 0.25 * (1 + 1) / 2 + 0 + 0.25 * (0.5 + 2 / 3) / 2 + 0
    assert s['auc'] == pytest.approx(expected_auc)


def test_mixed_loops_against_the_scikit_learn_convention_by_hand():
    # Six queries, best-candidate scores 0.9 .. 0.4 with loops T F T T F F; 3 positives.
    # scikit-learn's precision_recall_curve gives (R, P) = (1/3, 1), (1/3, 1/2), (2/3, 2/3),
    # (1, 3/4) and stops at full recall; with its (0, 1) start, auc(recall, precision) is
    # 1/3 * (1 + 1) / 2 + 0 + 1/3 * (1/2 + 2/3) / 2 + 1/3 * (2/3 + 3/4) / 2 = 55/72. Our
    # curve goes on at recall 1, which adds no area. F1: 1/2, 2/5, 2/3, 6/7, 3/4, 2/3.
    scores = [0.5, 0.9, 0.4, 0.7, 0.8, 0.6]
    is_loop = [False, True, False, True, False, True]
    curve = pr_curve(scores, is_loop, n_positives=3)
    assert pr_auc(curve) == pytest.approx(55 / 72)
    f1, threshold = f1_max(curve)
    assert f1 == pytest.approx(6 / 7) and threshold == 0.6


def _reference(scores, is_loop, n_positives):
    """Count precision and recall at each distinct threshold directly; area and best F1."""
    finite = [(s, t) for s, t in zip(scores, is_loop) if np.isfinite(s)]
    points = [(0.0, 1.0)]
    best_f1 = 0.0
    for threshold in sorted({s for s, _ in finite}, reverse=True):
        predicted = [t for s, t in finite if s >= threshold]
        p, r = sum(predicted) / len(predicted), sum(predicted) / n_positives
        points.append((r, p))
        best_f1 = max(best_f1, 2 * p * r / (p + r) if p + r else 0.0)
    area = sum((r1 - r0) * (p0 + p1) / 2 for (r0, p0), (r1, p1) in zip(points, points[1:]))
    return area, best_f1


def test_auc_and_f1max_match_a_direct_count_on_random_mixed_data():
    rng = np.random.default_rng(1)
    for _ in range(200):
        n = int(rng.integers(1, 30))
        scores = np.round(rng.random(n), 1)  # many ties
        scores[rng.random(n) < 0.1] = np.nan  # queries without a candidate
        is_loop = rng.random(n) < 0.5
        n_positives = int(is_loop.sum() + rng.integers(0, 3))  # loops never chosen
        if n_positives == 0:
            continue
        area, best_f1 = _reference(scores, is_loop, n_positives)
        curve = pr_curve(scores, is_loop, n_positives)
        assert pr_auc(curve) == pytest.approx(area)
        assert f1_max(curve)[0] == pytest.approx(best_f1)


def test_training_pair_metrics_are_the_same_curve():
    from overlapnet_ros.training import metrics as training
    rng = np.random.default_rng(2)
    for _ in range(50):
        n = int(rng.integers(2, 40))
        scores, labels = np.round(rng.random(n), 2), rng.random(n) < 0.4
        if not labels.any():
            assert np.isnan(training.pr_auc(scores, labels))
            continue
        # Pair level: every pair is a prediction and every true pair a positive.
        area, best_f1 = _reference(scores, labels, int(labels.sum()))
        assert training.pr_auc(scores, labels) == pytest.approx(area)
        assert training.f1_max(scores, labels) == pytest.approx(best_f1)


def test_recall_at_n_matches_a_direct_count_on_random_rankings():
    rng = np.random.default_rng(3)
    ranked = [rng.random(int(rng.integers(0, 40))) < 0.1 for _ in range(300)]
    # Some queries have a loop among their candidates that the ranking never reached.
    has_loop = np.array([flags.any() or rng.random() < 0.2 for flags in ranked])
    n_values = [1, 2, 5, 10, 25]
    expected = [np.mean([bool(flags[:n].any()) for flags, h in zip(ranked, has_loop) if h])
                for n in n_values]
    got = recall_at_n(first_hit_rank(ranked), has_loop, n_values)
    np.testing.assert_allclose(got, expected)
    assert 0 < got[0] < got[-1] < 1


def test_yaw_summary_by_revisit_kind():
    from overlapnet_ros.eval.metrics import yaw_summary
    overlap = np.full(6, 0.5)
    error = np.array([1.0, 3.0, 10.0, 0.5, 2.0, 20.0])
    true_yaw = np.array([5.0, -40.0, 90.0, -100.0, 179.0, -150.0])
    summary = yaw_summary(overlap, error, true_yaw)
    assert summary['n'] == 6 and summary['within_5deg'] == pytest.approx(4 / 6)
    kinds = summary['by_heading']
    assert kinds['same_direction']['n'] == 2 and kinds['same_direction']['mean'] == 2.0
    assert kinds['crossing']['n'] == 2 and kinds['crossing']['within_5deg'] == 0.5
    assert kinds['reverse']['n'] == 2 and kinds['reverse']['median'] == 11.0
    assert 'by_heading' not in yaw_summary(overlap, error)


def test_wilson_interval_of_a_recall():
    """The 95 % Wilson interval, checked against its closed form."""
    for hits, n in ((44, 47), (40, 49), (0, 5), (47, 47)):
        p, z = hits / n, 1.959963984540054
        centre = (p + z * z / (2 * n)) / (1 + z * z / n)
        half = z * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
        assert wilson_interval(hits, n) == pytest.approx([centre - half, centre + half],
                                                         abs=1e-9)
    assert wilson_interval(44, 47) == pytest.approx([0.828, 0.978], abs=1e-3)
    assert wilson_interval(0, 0) == [None, None]
