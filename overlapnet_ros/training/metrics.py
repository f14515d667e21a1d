"""
Validation metrics (paper Sec. IV): overlap error, precision-recall AUC, F1max, yaw error.

A pair is a true loop when its ground-truth overlap exceeds the loop threshold (0.3); the
predicted overlap is the score that is thresholded.
"""

import numpy as np
from overlapnet_ros.core.geometry.poses import wrap_deg
from overlapnet_ros.eval import metrics as curve_metrics


def pair_curve(scores, labels) -> curve_metrics.PRCurve:
    """
    Sweep the precision-recall curve of (M,) pair scores with (M,) true-loop labels.

    Every pair is a prediction and every true-loop pair a positive (the recall denominator),
    swept by ``eval.metrics.pr_curve``, the one definition of the curve.
    """
    labels = np.asarray(labels, dtype=bool).reshape(-1)
    return curve_metrics.pr_curve(scores, labels, int(labels.sum()))


def pr_auc(scores, labels) -> float:
    """Area under the pair-level PR curve (``eval.metrics.pr_auc``); NaN without positives."""
    return curve_metrics.pr_auc(pair_curve(scores, labels))


def f1_max(scores, labels) -> float:
    """Best F1 = 2PR / (P + R) over the pair-level curve; NaN without positives."""
    return curve_metrics.f1_max(pair_curve(scores, labels))[0]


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
