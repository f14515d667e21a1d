"""
Checkpoint cost at a long run's cache size (opt-in: ``pytest -m benchmark -s``).

A synthetic cache of OVERLAPNET_CHECKPOINT_ENTRIES (default 4,000) entries as the shipped
model stores them (uint8 embeddings of 128 x 450, 256-value descriptors) with a stored
cloud of 6,000 float16 points each (a KITTI scan prepared for verification: ~36 kB): the
first checkpoint, which writes everything, then the next after 200 new entries (the node's
``checkpoint_every_scans``), which writes those only, then one past ``MAX_SEGMENTS`` (set
to the segments listed so far), which writes every live entry into one segment again; the
bytes written, how long the cache's lock is held, and the restore.
"""

import os
import threading
import time

import numpy as np
from overlapnet_ros.core.detection import checkpoints
from overlapnet_ros.core.detection.checkpoints import CheckpointStore
from overlapnet_ros.core.detection.feature_cache import FeatureCache, FeatureCacheConfig
from overlapnet_ros.core.detection.scan_store import ScanStore
import pytest
import torch

SHAPE, DESCRIPTOR, POINTS, EVERY = (128, 450), 256, 6000, 200


class TimedLock:
    """A lock that adds up how long it was held."""

    def __init__(self):
        self._lock, self.held_s = threading.Lock(), 0.0

    def __enter__(self):
        self._lock.acquire()
        self._since = time.perf_counter()

    def __exit__(self, *exc):
        self.held_s += time.perf_counter() - self._since
        self._lock.release()


def _add(cache, scans, i, rng):
    cache.append(float(i), torch.rand(SHAPE), np.eye(4), np.eye(6), scan_index=i,
                 descriptor=rng.normal(size=DESCRIPTOR).astype(np.float32))
    scans[i] = rng.normal(size=(POINTS, 3)).astype(np.float16)


def _written_mb(root, before: set) -> float:
    files = [p for p in root.rglob('*') if p.is_file() and p not in before]
    return sum(p.stat().st_size for p in files) / 1e6


@pytest.mark.benchmark
def test_benchmark_checkpoint_of_a_long_run(tmp_path, monkeypatch):
    n = int(os.environ.get('OVERLAPNET_CHECKPOINT_ENTRIES', '4000'))
    config = FeatureCacheConfig(keyframe_distance_m=0.0, keyframe_angle_deg=0.0,
                                max_bytes=None)
    cache, scans = FeatureCache(SHAPE, config, DESCRIPTOR), ScanStore()
    rng = np.random.default_rng(0)
    for i in range(n):
        _add(cache, scans, i, rng)
    store, root = CheckpointStore(tmp_path / 'state'), tmp_path / 'state'
    print(f'\ncheckpoints of {n} cached entries ({cache.nbytes / 1e6 + scans.nbytes / 1e6:.0f} '
          f'MB in memory):')
    for label, new in (('first (all entries)', 0), (f'next, {EVERY} new entries', EVERY),
                       (f'next, {EVERY} new entries', EVERY), (f'merge, {EVERY} new', EVERY)):
        if label.startswith('merge'):
            monkeypatch.setattr(checkpoints, 'MAX_SEGMENTS', 3)
        for i in range(len(scans), len(scans) + new):
            _add(cache, scans, i, rng)
        before, lock = set(root.rglob('*')) if root.exists() else set(), TimedLock()
        start = time.perf_counter()
        store.write(cache, scans, 'net', lock)
        seconds = time.perf_counter() - start
        print(f'  {label:24s} {seconds:6.2f} s, {_written_mb(root, before):7.1f} MB written, '
              f'lock held {1e3 * lock.held_s:6.1f} ms')
    start = time.perf_counter()
    restored = CheckpointStore(root).read(config, 'net', SHAPE)
    print(f'  restore                  {time.perf_counter() - start:6.2f} s, '
          f'{len(restored.cache)} entries')
    assert len(restored.cache) == len(cache)
