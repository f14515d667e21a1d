"""
OverlapNet, the siamese network: one leg applied to both scans, then an overlap and a yaw head.

Two architectures, recorded in every checkpoint's ``ModelConfig.architecture``:

- ``circular`` (default, ``circular.py``): legs exactly equivariant to rolls of the input
  around the whole circle (W' = W / 2 columns of 0.8 degrees for 900-column images), a
  correlation head by FFT and an overlap head that is yaw-invariant by construction.
- ``paper`` (``paper.py``): Table I as published (valid padding, W' = 360, the delta head),
  for the authors' Keras weights and side-by-side comparison.

Both give ``embed(images) -> (B, 128, W')`` and ``heads(left, right) -> (overlap (B,), yaw
logits (B, W'))``, the logits in the bin order of ``yaw_bins``; with ``descriptor_dim`` > 0
also ``describe(features) -> (B, D)``, the global descriptor (``descriptor.py``).
"""

from typing import Literal

import numpy as np
from overlapnet_ros.core.images.channels import (ChannelName, DEFAULT_CHANNELS,
                                                 input_channel_count, SemanticPCA)
from overlapnet_ros.core.network import circular, paper
from overlapnet_ros.core.network.descriptor import DescriptorHead
from overlapnet_ros.core.network.yaw_bins import peak_bins, yaw_bin_to_deg
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator
import torch
from torch import nn

Architecture = Literal['circular', 'paper']


class ModelConfig(BaseModel):
    """What a checkpoint must carry to rebuild its network: architecture, channels, image size."""

    model_config = ConfigDict(extra='forbid', frozen=True)

    architecture: Architecture = 'circular'
    channels: tuple[ChannelName, ...] = DEFAULT_CHANNELS
    height: int = 64
    width: int = 900
    semantic_pca: SemanticPCA | None = None
    descriptor_dim: int = Field(256, ge=0, description='global descriptor size; 0: none')

    @field_validator('channels')
    @classmethod
    def _check_channels(cls, channels):
        if not channels:
            raise ValueError('at least one input channel is needed')
        if len(set(channels)) != len(channels):
            raise ValueError(f'input channels repeat: {channels}')
        return channels

    @model_validator(mode='after')
    def _check_geometry(self):
        rows, cols = self.leg_output_shape
        if self.architecture == 'paper' and (rows != 1 or cols // paper.DELTA_BLOCK < 3):
            raise ValueError(f'a {self.height}x{self.width} input gives a {rows}x{cols} leg '
                             'output; the paper heads need 1 row and at least 45 columns')
        if self.architecture == 'circular' and (
                rows != 1 or self.width % circular.WIDTH_STRIDE or cols < 8):
            raise ValueError(f'a {self.height}x{self.width} input gives a {rows}x{cols} '
                             'circular leg output; it needs 1 row, an even width and at '
                             'least 8 columns')
        return self

    @property
    def leg_output_shape(self) -> tuple[int, int]:
        """Rows and columns of the leg's output for this image size."""
        if self.architecture == 'paper':
            return paper.leg_output_shape(self.height, self.width)
        return circular.circular_leg_output_shape(self.height, self.width)

    @property
    def in_channels(self) -> int:
        """Count the input tensor channels C."""
        return input_channel_count(self.channels)

    @property
    def feature_width(self) -> int:
        """Columns W' of the leg output: the number of yaw bins (360 paper, 450 circular)."""
        return self.leg_output_shape[1]

    @property
    def yaw_bin_deg(self) -> float:
        """
        Degrees per yaw bin as the network reads them.

        Circular: 360 / W', structural. Paper: 1 degree, what the authors' labels trained
        their head to (structurally the valid-padded leg moves 0.8 degrees per bin).
        """
        return 360.0 / self.feature_width


class OverlapNet(nn.Module):
    """The siamese network of ``config.architecture``."""

    def __init__(self, config: ModelConfig | None = None):
        super().__init__()
        self.config = config or ModelConfig()
        if self.config.architecture == 'paper':
            self.leg = paper.Leg(self.config.in_channels)
            self.delta_head = paper.DeltaHead(self.config.feature_width)
            self.correlation_head = paper.CorrelationHead()
        else:
            self.leg = circular.CircularLeg(self.config.in_channels)
            self.circular_heads = circular.CircularHeads(paper.FEATURE_CHANNELS)
        if self.config.descriptor_dim:
            self.descriptor_head = DescriptorHead(paper.FEATURE_CHANNELS,
                                                  self.config.descriptor_dim)

    @property
    def is_paper(self) -> bool:
        """Whether this is the paper's Table I network."""
        return self.config.architecture == 'paper'

    def embed(self, images: torch.Tensor) -> torch.Tensor:
        """Leg features of (B, C, H, W) images: (B, 128, W')."""
        return self.leg(images)

    @property
    def has_descriptor(self) -> bool:
        """Whether the network has a global descriptor head."""
        return bool(self.config.descriptor_dim)

    def describe(self, features: torch.Tensor) -> torch.Tensor:
        """Global descriptors (B, D), unit length, of (B, 128, W') leg features."""
        if not self.has_descriptor:
            raise ValueError('this network has no descriptor head (descriptor_dim 0)')
        return self.descriptor_head(features)

    def heads(self, left: torch.Tensor, right: torch.Tensor, blocked: bool = False):
        """
        Overlap (B,) and yaw logits (B, W') of (B, 128, W') left / right features.

        left may have batch 1 (broadcast). blocked: the paper delta head's memory-saving
        path (``DeltaHead.forward_blocked``); the circular heads need none.
        """
        if not self.is_paper:
            return self.circular_heads(left, right)
        left = left.expand(len(right), -1, -1)
        if blocked:
            overlap = self.delta_head.forward_blocked(left, right)
        else:
            overlap = self.delta_head(left, right)
        return overlap, self.correlation_head(left, right)

    def yaw_deg(self, yaw_logits) -> np.ndarray:
        """
        Relative yaw (degrees, (B,) float64) from (B, W') yaw logits.

        Circular: the peak refined below a bin by a parabola; paper: the argmax, as the
        authors read it.
        """
        logits = torch.as_tensor(yaw_logits).detach().float().cpu().numpy()
        return yaw_bin_to_deg(peak_bins(logits, refine=not self.is_paper), logits.shape[-1])

    def forward(self, left_images: torch.Tensor, right_images: torch.Tensor,
                blocked: bool = False):
        """
        Run both legs (one batch) and both heads on (B, C, H, W) current / reference images.

        Returns overlap (B,) in [0, 1] and yaw logits (B, W'); ``yaw_deg(logits)`` decodes.
        """
        features = self.leg(torch.cat([left_images, right_images]))
        left, right = features.split(len(left_images))
        return self.heads(left, right, blocked=blocked)
