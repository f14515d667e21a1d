"""
The feature cache: leg embeddings of past scans with their stamps, poses and covariances.

Rows of preallocated torch tensors (capacity doubles), uint8 per column by default
(``feature_codec``): a query's candidates are one index_select and a decode. A keyframe rule
and bounds on entries and bytes (with what the caller keeps beside them: stored clouds) keep
memory finite; ``save``/``load`` resume a node, new entries in a new session (no gate across).
"""

from dataclasses import dataclass
from pathlib import Path
from typing import Literal, Optional

import numpy as np
from overlapnet_ros.core.detection.feature_codec import FeatureCodec, FeatureStorage
from overlapnet_ros.core.geometry import lie
from overlapnet_ros.core.geometry.poses import rotation_angle_deg
from pydantic import BaseModel, ConfigDict, Field
import torch

# The per-entry arrays: their name in the files (feature_cache_files.py) -> the attribute.
ROW_ARRAYS = {'stamps': '_stamps', 'poses': '_poses', 'covariances': '_covs',
              'scan_indices': '_scan_indices', 'sessions': '_sessions',
              'extra_bytes': '_extra_bytes', 'descriptors': '_descriptors'}
_META = tuple(ROW_ARRAYS.values())


class FeatureCacheConfig(BaseModel):
    """Storage, bounds, keyframe rule."""

    model_config = ConfigDict(extra='forbid')

    initial_capacity: int = Field(256, gt=0, description='rows preallocated; doubles when full')
    feature_storage: FeatureStorage = Field(
        'uint8', description='uint8: per-column affine codes (half of float16, heads agree '
        'to ~1e-3 in overlap); float16: as the leg computed them')
    max_entries: Optional[int] = Field(
        None, gt=0, description='bound on entries (None: unbounded); keep it above the '
        "selector's exclude_recent so that drop_oldest only drops searchable entries")
    max_bytes: Optional[int] = Field(
        1_000_000_000, gt=0, description='bound on the bytes of all entries, embeddings, '
        'row metadata and what the caller keeps beside them (stored clouds); None: unbounded')
    when_full: Literal['drop_oldest', 'refuse'] = 'drop_oldest'
    keyframe_distance_m: float = Field(
        1.0, ge=0, description='keep a scan when it moved this far from the last kept one')
    keyframe_angle_deg: float = Field(
        10.0, ge=0, description='... or turned this much; both 0: keep every scan')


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
    Embeddings with per-entry stamp, pose, cumulative covariance, scan index and session.

    feature_shape: one embedding's, e.g. (128, 450) (C, W'); row r of the row arrays
    (``stamps`` etc.) and of ``view()`` is entry r.
    """

    # for feature_cache_files (no import back from there)
    config_class, stats_class, row_arrays = FeatureCacheConfig, FeatureCacheStats, ROW_ARRAYS

    def __init__(self, feature_shape, config: FeatureCacheConfig | None = None,
                 descriptor_dim: int = 0):
        self.config = config or FeatureCacheConfig()
        self.feature_shape = tuple(int(s) for s in feature_shape)
        self.descriptor_dim = int(descriptor_dim)
        self.codec = FeatureCodec(self.config.feature_storage, self.feature_shape)
        self.stats = FeatureCacheStats()
        self.session = 0
        self._start = self._end = 0
        self._extra_total = 0
        self._last_kept_pose: np.ndarray | None = None
        self._allocate(self.config.initial_capacity)

    def _allocate(self, capacity):
        n = len(self)
        old = getattr(self, '_rows', None)
        rows = self.codec.allocate(capacity)
        meta = {'_stamps': np.zeros(capacity), '_poses': np.full((capacity, 4, 4), np.nan),
                '_covs': np.full((capacity, 6, 6), np.nan),
                '_scan_indices': np.zeros(capacity, np.int64),
                '_sessions': np.zeros(capacity, np.int64),
                '_extra_bytes': np.zeros(capacity, np.int64),
                '_descriptors': np.zeros((capacity, self.descriptor_dim), np.float32)}
        if old is not None:
            for name, tensor in rows.items():
                tensor[:n].copy_(old[name][self._start:self._end])
            for name, array in meta.items():
                array[:n] = getattr(self, name)[self._start:self._end]
        self._rows = rows
        for name, array in meta.items():
            setattr(self, name, array)
        self._start, self._end = 0, n

    def __len__(self) -> int:
        """Return the number of entries."""
        return self._end - self._start

    @property
    def capacity(self) -> int:
        """Rows allocated."""
        return len(self._stamps)

    @property
    def bytes_per_entry(self) -> int:
        """Bytes of one entry in the cache: the stored embedding plus its row metadata."""
        return self.codec.bytes_per_row + sum(getattr(self, n)[0].nbytes for n in _META)

    @property
    def nbytes(self) -> int:
        """Bytes of the live entries, with the extra bytes reported for them (``max_bytes``)."""
        return len(self) * self.bytes_per_entry + self._extra_total

    def view(self) -> torch.Tensor:
        """(N, *feature_shape) float32 embeddings of all entries, decoded (a copy)."""
        return self.features(np.arange(len(self)))

    def encoded(self, rows) -> dict:
        """Return the stored tensors of the given rows, gathered but still encoded."""
        rows = torch.as_tensor(np.asarray(rows, dtype=np.int64)) + self._start
        return {k: t.index_select(0, rows) for k, t in self._rows.items()}

    def features(self, rows) -> torch.Tensor:
        """(K, *feature_shape) float32 embeddings of the given rows (one gather, decoded)."""
        return self.codec.decode(self.encoded(rows))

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
    def descriptors(self) -> np.ndarray:
        """Global descriptors, (N, D) float32 of unit length; D = 0 without a descriptor head."""
        return self._descriptors[self._start:self._end]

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
               cumulative_cov: np.ndarray | None = None, scan_index: int | None = None,
               extra_bytes: int = 0, descriptor=None) -> int | None:
        """
        Offer one scan's embedding; returns its row, or None when skipped or refused.

        feature: tensor/array of ``feature_shape`` (a leading 1 is dropped). pose (4, 4) and
        cumulative_cov (6, 6) from the odometry, or None. scan_index defaults to the count
        of scans offered so far (so the selector's recency window counts scans, not rows).
        extra_bytes: what the caller keeps beside this entry, counted against ``max_bytes``.
        descriptor: (D,) global descriptor, required when the cache has ``descriptor_dim``.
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
        too_big = (self.config.max_bytes is not None
                   and self.bytes_per_entry + extra_bytes > self.config.max_bytes)
        if not too_big and self.config.when_full == 'drop_oldest':
            self._drop_oldest_while(1, extra_bytes)
        if too_big or self._over(1, extra_bytes):
            self.stats.refused += 1
            return None
        self._make_room()
        row = self._end
        for name, value in self.codec.encode(feature).items():
            self._rows[name][row].copy_(value)
        self._stamps[row], self._scan_indices[row], self._sessions[row] = (
            stamp, index, self.session)
        self._poses[row] = np.nan if pose is None else pose
        self._covs[row] = np.nan if cumulative_cov is None else cumulative_cov
        self._extra_bytes[row] = extra_bytes
        if self.descriptor_dim:
            self._descriptors[row] = np.asarray(descriptor, np.float32).reshape(-1)
        self._extra_total += int(extra_bytes)
        self._end += 1
        self.stats.appended += 1
        if pose is not None:
            self._last_kept_pose = np.array(pose, dtype=np.float64)
        return row - self._start

    def _over(self, entries: int, extra_bytes: int) -> bool:
        """Whether ``entries`` more entries with ``extra_bytes`` in all would break a bound."""
        c = self.config
        return ((c.max_entries is not None and len(self) + entries > c.max_entries)
                or (c.max_bytes is not None and self.nbytes + entries * self.bytes_per_entry
                    + extra_bytes > c.max_bytes))

    def _drop_oldest_while(self, entries: int, extra_bytes: int):
        while len(self) and self._over(entries, extra_bytes):
            self._extra_total -= int(self._extra_bytes[self._start])
            self._start += 1
            self.stats.dropped_oldest += 1

    def _row_bound(self) -> int | None:
        """Most entries the bounds allow (max_bytes at the mean extra bytes so far), or None."""
        c = self.config
        bounds = [] if c.max_entries is None else [c.max_entries]
        if c.max_bytes is not None:
            mean_extra = self._extra_total // len(self) if len(self) else 0
            bounds.append(max(1, c.max_bytes // (self.bytes_per_entry + mean_extra)))
        return min(bounds) if bounds else None

    def _make_room(self):
        if self._end < self.capacity:
            return
        bound = self._row_bound()
        limit = None if bound is None else bound + max(1, bound // 4)
        if self._start > 0 and (self._start >= self.capacity // 4
                                or (limit is not None and self.capacity >= limit)):
            self._compact()
        else:
            grown = 2 * self.capacity if limit is None else min(2 * self.capacity, limit)
            self._allocate(max(grown, self.capacity + max(1, self.capacity // 4)))

    def _compact(self):
        """Move the live rows to the front, in chunks that never overlap their source."""
        n, start = len(self), self._start
        for tensor in self._rows.values():
            for lo in range(0, n, start):
                hi = min(lo + start, n)
                tensor[lo:hi].copy_(tensor[start + lo:start + hi])
        for name in _META:
            array = getattr(self, name)
            array[:n] = array[start:start + n].copy()
        self._start, self._end = 0, n

    def save(self, directory) -> Path:
        """Write features.pt and meta.npz (feature_cache_files.py); returns the dir."""
        from overlapnet_ros.core.detection.feature_cache_files import save_cache
        return save_cache(self, directory)

    @classmethod
    def load(cls, directory, config: FeatureCacheConfig | None = None) -> 'FeatureCache':
        """Read a saved cache; new entries start a new session (feature_cache_files.py)."""
        from overlapnet_ros.core.detection.feature_cache_files import load_cache
        return load_cache(cls, directory, config)
