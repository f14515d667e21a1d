"""Precision-recall, AUC, F1max and recall@N against hand-computed cases."""

import numpy as np
from overlapnet_ros.eval.metrics import (f1_max, first_hit_rank, pr_auc, pr_curve, recall_at_n,
                                         summarise)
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
