"""
How the feature cache stores one leg embedding per row: float16, or uint8 per column.

``uint8`` keeps each column (one yaw bin, C channels) as codes 0-255 on the column's own
affine grid, ``offset + step * code`` with a float16 offset and step: half the bytes of
float16 plus 4 bytes a column, and an error of at most half a step (1/510 of the column's
range; zeros stay exact where the column's minimum is 0, as after a ReLU). Rows are named
tensors with the capacity first, so the cache grows, compacts and saves them alike.
"""

from typing import Literal

import torch

FeatureStorage = Literal['uint8', 'float16']
_LEVELS = 255
# float16 rounds by at most 2^-11 relative: widening the step by 2^-10 first keeps the
# column's maximum on the grid after rounding.
_STEP_WIDENING = 1.0 + 2.0 ** -10


class FeatureCodec:
    """Encode (C, W) embeddings into named row tensors and decode rows back to float32."""

    def __init__(self, storage: FeatureStorage, feature_shape):
        if storage not in ('uint8', 'float16'):
            raise ValueError(f'feature storage {storage!r}: uint8 or float16')
        self.storage = storage
        self.feature_shape = tuple(int(s) for s in feature_shape)

    def row_shapes(self) -> dict:
        """Name -> (shape of one row, dtype) of the tensors that hold an embedding."""
        if self.storage == 'float16':
            return {'codes': (self.feature_shape, torch.float16)}
        column = self.feature_shape[-1:]
        return {'codes': (self.feature_shape, torch.uint8),
                'offset': (column, torch.float16), 'step': (column, torch.float16)}

    def allocate(self, capacity: int) -> dict:
        """Empty row tensors for ``capacity`` embeddings."""
        return {name: torch.empty((capacity,) + shape, dtype=dtype)
                for name, (shape, dtype) in self.row_shapes().items()}

    @property
    def bytes_per_row(self) -> int:
        """Bytes one embedding takes in storage."""
        return sum(torch.empty(shape, dtype=dtype).nbytes
                   for shape, dtype in self.row_shapes().values())

    def encode(self, feature: torch.Tensor) -> dict:
        """Row values of (..., C, W) embeddings, name -> tensor of (..., row shape)."""
        feature = torch.as_tensor(feature).detach().float()
        if self.storage == 'float16':
            return {'codes': feature.half()}
        low, high = feature.amin(-2), feature.amax(-2)
        offset = low.half()
        step = ((high - offset.float()) / _LEVELS * _STEP_WIDENING).half()
        scale = step.float()
        codes = torch.round((feature - offset.float()[..., None, :])
                            / torch.where(scale > 0, scale, 1.0)[..., None, :])
        return {'codes': codes.clamp_(0, _LEVELS).to(torch.uint8), 'offset': offset,
                'step': step}

    def decode(self, rows: dict) -> torch.Tensor:
        """(K, C, W) float32 embeddings of row tensors with K rows."""
        if self.storage == 'float16':
            return rows['codes'].float()
        # in place on the one float copy: ~1.5 ms for 32 rows of 128 x 450 on one core
        return rows['codes'].float().mul_(rows['step'].float()[:, None]).add_(
            rows['offset'].float()[:, None])

    def matches(self, rows, n: int) -> bool:
        """Whether ``rows`` (e.g. read from a file) are this codec's tensors for n rows."""
        expected = {k: ((n,) + s, d) for k, (s, d) in self.row_shapes().items()}
        return (isinstance(rows, dict) and set(rows) == set(expected)
                and all(isinstance(rows[k], torch.Tensor)
                        and (tuple(rows[k].shape), rows[k].dtype) == expected[k]
                        for k in expected))

    def transcode(self, rows: dict, target: 'FeatureCodec') -> dict:
        """Return the same rows in ``target``'s storage (as they are when it is this one's)."""
        return rows if target.storage == self.storage else target.encode(self.decode(rows))
