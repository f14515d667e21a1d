"""
Durable detector state: atomic, versioned checkpoints of the feature cache and stored scans.

Layout under ``persistence_dir``::

    segments/segment-000012.npz  entries added since the checkpoint before: embeddings, row
                                 metadata and stored clouds (written once, never changed)
    checkpoint-000012/cache.json the segments in use, the first live scan, counters, settings
                                 and the model's fingerprint (complete, read-only)
    LATEST                       the name of the newest complete checkpoint

An entry never changes once cached and the cache drops its oldest first, so a checkpoint
writes only the entries that came since the last one (was: the whole cache, ~100 kB an
entry, every time: 1 GB a write at the default bound), and a restored cache lists the same
segments on. Past ``MAX_SEGMENTS`` the live entries go into one new segment. Files are
written beside their final name, flushed to disk and renamed; the checkpoint folder is
renamed into place, then ``LATEST`` replaced (``os.replace``) and the parent flushed: a
reader sees the previous set or the new one, never a mix, whatever instant the process
dies. Checkpoints beyond ``keep`` and segments none of the kept ones list are removed
after ``LATEST`` moved. Folders written before segments (features.pt, meta.npz, scans.npz
in a checkpoint folder, or directly in ``persistence_dir``) are still read. The
fingerprint of the network's weights refuses a cache embedded by another model.
"""

from contextlib import nullcontext
from dataclasses import asdict, dataclass
import hashlib
import json
import os
from pathlib import Path
import shutil
import threading
from typing import Callable

import numpy as np
from overlapnet_ros.core.detection.feature_cache import FeatureCache, FeatureCacheConfig
from overlapnet_ros.core.detection.feature_cache_files import assemble, export_rows
from overlapnet_ros.core.detection.scan_store import ScanStore
import torch

LATEST, MODEL_FILE, MANIFEST, PREFIX = 'LATEST', 'model.json', 'cache.json', 'checkpoint-'
SEGMENTS, SEGMENT_PREFIX = 'segments', 'segment-'
MAX_SEGMENTS = 64  # beyond: one segment of all live entries (bounds files and dead rows)
FORMAT = 3  # 3: segments; the folders before were full copies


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


def _write_segment(path: Path, rows: dict, clouds: list):
    """Write one segment (rows from export_rows, their clouds) beside ``path``, then rename."""
    staging = path.with_name(f'.{path.name}.tmp-{os.getpid()}')
    with open(staging, 'wb') as f:
        np.savez(f, cloud_sizes=np.array([len(c) for c in clouds], np.int64),
                 cloud_points=(np.concatenate(clouds) if clouds else np.zeros((0, 3))), **rows)
        f.flush()
        os.fsync(f.fileno())
    os.rename(staging, path)


def _read_segments(folder: Path, names: list) -> tuple[dict, dict]:
    """Concatenate the listed segments: (row arrays by name, clouds by scan index)."""
    parts, clouds = [], {}
    for name in names:
        with np.load(folder / name, allow_pickle=False) as segment:
            part = {key: segment[key] for key in segment.files}
        ends = np.cumsum(part.pop('cloud_sizes'))
        points = part.pop('cloud_points')
        for index, lo, hi in zip(part['scan_indices'], np.r_[0, ends[:-1]], ends):
            clouds[int(index)] = points[lo:hi]
        parts.append(part)
    if not parts:
        return {}, clouds
    return {key: np.concatenate([p[key] for p in parts]) for key in parts[0]}, clouds


@dataclass
class _Snapshot:
    """What a checkpoint needs, copied under the cache's lock: new entries only."""

    manifest: dict
    segments: list  # [name, first scan index, last scan index] kept from the last checkpoint
    rows: dict | None  # the new entries (export_rows), None when none came
    clouds: list


class CheckpointStore:
    """Write and read the checkpoints under one root folder (one writer)."""

    def __init__(self, root, keep: int = 2):
        self.root = Path(root)
        self.keep = max(1, int(keep))
        self._last: dict | None = None  # cache.json of the checkpoint written or read last
        self._writing = threading.Lock()

    def latest(self) -> Path | None:
        """Return the newest complete checkpoint folder (or a legacy root); None if none."""
        pointer = self.root / LATEST
        if pointer.is_file():
            return self.root / pointer.read_text().strip()
        if (self.root / 'meta.npz').is_file():  # written before checkpoints had folders
            return self.root
        return None

    def write(self, cache: FeatureCache, scans: ScanStore, fingerprint: str,
              lock=None) -> Path:
        """
        Write a new checkpoint atomically; returns its folder.

        lock: held while the new entries are copied (the one that guards the cache), not
        while they are written to disk.
        """
        with self._writing:
            with lock or nullcontext():
                snapshot = self._snapshot(cache, scans, fingerprint)
            return self._commit(snapshot)

    def _snapshot(self, cache, scans, fingerprint) -> _Snapshot:
        live = cache.scan_indices
        manifest = {'format': FORMAT, 'fingerprint': fingerprint,
                    'feature_shape': list(cache.feature_shape),
                    'feature_storage': cache.codec.storage,
                    'descriptor_dim': cache.descriptor_dim, 'entries': len(cache),
                    'first_scan_index': int(live[0]) if len(live) else None,
                    'session': cache.session, 'stats': asdict(cache.stats),
                    'config': json.loads(cache.config.model_dump_json())}
        last, kept, new_from = self._last, [], 0
        same = last is not None and last['last_scan_index'] is not None and all(
            last[k] == manifest[k] for k in ('fingerprint', 'feature_shape', 'feature_storage',
                                             'descriptor_dim'))
        if same and len(live):
            kept = [s for s in last['segments'] if s[2] >= live[0]]
            new_from = int(np.searchsorted(live, last['last_scan_index'], side='right'))
        if len(kept) >= MAX_SEGMENTS:
            kept, new_from = [], 0
        manifest['last_scan_index'] = int(live[-1]) if len(live) else None
        if new_from == len(live):
            return _Snapshot(manifest, kept, None, [])
        return _Snapshot(manifest, kept, export_rows(cache, new_from),
                         [scans[i] for i in live[new_from:]])

    def _commit(self, snapshot: _Snapshot) -> Path:
        segments = self.root / SEGMENTS
        segments.mkdir(parents=True, exist_ok=True)
        number = 1 + max((int(p.name[len(PREFIX):]) for p in self._folders()), default=0)
        final = self.root / f'{PREFIX}{number:06d}'
        for stale in self.root.glob('.*.tmp-*'):  # left by a writer that died mid-way
            shutil.rmtree(stale) if stale.is_dir() else stale.unlink()
        listed = list(snapshot.segments)
        if snapshot.rows is not None:
            name, indices = f'{SEGMENT_PREFIX}{number:06d}.npz', snapshot.rows['scan_indices']
            _write_segment(segments / name, snapshot.rows, snapshot.clouds)
            listed.append([name, int(indices[0]), int(indices[-1])])
        _fsync(segments)
        manifest = {**snapshot.manifest, 'segments': listed}
        staging = self.root / f'.{final.name}.tmp-{os.getpid()}'
        staging.mkdir()
        (staging / MANIFEST).write_text(json.dumps(manifest))
        _fsync(staging / MANIFEST)
        os.rename(staging, final)
        pointer = self.root / f'.{LATEST}.tmp-{os.getpid()}'
        pointer.write_text(final.name + '\n')
        _fsync(pointer)
        os.replace(pointer, self.root / LATEST)
        _fsync(self.root)
        self._last = manifest
        self._prune()
        return final

    def _prune(self):
        """Remove checkpoints beyond ``keep``, then the segments no kept one lists."""
        folders = self._folders()
        for old in folders[:-self.keep]:
            shutil.rmtree(old, ignore_errors=True)
        listed = set()
        for folder in folders[-self.keep:]:
            try:
                listed |= {s[0] for s in json.loads((folder / MANIFEST).read_text())['segments']}
            except (OSError, ValueError, KeyError):  # a folder from before segments
                pass
        for path in (self.root / SEGMENTS).iterdir():
            if path.name not in listed:
                path.unlink(missing_ok=True)

    def read(self, config: FeatureCacheConfig, fingerprint: str, feature_shape,
             prepare: Callable | None = None) -> Restored | None:
        """
        Load the newest checkpoint; None when there is none.

        prepare: applied to each stored cloud (``Verifier.prepare_scan``: clouds saved with
        other settings are kept as the verifier stores them now). Raises CheckpointError,
        naming the folder, when it is incomplete or corrupt, or was embedded by another
        model (fingerprint or feature shape).
        """
        folder = self.latest()
        if folder is None:
            return None
        manifest = None
        try:
            if (folder / MANIFEST).is_file():
                manifest = json.loads((folder / MANIFEST).read_text())
                cache, scans = self._read_segmented(folder, manifest, config, fingerprint,
                                                    prepare)
            else:
                cache, scans = _read_legacy(folder, config, fingerprint, prepare)
            if tuple(cache.feature_shape) != tuple(feature_shape):
                raise CheckpointError(f'{folder}: embeddings {tuple(cache.feature_shape)}, '
                                      f'the model makes {tuple(feature_shape)}')
        except CheckpointError:
            raise
        except Exception as error:  # any unreadable or inconsistent file
            raise CheckpointError(f'{folder}: not a usable checkpoint ({error})') from error
        missing = [int(i) for i in cache.scan_indices if i not in scans]
        if missing:
            raise CheckpointError(f'{folder}: no stored cloud for {len(missing)} cached scans '
                                  f'(first: {missing[0]})')
        scans.retain(cache.scan_indices)
        self._last = manifest  # the next checkpoint lists its segments on
        return Restored(cache, scans, folder)

    def _read_segmented(self, folder, manifest, config, fingerprint, prepare):
        _check_model(folder, manifest['fingerprint'], fingerprint)
        shape, storage = tuple(manifest['feature_shape']), manifest['feature_storage']
        arrays, clouds = _read_segments(self.root / SEGMENTS, [s[0] for s in manifest['segments']])
        if not arrays:  # an empty cache: no segment
            arrays = export_rows(FeatureCache(shape, FeatureCacheConfig(
                feature_storage=storage), manifest['descriptor_dim']))
        live = arrays['scan_indices'] >= (manifest['first_scan_index'] or 0)
        arrays = {key: value[live] for key, value in arrays.items()}
        if len(arrays['stamps']) != manifest['entries']:
            raise CheckpointError(f"{folder}: its segments hold {len(arrays['stamps'])} of "
                                  f"its {manifest['entries']} entries")
        saved = {k[4:]: torch.from_numpy(v) for k, v in arrays.items() if k.startswith('row_')}
        cache = assemble(FeatureCache, shape, storage, saved, arrays, config,
                         manifest['stats'], manifest['session'])
        return cache, ScanStore({i: clouds[i] if prepare is None else prepare(clouds[i])
                                 for i in map(int, cache.scan_indices) if i in clouds})

    def _folders(self) -> list:
        return sorted(p for p in self.root.glob(f'{PREFIX}[0-9]*') if p.is_dir())


def _check_model(folder: Path, stored: str, fingerprint: str):
    if stored != fingerprint:
        raise CheckpointError(f'{folder}: cached by another model (weights {stored}, the '
                              f'detector runs {fingerprint})')


def _read_legacy(folder: Path, config, fingerprint: str, prepare):
    """Read a checkpoint folder (or root) from before segments: full copies of both."""
    if (folder / MODEL_FILE).is_file():
        _check_model(folder, json.loads((folder / MODEL_FILE).read_text())['fingerprint'],
                     fingerprint)
    return FeatureCache.load(folder, config), ScanStore.load(folder, prepare)
