"""
The loaded network as the detector calls it: leg embedding, global descriptor, heads.

On the CPU the leg and the heads take the fast path (core.network.inference), on CUDA the
model itself; the descriptor head is small and runs eagerly on either.
"""

import numpy as np
import torch


class Heads:
    """Leg, descriptor, delta and correlation heads of a loaded model (CPU fast path or CUDA)."""

    def __init__(self, model, device: str):
        self.device = device
        self.model = model.to(device)
        if device == 'cpu':
            from overlapnet_ros.core.network.inference import FastOverlapNet
            self.fast = FastOverlapNet(model)

    @torch.no_grad()
    def embed(self, image: np.ndarray) -> torch.Tensor:
        if self.device == 'cpu':
            return self.fast.embed(image[None])[0]
        return self.model.embed(torch.as_tensor(image[None], device=self.device))[0].cpu()

    @torch.no_grad()
    def describe(self, feature: torch.Tensor) -> np.ndarray | None:
        """(D,) float32 global descriptor of one (128, W') embedding; None without a head."""
        if not self.model.has_descriptor:
            return None
        return self.model.describe(feature[None].float().to(self.device))[0].cpu().numpy()

    @torch.no_grad()
    def match(self, query: torch.Tensor, candidates: torch.Tensor):
        if self.device == 'cpu':
            return self.fast.overlap_and_yaw(query.float(), candidates.float())
        left = query.float().to(self.device)[None]
        right = candidates.float().to(self.device)
        overlap, logits = self.model.heads(left.expand(len(right), -1, -1), right,
                                           blocked=True)
        return overlap.double().cpu().numpy(), self.model.yaw_deg(logits)
