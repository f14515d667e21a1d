"""Training pairs of a sequence: inputs, ground-truth labels and overlap balancing."""

import json

import numpy as np
from overlapnet_ros.core.images.ground_truth import overlap_and_yaw
from overlapnet_ros.core.images.semantics import CLASS_NAMES, EMPTY_CLASS
from overlapnet_ros.data.kitti import KittiSequence
from overlapnet_ros.training.pairs import balance, PairSamplingConfig, prepare_sequence


def test_prepare_kitti_sample(kitti_dir, tmp_path):
    sequence = KittiSequence(kitti_dir)
    out = prepare_sequence(sequence, tmp_path / 'prep',
                           sampling=PairSamplingConfig(pairs_per_bin=3, far_fraction=0.0))
    inputs = np.load(out / 'inputs.npy', mmap_mode='r')
    # every geometric plane: range, normal (3), intensity
    assert inputs.shape == (10, 5, 64, 900) and inputs.dtype == np.float16
    golden = np.load(kitti_dir / 'reference' / 'depth' / '000000.npy')
    assert np.isclose(inputs[0, 0].astype(np.float32), golden, atol=0.05).mean() > 0.999
    golden_intensity = np.load(kitti_dir / 'reference' / 'intensity' / '000000.npy')
    assert np.isclose(inputs[0, 4].astype(np.float32), golden_intensity,
                      atol=0.01).mean() > 0.999
    # the SemanticKITTI labels of the sample, as the class of each pixel's point
    classes = np.load(out / 'classes.npy')
    assert classes.shape == (10, 64, 900) and classes.dtype == np.uint8
    assert ((classes == EMPTY_CLASS) == (inputs[:, 0] < 0)).all()
    names, counts = np.unique(classes[classes != EMPTY_CLASS], return_counts=True)
    share = dict(zip((CLASS_NAMES[n] for n in names), counts / counts.sum()))
    assert share['road'] > 0.1 and share['building'] > 0.05 and share['car'] > 0.01
    assert json.loads((out / 'meta.json').read_text())['labelled']
    data = np.load(out / 'pairs.npz')
    pairs, overlap = data['pairs'], data['overlap']
    # At most 3 pairs per 0.1-wide overlap bin.
    assert np.histogram(overlap, bins=10, range=(0, 1))[0].max() <= 3
    i, j = pairs[0]
    expected = overlap_and_yaw(sequence[i], sequence.poses[i], sequence[j], sequence.poses[j])
    assert overlap[0] == np.float32(expected[0])
    assert abs(data['yaw_deg'][0] - expected[1]) < 1e-4
    assert json.loads((out / 'meta.json').read_text())['pairs'] == len(pairs)


def test_balance_caps_every_bin():
    rng = np.random.default_rng(0)
    overlap = np.concatenate([np.zeros(500), rng.uniform(0.9, 1.0, 20)])
    keep = balance(overlap, PairSamplingConfig(pairs_per_bin=30), rng)
    assert (overlap[keep] == 0).sum() == 30 and (overlap[keep] >= 0.9).sum() == 20
