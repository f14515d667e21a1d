"""
Loop-closure metrics of the paper's protocol: precision-recall, its AUC, F1max, recall@N.

Every query contributes at most one prediction, its best candidate: a score (higher = more
confident: the predicted overlap, or minus a baseline's distance) and whether that candidate
is a true loop. Sweeping a threshold t over the scores, the queries with score >= t are the
predicted loops; precision = true ones among them / all of them, recall = true ones / the
number of queries that have a true loop at all (``n_positives``, fixed by the caller). A
query's ranked candidates give ``first_hit``: the 1-based rank of its first true loop
(``np.inf`` if none was found), from which recall@N follows.
"""

from dataclasses import dataclass

import numpy as np
from scipy.stats import binomtest

RECALL_N = tuple(range(1, 26))  # the N of recall@N, as in the paper's recall figure


@dataclass
class PRCurve:
    """
    A precision-recall curve, one point per distinct score, strictest threshold first.

    thresholds, precision, recall: (T,) float64; n_positives: the recall denominator.
    """

    thresholds: np.ndarray
    precision: np.ndarray
    recall: np.ndarray
    n_positives: int


def pr_curve(scores, is_loop, n_positives: int) -> PRCurve:
    """
    Sweep the threshold over the (Q,) scores of Q predictions with (Q,) true-loop flags.

    NaN scores (queries without a candidate) never count as predicted. Tied scores enter
    together, so a threshold is never placed between equal scores. Raises ValueError when
    more predictions are true than ``n_positives`` allows.
    """
    scores = np.asarray(scores, dtype=np.float64).ravel()
    is_loop = np.asarray(is_loop, dtype=bool).ravel()
    if scores.shape != is_loop.shape:
        raise ValueError(f'scores {scores.shape} and is_loop {is_loop.shape} differ in shape')
    keep = np.isfinite(scores)
    scores, is_loop = scores[keep], is_loop[keep]
    if int(is_loop.sum()) > n_positives:
        raise ValueError(f'{int(is_loop.sum())} true predictions but only {n_positives} '
                         'queries with a true loop')
    if len(scores) == 0:
        empty = np.zeros(0)
        return PRCurve(empty, empty, empty.copy(), int(n_positives))
    order = np.argsort(-scores, kind='stable')
    scores, is_loop = scores[order], is_loop[order]
    true_positives = np.cumsum(is_loop)
    # The last index of each group of equal scores: all of the group is predicted at once.
    last = np.flatnonzero(np.append(scores[1:] != scores[:-1], True))
    predicted = last + 1
    precision = true_positives[last] / predicted
    recall = (true_positives[last] / n_positives if n_positives > 0
              else np.full(len(last), np.nan))
    return PRCurve(scores[last], precision.astype(np.float64), recall.astype(np.float64),
                   int(n_positives))


def pr_auc(curve: PRCurve) -> float:
    """
    Area under the precision-recall curve, trapezoidal, from the point (recall 0, precision 1).

    The same convention as scikit-learn's ``auc(recall, precision)`` on its curve. A curve
    that never reaches recall 1 ends where its recall ends. NaN without positives.
    """
    if curve.n_positives <= 0:
        return float('nan')
    recall = np.concatenate([[0.0], curve.recall])
    precision = np.concatenate([[1.0], curve.precision])
    return float(np.sum(np.diff(recall) * (precision[1:] + precision[:-1]) / 2.0))


def f1_max(curve: PRCurve) -> tuple[float, float]:
    """Return (the largest F1 = 2PR/(P+R) over the curve, its threshold); (0, NaN) if none."""
    if curve.n_positives <= 0:
        return float('nan'), float('nan')
    p, r = curve.precision, curve.recall
    f1 = np.where(p + r > 0, 2.0 * p * r / np.maximum(p + r, 1e-300), 0.0)
    if len(f1) == 0 or f1.max() <= 0:
        return 0.0, float('nan')
    best = int(np.argmax(f1))
    return float(f1[best]), float(curve.thresholds[best])


def first_hit_rank(ranked_is_loop: list) -> np.ndarray:
    """
    1-based rank of the first true loop in each query's ranked candidates, ``inf`` if none.

    ranked_is_loop: per query, a (K_q,) bool array in ranking order. Returns (Q,) float64.
    """
    out = np.full(len(ranked_is_loop), np.inf)
    for q, flags in enumerate(ranked_is_loop):
        hits = np.flatnonzero(np.asarray(flags, dtype=bool))
        if len(hits):
            out[q] = hits[0] + 1
    return out


def recall_at_n(first_hit, has_loop, n_values) -> np.ndarray:
    """
    Recall@N: of the queries with a true loop, the share whose top N candidates hold one.

    first_hit: (Q,) ranks from ``first_hit_rank``; has_loop: (Q,) bool, the denominator;
    n_values: the N to report. Returns (len(n_values),) float64 (NaN without positives).
    """
    first_hit = np.asarray(first_hit, dtype=np.float64)
    has_loop = np.asarray(has_loop, dtype=bool)
    if np.any(np.isfinite(first_hit) & ~has_loop):
        raise ValueError('a query with a true loop among its candidates is not in has_loop')
    n_values = np.asarray(n_values)
    if not has_loop.any():
        return np.full(len(n_values), np.nan)
    hits = first_hit[has_loop]
    return (hits[None, :] <= n_values[:, None]).mean(axis=1)


def summarise(scores, first_hit, has_loop, n_values) -> dict:
    """
    Every number of one method from its per-query results.

    scores: (Q,) score of each query's best candidate (NaN: none); first_hit: (Q,) rank of the
    first true loop (1: the best candidate is a true loop); has_loop: (Q,) bool; n_values:
    the N of recall@N. Returns auc, f1max (with its threshold, precision and recall),
    recall_at_n (list), n_queries, n_predicted, n_with_loop, and the curve itself.
    """
    scores = np.asarray(scores, dtype=np.float64)
    first_hit = np.asarray(first_hit, dtype=np.float64)
    has_loop = np.asarray(has_loop, dtype=bool)
    curve = pr_curve(scores, first_hit == 1, int(has_loop.sum()))
    f1, threshold = f1_max(curve)
    at = np.flatnonzero(curve.thresholds == threshold)
    return {
        'auc': pr_auc(curve), 'f1max': f1, 'f1max_threshold': threshold,
        'f1max_precision': float(curve.precision[at[0]]) if len(at) else float('nan'),
        'f1max_recall': float(curve.recall[at[0]]) if len(at) else float('nan'),
        'recall_at_n': recall_at_n(first_hit, has_loop, n_values).tolist(),
        'n_queries': int(len(scores)), 'n_predicted': int(np.isfinite(scores).sum()),
        'n_with_loop': int(has_loop.sum()), 'curve': curve,
    }


def wilson_interval(hits: int, n: int) -> list:
    """
    Return the 95 % Wilson score interval [low, high] of hits out of n; [None, None] if n 0.

    How far a recall over n queries can move by chance: over the 47 queries with a loop of
    the 1,088-scan simulator drive, a recall@1 of 44 / 47 = 0.936 spans [0.83, 0.98].
    """
    if not n:
        return [None, None]
    interval = binomtest(int(hits), int(n)).proportion_ci(0.95, method='wilson')
    return [float(interval.low), float(interval.high)]


# revisit kinds by the true relative heading |yaw| (degrees): [low, high)
HEADINGS = {'same_direction': (0.0, 45.0), 'crossing': (45.0, 135.0), 'reverse': (135.0, 181.0)}


def _errors(error: np.ndarray) -> dict:
    return {'n': int(len(error)),
            'mean': float(error.mean()) if len(error) else None,
            'std': float(error.std()) if len(error) else None,
            'median': float(np.median(error)) if len(error) else None,
            'within_5deg': float((error <= 5.0).mean()) if len(error) else None}


def yaw_summary(overlap: np.ndarray, error: np.ndarray, true_yaw=None) -> dict:
    """
    Yaw errors (M,) in degrees: mean, std, median, share within 5 deg, per overlap bin.

    true_yaw: (M,) true relative yaws; then also per revisit kind (``HEADINGS``: same
    direction, crossing, reverse).
    """
    by_overlap = []
    for lo, hi in ((0.3, 0.5), (0.5, 0.7), (0.7, 0.9), (0.9, 1.0)):
        inside = (overlap > lo) & (overlap <= hi)
        by_overlap.append({'overlap_min': lo, 'overlap_max': hi, 'n': int(inside.sum()),
                           'mean': float(error[inside].mean()) if inside.any() else None})
    out = _errors(error) | {'by_overlap': by_overlap}
    if true_yaw is not None:
        heading = np.abs(np.asarray(true_yaw, np.float64))
        out['by_heading'] = {name: _errors(error[(heading >= lo) & (heading < hi)])
                             for name, (lo, hi) in HEADINGS.items()}
    return out


def icp_summary(rows: np.ndarray) -> dict:
    """Summarise (M, 5) rows (query, candidate, GT overlap, identity error, yaw error)."""
    out = {'n': int(len(rows))}
    for column, name in ((3, 'identity'), (4, 'yaw_seeded')):
        err = rows[:, column]
        out[name] = {'median': float(np.median(err)) if len(err) else None,
                     'mean': float(err.mean()) if len(err) else None,
                     'within_1m': float((err < 1.0).mean()) if len(err) else None}
    out['by_overlap'] = []
    for lo, hi in ((0.3, 0.5), (0.5, 0.7), (0.7, 1.0)):
        inside = (rows[:, 2] > lo) & (rows[:, 2] <= hi)
        out['by_overlap'].append({
            'overlap_min': lo, 'overlap_max': hi, 'n': int(inside.sum()),
            **{name: float(np.median(rows[inside, c])) if inside.any() else None
               for c, name in ((3, 'identity_median'), (4, 'yaw_seeded_median'))}})
    return out


def runtime_summary(timings_ms: dict) -> dict:
    """Per stage: median, p95, max (ms) and the sample count; empty stages are left out."""
    out = {}
    for stage, values in timings_ms.items():
        values = np.asarray(values, dtype=np.float64)
        if len(values):
            out[stage] = {'median': float(np.median(values)),
                          'p95': float(np.percentile(values, 95)),
                          'max': float(values.max()), 'n': int(len(values))}
    return out
