"""The feature cache: storage, bound policies, keyframes, persistence."""

import json
import time

import numpy as np
from overlapnet_ros.core.detection.feature_cache import FeatureCache, FeatureCacheConfig
from overlapnet_ros.core.geometry import lie
import pytest
import torch

SHAPE = (128, 450)  # one leg embedding (C, W') of the default network
EVERY_SCAN = {'keyframe_distance_m': 0.0, 'keyframe_angle_deg': 0.0}  # no keyframe rule


def _feature(i, shape=SHAPE):
    return torch.full(shape, float(i)) + torch.linspace(0, 1, shape[-1])


def _leg_like(seed, shape=SHAPE, relu=False):
    """Heavy-tailed signed (or ReLU'd) features like a leg's output."""
    x = torch.randn(shape, generator=torch.Generator().manual_seed(seed)) ** 3
    return x.clamp_min(0) if relu else x


def test_append_and_gather_decode_rows_of_one_growing_uint8_storage():
    cache = FeatureCache(SHAPE, FeatureCacheConfig(initial_capacity=4))
    # codes 1 B a value, offset and step 2 B each a column, 6 row arrays of metadata
    assert cache.bytes_per_entry == 128 * 450 + 4 * 450 + 448
    print(f'bytes per entry: {cache.bytes_per_entry}')
    features = [_leg_like(i) for i in range(10)]
    for i, feature in enumerate(features):
        assert cache.append(0.1 * i, feature[None]) == i  # a leading batch dim is fine
    assert len(cache) == 10 and cache.capacity == 16  # 4 -> 8 -> 16
    assert cache._rows['codes'].dtype == torch.uint8
    view = cache.view()
    assert view.dtype == torch.float32 and view.shape == (10,) + SHAPE
    for i, feature in enumerate(features):
        half_step = (feature.amax(0) - feature.amin(0)) / 255 / 2
        assert ((view[i] - feature).abs() <= half_step * 1.002 + 1e-3 * feature.abs()).all()
    torch.testing.assert_close(cache.features([7, 2]), view[[7, 2]], atol=0, rtol=0)
    np.testing.assert_allclose(cache.stamps, 0.1 * np.arange(10))
    np.testing.assert_array_equal(cache.scan_indices, np.arange(10))
    assert np.isnan(cache.poses).all()  # no odometry given
    with pytest.raises(ValueError):
        cache.append(1.0, torch.zeros(128, 100))


def test_uint8_keeps_relu_zeros_and_float16_storage_stays_available():
    relu = _leg_like(3, relu=True)
    cache = FeatureCache(SHAPE)
    cache.append(0.0, relu)
    decoded = cache.view()[0]
    assert torch.equal(decoded[relu == 0], torch.zeros(int((relu == 0).sum())))
    half = FeatureCache(SHAPE, FeatureCacheConfig(feature_storage='float16'))
    half.append(0.0, relu)
    assert half.bytes_per_entry == 2 * 128 * 450 + 448
    assert torch.equal(half.view()[0], relu.half().float())


def test_drop_oldest_keeps_the_newest_entries_in_order():
    cache = FeatureCache((4, 6), FeatureCacheConfig(initial_capacity=2, max_entries=8,
                                                    **EVERY_SCAN))
    for i in range(50):
        cache.append(float(i), _feature(i, (4, 6)), pose=np.eye(4), cumulative_cov=np.eye(6) * i)
    assert len(cache) == 8 and cache.stats.dropped_oldest == 42
    assert cache.capacity <= 10  # bound + 25 % slack for amortised compaction
    np.testing.assert_array_equal(cache.scan_indices, np.arange(42, 50))
    np.testing.assert_array_equal(cache.stamps, np.arange(42, 50))
    np.testing.assert_array_equal(cache.covariances[:, 0, 0], np.arange(42, 50))
    assert torch.equal(cache.view()[:, 0, 0], torch.arange(42, 50, dtype=torch.float32))


def test_refuse_policy_counts_refusals():
    cache = FeatureCache((2, 3), FeatureCacheConfig(max_entries=3, when_full='refuse'))
    rows = [cache.append(float(i), torch.zeros(2, 3)) for i in range(5)]
    assert rows == [0, 1, 2, None, None]
    assert cache.stats.refused == 2 and cache.stats.offered == 5 and len(cache) == 3


def test_byte_budget_drops_the_oldest_or_refuses_and_always_holds():
    shape = (16, 10)
    probe = FeatureCache(shape)
    budget = 10 * probe.bytes_per_entry + 25_000  # ~5 entries with their extra bytes
    cache = FeatureCache(shape, FeatureCacheConfig(initial_capacity=2, max_bytes=budget,
                                                   **EVERY_SCAN))
    extras = [3000 + 1000 * (i % 4) for i in range(200)]  # clouds of varying size
    for i, extra in enumerate(extras):
        assert cache.append(float(i), _leg_like(i, shape), extra_bytes=extra) is not None
        assert cache.nbytes <= budget
        kept = cache.scan_indices
        np.testing.assert_array_equal(kept, np.arange(i - len(kept) + 1, i + 1))  # the newest
        # one more of the oldest would not fit: nothing was dropped that need not be
        assert cache.nbytes + cache.bytes_per_entry + int(cache._extra_bytes[
            cache._start - 1]) > budget or cache._start == 0
    assert cache.stats.dropped_oldest == 200 - len(cache) and cache.stats.refused == 0
    assert cache.capacity <= 1.25 * budget / cache.bytes_per_entry + 1
    # An entry larger than the whole budget is refused and drops nothing.
    before = len(cache)
    assert cache.append(0.0, _leg_like(0, shape), extra_bytes=budget) is None
    assert cache.stats.refused == 1 and len(cache) == before
    # refuse keeps the oldest: 5 entries of 648 + 5000 B fit in 31,480 B
    refusing = FeatureCache(shape, FeatureCacheConfig(max_bytes=budget, when_full='refuse',
                                                      **EVERY_SCAN))
    rows = [refusing.append(float(i), _leg_like(i, shape), extra_bytes=5000) for i in range(8)]
    assert rows == [0, 1, 2, 3, 4, None, None, None] and refusing.nbytes <= budget


def test_keyframe_rule_keeps_scans_by_distance_or_angle():
    cache = FeatureCache((2, 3), FeatureCacheConfig(keyframe_distance_m=1.0,
                                                    keyframe_angle_deg=20.0))
    for i in range(12):  # 0.3 m per scan, then a turn on the spot
        pose = lie.exp(np.array([0.3 * min(i, 8), 0, 0, 0, 0, np.radians(25) * max(0, i - 8)]))
        cache.append(float(i), torch.zeros(2, 3), pose=pose)
    # kept: 0 (first), 4 (1.2 m), 8 (1.2 m), then 9, 10, 11 (25 deg each)
    np.testing.assert_array_equal(cache.scan_indices, [0, 4, 8, 9, 10, 11])
    assert cache.stats.skipped_keyframe == 6 and cache.stats.offered == 12


def test_save_and_load_resume_with_history(tmp_path):
    config = FeatureCacheConfig(initial_capacity=64)
    cache = FeatureCache(SHAPE, config)
    rng = np.random.default_rng(0)
    for i in range(5):  # 2 m apart: every one a keyframe
        pose = lie.exp(np.r_[2.0 * i, rng.normal(size=5)])
        cache.append(10.0 + i, _leg_like(i), pose=pose, cumulative_cov=np.eye(6) * (i + 1),
                     extra_bytes=1000 * i)
    assert len(cache) == 5 and cache.nbytes == 5 * cache.bytes_per_entry + 10_000
    cache.save(tmp_path / 'cache')
    size = (tmp_path / 'cache' / 'features.pt').stat().st_size
    assert size < 5 * cache.bytes_per_entry + 10_000  # the live rows, not the 64-row storage
    loaded = FeatureCache.load(tmp_path / 'cache')
    assert len(loaded) == 5 and loaded.config == config
    assert torch.equal(loaded.view(), cache.view())
    for name in ('stamps', 'poses', 'covariances', 'scan_indices', 'sessions'):
        np.testing.assert_array_equal(getattr(loaded, name), getattr(cache, name))
    assert loaded.stats == cache.stats and loaded.nbytes == cache.nbytes
    # New entries continue the stream in a new session (a new odometry frame).
    assert loaded.append(20.0, _leg_like(9)) == 5
    assert loaded.scan_indices[-1] == 5 and loaded.sessions.tolist() == [0] * 5 + [1]
    # A smaller bound on load trims the oldest.
    trimmed = FeatureCache.load(tmp_path / 'cache', FeatureCacheConfig(max_entries=3))
    np.testing.assert_array_equal(trimmed.stamps, [12.0, 13.0, 14.0])


def test_load_fails_clearly_on_missing_or_mismatched_files(tmp_path):
    with pytest.raises(FileNotFoundError):
        FeatureCache.load(tmp_path / 'nothing')
    cache = FeatureCache((2, 3))
    cache.append(0.0, torch.zeros(2, 3))
    cache.save(tmp_path / 'c')
    torch.save(torch.zeros(2, 2, 3, dtype=torch.float16), tmp_path / 'c' / 'features.pt')
    with pytest.raises(ValueError, match='do not match'):
        FeatureCache.load(tmp_path / 'c')


def test_a_version_1_cache_loads_into_the_configured_storage(tmp_path):
    """A folder written before feature_storage (one fp16 tensor) resumes, re-encoded."""
    features = torch.stack([_leg_like(i) for i in range(3)]).half()
    torch.save(features, tmp_path / 'features.pt')
    old_config = {'initial_capacity': 256, 'max_entries': None, 'when_full': 'drop_oldest',
                  'keyframe_distance_m': 0.0, 'keyframe_angle_deg': 0.0}
    np.savez(tmp_path / 'meta.npz', version=1, feature_shape=np.array(SHAPE),
             stamps=np.arange(3.0), poses=np.full((3, 4, 4), np.nan),
             covariances=np.full((3, 6, 6), np.nan), scan_indices=np.arange(3),
             sessions=np.zeros(3, np.int64), session=0,
             stats=json.dumps({'offered': 3, 'appended': 3}), config=json.dumps(old_config))
    cache = FeatureCache.load(tmp_path)
    assert len(cache) == 3 and cache.codec.storage == 'uint8' and cache.session == 1
    assert cache.config.keyframe_distance_m == 0.0 and cache.config.max_bytes == 1_000_000_000
    assert (cache.view() - features.float()).abs().max() < 0.02 * features.float().abs().max()
    kept = FeatureCache.load(tmp_path, FeatureCacheConfig(feature_storage='float16'))
    assert torch.equal(kept.view(), features.float())


@pytest.mark.benchmark
def test_benchmark_append_and_gather():
    feature = torch.randn(SHAPE)
    n = 2000
    for storage in ('uint8', 'float16'):
        cache = FeatureCache(SHAPE, FeatureCacheConfig(feature_storage=storage, **EVERY_SCAN))
        start = time.perf_counter()
        for i in range(n):
            cache.append(float(i), feature, pose=np.eye(4), cumulative_cov=np.eye(6))
        append_us = (time.perf_counter() - start) / n * 1e6
        rows = np.arange(0, n, 60)[:32]  # one head batch
        start = time.perf_counter()
        for _ in range(20):
            gathered = cache.features(rows)
        gather_ms = (time.perf_counter() - start) / 20 * 1e3
        print(f'\nfeature cache, {n} entries of {SHAPE} {storage} ({cache.bytes_per_entry} B '
              f'each): append {append_us:.0f} us (amortised, incl. doubling), gather + decode '
              f'of {len(rows)} rows {gather_ms:.2f} ms')
        assert gathered.shape == (len(rows),) + SHAPE and len(cache) == n
