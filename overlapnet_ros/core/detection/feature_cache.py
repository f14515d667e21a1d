"""
The feature cache: leg embeddings of past scans with their stamps, poses and covariances.

Embeddings live as float16 rows of one preallocated torch tensor (capacity doubles), so the
candidates of a query are a slice or an index_select, never a re-stack. A bound with an
explicit policy keeps memory finite; ``save``/``load`` let a restarted node resume.
Entries appended after a ``load`` belong to a new session: their odometry frame is not the
old one, so the selector does not gate across sessions.
"""

from dataclasses import asdict, dataclass
import json
import os
from pathlib import Path
from typing import Literal, Optional

import numpy as np
from overlapnet_ros.core.geometry import lie
from overlapnet_ros.core.geometry.poses import rotation_angle_deg
from pydantic import BaseModel, ConfigDict, Field
import torch

CACHE_VERSION = 1
_FEATURES_FILE, _META_FILE = 'features.pt', 'meta.npz'


class FeatureCacheConfig(BaseModel):
    """Capacity, bound, keyframe rule."""

    model_config = ConfigDict(extra='forbid')

    initial_capacity: int = Field(256, gt=0, description='rows preallocated; doubles when full')
    max_entries: Optional[int] = Field(
        None, gt=0, description='bound on entries (None: unbounded); keep it above the '
        "selector's exclude_recent so that drop_oldest only drops searchable entries")
    when_full: Literal['drop_oldest', 'refuse'] = 'drop_oldest'
    keyframe_distance_m: float = Field(
        0.0, ge=0, description='keep a scan when it moved this far from the last kept one')
    keyframe_angle_deg: float = Field(
        0.0, ge=0, description='... or turned this much; both 0: keep every scan')


@dataclass
class FeatureCacheStats:
    """Counters: offered = appended + skipped_keyframe + refused."""

    offered: int = 0
    appended: int = 0
    skipped_keyframe: int = 0
    refused: int = 0
    dropped_oldest: int = 0


class FeatureCache:
    """
    Embeddings (fp16) with per-entry stamp, pose, cumulative covariance, scan index, session.

    feature_shape: shape of one embedding, e.g. (128, 360) for the leg output (C, W').
    Row arrays (``stamps`` etc.) and ``view()`` are aligned: row r of each is entry r.
    """

    def __init__(self, feature_shape, config: FeatureCacheConfig | None = None):
        self.config = config or FeatureCacheConfig()
        self.feature_shape = tuple(int(s) for s in feature_shape)
        self.stats = FeatureCacheStats()
        self.session = 0
        self._start = self._end = 0
        self._last_kept_pose: np.ndarray | None = None
        self._allocate(self.config.initial_capacity)

    def _allocate(self, capacity):
        n = len(self)
        old = getattr(self, '_features', None)
        features = torch.empty((capacity,) + self.feature_shape, dtype=torch.float16)
        meta = {'_stamps': np.zeros(capacity), '_poses': np.full((capacity, 4, 4), np.nan),
                '_covs': np.full((capacity, 6, 6), np.nan),
                '_scan_indices': np.zeros(capacity, np.int64),
                '_sessions': np.zeros(capacity, np.int64)}
        if old is not None:
            features[:n].copy_(old[self._start:self._end])
            for name, array in meta.items():
                array[:n] = getattr(self, name)[self._start:self._end]
        self._features = features
        for name, array in meta.items():
            setattr(self, name, array)
        self._start, self._end = 0, n

    def __len__(self) -> int:
        """Return the number of entries."""
        return self._end - self._start

    @property
    def capacity(self) -> int:
        """Rows allocated."""
        return len(self._features)

    @property
    def bytes_per_entry(self) -> int:
        """Bytes of one entry: the fp16 embedding plus its row metadata."""
        meta = sum(getattr(self, n)[0].nbytes for n in
                   ('_stamps', '_poses', '_covs', '_scan_indices', '_sessions'))
        return int(np.prod(self.feature_shape)) * 2 + meta

    def view(self) -> torch.Tensor:
        """(N, *feature_shape) float16 slice of the storage, no copy; stale after an append."""
        return self._features[self._start:self._end]

    def features(self, rows) -> torch.Tensor:
        """(K, *feature_shape) float16 embeddings of the given rows (one gather)."""
        rows = torch.as_tensor(np.asarray(rows, dtype=np.int64)) + self._start
        return self._features.index_select(0, rows)

    @property
    def stamps(self) -> np.ndarray:
        """(N,) stamps, seconds."""
        return self._stamps[self._start:self._end]

    @property
    def poses(self) -> np.ndarray:
        """Odometry poses, (N, 4, 4) (NaN without odometry)."""
        return self._poses[self._start:self._end]

    @property
    def covariances(self) -> np.ndarray:
        """(N, 6, 6) cumulative world covariances P (covariance.py; NaN without odometry)."""
        return self._covs[self._start:self._end]

    @property
    def scan_indices(self) -> np.ndarray:
        """(N,) index of each entry's scan in the stream (counts every offered scan)."""
        return self._scan_indices[self._start:self._end]

    @property
    def sessions(self) -> np.ndarray:
        """(N,) session of each entry; 0 for a fresh cache, +1 per ``load``."""
        return self._sessions[self._start:self._end]

    def is_keyframe(self, pose: np.ndarray | None) -> bool:
        """Whether a scan at ``pose`` passes the keyframe rule (always without a rule/pose)."""
        c = self.config
        if (c.keyframe_distance_m <= 0 and c.keyframe_angle_deg <= 0) or pose is None \
                or self._last_kept_pose is None:
            return True
        step = lie.inverse(self._last_kept_pose) @ pose
        angle = rotation_angle_deg(step)
        return bool((c.keyframe_distance_m > 0
                     and np.linalg.norm(step[:3, 3]) >= c.keyframe_distance_m)
                    or (c.keyframe_angle_deg > 0 and angle >= c.keyframe_angle_deg))

    def append(self, stamp: float, feature, pose: np.ndarray | None = None,
               cumulative_cov: np.ndarray | None = None,
               scan_index: int | None = None) -> int | None:
        """
        Offer one scan's embedding; returns its row, or None when skipped or refused.

        feature: tensor/array of ``feature_shape`` (a leading 1 is dropped). pose (4, 4) and
        cumulative_cov (6, 6) from the odometry, or None. scan_index defaults to the count
        of scans offered so far (so the selector's recency window counts scans, not rows).
        """
        feature = torch.as_tensor(feature)
        if feature.shape != self.feature_shape and feature.shape[1:] == self.feature_shape:
            feature = feature[0]
        if tuple(feature.shape) != self.feature_shape:
            raise ValueError(f'feature shape {tuple(feature.shape)} != {self.feature_shape}')
        index = self.stats.offered if scan_index is None else int(scan_index)
        self.stats.offered = max(self.stats.offered, index) + 1
        if not self.is_keyframe(pose):
            self.stats.skipped_keyframe += 1
            return None
        bound = self.config.max_entries
        if bound is not None and len(self) >= bound:
            if self.config.when_full == 'refuse':
                self.stats.refused += 1
                return None
            self._start += 1
            self.stats.dropped_oldest += 1
        self._make_room()
        row = self._end
        self._features[row].copy_(feature)
        self._stamps[row], self._scan_indices[row], self._sessions[row] = (
            stamp, index, self.session)
        self._poses[row] = np.nan if pose is None else pose
        self._covs[row] = np.nan if cumulative_cov is None else cumulative_cov
        self._end += 1
        self.stats.appended += 1
        if pose is not None:
            self._last_kept_pose = np.array(pose, dtype=np.float64)
        return row - self._start

    def _make_room(self):
        if self._end < self.capacity:
            return
        bound = self.config.max_entries
        limit = None if bound is None else bound + max(1, bound // 4)
        if self._start > 0 and (self._start >= self.capacity // 4
                                or (limit is not None and self.capacity >= limit)):
            self._compact()
        else:
            self._allocate(self.capacity * 2 if limit is None else min(2 * self.capacity, limit))

    def _compact(self):
        """Move the live rows to the front, in chunks that never overlap their source."""
        n, start = len(self), self._start
        for lo in range(0, n, start):
            hi = min(lo + start, n)
            self._features[lo:hi].copy_(self._features[start + lo:start + hi])
        for name in ('_stamps', '_poses', '_covs', '_scan_indices', '_sessions'):
            array = getattr(self, name)
            array[:n] = array[start:start + n].copy()
        self._start, self._end = 0, n

    def save(self, directory) -> Path:
        """Write features.pt (fp16 tensor of the live rows) and meta.npz; returns the dir."""
        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        # clone(): torch.save of a slice would write the whole preallocated storage.
        torch.save(self.view().clone(), directory / (_FEATURES_FILE + '.tmp'))
        stats = json.dumps(asdict(self.stats))
        with open(directory / (_META_FILE + '.tmp'), 'wb') as f:
            np.savez(f, version=CACHE_VERSION, feature_shape=np.array(self.feature_shape),
                     stamps=self.stamps, poses=self.poses, covariances=self.covariances,
                     scan_indices=self.scan_indices, sessions=self.sessions,
                     session=self.session, stats=stats, config=self.config.model_dump_json())
        os.replace(directory / (_FEATURES_FILE + '.tmp'), directory / _FEATURES_FILE)
        os.replace(directory / (_META_FILE + '.tmp'), directory / _META_FILE)
        return directory

    @classmethod
    def load(cls, directory, config: FeatureCacheConfig | None = None) -> 'FeatureCache':
        """
        Read a saved cache; new entries start a new session.

        config: None uses the saved one; a smaller ``max_entries`` trims the oldest entries.
        Raises FileNotFoundError / ValueError on missing or inconsistent files.
        """
        directory = Path(directory)
        for name in (_FEATURES_FILE, _META_FILE):
            if not (directory / name).is_file():
                raise FileNotFoundError(f'{directory}: no {name} (not a saved feature cache)')
        meta = np.load(directory / _META_FILE, allow_pickle=False)
        if int(meta['version']) != CACHE_VERSION:
            raise ValueError(f'{directory}: cache version {int(meta["version"])}, '
                             f'expected {CACHE_VERSION}')
        features = torch.load(directory / _FEATURES_FILE, weights_only=True, map_location='cpu')
        shape = tuple(int(s) for s in meta['feature_shape'])
        n = len(meta['stamps'])
        if (not isinstance(features, torch.Tensor) or features.dtype != torch.float16
                or tuple(features.shape) != (n,) + shape):
            raise ValueError(f'{directory}: features do not match meta.npz ({n} x {shape})')
        if config is None:
            config = FeatureCacheConfig.model_validate_json(str(meta['config']))
        cache = cls(shape, config.model_copy(
            update={'initial_capacity': max(config.initial_capacity, n)}))
        cache._features[:n].copy_(features)
        for name, key in (('_stamps', 'stamps'), ('_poses', 'poses'), ('_covs', 'covariances'),
                          ('_scan_indices', 'scan_indices'), ('_sessions', 'sessions')):
            getattr(cache, name)[:n] = meta[key]
        cache._end = n
        cache.stats = FeatureCacheStats(**json.loads(str(meta['stats'])))
        cache.session = int(meta['session']) + 1
        # Poses of the old session are in another odometry frame: no keyframe test against them.
        cache._last_kept_pose = None
        if config.max_entries is not None and n > config.max_entries:
            cache._start = n - config.max_entries
            cache.stats.dropped_oldest += cache._start
        return cache
