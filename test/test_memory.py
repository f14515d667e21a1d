"""
Bounded memory of the detector: bytes per cached scan, the keyframe rule, the byte cap.

With the default config, on the real KITTI 00 scans: a cached scan costs its uint8 embedding,
its row metadata and its stored cloud (0.75 m voxels, float16), at most 120 kB in all; a scan
is cached only when the sensor moved 1 m or turned 10 deg since the last cached one; the
cache and the stored clouds stay within ``cache.max_bytes`` together, and uint8 embeddings
leave the heads' outputs as they are.
"""

import numpy as np
from overlapnet_ros.core.detection.detector import DetectorConfig, LoopDetector
from overlapnet_ros.core.detection.feature_codec import FeatureCodec
from overlapnet_ros.core.detection.scan_store import ScanStore
from overlapnet_ros.core.detection.verification import VerificationConfig, Verifier
from overlapnet_ros.core.geometry import lie
from overlapnet_ros.core.geometry.poses import rotation_angle_deg
from overlapnet_ros.core.images.channels import scan_input
from overlapnet_ros.core.network.checkpoint import default_weights_path, load_checkpoint
from overlapnet_ros.core.network.inference import FastOverlapNet
from overlapnet_ros.data.kitti import KittiSequence
import pytest
import torch

BUDGET_PER_SCAN = 120_000
CIRCULAR_SHAPE = (128, 450)  # the default network's embedding


@pytest.fixture(scope='module')
def kitti(kitti_dir):
    return KittiSequence(kitti_dir)


@pytest.fixture(scope='module')
def model():
    if not default_weights_path().is_file():
        pytest.skip(f'default model not trained yet ({default_weights_path()} missing)')
    return load_checkpoint(default_weights_path())


@pytest.fixture(scope='module')
def default_run(kitti, model):
    """Run the default pipeline over KITTI 00's 10 scans (6.7 m): detector and odometry."""
    detector = LoopDetector(DetectorConfig(threads=1), model=model)
    poses = []
    for i in range(len(kitti)):
        result = detector.process(kitti[i], float(kitti.timestamps[i]))
        poses.append(result.odometry.pose)
    return detector, np.array(poses)


def test_a_cached_kitti_scan_costs_at_most_120_kB(default_run):
    detector, _ = default_run
    cache, scans = detector.cache, detector.scans
    assert scans.indices() == cache.scan_indices.tolist()
    features = cache.codec.bytes_per_row
    metadata = cache.bytes_per_entry - features
    circular = FeatureCodec('uint8', CIRCULAR_SHAPE).bytes_per_row
    for index in cache.scan_indices:
        cloud = scans[index].nbytes
        print(f'scan {index}: features {features} B ({cache.feature_shape}; {circular} B at '
              f'{CIRCULAR_SHAPE}), metadata {metadata} B, cloud {cloud} B '
              f'({len(scans[index])} points) -> {features + metadata + cloud} B')
        assert scans[index].dtype == np.float16
        assert max(features, circular) + metadata + cloud <= BUDGET_PER_SCAN
    assert cache.nbytes == len(cache) * cache.bytes_per_entry + scans.nbytes


def test_the_keyframe_rule_caches_a_scan_per_metre_or_10_deg(default_run):
    detector, poses = default_run
    kept = detector.cache.scan_indices
    assert kept[0] == 0 and 3 <= len(kept) <= 8  # 6.7 m of road, ~0.74 m a scan
    stats = detector.cache.stats
    assert stats.offered == 10 and stats.appended + stats.skipped_keyframe == 10
    last = 0
    for i in range(1, len(poses)):
        step = lie.inverse(poses[last]) @ poses[i]
        moved = np.linalg.norm(step[:3, 3]) >= 1.0 or rotation_angle_deg(step) >= 10.0
        assert moved == (i in kept), i
        last = i if moved else last


def test_the_byte_cap_bounds_cache_and_stored_clouds_together(kitti, model):
    probe = LoopDetector(DetectorConfig(threads=1, odometry={'source': 'none'}), model=model)
    cloud = probe.verifier.prepare_scan(kitti[0]).nbytes
    budget = 3 * (probe.cache.bytes_per_entry + cloud) + 1000  # about three scans
    config = DetectorConfig(threads=1, odometry={'source': 'none'},
                            cache={'max_bytes': budget})
    detector = LoopDetector(config, model=model)
    for i in range(len(kitti)):
        detector.process(kitti[i], float(kitti.timestamps[i]))
        cache = detector.cache
        assert cache.nbytes <= budget and min(i + 1, 2) <= len(cache) <= 3
        assert detector.scans.indices() == cache.scan_indices.tolist()
        assert cache.scan_indices[-1] == i  # without odometry every scan is a keyframe
        assert cache.nbytes == len(cache) * cache.bytes_per_entry + detector.scans.nbytes
    assert detector.cache.stats.dropped_oldest == 10 - len(detector.cache)


def test_stored_scans_follow_the_cache_and_resume_in_the_current_form(kitti, tmp_path):
    """A store saved with 0.25 m float32 clouds (as before) loads as 0.75 m float16 ones."""
    before = Verifier(VerificationConfig(candidate_voxel_m=0.25, candidate_dtype='float32'))
    store = ScanStore({i: before.prepare_scan(kitti[i]) for i in range(3)})
    assert store.nbytes > 800_000 and store.get(7) is None and 1 in store
    store.retain([1, 2])
    assert store.indices() == [1, 2]
    store.save(tmp_path)
    now = Verifier()
    loaded = ScanStore.load(tmp_path, now.prepare_scan)
    assert loaded.indices() == [1, 2] and loaded[1].dtype == np.float16
    assert abs(len(loaded[1]) / len(now.prepare_scan(kitti[1])) - 1) < 0.02  # same voxels
    assert loaded.nbytes < 80_000
    with pytest.raises(FileNotFoundError):
        ScanStore.load(tmp_path / 'nothing')


def test_uint8_embeddings_keep_the_heads_outputs(kitti, kitti_dir, model):
    """Real scans (KITTI 00 and 01-10) against each other: fp32 vs uint8 candidates."""
    scans = [kitti[i] for i in (0, 4, 8)] + [
        KittiSequence(kitti_dir.parent / s)[k] for s, k in (
            ('01', 0), ('03', 0), ('03', 2), ('05', 0), ('07', 0), ('07', 2), ('09', 0))]
    fast = FastOverlapNet(model)
    features = torch.stack([fast.embed(scan_input(s, model.config)[None])[0] for s in scans])
    codec = FeatureCodec('uint8', features.shape[1:])
    stored = codec.decode(codec.encode(features))
    overlap_diff, yaw_diff = [], []
    for query in features:
        exact = fast.overlap_and_yaw(query, features)
        kept = fast.overlap_and_yaw(query, stored)
        overlap_diff.append(np.abs(kept[0] - exact[0]))
        yaw_diff.append(np.abs((kept[1] - exact[1] + 180.0) % 360.0 - 180.0))
    overlap_diff, yaw_diff = np.concatenate(overlap_diff), np.concatenate(yaw_diff)
    print(f'{len(overlap_diff)} pairs: overlap differs by {overlap_diff.max():.1e} at most, '
          f'yaw by {yaw_diff.max():.2f} deg at most (bins of {model.config.yaw_bin_deg:.2f})')
    assert overlap_diff.max() < 2e-3 and yaw_diff.max() < 0.5 * model.config.yaw_bin_deg
