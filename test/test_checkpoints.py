"""
Durable detector state: atomic checkpoints, refused corrupt or foreign ones, kill -9 restarts.

The crash test runs the real ``LoopDetector`` (real KITTI 00 scans, a checkpoint after every
scan) in a child process and kills it with SIGKILL at random instants, 20 times by default
(``OVERLAPNET_CRASH_TRIALS`` for more). Each restart must load a consistent set, lose at
most the scans since the last complete checkpoint, and at the end close a loop on a scan
cached before the crashes.
"""

import os
from pathlib import Path
import random
import signal
import subprocess
import sys
import time

from overlapnet_ros.core.detection.checkpoints import CheckpointStore, LATEST
from overlapnet_ros.core.detection.detector import DetectorConfig, LoopDetector
from overlapnet_ros.core.geometry.poses import pose_error, relative_pose
from overlapnet_ros.core.network.checkpoint import default_weights_path, load_checkpoint
from overlapnet_ros.core.network.model import OverlapNet
from overlapnet_ros.data.kitti import KittiSequence
import pytest

TRIALS = int(os.environ.get('OVERLAPNET_CRASH_TRIALS', '20'))
# No odometry and no gate: every cached scan is a candidate; every scan is cached.
SETTINGS = {'threads': 1, 'verify_top': 1, 'checkpoint_every_scans': 1,
            'odometry': {'source': 'none'},
            'selector': {'gate': 'none', 'exclude_recent': 0},
            'cache': {'keyframe_distance_m': 0.0, 'keyframe_angle_deg': 0.0}}
CHILD = """
import sys
from overlapnet_ros.core.detection.detector import DetectorConfig, LoopDetector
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
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir())}


def test_a_checkpoint_is_one_folder_behind_a_pointer_and_resumes(tmp_path, model, kitti):
    detector = _detector(tmp_path / 'state', model, checkpoint_every_scans=2)
    for k in range(5):
        detector.process(kitti[k], float(k))
    store = CheckpointStore(tmp_path / 'state')
    assert store.latest().name == 'checkpoint-000002'  # after scans 2 and 4
    assert (tmp_path / 'state' / LATEST).read_text().strip() == 'checkpoint-000002'
    assert sorted(p.name for p in (tmp_path / 'state').iterdir()) == [
        LATEST, 'checkpoint-000001', 'checkpoint-000002']
    assert len(_detector(tmp_path / 'state', model).cache) == 4
    detector.save()  # at shutdown: the fifth scan too; the oldest checkpoint goes
    resumed = _detector(tmp_path / 'state', model)
    assert resumed.persistence_message == (
        f"restored 5 cached scans from {tmp_path / 'state' / 'checkpoint-000003'}")
    assert resumed.cache.session == 1 and set(resumed.scans.indices()) == set(range(5))
    assert sorted(p.name for p in (tmp_path / 'state').iterdir()) == [
        LATEST, 'checkpoint-000002', 'checkpoint-000003']


def test_a_legacy_folder_is_read(tmp_path, model, kitti):
    detector = _detector(None, model)
    for k in range(3):
        detector.process(kitti[k], float(k))
    detector.cache.save(tmp_path / 'old')  # the layout before checkpoints
    detector.scans.save(tmp_path / 'old')
    assert len(_detector(tmp_path / 'old', model).cache) == 3


@pytest.mark.parametrize('damage', ['truncated features', 'missing scans', 'other model'])
def test_an_unusable_checkpoint_is_refused_kept_and_a_fresh_one_starts_beside(
        tmp_path, model, kitti, damage):
    root = tmp_path / 'state'
    detector = _detector(root, model)
    for k in range(3):
        detector.process(kitti[k], float(k))
    folder = CheckpointStore(root).latest()
    if damage == 'truncated features':
        data = (folder / 'features.pt').read_bytes()
        (folder / 'features.pt').write_bytes(data[:len(data) // 2])
    elif damage == 'missing scans':
        (folder / 'scans.npz').unlink()
    else:
        model = OverlapNet(model.config).eval()  # random weights, same shapes
    before = _files(folder)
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
    assert _files(folder) == before  # never overwritten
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
