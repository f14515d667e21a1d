"""
The global descriptor: a yaw-invariant vector per scan, pooled from the circular leg's columns.

A per-column network (1x1 convolutions 128 -> 256 -> 256 with ReLU) lifts each feature
column, generalised-mean pooling (GeM, Radenović et al. 2018; the exponent p learned) over
the columns, a linear projection and L2 normalisation give D values (256 by default: 512
bytes in float16). The circular leg turns a turn of the sensor into a roll of the columns,
which the column-wise lift and the pooling forget, so the descriptor is invariant to yaw by
construction. Two scans are compared by the dot product of their descriptors (cosine), the
first stage of the two-stage search before the overlap and correlation heads.

GeM over NetVLAD or a transformer: with 450 columns that are already contextual (the leg's
receptive field spans ~73 degrees), a pooled lift costs ~30 M multiply-adds per scan and no
extra attention; NetVLAD's soft assignment is also permutation-invariant but needs K x C
values before projection.
"""

import torch
from torch import nn
from torch.nn import functional as F


class DescriptorHead(nn.Module):
    """(B, C, W) leg embeddings -> (B, D) unit descriptors, invariant to column rolls."""

    def __init__(self, channels: int = 128, dim: int = 256, hidden: int = 256,
                 gem_p: float = 3.0):
        super().__init__()
        self.lift = nn.Sequential(nn.Conv1d(channels, hidden, 1), nn.ReLU(),
                                  nn.Conv1d(hidden, hidden, 1), nn.ReLU())
        self.log_p = nn.Parameter(torch.tensor(float(gem_p)).log())
        self.project = nn.Linear(hidden, dim)

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        """Descriptors (B, D), unit length, of (B, C, W) embeddings (any float dtype)."""
        x = self.lift(features.float()).clamp_min(1e-6)
        p = self.log_p.exp()
        pooled = x.pow(p).mean(dim=-1).pow(1.0 / p)
        return F.normalize(self.project(pooled), dim=-1)
