"""
A prepared folder's scans as the input tensor of one model: its channels, in its order.

A folder stores every geometric plane once (``inputs.npy``, (S, P, H, W) float16: the planes
of ``meta.json``'s ``channels``) and, for a labelled sequence, ``classes.npy`` ((S, H, W)
uint8, the class of each pixel's point, ``semantics.EMPTY_CLASS`` where empty). A model
picks planes by name; its ``semantic`` channel is the PCA of one-hot class probabilities,
which for one-hot input is a (K, 3) table looked up per pixel. So one prepared folder
serves a geometric and an all-cues model alike.
"""

from pathlib import Path

import numpy as np
from overlapnet_ros.core.images.channels import CHANNEL_WIDTHS, EMPTY, SemanticPCA
from overlapnet_ros.core.images.semantics import EMPTY_CLASS, N_CLASSES
import torch

STORED_CHANNELS = ('range', 'normal', 'intensity')  # what prepare_sequence writes


def semantic_table(pca: SemanticPCA) -> np.ndarray:
    """(256, 3) float32: the semantic channel of each class index, -1 for EMPTY_CLASS."""
    table = np.full((256, 3), EMPTY, np.float32)
    table[:N_CLASSES] = pca.class_table()
    return table


def widen_input(state_dict: dict, stored, channels) -> dict:
    """
    Weights of a network on ``stored`` channels, made to take ``channels`` (a superset).

    The first layer's kernels of the new channels are zero, so the widened network computes
    what the stored one did until training moves them; the other weights are unchanged.
    """
    if tuple(stored) == tuple(channels):
        return state_dict
    first = next(key for key in state_dict if key.endswith('.weight')
                 and state_dict[key].ndim == 4)
    weight = state_dict[first]
    widths = [CHANNEL_WIDTHS[name] for name in channels]
    out = torch.zeros(weight.shape[0], sum(widths), *weight.shape[2:], dtype=weight.dtype)
    start = 0
    for name in stored:
        width = CHANNEL_WIDTHS[name]
        target = sum(widths[:list(channels).index(name)])
        out[:, target:target + width] = weight[:, start:start + width]
        start += width
    return {**state_dict, first: out}


def widen_model(model, channels, semantic_pca: SemanticPCA | None = None):
    """
    Return a copy of an OverlapNet that takes ``channels`` (a superset of its own).

    It computes what ``model`` does on the shared channels (``widen_input``) until trained.
    """
    from overlapnet_ros.core.network.model import OverlapNet
    wide = OverlapNet(model.config.model_copy(update={'channels': tuple(channels),
                                                      'semantic_pca': semantic_pca}))
    wide.load_state_dict(widen_input(model.state_dict(), model.config.channels, channels))
    return wide


def fit_semantic_pca(folders, pixels: int = 200_000, seed: int = 0) -> SemanticPCA:
    """Fit the semantic PCA on one-hot classes of ``pixels`` random labelled training pixels."""
    rng = np.random.default_rng(seed)
    counts = np.zeros(N_CLASSES)
    for folder in folders:
        classes = np.load(Path(folder) / 'classes.npy', mmap_mode='r')
        scans = rng.choice(len(classes), min(len(classes), 64), replace=False)
        sample = np.asarray(classes[np.sort(scans)]).ravel()
        counts += np.bincount(sample[sample != EMPTY_CLASS], minlength=N_CLASSES)[:N_CLASSES]
    if counts.sum() == 0:
        raise ValueError('no labelled pixels in the training folders to fit the semantic PCA')
    drawn = rng.choice(N_CLASSES, pixels, p=counts / counts.sum())
    return SemanticPCA.fit(np.eye(N_CLASSES)[drawn])


class ScanInputs:
    """
    ``inputs[i]`` / ``inputs[a:b]`` / ``inputs[array]``: (…, C, H, W) float32 model input.

    planes: the folder's (S, P, H, W) memory map with ``stored`` channel names; classes: its
    (S, H, W) class map or None; table: ``semantic_table`` or None.
    """

    def __init__(self, planes, stored, channels, classes=None, table=None, where=''):
        self.planes, self.classes, self.table = planes, classes, table
        offsets, start = {}, 0
        for name in stored:
            offsets[name] = (start, start + CHANNEL_WIDTHS[name])
            start += CHANNEL_WIDTHS[name]
        self.slices = []
        for name in channels:
            if name == 'semantic':
                if classes is None or table is None:
                    raise ValueError(f'{where}: the model uses semantics, but the folder has '
                                     'no classes.npy (a sequence without labels)')
                self.slices.append(None)
            elif name not in offsets:
                raise ValueError(f'{where}: prepared with channels {list(stored)}, the model '
                                 f'needs {name!r}')
            else:
                self.slices.append(offsets[name])

    def __len__(self) -> int:
        """Return the number of scans."""
        return len(self.planes)

    @property
    def shape(self) -> tuple:
        """(S, C, H, W) of the assembled input."""
        height, width = self.planes.shape[-2:]
        return (len(self), sum(3 if s is None else s[1] - s[0] for s in self.slices),
                height, width)

    def __getitem__(self, index):
        """Assemble the model input of one scan, a slice or an index array."""
        planes = np.asarray(self.planes[index], dtype=np.float32)
        parts = []
        for piece in self.slices:
            if piece is None:
                semantic = self.table[np.asarray(self.classes[index])]  # (..., H, W, 3)
                parts.append(np.moveaxis(semantic, -1, -3))
            else:
                parts.append(planes[..., piece[0]:piece[1], :, :])
        return np.ascontiguousarray(np.concatenate(parts, axis=-3))
