"""
The paper's network (Chen et al., RSS 2020, Table I): valid-padded leg, delta + correlation heads.

Tensors are NCHW. A leg maps a (B, C, 64, 900) input to a (B, 128, 360) feature volume (its
single row dropped). Heads take a left (current scan) and a right (reference scan) volume.
Layers, kernel sizes, strides, valid padding, ReLU and biases follow the authors' Keras model
(``s_conv1 ... s_conv10`` with ``s_conv3a``; ``c_conv1 ... c_conv3``; ``overlap_output``) so
their weights convert one to one; initialisation is Keras' (Glorot uniform, zero bias).

Note on yaw resolution: only the first leg layer strides horizontally (by 2), so rolling the
input by 2 columns rolls the leg's interior features by exactly 1 column. The 900 input
columns span 360 degrees, so 1 degree (2.5 columns) is 1.25 feature columns at
initialisation; the paper's one-bin-per-degree reading of the correlation head is what the
yaw labels train it to, not a structural property.
"""

import torch
from torch import nn
from torch.nn import functional as F

# name, filters, kernel (h, w), stride (h, w): Table I with the authors' extra 3x12 layer
LEG_LAYERS = (
    ('conv1', 16, (5, 15), (2, 2)),
    ('conv2', 32, (3, 15), (2, 1)),
    ('conv3', 64, (3, 15), (2, 1)),
    ('conv3a', 64, (3, 12), (2, 1)),
    ('conv4', 128, (2, 9), (2, 1)),
    ('conv5', 128, (1, 9), (1, 1)),
    ('conv6', 128, (1, 9), (1, 1)),
    ('conv7', 128, (1, 9), (1, 1)),
    ('conv8', 128, (1, 7), (1, 1)),
    ('conv9', 128, (1, 5), (1, 1)),
    ('conv10', 128, (1, 3), (1, 1)),
)
FEATURE_CHANNELS = 128
DELTA_BLOCK = 15  # the delta head's 1x15 / 15x1 stride-15 convolutions


def leg_output_shape(height: int, width: int) -> tuple[int, int]:
    """Rows and columns of the paper leg's feature volume for a height x width input (valid)."""
    for _, _, (kh, kw), (sh, sw) in LEG_LAYERS:
        height = (height - kh) // sh + 1
        width = (width - kw) // sw + 1
    return height, width


def _keras_init(module: nn.Module):
    for layer in module.modules():
        if isinstance(layer, (nn.Conv2d, nn.Linear)):
            nn.init.xavier_uniform_(layer.weight)
            nn.init.zeros_(layer.bias)


class Leg(nn.Module):
    """The fully convolutional leg: (B, C, H, W) input -> (B, 128, W') features, W' = 360."""

    def __init__(self, in_channels: int):
        super().__init__()
        layers = {}
        for name, filters, kernel, stride in LEG_LAYERS:
            layers[name] = nn.Conv2d(in_channels, filters, kernel, stride)
            in_channels = filters
        self.layers = nn.ModuleDict(layers)
        _keras_init(self)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        """Map (B, C, H, W) images to (B, 128, W') feature volumes."""
        x = images
        for conv in self.layers.values():
            x = F.relu(conv(x))
        return x[:, :, 0]


def delta_layer(left: torch.Tensor, right: torch.Tensor) -> torch.Tensor:
    """
    All absolute differences of left and right columns (paper Fig. 3).

    left, right: (B, C, W). Returns (B, C, W, W) with [b, c, i, j] = |left[b,c,i] - right[b,c,j]|:
    rows index the left scan, columns the right one (as the authors' tiling).
    """
    return (left[:, :, :, None] - right[:, :, None, :]).abs()


class DeltaHead(nn.Module):
    """Overlap from two feature volumes: delta layer, three convolutions, dense, sigmoid."""

    def __init__(self, feature_width: int = 360):
        super().__init__()
        blocks = feature_width // DELTA_BLOCK
        self.conv1 = nn.Conv2d(FEATURE_CHANNELS, 64, (1, DELTA_BLOCK), (1, DELTA_BLOCK))
        self.conv2 = nn.Conv2d(64, 128, (DELTA_BLOCK, 1), (DELTA_BLOCK, 1))
        self.conv3 = nn.Conv2d(128, 256, 3)
        self.dense = nn.Linear(256 * (blocks - 2) ** 2, 1)
        _keras_init(self)

    def forward(self, left: torch.Tensor, right: torch.Tensor) -> torch.Tensor:
        """
        Compute the overlap the reference way: the literal (B, 128, W, W) delta tensor.

        left, right: (B, 128, W) features. Returns (B,) overlap in [0, 1].
        """
        return self.after_conv1(self.conv1(delta_layer(left, right)))

    def forward_blocked(self, left: torch.Tensor, right: torch.Tensor,
                        rows_per_block: int = 40) -> torch.Tensor:
        """
        Compute the same overlap with conv1 as a matmul over row blocks of the delta tensor.

        conv1 is linear with a 1x15 stride-15 kernel, so each output is a dot product of the
        (15 x 128) block |left_i - right_15g..15g+14| with the kernel; only ``rows_per_block``
        left columns of differences exist at a time. Differentiable; left may have batch 1
        and is then broadcast over right's batch.
        """
        return self.after_conv1(self.conv1_blocked(left, right, rows_per_block))

    def conv1_weight_matrix(self) -> torch.Tensor:
        """conv1's kernel as a (15 * 128, 64) matrix; row k * 128 + c is tap k of channel c."""
        return self.conv1.weight[:, :, 0, :].permute(2, 1, 0).reshape(-1, self.conv1.out_channels)

    def conv1_blocked(self, left, right, rows_per_block: int = 40) -> torch.Tensor:
        """conv1 of the delta tensor without building it: (B, 64, W, W // 15)."""
        width = left.shape[-1]
        blocks = right.shape[-1] // DELTA_BLOCK
        # right columns grouped per output column g: (B, G, 15 * C), index k * C + c
        right_blocks = right[..., :blocks * DELTA_BLOCK].transpose(1, 2).reshape(
            right.shape[0], blocks, -1)
        left_tiled = left.transpose(1, 2).repeat(1, 1, DELTA_BLOCK)  # (B, W, 15 * C)
        weight = self.conv1_weight_matrix().to(right_blocks.dtype)
        out = []
        for start in range(0, width, rows_per_block):
            rows = left_tiled[:, start:start + rows_per_block, None, :]
            diff = (rows - right_blocks[:, None]).abs()  # (B, rows, G, 15 * C)
            out.append(diff @ weight)
        out = torch.cat(out, dim=1) + self.conv1.bias.to(weight.dtype)  # (B, W, G, 64)
        return out.permute(0, 3, 1, 2)

    def after_conv1(self, x: torch.Tensor) -> torch.Tensor:
        """Run the head from conv1's (B, 64, W, G) output to the (B,) overlap."""
        x = F.relu(self.conv2(x))
        x = F.relu(self.conv3(x))
        return torch.sigmoid(self.dense(x.flatten(1)))[:, 0]


class CorrelationHead(nn.Module):
    """Yaw from two feature volumes: cyclic padding of the left one, correlation with the right."""

    def forward(self, left: torch.Tensor, right: torch.Tensor) -> torch.Tensor:
        """
        Correlate (B, C, W) left and right volumes; returns (B, W) raw scores (logits).

        Like the authors (``normalize='none'``) the scores are plain dot products: their
        argmax is the yaw bin (``yaw_bins.yaw_bin_to_deg``), and training applies a
        sigmoid cross entropy to them. Score s = sum_{c,w} left[c, (s + w + W // 2) mod W] *
        right[c, w].
        """
        batch, channels, width = right.shape
        half = width // 2
        left = left.expand(batch, -1, -1)
        padded = torch.cat([left[..., half:], left, left[..., :half - 1]], dim=-1)
        scores = F.conv1d(padded.reshape(1, batch * channels, -1), right, groups=batch)
        return scores[0]
