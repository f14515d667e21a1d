"""
The one place that converts between correlation-head bins and signed relative yaw.

The correlation head (paper Sec. III-C) pads the left (current) feature volume cyclically by
half its width and slides the right (reference) volume over it. If the reference features
are the current ones rolled right by ``k`` columns, the peak is at bin ``(-k - W // 2) mod W``;
with W = 360 columns that is ``180 - k``, the authors' ``yaw = 180 - argmax``.

Sign convention: ``yaw_deg`` is the ground truth's ``geometry.relative_yaw_deg(pose_current,
pose_reference)``, the yaw of the reference sensor seen from the current one, counter-clockwise
positive. A reference sensor turned by +theta sees the scene at azimuth ``phi - theta``, which
the projection (column ``0.5 (1 - atan2(y, x) / pi) W``) puts ``theta W / 360`` columns to the
right: the reference range image is the current one rolled right by theta.
"""

import numpy as np
from overlapnet_ros.core.geometry.poses import wrap_deg

YAW_BINS = 360  # leg output width of the published network: one bin per degree


def yaw_bin_to_deg(bins, n_bins: int = YAW_BINS):
    """
    Convert correlation-head bins (argmax indices) to signed relative yaw.

    bins: int array-like in [0, n_bins). Returns float64 degrees in [-180, 180).
    """
    bins = np.asarray(bins, dtype=np.float64)
    return wrap_deg(-(bins + n_bins // 2) * (360.0 / n_bins))


def yaw_deg_to_bin(yaw_deg, n_bins: int = YAW_BINS):
    """
    Convert signed relative yaw (degrees) to the nearest correlation-head bin.

    The inverse of ``yaw_bin_to_deg`` on bin centres; the training label of a pair.
    Returns int64 bins in [0, n_bins).
    """
    yaw_deg = np.asarray(yaw_deg, dtype=np.float64)
    bins = np.floor(-yaw_deg * (n_bins / 360.0) + 0.5) - n_bins // 2
    return (bins.astype(np.int64) % n_bins).astype(np.int64)


def peak_bins(scores, refine: bool = False) -> np.ndarray:
    """
    Peak bin of each row of (K, N) correlation scores: the argmax, or refined below one bin.

    refine: fit a parabola through the peak and its two (circular) neighbours and return its
    vertex, a float in [peak - 0.5, peak + 0.5]; ``yaw_bin_to_deg`` takes fractional bins.
    """
    scores = np.asarray(scores, dtype=np.float64)
    peak = scores.argmax(axis=-1)
    if not refine:
        return peak
    rows = np.arange(len(scores))
    n_bins = scores.shape[-1]
    left = scores[rows, (peak - 1) % n_bins]
    centre = scores[rows, peak]
    right = scores[rows, (peak + 1) % n_bins]
    curvature = left - 2.0 * centre + right
    safe = np.where(curvature < 0, curvature, -1.0)  # a flat or dipped peak stays put
    offset = np.where(curvature < 0, 0.5 * (left - right) / safe, 0.0)
    return peak + np.clip(offset, -0.5, 0.5)
