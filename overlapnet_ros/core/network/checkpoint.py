"""
The checkpoint file: ``{'state_dict', 'config', 'version'}`` (+ ``'meta'``), by torch.save.

``config`` is the ``ModelConfig`` as a plain dict, so weights and input channels never drift
apart. Loading uses ``torch.load(weights_only=True)`` and strict key and shape matching;
every failure is a ``ValueError`` (or ``FileNotFoundError``) naming the file and the mismatch.
"""

from importlib import resources
from pathlib import Path

from overlapnet_ros.core.network.model import ModelConfig, OverlapNet
import pydantic
import torch

CHECKPOINT_VERSION = 3
# Version 1 files predate ModelConfig.architecture (all hold the paper's network), version 2
# files predate ModelConfig.descriptor_dim (none has a descriptor head).
READABLE_VERSIONS = (1, 2, 3)
_KEYS = {'state_dict', 'config', 'version'}


# The shipped models (overlapnet_ros/models/, each with its model card), by name.
SHIPPED_MODELS = {'default': 'default.pt', 'all_cues': 'all_cues.pt'}


def default_weights_path() -> Path:
    """Return the shipped default model's path, ``overlapnet_ros/models/default.pt``."""
    return weights_path(None)


def weights_path(weights) -> Path:
    """
    Resolve a ``weights`` setting to a checkpoint path.

    None or '' is the shipped default, a name of SHIPPED_MODELS (``all_cues``: depth,
    normals, semantics, intensity) that model, anything else a path.
    """
    name = weights or 'default'
    if name in SHIPPED_MODELS:
        return Path(str(resources.files('overlapnet_ros'))) / 'models' / SHIPPED_MODELS[name]
    return Path(weights)


def save_checkpoint(path, model: OverlapNet, meta: dict | None = None,
                    half: bool = False) -> Path:
    """
    Write ``model`` (weights and config) to ``path``; meta: small JSON-like provenance.

    half: store the weights as float16 (half the file; loading casts them back to the
    model's float32 parameters).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    dtype = torch.float16 if half else None
    payload = {
        'state_dict': {k: v.detach().cpu().to(dtype) for k, v in model.state_dict().items()},
        'config': model.config.model_dump(mode='json'),
        'version': CHECKPOINT_VERSION,
    }
    if meta:
        payload['meta'] = dict(meta)
    torch.save(payload, path)
    return path


def read_checkpoint(path) -> dict:
    """Load and check the outer structure of a checkpoint file; returns the raw dict."""
    path = Path(path)
    if not path.is_file():
        hint = ''
        if path == default_weights_path():
            hint = (' (the shipped default model is written by training; pass --weights, e.g. '
                    'a checkpoint from `overlapnet convert-keras`)')
        raise FileNotFoundError(f'weights file not found: {path}{hint}')
    try:
        payload = torch.load(path, map_location='cpu', weights_only=True)
    except Exception as error:  # torch raises many types for a corrupt or foreign file
        raise ValueError(f'{path}: not a readable OverlapNet checkpoint ({_reason(error)})')
    if not isinstance(payload, dict) or not _KEYS <= set(payload):
        found = sorted(payload) if isinstance(payload, dict) else type(payload).__name__
        raise ValueError(f'{path}: not an OverlapNet checkpoint: expected keys '
                         f'{sorted(_KEYS)}, found {found}')
    if payload['version'] not in READABLE_VERSIONS:
        raise ValueError(f"{path}: checkpoint version {payload['version']!r} is not supported "
                         f'(this code reads versions {list(READABLE_VERSIONS)})')
    if payload['version'] < 3 and isinstance(payload['config'], dict):
        legacy = {'descriptor_dim': 0} | ({'architecture': 'paper'} if payload['version'] == 1
                                          else {})
        payload['config'] = legacy | payload['config']
    return payload


def _reason(error: Exception) -> str:
    lines = [line.strip() for line in str(error).splitlines() if line.strip()]
    refused = [line for line in lines if 'Unsupported global' in line]
    if refused:  # weights_only refused a Python object: say which, not torch's advice text
        return 'weights_only loading refused it: ' + refused[0].split('. Please')[0]
    return f'{type(error).__name__}: {lines[0][:200] if lines else ""}'


def load_checkpoint(path, channels=None) -> OverlapNet:
    """
    Rebuild the OverlapNet stored in ``path``, in eval mode.

    channels: if given, the input channels the caller will feed; a checkpoint trained on
    other channels is an error.
    """
    payload = read_checkpoint(path)
    try:
        config = ModelConfig.model_validate(payload['config'])
    except pydantic.ValidationError as error:
        raise ValueError(f'{path}: invalid model config in checkpoint: '
                         f'{error.errors()[0]["msg"]} at {error.errors()[0]["loc"]}')
    if channels is not None and tuple(channels) != config.channels:
        raise ValueError(f'{path}: weights were trained on channels {list(config.channels)}, '
                         f'but the input has channels {list(channels)}')
    model = OverlapNet(config)
    check_state_dict(path, model, payload['state_dict'])
    model.load_state_dict(payload['state_dict'], strict=True)
    return model.eval()


def check_state_dict(path, model: OverlapNet, state_dict) -> None:
    """Raise a ValueError naming ``path`` unless state_dict has exactly model's keys and shapes."""
    if not isinstance(state_dict, dict):
        raise ValueError(f'{path}: state_dict is a {type(state_dict).__name__}, not a dict')
    expected = model.state_dict()
    missing = sorted(set(expected) - set(state_dict))
    unexpected = sorted(set(state_dict) - set(expected))
    problems = []
    if missing:
        problems.append(f'missing keys {missing[:5]}' + (' ...' if len(missing) > 5 else ''))
    if unexpected:
        problems.append(f'unexpected keys {unexpected[:5]}'
                        + (' ...' if len(unexpected) > 5 else ''))
    for key in sorted(set(expected) & set(state_dict)):
        value = state_dict[key]
        if not isinstance(value, torch.Tensor):
            problems.append(f'{key} is a {type(value).__name__}, not a tensor')
        elif value.shape != expected[key].shape:
            problems.append(f'{key} has shape {tuple(value.shape)}, the config '
                            f'({model.config.in_channels} input channels '
                            f'{list(model.config.channels)}) needs {tuple(expected[key].shape)}')
    if problems:
        raise ValueError(f'{path}: weights do not match the {model.config.architecture} model: '
                         + '; '.join(problems))
