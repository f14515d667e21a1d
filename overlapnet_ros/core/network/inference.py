"""
Fast inference with a trained OverlapNet: the same function as the reference model, faster.

The leg runs under bfloat16 autocast (where the CPU has it natively) with channels-last
memory. The circular network's heads are cheap (FFT correlation and a small per-column
network) and run as they are, in float32.
The paper's delta head dominates its cost (the literal delta tensor of one pair is 360 x 360
x 128): here its first convolution, linear with a 1x15 stride-15 kernel, is a matmul of row
blocks of |left_i - right_j| (built in a reused bfloat16 buffer that stays in cache) with the
kernel; conv2 is a matmul too, conv3 a bfloat16 channels-last convolution. One query is
matched against K candidates per call; features are never re-stacked from a cache, the
caller passes them as one (K, 128, W') tensor.
"""

import numpy as np
from overlapnet_ros.core.network.model import OverlapNet
from overlapnet_ros.core.network.paper import DELTA_BLOCK
from overlapnet_ros.core.network.yaw_bins import yaw_bin_to_deg
import torch
from torch.nn import functional as F


def native_bf16() -> bool:
    """
    Whether this CPU computes bfloat16 natively (oneDNN: AVX-512 or newer).

    Without it (AVX2 only: many laptops, AMD Zen 2/3) oneDNN emulates bfloat16 and the leg
    runs ~6x slower than in float32 (measured: 450-690 vs 77-105 ms on an AVX2 EPYC).
    """
    try:
        return bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())
    except (AttributeError, RuntimeError):  # a torch without the probe: AVX-512 at least
        return bool(getattr(torch.cpu, '_is_avx512_supported', lambda: False)())


class FastOverlapNet:
    """
    Batched, no-grad inference of a (trained) OverlapNet on CPU.

    rows_per_block: left columns of differences built at a time (a reused buffer of
    rows x W'/15 x 1920 values, sized to stay in L2). bf16: bfloat16 compute (float32 when
    False; None: where the CPU has it natively, ``native_bf16``). The weights are copied at
    construction: build a new instance after changing the model's weights. One instance
    holds one buffer: use one instance per thread.
    """

    def __init__(self, model: OverlapNet, rows_per_block: int = 60, bf16: bool | None = None):
        self.model = model.eval()
        if bf16 is None:
            bf16 = native_bf16()
        self.dtype = torch.bfloat16 if bf16 else torch.float32
        self.rows_per_block = rows_per_block
        self._buffer = torch.empty(0, dtype=self.dtype)
        if model.is_paper:
            self._prepare_delta_head(model.delta_head)

    def _prepare_delta_head(self, head):
        dt = self.dtype
        with torch.no_grad():
            self._w1 = head.conv1_weight_matrix().to(dt).contiguous()
            self._b1 = head.conv1.bias.to(dt)
            # conv2 (15x1, stride 15) as a matmul: row m * 64 + o holds weight[:, o, m, 0]
            self._w2 = head.conv2.weight[..., 0].permute(2, 1, 0).reshape(
                -1, head.conv2.out_channels).to(dt).contiguous()
            self._b2 = head.conv2.bias.to(dt)
            self._w3 = head.conv3.weight.to(dt).contiguous(memory_format=torch.channels_last)
            self._b3 = head.conv3.bias.to(dt)
            side = int(round((head.dense.in_features // head.conv3.out_channels) ** 0.5))
            # dense weights reordered to the channels-last flatten of conv3's output
            self._wd = head.dense.weight.reshape(head.conv3.out_channels, side, side).permute(
                1, 2, 0).reshape(-1, 1).float().contiguous()
            self._bd = head.dense.bias.float()

    @torch.no_grad()
    def embed(self, images) -> torch.Tensor:
        """Leg features of (B, C, H, W) images (array or tensor): (B, 128, W') float32."""
        images = torch.as_tensor(np.asarray(images, dtype=np.float32))
        images = images.contiguous(memory_format=torch.channels_last)
        with torch.autocast('cpu', dtype=torch.bfloat16, enabled=self.dtype == torch.bfloat16):
            return self.model.leg(images).float()

    @torch.no_grad()
    def overlap(self, query: torch.Tensor, candidates: torch.Tensor) -> torch.Tensor:
        """Overlap of a (128, W') query with (K, 128, W') candidates: (K,) float32."""
        if not self.model.is_paper:
            return self.model.heads(query[None].float(), candidates.float())[0]
        out1 = self._conv1(query, candidates)  # (K, W', G, 64), NHWC
        k, _, blocks, channels = out1.shape
        x = out1[:, :blocks * DELTA_BLOCK].reshape(k, blocks, DELTA_BLOCK, blocks, channels)
        x = x.permute(0, 1, 3, 2, 4)  # (K, G_left, G_right, 15, 64): conv2's receptive fields
        x = torch.addmm(self._b2, x.reshape(k * blocks * blocks, -1), self._w2).relu_()
        x = x.view(k, blocks, blocks, -1).permute(0, 3, 1, 2)  # NCHW view, channels-last memory
        x = F.conv2d(x, self._w3, self._b3).relu_()
        x = x.permute(0, 2, 3, 1).reshape(k, -1).float()
        return torch.sigmoid(torch.addmm(self._bd, x, self._wd))[:, 0]

    def _conv1(self, query, candidates):
        dt = self.dtype
        width = query.shape[-1]
        blocks = candidates.shape[-1] // DELTA_BLOCK
        left = query.t().to(dt).repeat(1, DELTA_BLOCK)  # (W', 15 * C), index k * C + c
        right = candidates[..., :blocks * DELTA_BLOCK].transpose(1, 2).to(dt).reshape(
            len(candidates), blocks, -1)  # (K, G, 15 * C)
        rows = min(self.rows_per_block, width)
        size = rows * blocks * left.shape[1]
        if self._buffer.numel() < size:
            self._buffer = torch.empty(size, dtype=dt)
        out = torch.empty(len(candidates), width, blocks, len(self._b1), dtype=dt)
        for k in range(len(candidates)):
            for start in range(0, width, rows):
                stop = min(start + rows, width)
                diff = self._buffer[:(stop - start) * blocks * left.shape[1]].view(
                    stop - start, blocks, -1)
                torch.sub(left[start:stop, None, :], right[k][None], out=diff).abs_()
                torch.addmm(self._b1, diff.view(-1, diff.shape[-1]), self._w1,
                            out=out[k, start:stop].view(-1, len(self._b1)))
        return out

    @torch.no_grad()
    def yaw_scores(self, query: torch.Tensor, candidates: torch.Tensor) -> torch.Tensor:
        """Correlation-head scores of a query against K candidates: (K, W') float32."""
        if not self.model.is_paper:
            return self.model.heads(query[None].float(), candidates.float())[1]
        width = query.shape[-1]
        gram = candidates.float().transpose(1, 2) @ query.float()  # [k, w, a]: right w . left a
        shift = torch.arange(width)
        index = (shift[None, :] + shift[:, None] + width // 2) % width  # [w, s] -> a
        return gram.gather(2, index.expand(len(candidates), -1, -1)).sum(1)

    def overlap_and_yaw(self, query: torch.Tensor, candidates: torch.Tensor):
        """
        Match a query scan against K candidate scans by their leg features.

        query: (128, W') features of the current scan; candidates: (K, 128, W') features of
        the reference scans. Returns overlap (K,) float64 in [0, 1] and yaw_deg (K,) float64,
        the relative yaw of each reference seen from the query (``geometry.relative_yaw_deg``).
        """
        candidates = torch.as_tensor(candidates)
        query = torch.as_tensor(query)
        if candidates.ndim == 2:
            candidates = candidates[None]
        if len(candidates) == 0:
            return np.zeros(0), np.zeros(0)
        if not self.model.is_paper:
            with torch.no_grad():
                overlap, logits = self.model.heads(query[None].float(), candidates.float())
            return overlap.double().numpy(), self.model.yaw_deg(logits)
        overlap = self.overlap(query, candidates)
        bins = self.yaw_scores(query, candidates).argmax(-1)
        return (overlap.double().numpy(),
                yaw_bin_to_deg(bins.numpy(), n_bins=query.shape[-1]))
