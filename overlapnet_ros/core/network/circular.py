"""
The default network: legs equivariant around the whole circle and a yaw-invariant overlap head.

Leg: the layers of the paper's Table I (same kernels, filters and vertical strides, the
3x12 ``conv3a`` made 3x13 so that every width is odd), each padded circularly along the
width, so a 64 x 900 image gives a 128 x 450 embedding and rolling the input by 2k columns
rolls the embedding by exactly k columns: one feature column covers 360 / W' = 0.8 degrees
wherever in the circle the scene sits. GroupNorm + ReLU follow every layer but the last,
which is linear, so features can be signed.

Heads, for a left (current) and right (reference) embedding, each scaled to unit mean
column norm:

- correlation (``circular_correlation``): the cosine similarity of the left volume with the
  right one rolled by every shift m, by FFT along the width: ``g[m] = sum_{c,w} l[c, w + m]
  r[c, w] / W'``. Its peak is the relative yaw (``yaw_bins``); returned in the paper head's
  bin order (``score[s] = g[s + W' // 2]``) so ``yaw_bins.yaw_bin_to_deg`` applies unchanged.
- overlap (``AlignedOverlapHead``): the right volume is aligned to the left one by the
  softmax of ``g / tau`` over the shifts (a circular convolution, by FFT), then |l - r| and
  l * r per column go through a 1x1 and a circular 1x5 convolution, mean and max pooling over
  the columns and a small MLP. Rolling either input only rolls ``g`` and the compared
  columns, which the pooling forgets: the overlap is yaw-invariant by construction.
"""

import math

import torch
from torch import nn
from torch.nn import functional as F

# name, filters, kernel (h, w), stride (h, w); widths odd so the circular padding is centred
CIRCULAR_LEG_LAYERS = (
    ('conv1', 16, (5, 15), (2, 2)),
    ('conv2', 32, (3, 15), (2, 1)),
    ('conv3', 64, (3, 15), (2, 1)),
    ('conv3a', 64, (3, 13), (2, 1)),
    ('conv4', 128, (2, 9), (2, 1)),
    ('conv5', 128, (1, 9), (1, 1)),
    ('conv6', 128, (1, 9), (1, 1)),
    ('conv7', 128, (1, 9), (1, 1)),
    ('conv8', 128, (1, 7), (1, 1)),
    ('conv9', 128, (1, 5), (1, 1)),
    ('conv10', 128, (1, 3), (1, 1)),
)
WIDTH_STRIDE = 2  # product of the horizontal strides: input columns per feature column
GROUPS = 8


def circular_leg_output_shape(height: int, width: int) -> tuple[int, int]:
    """Rows and columns of the circular leg's embedding for a height x width input."""
    for _, _, (kh, _), (sh, sw) in CIRCULAR_LEG_LAYERS:
        height = (height - kh) // sh + 1
        width = math.ceil(width / sw)
    return height, width


def wrap_columns(x: torch.Tensor, pad: int) -> torch.Tensor:
    """(..., W) -> (..., W + 2 pad): the last ``pad`` columns before, the first after."""
    return torch.cat([x[..., -pad:], x, x[..., :pad]], dim=-1) if pad else x


class CircularConv(nn.Conv2d):
    """A Conv2d padded circularly along the width (odd kernel width) and not at all in height."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Convolve (B, C, H, W) with wrap-around columns."""
        # torch.cat keeps channels-last memory, F.pad(mode='circular') does not (2x slower)
        return super().forward(wrap_columns(x, (self.kernel_size[1] - 1) // 2))


class CircularLeg(nn.Module):
    """(B, C, 64, W) images -> (B, 128, W / 2) embeddings, exactly roll-equivariant."""

    def __init__(self, in_channels: int):
        super().__init__()
        self.layers = nn.ModuleDict()
        self.norms = nn.ModuleDict()
        last = CIRCULAR_LEG_LAYERS[-1][0]
        for name, filters, kernel, stride in CIRCULAR_LEG_LAYERS:
            self.layers[name] = CircularConv(in_channels, filters, kernel, stride)
            if name != last:
                self.norms[name] = nn.GroupNorm(GROUPS, filters)
            in_channels = filters
        for conv in self.layers.values():
            nn.init.kaiming_uniform_(conv.weight, nonlinearity='relu')
            nn.init.zeros_(conv.bias)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        """Map (B, C, H, W) images to (B, 128, W') embeddings."""
        x = images
        for name, conv in self.layers.items():
            x = conv(x)
            if name in self.norms:
                x = F.relu(self.norms[name](x))
        return x[:, :, 0]


def unit_columns(features: torch.Tensor, eps: float = 1e-6) -> torch.Tensor:
    """Scale (B, C, W) volumes to a mean column norm of 1 (the scale the heads compare at)."""
    norm = features.float().pow(2).sum(dim=(1, 2), keepdim=True).div(features.shape[-1]).sqrt()
    return features.float() / (norm + eps)


def circular_correlation(left: torch.Tensor, right: torch.Tensor,
                         right_spectrum: torch.Tensor | None = None) -> torch.Tensor:
    """
    Cosine similarity of unit-column (B, C, W) volumes at every shift m, by FFT: (B, W).

    ``g[m] = sum_{c,w} left[c, (w + m) mod W] * right[c, w] / W``; in [-1, 1]. A right
    volume equal to the left one rolled right by k columns peaks at m = -k mod W. left may
    have batch 1 and is broadcast; right_spectrum: ``rfft(right)`` if already computed.
    """
    width = right.shape[-1]
    if right_spectrum is None:
        right_spectrum = torch.fft.rfft(right, dim=-1)
    spectrum = torch.fft.rfft(left, dim=-1) * right_spectrum.conj()
    return torch.fft.irfft(spectrum.sum(dim=1), n=width, dim=-1) / width


def shift_to_bins(g: torch.Tensor) -> torch.Tensor:
    """Reorder (B, W) scores by shift m to the paper head's bins s = m - W // 2 (yaw_bins)."""
    return torch.roll(g, shifts=-(g.shape[-1] // 2), dims=-1)


def align(right: torch.Tensor, weights: torch.Tensor,
          right_spectrum: torch.Tensor | None = None) -> torch.Tensor:
    """
    Roll (B, C, W) right volumes by (B, W) shift weights: ``sum_m weights[m] roll(right, m)``.

    A circular convolution along the width, by FFT; with one-hot weights at m it is
    ``torch.roll(right, m, -1)``. right_spectrum: ``rfft(right)`` if already computed.
    """
    width = right.shape[-1]
    if right_spectrum is None:
        right_spectrum = torch.fft.rfft(right, dim=-1)
    spectrum = right_spectrum * torch.fft.rfft(weights, dim=-1)[:, None]
    return torch.fft.irfft(spectrum, n=width, dim=-1)


class AlignedOverlapHead(nn.Module):
    """Overlap of two unit-column embeddings after soft yaw alignment; invariant to rolls."""

    def __init__(self, channels: int = 128, hidden: int = 64, kernel: int = 5,
                 temperature: float = 0.02):
        super().__init__()
        self.log_temperature = nn.Parameter(torch.tensor(math.log(temperature)))
        self.mix = nn.Conv1d(2 * channels, hidden, 1)
        self.local = nn.Conv1d(hidden, hidden, kernel)
        self.hidden = nn.Linear(2 * hidden, hidden)
        self.out = nn.Linear(hidden, 1)

    def shift_logits(self, g: torch.Tensor) -> torch.Tensor:
        """Logits over shifts of (B, W) correlations: ``g / tau`` (tau learned)."""
        return g / self.log_temperature.exp()

    def forward(self, left: torch.Tensor, right: torch.Tensor, g: torch.Tensor,
                right_spectrum: torch.Tensor | None = None) -> torch.Tensor:
        """
        Overlap logit (B,) of unit-column (B, C, W) volumes with their (B, W) correlations g.

        left may have batch 1 (broadcast over right's batch).
        """
        aligned = align(right, torch.softmax(self.shift_logits(g), dim=-1), right_spectrum)
        left = left.expand_as(aligned)
        x = torch.cat([(left - aligned).abs(), left * aligned], dim=1)
        x = F.relu(self.mix(x))
        x = F.relu(self.local(wrap_columns(x, (self.local.kernel_size[0] - 1) // 2)))
        x = torch.cat([x.mean(dim=-1), x.amax(dim=-1)], dim=1)
        return self.out(F.relu(self.hidden(x)))[:, 0]


class CircularHeads(nn.Module):
    """Both heads of the circular network: overlap (B,) and yaw logits (B, W) in bin order."""

    def __init__(self, channels: int = 128):
        super().__init__()
        self.overlap_head = AlignedOverlapHead(channels)

    def forward(self, left: torch.Tensor, right: torch.Tensor):
        """Overlap in [0, 1] and yaw logits of (B, C, W) left / right embeddings (float32)."""
        left, right = unit_columns(left), unit_columns(right)
        right_spectrum = torch.fft.rfft(right, dim=-1)
        g = circular_correlation(left, right, right_spectrum)
        overlap = torch.sigmoid(self.overlap_head(left, right, g, right_spectrum))
        return overlap, shift_to_bins(self.overlap_head.shift_logits(g))
