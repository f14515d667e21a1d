"""
One training step of OverlapNet: the forward pass as trained, the loss, the update.

``PairForward`` is the module that torch's DistributedDataParallel wraps: both legs in one
batch under bfloat16 autocast (optional). The paper's delta head runs under autocast too,
its correlation head in float32 (raw dot products of 128 x 360 features, whose bfloat16
rounding would blur the yaw peak); the circular network's heads run in float32.

The global descriptor (a model with one) gets an InfoNCE loss over the batch's scans: each
pair with overlap nearer than its known negatives (``losses.descriptor_loss``).

In-batch negatives (circular network): the pairs of a batch come from different places, so
the current scan of pair i and the reference scan of pair j != i are a free negative when
they are known not to overlap: from different sequences, or from one sequence with sensors
farther apart than twice the ground truth's range. Their overlap loss (label 0) adds
``inbatch_negative_weight`` times the batch's weight; the yaw loss skips them.
"""

import numpy as np
from overlapnet_ros.core.network.model import OverlapNet
from overlapnet_ros.training.losses import (descriptor_loss, LossConfig, weighted_overlap_loss,
                                            yaw_loss)
import torch
from torch import nn


def inbatch_negatives(sequence: torch.Tensor, positions: torch.Tensor,
                      min_distance_m: float) -> torch.Tensor:
    """
    (M, 2) index pairs (i, j), i != j, whose current i and reference j cannot overlap.

    sequence: (B,) folder numbers; positions: (B, 2, 3) current / reference sensor positions
    (NaN when unknown: then only pairs across sequences count).
    """
    sequence = sequence.cpu().numpy()
    positions = positions.cpu().numpy()
    i, j = np.nonzero(~np.eye(len(sequence), dtype=bool))
    distance = np.linalg.norm(positions[i, 0] - positions[j, 1], axis=1)
    known = (sequence[i] != sequence[j]) | (np.nan_to_num(distance, nan=0.0) > min_distance_m)
    return torch.from_numpy(np.stack([i[known], j[known]], axis=1).astype(np.int64))


class PairForward(nn.Module):
    """Overlap (B,) and yaw logits (B, W') of (B, C, H, W) current / reference inputs."""

    def __init__(self, model: OverlapNet, bf16: bool = True, blocked: bool = True):
        super().__init__()
        self.model = model
        self.bf16 = bf16
        self.blocked = blocked
        self.descriptors = None  # (current, reference) descriptors of the last forward

    def forward(self, left: torch.Tensor, right: torch.Tensor,
                cross: torch.Tensor | None = None):
        """
        Run both legs (one batch) and the heads on the B pairs, then on the M ``cross`` pairs.

        cross: (M, 2) (current i, reference j) index pairs (circular network only). Returns
        overlap (B + M,) and yaw logits (B + M, W').
        """
        device_type = left.device.type
        images = torch.cat([left, right]).contiguous(memory_format=torch.channels_last)
        if not self.model.is_paper:
            with torch.autocast(device_type, dtype=torch.bfloat16, enabled=self.bf16):
                features = self.model.embed(images)
            current, reference = features.float().split(len(left))
            if self.model.has_descriptor:
                self.descriptors = self.model.describe(features).split(len(left))
            if cross is not None and len(cross):
                current = torch.cat([current, current[cross[:, 0]]])
                reference = torch.cat([reference, reference[cross[:, 1]]])
            return self.model.heads(current, reference)
        with torch.autocast(device_type, dtype=torch.bfloat16, enabled=self.bf16):
            features = self.model.embed(images)
            current, reference = features.split(len(left))
            if self.blocked:
                overlap = self.model.delta_head.forward_blocked(current, reference)
            else:
                overlap = self.model.delta_head(current, reference)
        yaw_logits = self.model.correlation_head(current.float(), reference.float())
        return overlap.float(), yaw_logits


def train_step(forward: nn.Module, optimizer: torch.optim.Optimizer, batch: dict,
               loss_config: LossConfig, device: torch.device,
               grad_clip: float | None = None):
    """
    Run one optimiser step on a batch from ``PairDataset``; returns (loss, parts) floats.

    forward: a PairForward, or the DistributedDataParallel wrapping one. A batch whose loss
    or gradient is not finite leaves the weights as they are (no update; parts['skipped']
    is True), so one bad batch cannot poison the weights (a non-finite gradient reaching
    Adam made every weight NaN at step 625 of a simulator run). With grad_clip the
    gradient's norm is clipped to it.
    """
    left = batch['left'].to(device, non_blocking=True)
    right = batch['right'].to(device, non_blocking=True)
    overlap_true = batch['overlap'].to(device)
    size = len(left)
    model = getattr(forward, 'module', forward).model
    cross = None
    if loss_config.inbatch_negative_weight > 0 and not model.is_paper and 'sequence' in batch:
        cross = inbatch_negatives(batch['sequence'], batch['positions'],
                                  loss_config.inbatch_min_distance_m).to(device)
    overlap, yaw_logits = forward(left, right, cross) if cross is not None else forward(
        left, right)
    n_cross = len(overlap) - size
    target = torch.cat([overlap_true, overlap_true.new_zeros(n_cross)])
    weight = torch.cat([torch.ones(size, device=device),
                        torch.full((n_cross,), loss_config.inbatch_negative_weight * size
                                   / max(n_cross, 1), device=device)])
    l_overlap = weighted_overlap_loss(overlap, target, weight, loss_config)
    l_yaw = yaw_loss(yaw_logits[:size], batch['yaw_deg'].to(device), overlap_true, loss_config)
    loss = loss_config.overlap_weight * l_overlap + loss_config.yaw_weight * l_yaw
    parts = {'overlap': float(l_overlap.detach()), 'yaw': float(l_yaw.detach()),
             'cross_pairs': n_cross, 'descriptor': 0.0}
    descriptors = getattr(forward, 'module', forward).descriptors
    if descriptors is not None and loss_config.descriptor_weight > 0:
        none = torch.zeros((0, 2), dtype=torch.int64, device=device)
        l_descriptor = descriptor_loss(*descriptors, overlap_true,
                                       cross if cross is not None else none, loss_config)
        loss = loss + loss_config.descriptor_weight * l_descriptor
        parts['descriptor'] = float(l_descriptor.detach())
    optimizer.zero_grad(set_to_none=True)
    parts['skipped'] = not bool(torch.isfinite(loss))
    if parts['skipped']:
        return float(loss.detach()), parts
    loss.backward()
    norm = torch.nn.utils.clip_grad_norm_(
        forward.parameters(), grad_clip if grad_clip is not None else float('inf'))
    parts['skipped'] = not bool(torch.isfinite(norm))
    if parts['skipped']:
        optimizer.zero_grad(set_to_none=True)
    else:
        optimizer.step()
    return float(loss.detach()), parts
