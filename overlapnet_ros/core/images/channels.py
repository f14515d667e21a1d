"""
The network input: a (C, H, W) float32 tensor stacked from a scan's images (paper Sec. III-A).

Channels are named; their order in ``channels`` is the order in the tensor. ``range`` is the
depth in raw metres, ``normal`` the three normal components, ``intensity`` the remission,
``semantic`` three PCA components of per-point class probabilities. Every channel holds -1
where the pixel is empty, which is the input the authors' geometric model expects (their
default channel order is range, normal, semantic, intensity).
"""

from typing import Literal

import numpy as np
from overlapnet_ros.core.images.projection import (finite_rows, pixel_coordinates, project,
                                                   ProjectionConfig, RangeImages)
from pydantic import BaseModel, ConfigDict, model_validator

ChannelName = Literal['range', 'normal', 'intensity', 'semantic']
CHANNEL_WIDTHS = {'range': 1, 'normal': 3, 'intensity': 1, 'semantic': 3}
DEFAULT_CHANNELS = ('range', 'normal')  # the geometric default model's input
EMPTY = -1.0


def input_channel_count(channels) -> int:
    """Count the tensor channels C of a tuple of channel names."""
    return sum(CHANNEL_WIDTHS[name] for name in channels)


class SemanticPCA(BaseModel):
    """Linear map of K class probabilities to 3 values: ``(p - mean) @ components.T``."""

    model_config = ConfigDict(extra='forbid', frozen=True)

    mean: tuple[float, ...]
    components: tuple[tuple[float, ...], tuple[float, ...], tuple[float, ...]]

    @model_validator(mode='after')
    def _check_sizes(self):
        if any(len(row) != len(self.mean) for row in self.components):
            raise ValueError(f'each PCA component needs {len(self.mean)} entries (one per class)')
        return self

    @classmethod
    def fit(cls, probabilities: np.ndarray) -> 'SemanticPCA':
        """
        Fit the 3 principal directions of (M, K) class-probability vectors, K >= 3.

        Each direction's sign is fixed (its largest entry positive) so a fit is reproducible.
        """
        probabilities = np.asarray(probabilities, dtype=np.float64)
        if probabilities.ndim != 2 or probabilities.shape[1] < 3:
            raise ValueError(f'need (M, K>=3) probabilities, got shape {probabilities.shape}')
        mean = probabilities.mean(axis=0)
        _, _, vt = np.linalg.svd(probabilities - mean, full_matrices=False)
        basis = vt[:3]
        flip = np.sign(basis[np.arange(3), np.abs(basis).argmax(axis=1)])
        basis = basis * flip[:, None]
        return cls(mean=tuple(mean.tolist()), components=tuple(map(tuple, basis.tolist())))

    def transform(self, probabilities: np.ndarray) -> np.ndarray:
        """Reduce (..., K) probabilities to (..., 3) float32."""
        probabilities = np.asarray(probabilities, dtype=np.float64)
        if probabilities.shape[-1] != len(self.mean):
            raise ValueError(f'PCA was fitted on {len(self.mean)} classes, got '
                             f'{probabilities.shape[-1]}')
        reduced = (probabilities - np.asarray(self.mean)) @ np.asarray(self.components).T
        return reduced.astype(np.float32)

    def class_table(self) -> np.ndarray:
        """Return (K, 3) float32: the reduced values of each one-hot class."""
        return self.transform(np.eye(len(self.mean)))


def pixel_owner(points: np.ndarray, config: ProjectionConfig) -> np.ndarray:
    """
    Index of the point that ``projection.project`` keeps in each pixel, -1 where empty.

    Same range filter and nearest-point rule as ``project``. points: (N, 3) or (N, 4).
    Returns (H, W) int64.
    """
    points = np.asarray(points, dtype=np.float32)
    rows, cols, rng = pixel_coordinates(points[:, :3], config)
    keep = (rng > config.min_range_m) & (rng < config.max_range_m)
    keep &= finite_rows(points)
    idx = np.flatnonzero(keep)
    flat = rows[idx] * config.width + cols[idx]
    best = np.full(config.height * config.width, np.inf, dtype=np.float32)
    np.minimum.at(best, flat, rng[idx])
    winner = rng[idx] == best[flat]
    owner = np.full(config.height * config.width, -1, dtype=np.int64)
    owner[flat[winner]] = idx[winner]  # ties resolve exactly as in project()
    return owner.reshape(config.height, config.width)


def semantic_image(points: np.ndarray, probabilities: np.ndarray, pca: SemanticPCA | None,
                   config: ProjectionConfig) -> np.ndarray:
    """
    Project per-point class probabilities (N, K) to a (H, W, 3) float32 image, -1 where empty.

    K > 3 needs ``pca``; K == 3 without one is taken as already reduced. (N,) integer class
    indices (0 to K-1) count as one-hot probabilities and need ``pca``.
    """
    probabilities = np.asarray(probabilities)
    if probabilities.ndim == 1 and np.issubdtype(probabilities.dtype, np.integer):
        if pca is None:
            raise ValueError('class indices need a semantic PCA (ModelConfig.semantic_pca)')
        n_classes = len(pca.mean)
        if len(probabilities) and (probabilities.min() < 0 or probabilities.max() >= n_classes):
            raise ValueError(f'class indices must lie in 0-{n_classes - 1}, got '
                             f'{probabilities.min()}-{probabilities.max()}')
        probabilities = probabilities.astype(np.int64)
    else:
        probabilities = probabilities.astype(np.float32)
    if probabilities.ndim not in (1, 2) or len(probabilities) != len(points):
        raise ValueError(f'class probabilities must be (N, K) with N = {len(points)} points, '
                         f'got shape {probabilities.shape}')
    if probabilities.ndim == 1:  # one-hot: the PCA of each class, looked up
        reduced = pca.class_table()[probabilities]
    elif pca is not None:
        reduced = pca.transform(probabilities)
    elif probabilities.shape[1] == 3:
        reduced = probabilities
    else:
        raise ValueError(f'{probabilities.shape[1]} class probabilities need a semantic PCA '
                         '(ModelConfig.semantic_pca) to reduce them to 3 channels')
    owner = pixel_owner(points, config)
    image = np.full((config.height, config.width, 3), EMPTY, dtype=np.float32)
    image[owner >= 0] = reduced[owner[owner >= 0]]
    return image


def stack_channels(images: RangeImages, channels, semantic: np.ndarray | None = None):
    """
    Stack the named channels of one scan into a (C, H, W) float32 array.

    semantic: (H, W, 3) image from ``semantic_image``; required when 'semantic' is named.
    """
    planes = []
    for name in channels:
        if name == 'range':
            planes.append(images.range_m[None])
        elif name == 'normal':
            planes.append(np.moveaxis(images.normal, -1, 0))
        elif name == 'intensity':
            planes.append(images.intensity[None])
        elif name == 'semantic':
            if semantic is None:
                raise ValueError("channel 'semantic' needs per-point class probabilities")
            planes.append(np.moveaxis(semantic, -1, 0))
        else:
            raise ValueError(f'unknown input channel {name!r} (use {sorted(CHANNEL_WIDTHS)})')
    return np.ascontiguousarray(np.concatenate(planes, axis=0), dtype=np.float32)


def scan_input(points: np.ndarray, config, probabilities: np.ndarray | None = None,
               projection: ProjectionConfig | None = None) -> np.ndarray:
    """
    Turn one scan (N, 3|4) into the (C, H, W) input of a model with ``config`` (ModelConfig).

    projection defaults to the authors' KITTI geometry at the model's image size.
    """
    projection = projection or ProjectionConfig(height=config.height, width=config.width)
    if (projection.height, projection.width) != (config.height, config.width):
        raise ValueError(f'projection is {projection.height}x{projection.width} but the model '
                         f'expects {config.height}x{config.width} images')
    semantic = None
    if 'semantic' in config.channels:
        if probabilities is None:
            raise ValueError("the model uses channel 'semantic': pass per-point class "
                             'probabilities or labels')
        semantic = semantic_image(points, probabilities, config.semantic_pca, projection)
    return stack_channels(project(points, projection), config.channels, semantic)
