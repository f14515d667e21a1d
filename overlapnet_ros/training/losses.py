"""
The training losses of OverlapNet (paper Sec. III-D and the circular network's).

Defaults (``overlap_loss: bce``, ``yaw_loss: softmax``) are the circular network's:

- Overlap: binary cross entropy of the predicted overlap against the ground-truth overlap
  as a soft label, per pair weighted. Its gradient in logit space is ``o_hat - o`` whatever
  the error. Eq. 8's scaled sigmoid (``paper``) saturates: at an error of 0.5 its gradient is
  ~1e-3 of its peak, so a far look-alike predicted at 0.8 is never corrected. Measured on
  the first shipped model (issue 9): that is the retrieval failure mode.
- Yaw: softmax cross entropy of the yaw logits (correlation / learned temperature) over
  the N bins against a wrapped Gaussian of ``yaw_label_sigma_deg`` around the exact yaw
  (the target is fractional, so 0.8-degree bins need no rounding).

The paper network's choices (``overlap_loss: paper``, ``yaw_loss: bce``):

- Overlap: eq. 8, ``L_O = sigmoid(s (|o_hat - o| + a) - b)`` with a = 0.25, b = 12, s = 24,
  averaged over the batch. It is ~0 for errors below 0.1 and ~1 above 0.9.
- Yaw: a binary cross entropy on each of the N correlation-head bins against a one-hot
  label at ``yaw_bins.yaw_deg_to_bin(yaw_deg)`` (or, with ``yaw_label_sigma_deg > 0``, a
  Gaussian of that width around the exact yaw, peak 1), averaged over the N bins as the
  authors' Keras loss is (the paper's sum over bins is N times it). The positive bin is
  weighted by ``yaw_pos_weight`` (default N - 1: positive and negative bins weigh the same,
  like the authors' weighted cross entropy).
- The BCE logits: the correlation scores are dot products of ReLU features, so they are
  never negative and a sigmoid of them never drops below 0.5. On those ``raw`` scores (the
  authors' choice) the cheapest way to lower the loss of the 359 negative bins is to shrink
  every feature: on two KITTI pairs, 8 steps left the yaw loss stuck at 2 ln 2 and 90 % of
  the leg features at zero (mean 30 times smaller). The default ``standardized`` logits are
  the per-pair z-scores of the scores minus ``yaw_z_offset`` (3): invariant to the feature
  scale, so there is nothing to gain by collapsing, and the negatives sit near -3. Both
  are monotone per pair, so the argmax, hence inference and checkpoints, are the same
  either way.
- Only pairs with ground-truth overlap above ``yaw_min_overlap`` (0.3, the paper's value;
  the authors' code used 0.7) contribute to the yaw loss; its mean is over those pairs.
- Combined: ``overlap_weight * L_O + yaw_weight * L_Y`` = 5 : 1 by default, the authors'
  weighting. With the mean over bins, the paper's ``L_O + 5 L_Y`` (sum over bins) would
  weigh yaw ~1800 times the overlap term, so we follow the code.
"""

from typing import Literal

import numpy as np
from overlapnet_ros.core.geometry.poses import wrap_deg
from overlapnet_ros.core.network.yaw_bins import yaw_bin_to_deg, yaw_deg_to_bin
from pydantic import BaseModel, ConfigDict, Field
import torch
from torch.nn import functional as F


class LossConfig(BaseModel):
    """Weights and constants of the combined loss."""

    model_config = ConfigDict(extra='forbid', frozen=True)

    overlap_loss: Literal['bce', 'paper'] = Field(
        'bce', description='bce: soft-label cross entropy; paper: eq. 8 scaled sigmoid')
    yaw_loss: Literal['softmax', 'bce'] = Field(
        'softmax', description='softmax: cross entropy over bins; bce: per-bin (authors)')

    overlap_weight: float = Field(5.0, ge=0, description='weight of the overlap loss')
    yaw_weight: float = Field(1.0, ge=0, description='weight of the yaw loss')
    a: float = Field(0.25, description='overlap loss offset a (eq. 8)')
    b: float = Field(12.0, description='overlap loss offset b (eq. 8)')
    s: float = Field(24.0, gt=0, description='overlap loss scale s (eq. 8)')
    yaw_min_overlap: float = Field(0.3, ge=0, le=1,
                                   description='train yaw only on pairs with more overlap')
    yaw_pos_weight: float | None = Field(None, gt=0,
                                         description='weight of the positive bin; None: N - 1')
    yaw_label_sigma_deg: float = Field(1.0, ge=0,
                                       description='0: one-hot label; > 0: Gaussian label')
    yaw_logits: Literal['raw', 'standardized'] = Field(
        'standardized', description='BCE on raw correlation scores or on per-pair z-scores')
    yaw_z_offset: float = Field(3.0, description='standardized: BCE logits are z - offset')
    inbatch_negative_weight: float = Field(
        0.5, ge=0, description='weight of the in-batch negatives relative to the batch '
        '(circular network; 0: off)')
    inbatch_min_distance_m: float = Field(
        150.0, gt=0, description='sensors farther apart cannot overlap (2 x GT range cap)')
    descriptor_weight: float = Field(
        1.0, ge=0, description='weight of the global descriptor loss (models with one)')
    descriptor_temperature: float = Field(0.1, gt=0, description='InfoNCE temperature')
    descriptor_min_overlap: float = Field(
        0.3, ge=0, le=1, description='a pair with more ground-truth overlap is a positive')


def overlap_loss(predicted: torch.Tensor, target: torch.Tensor, a: float = 0.25,
                 b: float = 12.0, s: float = 24.0) -> torch.Tensor:
    """Eq. 8 averaged over the batch; predicted, target: (B,) overlaps in [0, 1]."""
    return torch.sigmoid(s * ((predicted - target).abs() + a) - b).mean()


def weighted_overlap_loss(predicted: torch.Tensor, target: torch.Tensor,
                          weight: torch.Tensor | None = None,
                          config: 'LossConfig | None' = None) -> torch.Tensor:
    """
    Compute the configured overlap loss of (M,) pairs, weighted (``weight`` (M,), None: 1 each).

    Returns the weighted mean (0 attached to the graph when M is 0).
    """
    config = config or LossConfig()
    predicted, target = predicted.float(), target.float()
    if config.overlap_loss == 'paper':
        per_pair = torch.sigmoid(config.s * ((predicted - target).abs() + config.a) - config.b)
    else:
        # written out: F.binary_cross_entropy raises on NaN, which must reach the trainer's
        # non-finite check as a NaN loss instead
        p = predicted.clamp(1e-6, 1 - 1e-6)
        per_pair = -(target * torch.log(p) + (1 - target) * torch.log1p(-p))
    if weight is None:
        weight = torch.ones_like(per_pair)
    total = weight.sum()
    if float(total) <= 0:
        return predicted.sum() * 0.0
    return (per_pair * weight).sum() / total


def yaw_targets(yaw_deg, n_bins: int, sigma_deg: float = 0.0) -> np.ndarray:
    """
    Training labels of the correlation head for relative yaws (degrees, (B,)).

    One-hot at ``yaw_deg_to_bin`` when sigma_deg is 0; else exp(-d^2 / (2 sigma^2)) with d
    the wrapped distance (degrees) of each bin's yaw to the exact yaw. Returns (B, n_bins)
    float32.
    """
    yaw_deg = np.asarray(yaw_deg, dtype=np.float64).reshape(-1)
    if sigma_deg <= 0:
        targets = np.zeros((len(yaw_deg), n_bins), dtype=np.float32)
        targets[np.arange(len(yaw_deg)), yaw_deg_to_bin(yaw_deg, n_bins)] = 1.0
        return targets
    centres = yaw_bin_to_deg(np.arange(n_bins), n_bins)
    distance = wrap_deg(centres[None, :] - yaw_deg[:, None])
    return np.exp(-0.5 * (distance / sigma_deg) ** 2).astype(np.float32)


def standardize(logits: torch.Tensor, eps: float = 1e-6) -> torch.Tensor:
    """
    Per-row z-scores of (B, N) scores: (s - mean) / sqrt(var + eps); the argmax is unchanged.

    eps sits under the root so that a constant row (all features zero) has a finite gradient;
    ``Tensor.std`` has an infinite one there.
    """
    mean = logits.mean(dim=-1, keepdim=True)
    return (logits - mean) / torch.sqrt(logits.var(dim=-1, keepdim=True) + eps)


def yaw_loss(logits: torch.Tensor, yaw_deg: torch.Tensor, overlap: torch.Tensor,
             config: LossConfig | None = None) -> torch.Tensor:
    """
    Weighted BCE of (B, N) correlation-head logits, over pairs with enough overlap.

    yaw_deg: (B,) ground-truth relative yaw; overlap: (B,) ground-truth overlap. Returns a
    scalar (0, still attached to the graph, when no pair qualifies).
    """
    config = config or LossConfig()
    n_bins = logits.shape[-1]
    keep = overlap > config.yaw_min_overlap
    if not bool(keep.any()):
        return logits.sum() * 0.0
    logits = logits[keep].float()
    if config.yaw_loss == 'bce' and config.yaw_logits == 'standardized':
        logits = standardize(logits) - config.yaw_z_offset
    targets = torch.from_numpy(yaw_targets(yaw_deg[keep].detach().cpu().numpy(), n_bins,
                                           config.yaw_label_sigma_deg)).to(logits.device)
    if config.yaw_loss == 'softmax':
        targets = targets / targets.sum(dim=-1, keepdim=True)
        return -(targets * torch.log_softmax(logits, dim=-1)).sum(dim=-1).mean()
    pos_weight = config.yaw_pos_weight if config.yaw_pos_weight is not None else n_bins - 1.0
    return F.binary_cross_entropy_with_logits(
        logits, targets, pos_weight=torch.tensor(pos_weight, device=logits.device))


def combined_loss(overlap_pred: torch.Tensor, yaw_logits: torch.Tensor,
                  overlap: torch.Tensor, yaw_deg: torch.Tensor,
                  config: LossConfig | None = None):
    """
    Return the total training loss and its parts (floats) for one batch.

    overlap_pred: (B,) network overlap; yaw_logits: (B, N); overlap, yaw_deg: (B,) labels.
    Returns (total scalar tensor, {'overlap': L_O, 'yaw': L_Y}).
    """
    config = config or LossConfig()
    l_overlap = weighted_overlap_loss(overlap_pred, overlap, None, config)
    l_yaw = yaw_loss(yaw_logits, yaw_deg, overlap, config)
    total = config.overlap_weight * l_overlap + config.yaw_weight * l_yaw
    return total, {'overlap': float(l_overlap.detach()), 'yaw': float(l_yaw.detach())}


def descriptor_loss(current: torch.Tensor, reference: torch.Tensor, overlap: torch.Tensor,
                    negatives: torch.Tensor, config: LossConfig | None = None) -> torch.Tensor:
    """
    Return the InfoNCE loss of the descriptors: a pair's scans nearer than known negatives.

    current, reference: (B, D) unit descriptors of the B pairs' scans; overlap: (B,) labels;
    negatives: (M, 2) index pairs (i, j) whose current i and reference j cannot overlap
    (``step.inbatch_negatives``). A pair over ``descriptor_min_overlap`` is a positive; its
    row's negatives are its known cross pairs and every pair of the batch without overlap.
    Returns the mean over rows with a positive (0 attached to the graph when none has one).
    """
    config = config or LossConfig()
    size = len(current)
    similarity = current.float() @ reference.float().T / config.descriptor_temperature
    known = torch.zeros(size, size, dtype=torch.bool, device=current.device)
    if len(negatives):
        known[negatives[:, 0], negatives[:, 1]] = True
    empty = overlap <= 0.05  # far and hard-negative pairs: their reference is a negative too
    known[:, empty] = known[:, empty] | ~torch.eye(size, dtype=torch.bool,
                                                   device=current.device)[:, empty]
    known[empty, empty] = True
    positive = overlap > config.descriptor_min_overlap
    if not bool(positive.any()):
        return similarity.sum() * 0.0
    eye = torch.eye(size, dtype=torch.bool, device=current.device)
    logits = similarity.masked_fill(~(known | eye), float('-inf'))[positive]
    target = positive.nonzero()[:, 0]
    return F.cross_entropy(logits, target)
