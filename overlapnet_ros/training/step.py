"""
One training step of OverlapNet: the forward pass as trained, the loss, the update.

``PairForward`` is the module that torch's DistributedDataParallel wraps: both legs in one
batch and the delta head under bfloat16 autocast (optional), the correlation head in
float32, because its logits are raw dot products of 128 x 360 features whose bfloat16
rounding (3 significant digits) would blur the yaw peak.
"""

from overlapnet_ros.core.network.model import OverlapNet
from overlapnet_ros.training.losses import combined_loss, LossConfig
import torch
from torch import nn


class PairForward(nn.Module):
    """Overlap (B,) and yaw logits (B, W') of (B, C, H, W) current / reference inputs."""

    def __init__(self, model: OverlapNet, bf16: bool = True, blocked: bool = True):
        super().__init__()
        self.model = model
        self.bf16 = bf16
        self.blocked = blocked

    def forward(self, left: torch.Tensor, right: torch.Tensor):
        """Run both legs (one batch), the delta head and the correlation head."""
        device_type = left.device.type
        images = torch.cat([left, right]).contiguous(memory_format=torch.channels_last)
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
    overlap, yaw_logits = forward(left, right)
    loss, parts = combined_loss(overlap, yaw_logits, overlap_true, batch['yaw_deg'].to(device),
                                loss_config)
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
