"""
Saving and loading a ``FeatureCache``: features.pt (the stored row tensors) and meta.npz.

Also its rows as plain arrays (``export_rows``) and a cache built back from them
(``assemble``), for the checkpoints' segments (checkpoints.py).

Each file is written beside its final name and renamed into place; a checkpoint
(checkpoints.py) makes the pair atomic as a whole. Version 2 files may carry the global
descriptors (absent: a cache without them); version 1 (one float16 tensor) still loads.
"""

from dataclasses import asdict
import json
import os
from pathlib import Path

import numpy as np
from overlapnet_ros.core.detection.feature_codec import FeatureCodec
import torch

# 2: named row tensors (feature_codec), extra bytes, descriptors; 1: one fp16 tensor
CACHE_VERSION = 2
FEATURES_FILE, META_FILE = 'features.pt', 'meta.npz'


def save_cache(cache, directory) -> Path:
    """Write a cache's live rows (features.pt) and metadata (meta.npz); returns the dir."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    arrays = export_rows(cache)  # copies: torch.save of a slice writes all its storage
    torch.save({k[4:]: torch.from_numpy(arrays.pop(k)) for k in list(arrays)
                if k.startswith('row_')}, directory / (FEATURES_FILE + '.tmp'))
    with open(directory / (META_FILE + '.tmp'), 'wb') as f:
        np.savez(f, version=CACHE_VERSION, feature_shape=np.array(cache.feature_shape),
                 feature_storage=cache.codec.storage, session=cache.session,
                 stats=json.dumps(asdict(cache.stats)), config=cache.config.model_dump_json(),
                 **arrays)
    os.replace(directory / (FEATURES_FILE + '.tmp'), directory / FEATURES_FILE)
    os.replace(directory / (META_FILE + '.tmp'), directory / META_FILE)
    return directory


def load_cache(cls, directory, config=None):
    """
    Read a saved cache into ``cls`` (version 1 or 2); new entries start a new session.

    config: None uses the saved one; a smaller bound trims the oldest entries; another
    ``feature_storage`` re-encodes. Raises FileNotFoundError / ValueError on missing or
    inconsistent files.
    """
    directory = Path(directory)
    for name in (FEATURES_FILE, META_FILE):
        if not (directory / name).is_file():
            raise FileNotFoundError(f'{directory}: no {name} (not a saved feature cache)')
    meta = np.load(directory / META_FILE, allow_pickle=False)
    version = int(meta['version'])
    if version not in (1, CACHE_VERSION):
        raise ValueError(f'{directory}: cache version {version}, expected {CACHE_VERSION}')
    shape = tuple(int(s) for s in meta['feature_shape'])
    n = len(meta['stamps'])
    saved = torch.load(directory / FEATURES_FILE, weights_only=True, map_location='cpu')
    storage = str(meta['feature_storage']) if version > 1 else 'float16'
    if version == 1 and isinstance(saved, torch.Tensor):
        saved = {'codes': saved}
    if not FeatureCodec(storage, shape).matches(saved, n):
        raise ValueError(f'{directory}: features do not match meta.npz ({n} x {shape})')
    if config is None:  # a version 1 config gets today's defaults for what it lacks
        config = cls.config_class.model_validate_json(str(meta['config']))
    arrays = {key: meta[key] for key in cls.row_arrays if key in meta}
    arrays.setdefault('descriptors', np.zeros((n, 0)))  # version 1: no descriptors
    return assemble(cls, shape, storage, saved, arrays, config, json.loads(str(meta['stats'])),
                    int(meta['session']))


def export_rows(cache, first: int = 0) -> dict:
    """
    Copy the live entries from ``first`` on: 'row_' + each tensor, and the row arrays.

    Rows never change once appended, so a checkpoint writes each one once (checkpoints.py).
    """
    lo, hi = cache._start + first, cache._end
    out = {f'row_{name}': tensor[lo:hi].numpy().copy() for name, tensor in cache._rows.items()}
    out.update({key: getattr(cache, name)[lo:hi].copy()
                for key, name in cache.row_arrays.items()})
    return out


def assemble(cls, shape, storage: str, saved: dict, arrays: dict, config, stats: dict,
             session: int):
    """
    Build a cache (the next session) from stored tensors (in ``storage``) and row arrays.

    Keys of ``arrays`` that are not row arrays are ignored.

    config: the cache's settings; a smaller bound than the saved one trims the oldest entries,
    another ``feature_storage`` re-encodes. Raises ValueError when the tensors and arrays do
    not agree.
    """
    n = len(arrays['stamps'])
    codec = FeatureCodec(storage, shape)
    if not codec.matches(saved, n):
        raise ValueError(f'features do not match the row metadata ({n} x {shape})')
    cache = cls(shape, config.model_copy(
        update={'initial_capacity': max(config.initial_capacity, n)}),
        arrays['descriptors'].shape[1])
    for name, tensor in codec.transcode(saved, cache.codec).items():
        cache._rows[name][:n].copy_(tensor)
    for key, name in cls.row_arrays.items():
        if key in arrays:  # a version 1 file has no extra_bytes
            getattr(cache, name)[:n] = arrays[key]
    cache._end = n
    cache._extra_total = int(cache._extra_bytes[:n].sum())
    cache.stats = cls.stats_class(**stats)
    cache.session = session + 1
    # Poses of the old session are in another odometry frame: no keyframe test against them.
    cache._last_kept_pose = None
    cache._drop_oldest_while(0, 0)  # a smaller bound than the saved one
    return cache
