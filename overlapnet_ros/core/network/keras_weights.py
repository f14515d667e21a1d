"""
Read the OverlapNet authors' Keras HDF5 weights (e.g. their ``model_geo.weight``) into our model.

Layers are found by name, in the ``model.save`` layout (``model_weights/<layer>/<layer>/
kernel:0``) or the plain ``save_weights`` layout (``<layer>/<layer>/kernel:0``). Keras stores
conv kernels as (kh, kw, in, out), torch as (out, in, kh, kw); the dense kernel of
``overlap_output`` is (22 * 22 * 256, 1) in the channels-last flatten order of conv3's output,
which is reordered to torch's channels-first flatten.
"""

from pathlib import Path

import h5py
import numpy as np
from overlapnet_ros.core.network.checkpoint import check_state_dict
from overlapnet_ros.core.network.model import ModelConfig, OverlapNet
from overlapnet_ros.core.network.paper import LEG_LAYERS
import torch

# Keras layer name -> our module
KERAS_LAYERS = {f's_{name}': f'leg.layers.{name}' for name, *_ in LEG_LAYERS}
KERAS_LAYERS.update({'c_conv1': 'delta_head.conv1', 'c_conv2': 'delta_head.conv2',
                     'c_conv3': 'delta_head.conv3', 'overlap_output': 'delta_head.dense'})

# input channels of the authors' published variants, in their stacking order
DEFAULT_CHANNELS = {1: ('range',), 4: ('range', 'normal'), 5: ('range', 'normal', 'intensity'),
                    8: ('range', 'normal', 'semantic', 'intensity')}


def read_keras_weights(path) -> dict:
    """Return {layer name: (kernel, bias)} float32 arrays for every layer OverlapNet needs."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f'Keras weights file not found: {path}')
    try:
        handle = h5py.File(path, 'r')
    except OSError as error:
        raise ValueError(f'{path}: not an HDF5 file ({error})')
    with handle:
        root = handle['model_weights'] if 'model_weights' in handle else handle
        missing = [name for name in KERAS_LAYERS if name not in root]
        if missing:
            raise ValueError(f'{path}: no Keras layers {missing} (found {sorted(root)[:20]}); '
                             'is this an OverlapNet weight file?')
        return {name: _kernel_and_bias(path, name, root[name]) for name in KERAS_LAYERS}


def _kernel_and_bias(path, name, group):
    arrays = {}

    def collect(key, item):
        if isinstance(item, h5py.Dataset):
            arrays.setdefault(key.rsplit('/', 1)[-1].split(':')[0], []).append(item[()])

    group.visititems(collect)
    if len(arrays.get('kernel', [])) != 1 or len(arrays.get('bias', [])) != 1:
        raise ValueError(f'{path}: layer {name} should hold one kernel and one bias, found '
                         f'{ {key: len(value) for key, value in arrays.items()} }')
    return (np.asarray(arrays['kernel'][0], dtype=np.float32),
            np.asarray(arrays['bias'][0], dtype=np.float32))


def keras_to_state_dict(weights: dict) -> dict:
    """Turn {layer: (kernel, bias)} Keras arrays into our state-dict tensors (shapes unchecked)."""
    state = {}
    for name, module in KERAS_LAYERS.items():
        kernel, bias = weights[name]
        if kernel.ndim == 4:
            kernel = kernel.transpose(3, 2, 0, 1)  # (kh, kw, in, out) -> (out, in, kh, kw)
        elif kernel.ndim == 2:
            kernel = _dense_channels_first(kernel, weights['c_conv3'][0].shape[-1])
        state[f'{module}.weight'] = torch.from_numpy(np.ascontiguousarray(kernel))
        state[f'{module}.bias'] = torch.from_numpy(np.ascontiguousarray(bias))
    return state


def _dense_channels_first(kernel: np.ndarray, channels: int) -> np.ndarray:
    """Reorder a (y * x * c, out) channels-last dense kernel to torch's (out, c * y * x)."""
    side = int(round(np.sqrt(kernel.shape[0] / channels)))
    if side * side * channels != kernel.shape[0]:
        return kernel.T  # not a square map: left for the shape check to report
    kernel = kernel.reshape(side, side, channels, kernel.shape[1]).transpose(3, 2, 0, 1)
    return kernel.reshape(kernel.shape[0], -1)


def convert_keras(path, channels=None) -> OverlapNet:
    """
    Build an OverlapNet holding the Keras weights in ``path``.

    channels: input channel names in the order the weights were trained with; by default
    inferred from the first kernel's input size (4 -> range, normal: the released model).
    """
    weights = read_keras_weights(path)
    in_channels = weights['s_conv1'][0].shape[2]
    if channels is None:
        if in_channels not in DEFAULT_CHANNELS:
            raise ValueError(f'{path}: s_conv1 takes {in_channels} input channels; pass the '
                             'channel names explicitly')
        channels = DEFAULT_CHANNELS[in_channels]
    config = ModelConfig(architecture='paper', channels=tuple(channels), descriptor_dim=0)
    if config.in_channels != in_channels:
        raise ValueError(f'{path}: s_conv1 takes {in_channels} input channels, but channels '
                         f'{list(config.channels)} make {config.in_channels}')
    model = OverlapNet(config)
    state = keras_to_state_dict(weights)
    check_state_dict(path, model, state)
    model.load_state_dict(state, strict=True)
    return model.eval()
