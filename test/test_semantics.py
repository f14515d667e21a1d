"""The semantic cue: labels from the simulator, files, bags and clouds; the semantic channel."""

from pathlib import Path

import numpy as np
from overlapnet_ros.core.images.channels import scan_input, semantic_image, SemanticPCA
from overlapnet_ros.core.images.pointcloud import decode_fields, encode_xyzi, Field
from overlapnet_ros.core.images.projection import ProjectionConfig
from overlapnet_ros.core.images.semantics import (CLASS_NAMES, EMPTY_CLASS, label_classes,
                                                  LABEL_IDS, one_hot, point_semantics,
                                                  read_label_file)
from overlapnet_ros.core.network.checkpoint import default_weights_path, load_checkpoint
from overlapnet_ros.core.network.inference import FastOverlapNet
from overlapnet_ros.core.network.model import ModelConfig, OverlapNet
from overlapnet_ros.data.kitti import KittiSequence, write_kitti_sequence
from overlapnet_ros.data.rosbag import BagSequence, write_sequence_bag
from overlapnet_ros.data.simulator import SimulatedSequence, SimulatorConfig
from overlapnet_ros.ros.detector_messages import model_fields
from overlapnet_ros.training.inputs import fit_semantic_pca, ScanInputs, semantic_table
from overlapnet_ros.training.inputs import STORED_CHANNELS, widen_input, widen_model
from overlapnet_ros.training.pairs import PairSamplingConfig, prepare_sequence
import pytest
import torch

ALL_CUES = ('range', 'normal', 'semantic', 'intensity')
DATA = Path(__file__).resolve().parents[2] / 'shared' / 'data' / 'kitti'


def _class(name):
    return CLASS_NAMES.index(name)


def all_cues_config(pca):
    return ModelConfig(channels=ALL_CUES, semantic_pca=pca)


def test_semantic_kitti_labels_fold_into_the_20_classes():
    packed = np.array([LABEL_IDS['car'] | (7 << 16), LABEL_IDS['moving-car'],
                       LABEL_IDS['lane-marking'], LABEL_IDS['road'], LABEL_IDS['other-object'],
                       LABEL_IDS['moving-person'] | (3 << 16), 12345, LABEL_IDS['traffic-sign']],
                      np.uint32)
    assert [CLASS_NAMES[c] for c in label_classes(packed)] == [
        'car', 'car', 'road', 'road', 'unlabeled', 'person', 'unlabeled', 'traffic-sign']
    assert len(CLASS_NAMES) == 20  # what RangeNet++ predicts (paper Sec. III-A)
    with pytest.raises(ValueError, match='integer'):
        label_classes(np.zeros(3, np.float32))


@pytest.fixture(scope='module')
def sim():
    return SimulatedSequence(SimulatorConfig(seed=6, n_scans=3))


def test_every_simulated_return_carries_the_class_of_what_it_hit(sim):
    points, labels = sim.labelled(1)
    assert labels.shape == (len(points),) and labels.dtype == np.uint32
    np.testing.assert_array_equal(points, sim[1])  # the same scan as plain indexing
    classes = label_classes(labels)
    share = np.bincount(classes, minlength=20) / len(classes)
    for name in ('road', 'sidewalk', 'building', 'vegetation', 'car', 'pole', 'terrain'):
        assert share[_class(name)] > 0, name
    assert share[_class('unlabeled')] < 0.05  # only street furniture (other-object)
    # The ground classes lie on the ground, buildings and crowns stand above it.
    height = points[:, 2] + sim.config.lidar.mount_height_m
    for name in ('road', 'parking'):
        assert np.median(np.abs(height[classes == _class(name)])) < 0.3, name
    # grass reaches farther, over swells of the terrain and the sensor's tilt
    assert np.median(np.abs(height[classes == _class('terrain')])) < 0.8
    ground = np.median(height[classes == _class('road')])
    for name in ('building', 'vegetation', 'pole'):  # they rise into the upper beams (+2 deg)
        assert np.percentile(height[classes == _class(name)], 90) > ground + 1.5, name
    lane = label_classes(labels[labels == LABEL_IDS['lane-marking']])
    assert len(lane) and (lane == _class('road')).all()


def test_labels_survive_kitti_folders_and_bags(sim, tmp_path):
    write_kitti_sequence(sim, tmp_path / 'kitti', progress=False)
    kitti = KittiSequence(tmp_path / 'kitti')
    write_sequence_bag(sim, tmp_path / 'bag', progress=False)
    bag = BagSequence(tmp_path / 'bag')
    for i in range(len(sim)):
        points, labels = sim.labelled(i)
        for copy in (kitti, bag):
            copy_points, copy_labels = copy.labelled(i)
            np.testing.assert_array_equal(copy_points, points)
            np.testing.assert_array_equal(copy_labels, labels)
    assert (tmp_path / 'kitti' / 'labels' / '000002.label').stat().st_size == 4 * len(points)
    (tmp_path / 'kitti' / 'labels' / '000000.label').write_bytes(b'\0' * 12)
    with pytest.raises(ValueError, match=r'000000.label: 3 labels for a scan of \d+ points'):
        kitti.labelled(0)


def test_the_demo_bag_carries_the_labels_an_all_cues_model_needs(sim, tmp_path):
    from overlapnet_ros.cli.demo_truth import Recorded
    recorded = Recorded(sim)
    write_sequence_bag(recorded, tmp_path / 'demo_bag', progress=False)
    bag = BagSequence(tmp_path / 'demo_bag')
    for i in range(len(sim)):
        np.testing.assert_array_equal(bag.labelled(i)[1], sim.labelled(i)[1])
        np.testing.assert_array_equal(recorded[i], sim[i])
    write_sequence_bag(recorded, tmp_path / 'geometric_bag', progress=False, labels=False)
    assert BagSequence(tmp_path / 'geometric_bag').labelled(0)[1] is None


def _cloud(points, **columns):
    """Decode a PointCloud2 of float32 x, y, z and the given (name: array) fields."""
    layout = [('x', '<f4'), ('y', '<f4'), ('z', '<f4')]
    layout += [(name, value.dtype.str, value.shape[1:]) for name, value in columns.items()]
    data = np.zeros(len(points), layout)
    for i, axis in enumerate('xyz'):
        data[axis] = points[:, i]
    for name, value in columns.items():
        data[name] = value
    codes = {'i1': 1, 'u1': 2, 'i2': 3, 'u2': 4, 'i4': 5, 'u4': 6, 'f4': 7, 'f8': 8}
    fields = [Field(name, data.dtype.fields[name][1],
                    codes[data.dtype.fields[name][0].base.str[1:]],
                    int(np.prod(data.dtype.fields[name][0].shape)) or 1)
              for name in data.dtype.names]
    step = data.dtype.itemsize
    return decode_fields(fields, data.tobytes(), 1, len(points), step, step * len(points))


def test_clouds_bring_labels_or_probabilities():
    rng = np.random.default_rng(0)
    points = rng.normal(size=(50, 3)).astype(np.float32)
    points[3] = np.nan  # dropped, and its label with it
    labels = rng.choice([10, 40, 50, 70, 252], 50).astype(np.uint32) | (5 << 16)
    cloud = _cloud(points, label=labels)
    assert len(cloud.points) == 49 and not cloud.has_intensity
    np.testing.assert_array_equal(cloud.labels, np.delete(labels, 3))
    np.testing.assert_array_equal(point_semantics(cloud.labels, None),
                                  label_classes(np.delete(labels, 3)))
    plain = rng.integers(0, 20, 50).astype(np.uint16)  # class indices, e.g. from a network
    classes = point_semantics(_cloud(points, label=plain).labels, None, 'class')
    np.testing.assert_array_equal(classes, np.delete(plain, 3))
    with pytest.raises(ValueError, match='class labels must lie in 0-19'):
        point_semantics(np.array([3, 25]), None, 'class')
    probabilities = rng.dirichlet(np.ones(20), 50).astype(np.float32)
    np.testing.assert_array_equal(_cloud(points, probabilities=probabilities).probabilities,
                                  np.delete(probabilities, 3, axis=0))
    separate = _cloud(points, **{f'prob_{k}': probabilities[:, k] for k in range(20)})
    np.testing.assert_array_equal(separate.probabilities, np.delete(probabilities, 3, axis=0))
    with pytest.raises(ValueError, match="field 'label' must be an integer type"):
        _cloud(points, label=labels.astype(np.float32))
    # encode_xyzi writes the label field that the decoder reads back
    xyzi = np.column_stack([points, np.ones(50, np.float32)])
    encoded = encode_xyzi(xyzi, labels)
    decoded = decode_fields(encoded['fields'], encoded['data'], 1, 50, encoded['point_step'],
                            encoded['row_step'])
    np.testing.assert_array_equal(decoded.labels, np.delete(labels, 3))


def test_a_model_says_which_fields_its_clouds_lack():
    points = np.random.default_rng(1).normal(size=(20, 3)).astype(np.float32)
    bare = _cloud(points)
    semantics, problem = model_fields(bare, ALL_CUES)
    assert semantics is None
    assert 'label' in problem and 'intensity' in problem and "['x', 'y', 'z']" in problem
    assert model_fields(bare, ('range', 'normal')) == (None, None)
    labelled = _cloud(points, label=np.full(20, 40, np.uint32),
                      intensity=np.ones(20, np.float32))
    semantics, problem = model_fields(labelled, ALL_CUES)
    assert problem is None and (semantics == _class('road')).all()


def test_class_indices_are_one_hot_probabilities(kitti_dir):
    points, labels = KittiSequence(kitti_dir).labelled(0)
    classes = label_classes(labels)
    pca = SemanticPCA.fit(one_hot(classes))
    config = ProjectionConfig()
    looked_up = semantic_image(points, classes, pca, config)
    np.testing.assert_allclose(looked_up, semantic_image(points, one_hot(classes), pca, config),
                               atol=1e-6)
    empty = looked_up[..., 0] == -1
    assert 0.05 < empty.mean() < 0.3 and (looked_up[empty] == -1).all()
    with pytest.raises(ValueError, match='class indices need a semantic PCA'):
        semantic_image(points, classes, None, config)


@pytest.mark.parametrize('sequence', ['00', '01', '02', '03', '04', '05', '06', '07', '08',
                                      '09', '10'])
def test_real_semantickitti_labels_load_and_make_the_semantic_channel(sequence):
    kitti = KittiSequence(DATA / sequence)
    pca = SemanticPCA.fit(np.eye(20)[np.arange(200) % 20])
    model = OverlapNet(all_cues_config(pca)).eval()
    for i in range(len(kitti)):
        points, labels = kitti.labelled(i)
        assert len(labels) == len(points) == len(kitti[i])
        assert labels.dtype == np.uint32 and (labels >> 16).any()  # instance ids above
        image = scan_input(points, model.config, label_classes(labels))
        assert image.shape == (8, 64, 900)
        empty = image[0] < 0
        assert (image[4:7][:, empty] == -1).all() and (image[4:7][:, ~empty] != -1).any()
        classes = label_classes(labels)
        assert np.isin(classes, [_class('road'), _class('sidewalk'), _class('terrain'),
                                 _class('parking')]).mean() > 0.2  # the ground is labelled
    assert read_label_file(kitti.label_file(0)).shape == (len(kitti[0]),)


def test_training_inputs_match_what_the_detector_builds(kitti_dir, tmp_path):
    """A prepared folder's all-cues input equals ``scan_input`` on the same labelled scan."""
    kitti = KittiSequence(kitti_dir)
    out = prepare_sequence(kitti, tmp_path / 'p', channels=STORED_CHANNELS,
                           sampling=PairSamplingConfig(pairs_per_bin=2, far_fraction=0.0))
    pca = fit_semantic_pca([out], pixels=20_000)
    assert len(pca.mean) == 20 and abs(sum(pca.mean) - 1) < 1e-6
    inputs = ScanInputs(np.load(out / 'inputs.npy', mmap_mode='r'), STORED_CHANNELS,
                        ALL_CUES, np.load(out / 'classes.npy'), semantic_table(pca))
    assert inputs.shape == (10, 8, 64, 900) and inputs[2:5].shape == (3, 8, 64, 900)
    config = all_cues_config(pca)
    for i in (0, 7):
        points, labels = kitti.labelled(i)
        expected = scan_input(points, config, label_classes(labels))
        np.testing.assert_allclose(inputs[i], expected, atol=0.02)  # float16 storage
    assert (np.load(out / 'classes.npy') != EMPTY_CLASS).any()
    with pytest.raises(ValueError, match='no classes.npy'):
        ScanInputs(np.load(out / 'inputs.npy', mmap_mode='r'), STORED_CHANNELS, ALL_CUES,
                   None, semantic_table(pca), where='folder')


def test_a_widened_network_computes_what_the_geometric_one_did(kitti_dir):
    """New input channels start at zero weight: same embeddings, overlaps and yaws."""
    geometric = load_checkpoint(default_weights_path()).eval()
    pca = SemanticPCA.fit(np.eye(20)[np.arange(200) % 20])
    wide = OverlapNet(all_cues_config(pca)).eval()
    wide.load_state_dict(widen_input(geometric.state_dict(), geometric.config.channels,
                                     ALL_CUES))
    assert all(torch.equal(a, b) for a, b in zip(
        wide.state_dict().values(), widen_model(geometric, ALL_CUES, pca).state_dict().values()))
    kitti = KittiSequence(kitti_dir)
    scans = [kitti.labelled(i) for i in (0, 5)]
    narrow_in = np.stack([scan_input(p, geometric.config) for p, _ in scans])
    wide_in = np.stack([scan_input(p, wide.config, label_classes(lab)) for p, lab in scans])
    with torch.no_grad():
        a, b = FastOverlapNet(geometric), FastOverlapNet(wide)
        fa, fb = a.embed(narrow_in), b.embed(wide_in)
        np.testing.assert_allclose(fa.numpy(), fb.numpy(), atol=1e-5)
        overlap_a, yaw_a = a.overlap_and_yaw(fa[0], fa[1:])
        overlap_b, yaw_b = b.overlap_and_yaw(fb[0], fb[1:])
    np.testing.assert_allclose(overlap_a, overlap_b, atol=1e-5)
    np.testing.assert_allclose(yaw_a, yaw_b, atol=1e-3)
