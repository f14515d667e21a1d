"""The feature cache: storage, bound policies, keyframes, persistence."""

import time

import numpy as np
from overlapnet_ros.core.detection.feature_cache import FeatureCache, FeatureCacheConfig
from overlapnet_ros.core.geometry import lie
import pytest
import torch

SHAPE = (128, 360)  # one leg embedding (C, W')


def _feature(i, shape=SHAPE):
    return torch.full(shape, float(i)) + torch.linspace(0, 1, shape[-1])


def test_append_and_view_share_one_growing_fp16_tensor():
    cache = FeatureCache(SHAPE, FeatureCacheConfig(initial_capacity=4))
    assert cache.bytes_per_entry < 100_000
    print(f'bytes per entry: {cache.bytes_per_entry}')
    for i in range(10):
        assert cache.append(0.1 * i, _feature(i)[None]) == i  # a leading batch dim is fine
    assert len(cache) == 10 and cache.capacity == 16  # 4 -> 8 -> 16
    view = cache.view()
    assert view.dtype == torch.float16 and view.shape == (10,) + SHAPE
    assert view.data_ptr() == cache._features.data_ptr()  # a slice, not a copy
    torch.testing.assert_close(view[3].float(), _feature(3), atol=4e-3, rtol=0)
    torch.testing.assert_close(cache.features([7, 2]), view[[7, 2]])
    np.testing.assert_allclose(cache.stamps, 0.1 * np.arange(10))
    np.testing.assert_array_equal(cache.scan_indices, np.arange(10))
    assert np.isnan(cache.poses).all()  # no odometry given
    with pytest.raises(ValueError):
        cache.append(1.0, torch.zeros(128, 100))


def test_drop_oldest_keeps_the_newest_entries_in_order():
    cache = FeatureCache((4, 6), FeatureCacheConfig(initial_capacity=2, max_entries=8))
    for i in range(50):
        cache.append(float(i), _feature(i, (4, 6)), pose=np.eye(4), cumulative_cov=np.eye(6) * i)
    assert len(cache) == 8 and cache.stats.dropped_oldest == 42
    assert cache.capacity <= 10  # bound + 25 % slack for amortised compaction
    np.testing.assert_array_equal(cache.scan_indices, np.arange(42, 50))
    np.testing.assert_array_equal(cache.stamps, np.arange(42, 50))
    np.testing.assert_array_equal(cache.covariances[:, 0, 0], np.arange(42, 50))
    assert torch.equal(cache.view()[:, 0, 0], torch.arange(42, 50, dtype=torch.float16))


def test_refuse_policy_counts_refusals():
    cache = FeatureCache((2, 3), FeatureCacheConfig(max_entries=3, when_full='refuse'))
    rows = [cache.append(float(i), torch.zeros(2, 3)) for i in range(5)]
    assert rows == [0, 1, 2, None, None]
    assert cache.stats.refused == 2 and cache.stats.offered == 5 and len(cache) == 3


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
    for i in range(5):
        pose = lie.exp(rng.normal(size=6))
        cache.append(10.0 + i, _feature(i), pose=pose, cumulative_cov=np.eye(6) * (i + 1))
    cache.save(tmp_path / 'cache')
    size = (tmp_path / 'cache' / 'features.pt').stat().st_size
    assert size < 5 * cache.bytes_per_entry + 10_000  # the live rows, not the 64-row storage
    loaded = FeatureCache.load(tmp_path / 'cache')
    assert len(loaded) == 5 and loaded.config == config
    assert torch.equal(loaded.view(), cache.view())
    for name in ('stamps', 'poses', 'covariances', 'scan_indices', 'sessions'):
        np.testing.assert_array_equal(getattr(loaded, name), getattr(cache, name))
    assert loaded.stats == cache.stats
    # New entries continue the stream in a new session (a new odometry frame).
    assert loaded.append(20.0, _feature(9)) == 5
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


@pytest.mark.benchmark
def test_benchmark_append_and_view():
    cache = FeatureCache(SHAPE)
    feature = torch.randn(SHAPE)
    n = 2000
    start = time.perf_counter()
    for i in range(n):
        cache.append(float(i), feature, pose=np.eye(4), cumulative_cov=np.eye(6))
    append_us = (time.perf_counter() - start) / n * 1e6
    start = time.perf_counter()
    for _ in range(1000):
        view = cache.view()
    view_us = (time.perf_counter() - start) / 1000 * 1e6
    rows = np.arange(0, n, 20)
    start = time.perf_counter()
    for _ in range(20):
        cache.features(rows)
    gather_ms = (time.perf_counter() - start) / 20 * 1e3
    print(f'\nfeature cache, {n} entries of {SHAPE} fp16 ({cache.bytes_per_entry} B each): '
          f'append {append_us:.0f} us (amortised, incl. doubling), view {view_us:.1f} us, '
          f'gather of {len(rows)} rows {gather_ms:.2f} ms')
    assert view.shape[0] == n
