"""
Durable detector state: atomic checkpoints, refused corrupt or foreign ones, kill -9 restarts.

The crash test runs the real ``LoopDetector`` (real KITTI 00 scans, a checkpoint after every
scan) in a child process and kills it with SIGKILL at random instants, 20 times by default
(``OVERLAPNET_CRASH_TRIALS`` for more). Each restart must load a consistent set, lose at
most the scans since the last complete checkpoint, and at the end close a loop on a scan
cached before the crashes.
"""

import json
import os
from pathlib import Path
import random
import signal
import subprocess
import sys
import time

import numpy as np
from overlapnet_ros.core.detection import checkpoints
from overlapnet_ros.core.detection.checkpoints import CheckpointStore, LATEST, SEGMENTS
from overlapnet_ros.core.detection.detector import DetectorConfig, LoopDetector
from overlapnet_ros.core.detection.feature_cache import FeatureCache, FeatureCacheConfig
from overlapnet_ros.core.detection.scan_store import ScanStore
from overlapnet_ros.core.geometry.poses import pose_error, relative_pose
from overlapnet_ros.core.network.checkpoint import default_weights_path, load_checkpoint
from overlapnet_ros.core.network.model import OverlapNet
from overlapnet_ros.data.kitti import KittiSequence
import pytest
import torch

TRIALS = int(os.environ.get('OVERLAPNET_CRASH_TRIALS', '20'))
# No odometry and no gate: every cached scan is a candidate; every scan is cached.
SETTINGS = {'threads': 1, 'verify_top': 1, 'checkpoint_every_scans': 1,
            'odometry': {'source': 'none'},
            'selector': {'gate': 'none', 'exclude_recent': 0},
            'cache': {'keyframe_distance_m': 0.0, 'keyframe_angle_deg': 0.0}}
CHILD = """
import sys
from overlapnet_ros.core.detection.detector import DetectorConfig, LoopDetector
from overlapnet_ros.core.detection.feature_cache import FeatureCache, FeatureCacheConfig
from overlapnet_ros.core.detection.scan_store import ScanStore
from overlapnet_ros.data.kitti import KittiSequence
import json
root, kitti_dir, settings = sys.argv[1], sys.argv[2], json.loads(sys.argv[3])
detector = LoopDetector(DetectorConfig(persistence_dir=root, **settings))
print('restored', len(detector.cache), flush=True)
sequence = KittiSequence(kitti_dir)
k = len(detector.cache)
while True:
    detector.process(sequence[k % len(sequence)], 1000.0 + k)
    print('checkpointed', len(detector.cache), flush=True)
    k += 1
"""


@pytest.fixture(scope='module')
def model():
    if not default_weights_path().is_file():
        pytest.skip('no shipped model')
    return load_checkpoint(default_weights_path())


@pytest.fixture(scope='module')
def kitti(kitti_dir):
    return KittiSequence(kitti_dir)


def _detector(root, model, **changes):
    settings = {**SETTINGS, 'persistence_dir': None if root is None else str(root), **changes}
    return LoopDetector(DetectorConfig(**settings), model=model)


def _files(folder: Path) -> dict:
    return {p.name: p.read_bytes() for p in sorted(folder.rglob('*')) if p.is_file()}


def _segments(root: Path) -> list:
    return sorted(p.name for p in (root / SEGMENTS).iterdir())


def test_a_checkpoint_is_one_folder_behind_a_pointer_and_resumes(tmp_path, model, kitti):
    detector = _detector(tmp_path / 'state', model, checkpoint_every_scans=2)
    for k in range(5):
        detector.process(kitti[k], float(k))
    store = CheckpointStore(tmp_path / 'state')
    assert store.latest().name == 'checkpoint-000002'  # after scans 2 and 4
    assert (tmp_path / 'state' / LATEST).read_text().strip() == 'checkpoint-000002'
    assert sorted(p.name for p in (tmp_path / 'state').iterdir()) == [
        LATEST, 'checkpoint-000001', 'checkpoint-000002', SEGMENTS]
    # each checkpoint wrote the two scans that came since the one before, and lists both
    assert _segments(tmp_path / 'state') == ['segment-000001.npz', 'segment-000002.npz']
    assert len(_detector(tmp_path / 'state', model).cache) == 4
    detector.save()  # at shutdown: the fifth scan too; the oldest checkpoint goes
    resumed = _detector(tmp_path / 'state', model)
    assert resumed.persistence_message == (
        f"restored 5 cached scans from {tmp_path / 'state' / 'checkpoint-000003'}")
    assert resumed.cache.session == 1 and set(resumed.scans.indices()) == set(range(5))
    assert sorted(p.name for p in (tmp_path / 'state').iterdir()) == [
        LATEST, 'checkpoint-000002', 'checkpoint-000003', SEGMENTS]
    assert _segments(tmp_path / 'state') == [
        'segment-000001.npz', 'segment-000002.npz', 'segment-000003.npz']


def test_a_legacy_folder_is_read(tmp_path, model, kitti):
    detector = _detector(None, model)
    for k in range(3):
        detector.process(kitti[k], float(k))
    detector.cache.save(tmp_path / 'old')  # the layout before checkpoints
    detector.scans.save(tmp_path / 'old')
    assert len(_detector(tmp_path / 'old', model).cache) == 3


@pytest.mark.parametrize('damage', ['truncated segment', 'missing segment', 'other model'])
def test_an_unusable_checkpoint_is_refused_kept_and_a_fresh_one_starts_beside(
        tmp_path, model, kitti, damage):
    root = tmp_path / 'state'
    detector = _detector(root, model)
    for k in range(3):
        detector.process(kitti[k], float(k))
    folder = CheckpointStore(root).latest()
    segment = root / SEGMENTS / _segments(root)[-1]
    if damage == 'truncated segment':
        segment.write_bytes(segment.read_bytes()[:segment.stat().st_size // 2])
    elif damage == 'missing segment':
        segment.unlink()
    else:
        model = OverlapNet(model.config).eval()  # random weights, same shapes
    before = _files(root)
    fresh = _detector(root, model)
    assert fresh.restored is None and len(fresh.cache) == 0
    message = fresh.persistence_message
    assert message.startswith(f'refused {folder}: ') and 'starting a fresh cache in' in message
    if damage == 'other model':
        assert 'cached by another model' in message
    assert fresh.store.root.parent == root.parent and fresh.store.root.name.startswith(
        'state-fresh-')
    for k in range(3, 5):
        fresh.process(kitti[k], float(k))
    assert _files(root) == before  # never overwritten
    assert len(CheckpointStore(fresh.store.root).read(
        fresh.config.cache, fresh.fingerprint, fresh.cache.feature_shape).cache) == 2


def _run_child(root, kitti_dir):
    import json
    return subprocess.Popen(
        [sys.executable, '-c', CHILD, str(root), str(kitti_dir), json.dumps(SETTINGS)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _last_checkpointed(lines, default):
    counts = [int(line.split()[1]) for line in lines if line.startswith('checkpointed')]
    return counts[-1] if counts else default


def test_kill_9_at_random_instants_loses_at_most_the_scans_since_the_last_checkpoint(
        tmp_path, model, kitti, kitti_dir):
    if not default_weights_path().is_file():
        pytest.skip('no shipped model')
    rng = random.Random(11)
    root, saved, restored = tmp_path / 'state', 0, []
    for trial in range(TRIALS):
        child = _run_child(root, kitti_dir)
        try:
            first = child.stdout.readline()
            assert first.startswith('restored'), child.stderr.read()
            n = int(first.split()[1])
            # a checkpoint may have completed after its line was printed, never before
            assert saved <= n <= saved + 1, (trial, saved, n)
            restored.append(n)
            time.sleep(rng.uniform(0.0, 1.5))
        finally:
            child.send_signal(signal.SIGKILL)
            out, _ = child.communicate(timeout=30)
        saved = _last_checkpointed(out.splitlines(), n)
    print(f'\n{TRIALS} kill -9 restarts, cached scans restored: {restored}')
    assert restored[-1] > 0
    detector = _detector(root, model)  # consistent after the last kill too
    assert saved <= len(detector.cache) <= saved + 1
    before = set(detector.cache.scan_indices.tolist())
    result = detector.process(kitti[0], 5000.0)
    assert result.loop is not None and result.match_index in before
    # the child cached KITTI scan k % 10 as scan index k: the loop's pose is that pair's
    frame = result.match_index % len(kitti)
    shift, angle = pose_error(result.loop.pose, relative_pose(kitti.poses[frame], kitti.poses[0]))
    assert shift < 0.3 and angle < 2.0, (frame, shift, angle)


def _cache_with(indices, max_entries=None, storage='uint8'):
    """Build a small synthetic cache (and its clouds) holding the given scan indices."""
    cache = FeatureCache((4, 6), FeatureCacheConfig(
        keyframe_distance_m=0.0, keyframe_angle_deg=0.0, max_entries=max_entries,
        feature_storage=storage), descriptor_dim=3)
    scans = ScanStore()
    for i in indices:
        _append(cache, scans, i)
    return cache, scans


def _append(cache, scans, i):
    rng = np.random.default_rng(i)
    cache.append(float(i), torch.from_numpy(rng.normal(size=(4, 6)).astype(np.float32)),
                 np.eye(4), np.eye(6), scan_index=i, descriptor=np.ones(3, np.float32))
    scans[i] = rng.normal(size=(10 + i, 3)).astype(np.float16)
    scans.retain(cache.scan_indices)


def _segment_indices(root: Path) -> dict:
    return {name: np.load(root / SEGMENTS / name)['scan_indices'].tolist()
            for name in _segments(root)}


def test_each_checkpoint_writes_only_the_entries_since_the_last_one(tmp_path):
    root, config = tmp_path / 'state', FeatureCacheConfig(feature_storage='uint8')
    cache, scans = _cache_with(range(3), max_entries=5)
    store = CheckpointStore(root)
    store.write(cache, scans, 'net')
    for i in range(3, 7):  # the cache keeps 5: scans 0 and 1 leave it
        _append(cache, scans, i)
    store.write(cache, scans, 'net')
    assert _segment_indices(root) == {'segment-000001.npz': [0, 1, 2],
                                      'segment-000002.npz': [3, 4, 5, 6]}
    for i in range(7, 10):  # now all of segment 1 has left the cache ...
        _append(cache, scans, i)
    store.write(cache, scans, 'net')
    assert list(_segment_indices(root)) == [  # ... but checkpoint 2, still kept, lists it
        'segment-000001.npz', 'segment-000002.npz', 'segment-000003.npz']
    _append(cache, scans, 10)
    store.write(cache, scans, 'net')
    assert _segment_indices(root) == {'segment-000002.npz': [3, 4, 5, 6],
                                      'segment-000003.npz': [7, 8, 9],
                                      'segment-000004.npz': [10]}
    restored = CheckpointStore(root).read(config, 'net', (4, 6))
    assert restored.cache.scan_indices.tolist() == [6, 7, 8, 9, 10]
    assert torch.equal(restored.cache.view(), cache.view())
    for i in range(6, 11):
        np.testing.assert_array_equal(restored.scans[i], scans[i])
    assert restored.cache.session == cache.session + 1


def test_a_restored_cache_lists_its_segments_on_and_past_the_limit_they_merge(
        tmp_path, monkeypatch):
    root = tmp_path / 'state'
    config = FeatureCacheConfig(keyframe_distance_m=0.0, keyframe_angle_deg=0.0)
    cache, scans = _cache_with(range(2))
    CheckpointStore(root).write(cache, scans, 'net')
    store = CheckpointStore(root)
    restored = store.read(config, 'net', (4, 6))
    _append(restored.cache, restored.scans, 2)
    store.write(restored.cache, restored.scans, 'net')  # the new scan only
    assert _segment_indices(root) == {'segment-000001.npz': [0, 1], 'segment-000002.npz': [2]}
    monkeypatch.setattr(checkpoints, 'MAX_SEGMENTS', 2)
    _append(restored.cache, restored.scans, 3)
    store.write(restored.cache, restored.scans, 'net')
    assert _listed(root) == ['segment-000003.npz']
    assert _segment_indices(root)['segment-000003.npz'] == [0, 1, 2, 3]
    # another storage on restore: the entries are re-encoded, so all of them are written
    float16 = store.read(config.model_copy(update={'feature_storage': 'float16'}), 'net',
                         (4, 6))
    store.write(float16.cache, float16.scans, 'net')
    assert _listed(root) == ['segment-000004.npz']
    assert _segment_indices(root)['segment-000004.npz'] == [0, 1, 2, 3]
    again = CheckpointStore(root).read(float16.cache.config, 'net', (4, 6))
    assert torch.equal(again.cache.view(), float16.cache.view())


def _listed(root: Path) -> list:
    """Return the segments the newest checkpoint lists."""
    manifest = json.loads((CheckpointStore(root).latest() / checkpoints.MANIFEST).read_text())
    return [name for name, _, _ in manifest['segments']]


def test_an_empty_cache_checkpoints_and_restores(tmp_path):
    cache, scans = _cache_with([])
    CheckpointStore(tmp_path).write(cache, scans, 'net')
    restored = CheckpointStore(tmp_path).read(FeatureCacheConfig(), 'net', (4, 6))
    assert len(restored.cache) == 0 and restored.cache.descriptor_dim == 3


def test_a_failed_checkpoint_is_counted_and_the_search_goes_on(
        tmp_path, model, kitti, monkeypatch):
    detector = _detector(tmp_path / 'state', model, checkpoint_every_scans=2)
    for k in range(2):
        detector.process(kitti[k], float(k))
    assert detector.counters['checkpoints'] == 1
    commit = detector.store._commit

    def full_disk(snapshot):
        raise OSError(28, 'No space left on device')

    monkeypatch.setattr(detector.store, '_commit', full_disk)
    results = [detector.process(kitti[k], float(k)) for k in range(2, 4)]
    assert detector.counters['checkpoint_errors'] == 1 and len(detector.cache) == 4
    assert all('checkpoint' not in r.timings_ms for r in results)
    monkeypatch.setattr(detector.store, '_commit', commit)  # the disk has room again
    results = [detector.process(kitti[k], float(k)) for k in range(4, 6)]
    assert results[-1].timings_ms['checkpoint'] > 0 and detector.counters['checkpoints'] == 2
    assert len(_detector(tmp_path / 'state', model).cache) == 6  # nothing lost
