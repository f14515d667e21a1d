"""
Validation metrics (paper Sec. IV): overlap error, precision-recall AUC, F1max, yaw error.

A pair is a true loop when its ground-truth overlap exceeds the loop threshold (0.3); the
predicted overlap is the score that is thresholded.
"""

import numpy as np
from overlapnet_ros.core.geometry.poses import wrap_deg


def precision_recall(scores, labels):
    """
    Precision and recall at every distinct score threshold, from the highest score down.

    scores: (M,) float; labels: (M,) bool. Returns precision, recall, thresholds (each
    (T,)), where entry t counts every pair with score >= thresholds[t] as a detected loop.
    """
    scores = np.asarray(scores, dtype=np.float64).reshape(-1)
    labels = np.asarray(labels, dtype=bool).reshape(-1)
    order = np.argsort(-scores, kind='stable')
    scores, labels = scores[order], labels[order]
    # last index of each run of equal scores: ties are accepted or rejected together
    last = np.flatnonzero(np.r_[np.diff(scores) != 0, True])
    true_pos = np.cumsum(labels)[last]
    detected = last + 1
    precision = true_pos / detected
    recall = true_pos / max(int(labels.sum()), 1)
    return precision, recall, scores[last]


def pr_auc(scores, labels) -> float:
    """
    Area under the precision-recall curve (trapezoids over recall), NaN without positives.

    The curve starts at (recall 0, precision 1), as scikit-learn's ``precision_recall_curve``
    followed by ``auc``, which the authors' evaluation used.
    """
    labels = np.asarray(labels, dtype=bool)
    if not labels.any():
        return float('nan')
    precision, recall, _ = precision_recall(scores, labels)
    precision = np.r_[1.0, precision]
    recall = np.r_[0.0, recall]
    return float(np.sum(np.diff(recall) * 0.5 * (precision[1:] + precision[:-1])))


def f1_max(scores, labels) -> float:
    """Best F1 = 2PR / (P + R) over all thresholds; NaN without positives."""
    labels = np.asarray(labels, dtype=bool)
    if not labels.any():
        return float('nan')
    precision, recall, _ = precision_recall(scores, labels)
    with np.errstate(invalid='ignore', divide='ignore'):
        f1 = np.where(precision + recall > 0,
                      2 * precision * recall / (precision + recall), 0.0)
    return float(f1.max())


def yaw_errors_deg(predicted_deg, true_deg) -> np.ndarray:
    """Absolute wrapped yaw differences, (M,) float64 degrees in [0, 180]."""
    return np.abs(wrap_deg(np.asarray(predicted_deg) - np.asarray(true_deg)))


def validation_metrics(overlap_pred, yaw_pred_deg, overlap_true, yaw_true_deg,
                       loop_threshold: float = 0.3) -> dict:
    """
    All validation numbers of one pass over labelled pairs.

    overlap_pred, overlap_true: (M,) in [0, 1]; yaw_pred_deg, yaw_true_deg: (M,) degrees.
    Returns overlap_mae, auc, f1_max, yaw_error_mean_deg / yaw_error_std_deg (over true
    loops, overlap > loop_threshold), pairs and loops.
    """
    overlap_pred = np.asarray(overlap_pred, dtype=np.float64)
    overlap_true = np.asarray(overlap_true, dtype=np.float64)
    loops = overlap_true > loop_threshold
    errors = yaw_errors_deg(yaw_pred_deg, yaw_true_deg)[loops]
    return {
        'overlap_mae': float(np.mean(np.abs(overlap_pred - overlap_true))),
        'auc': pr_auc(overlap_pred, loops),
        'f1_max': f1_max(overlap_pred, loops),
        'yaw_error_mean_deg': float(errors.mean()) if len(errors) else float('nan'),
        'yaw_error_std_deg': float(errors.std()) if len(errors) else float('nan'),
        'pairs': int(len(overlap_true)),
        'loops': int(loops.sum()),
    }
