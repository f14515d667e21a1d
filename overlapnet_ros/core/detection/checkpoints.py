"""
Durable detector state: atomic, versioned checkpoints of the feature cache and stored scans.

Layout under ``persistence_dir``::

    checkpoint-000012/   features.pt, meta.npz, scans.npz, model.json (complete, read-only)
    LATEST               the name of the newest complete checkpoint

A checkpoint is written into a temporary folder, every file flushed to disk, the folder
renamed to its final name, and only then ``LATEST`` replaced (``os.replace``) and the
parent folder flushed: a reader sees the previous set or the new one, never a mix, whatever
instant the process dies. Older checkpoints beyond ``keep`` are removed after ``LATEST``
moved. A folder written before this layout (the files directly in ``persistence_dir``)
is still read. ``model.json`` holds a fingerprint of the network's weights, so a cache
embedded by another model is refused instead of being matched against.
"""

from dataclasses import dataclass
import hashlib
import json
import os
from pathlib import Path
import shutil
from typing import Callable

from overlapnet_ros.core.detection.feature_cache import FeatureCache, FeatureCacheConfig
from overlapnet_ros.core.detection.scan_store import ScanStore
import torch

LATEST, MODEL_FILE, PREFIX = 'LATEST', 'model.json', 'checkpoint-'


class CheckpointError(ValueError):
    """A checkpoint that cannot be used: corrupt, incomplete, or from another model."""


@dataclass
class Restored:
    """What a checkpoint gave back: the cache, its stored scans and the folder read."""

    cache: FeatureCache
    scans: ScanStore
    folder: Path


def model_fingerprint(model: torch.nn.Module) -> str:
    """Return a short hash of a network's weights (names, shapes and values)."""
    digest = hashlib.sha256()
    for name, tensor in sorted(model.state_dict().items()):
        digest.update(name.encode())
        digest.update(str(tuple(tensor.shape)).encode())
        digest.update(tensor.detach().cpu().contiguous().numpy().tobytes())
    return digest.hexdigest()[:16]


def _fsync(path: Path):
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


class CheckpointStore:
    """Write and read the checkpoints under one root folder."""

    def __init__(self, root, keep: int = 2):
        self.root = Path(root)
        self.keep = max(1, int(keep))

    def latest(self) -> Path | None:
        """Return the newest complete checkpoint folder (or a legacy root); None if none."""
        pointer = self.root / LATEST
        if pointer.is_file():
            return self.root / pointer.read_text().strip()
        if (self.root / 'meta.npz').is_file():  # written before checkpoints had folders
            return self.root
        return None

    def write(self, cache: FeatureCache, scans: ScanStore, fingerprint: str) -> Path:
        """Write a new checkpoint atomically; returns its folder."""
        self.root.mkdir(parents=True, exist_ok=True)
        number = 1 + max((int(p.name[len(PREFIX):]) for p in self._folders()), default=0)
        final = self.root / f'{PREFIX}{number:06d}'
        for stale in self.root.glob('.*.tmp-*'):  # left by a writer that died mid-way
            shutil.rmtree(stale) if stale.is_dir() else stale.unlink()
        staging = self.root / f'.{final.name}.tmp-{os.getpid()}'
        cache.save(staging)
        scans.save(staging)
        (staging / MODEL_FILE).write_text(json.dumps(
            {'fingerprint': fingerprint, 'feature_shape': list(cache.feature_shape),
             'entries': len(cache)}))
        for path in staging.iterdir():
            _fsync(path)
        os.rename(staging, final)
        pointer = self.root / f'.{LATEST}.tmp-{os.getpid()}'
        pointer.write_text(final.name + '\n')
        _fsync(pointer)
        os.replace(pointer, self.root / LATEST)
        _fsync(self.root)
        for old in self._folders()[:-self.keep]:
            shutil.rmtree(old, ignore_errors=True)
        return final

    def read(self, config: FeatureCacheConfig, fingerprint: str, feature_shape,
             prepare: Callable | None = None) -> Restored | None:
        """
        Load the newest checkpoint; None when there is none.

        Raises CheckpointError, naming the folder, when it is incomplete or corrupt, or was
        embedded by another model (fingerprint or feature shape).
        """
        folder = self.latest()
        if folder is None:
            return None
        try:
            model = folder / MODEL_FILE
            if model.is_file():
                stored = json.loads(model.read_text())['fingerprint']
                if stored != fingerprint:
                    raise CheckpointError(
                        f'{folder}: cached by another model (weights {stored}, the detector '
                        f'runs {fingerprint})')
            cache = FeatureCache.load(folder, config)
            if tuple(cache.feature_shape) != tuple(feature_shape):
                raise CheckpointError(f'{folder}: embeddings {tuple(cache.feature_shape)}, '
                                      f'the model makes {tuple(feature_shape)}')
            scans = ScanStore.load(folder, prepare)
        except CheckpointError:
            raise
        except Exception as error:  # any unreadable or inconsistent file
            raise CheckpointError(f'{folder}: not a usable checkpoint ({error})') from error
        missing = [int(i) for i in cache.scan_indices if i not in scans]
        if missing:
            raise CheckpointError(f'{folder}: no stored cloud for {len(missing)} cached scans '
                                  f'(first: {missing[0]})')
        scans.retain(cache.scan_indices)
        return Restored(cache, scans, folder)

    def _folders(self) -> list:
        return sorted(p for p in self.root.glob(f'{PREFIX}[0-9]*') if p.is_dir())
