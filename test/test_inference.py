"""The fast inference path computes the reference network's overlaps and yaws; the infer CLI."""

import json

import numpy as np
from overlapnet_ros.cli import main as cli_main
from overlapnet_ros.core.geometry.poses import wrap_deg
from overlapnet_ros.core.images.channels import scan_input
from overlapnet_ros.core.network.checkpoint import default_weights_path, save_checkpoint
from overlapnet_ros.core.network.inference import FastOverlapNet
from overlapnet_ros.core.network.model import ModelConfig, OverlapNet
from overlapnet_ros.core.network.paper import delta_layer
from overlapnet_ros.core.network.yaw_bins import yaw_bin_to_deg
from overlapnet_ros.data.scan_files import read_scan
import pytest
import torch

# pairs (left, right) of images: 0-9 are KITTI 00 scans 0-9, 10-19 the same rolled by 90 deg
CALIBRATION = [(0, j) for j in (1, 3, 5, 7, 9)] + [(0, 10), (5, 15), (9, 2)]
CALIBRATION_LOGITS = [3 - 0.7 * j for j in (1, 3, 5, 7, 9)] + [3.0, 3.0, -3.0]
HELD_OUT = [(i, j) for i in (1, 8, 13, 18) for j in (4, 11, 16)]
PAPER = ModelConfig(architecture='paper')


def _conv3_output(model, left, right):
    head = model.delta_head
    x = torch.relu(head.conv2(head.conv1(delta_layer(left, right))))
    return torch.relu(head.conv3(x)).flatten(1)


def fit_dense_layer(model, features):
    """
    Fit the dense layer in closed form (ridge) so calibration pairs get spread-out logits.

    An untrained network gives every pair about the same overlap, which would make any
    comparison of overlaps vacuous; a fitted last layer behaves like a trained head.
    """
    x = torch.cat([_conv3_output(model, features[[a]], features[[b]]) for a, b in CALIBRATION])
    target = torch.tensor(CALIBRATION_LOGITS)
    mean = x.mean(0)
    centred = x - mean
    gram = centred @ centred.T
    alpha = torch.linalg.solve(gram + 1e-3 * gram.diag().mean() * torch.eye(len(x)),
                               target - target.mean())
    weight = centred.T @ alpha
    model.delta_head.dense.weight.copy_(weight[None])
    model.delta_head.dense.bias.fill_(float(target.mean() - mean @ weight))


@pytest.fixture(scope='module')
def images(kitti_dir):
    scans = [read_scan(kitti_dir / 'velodyne' / f'{i:06d}.bin') for i in range(10)]
    x = np.stack([scan_input(scan, ModelConfig()) for scan in scans])
    return torch.from_numpy(np.concatenate([x, np.roll(x, 225, axis=-1)]))


@pytest.fixture(scope='module')
def fitted(images):
    """Build a seeded model with a fitted dense layer; its features and reference outputs."""
    torch.manual_seed(0)
    model = OverlapNet(PAPER).eval()
    with torch.no_grad():
        features = model.embed(images)
        fit_dense_layer(model, features)
        # one pair at a time: a batch of literal delta tensors costs 66 MB per pair
        outputs = [model.heads(features[[a]], features[[b]]) for a, b in HELD_OUT]
    overlap = np.array([o.item() for o, _ in outputs])
    scores = torch.cat([s for _, s in outputs]).numpy()
    return model, features, overlap, scores


@pytest.fixture(scope='module')
def fast_outputs(fitted, images):
    """Overlap and yaw of the held-out pairs through the whole fast path (bf16 leg too)."""
    fast = FastOverlapNet(fitted[0])
    features = fast.embed(images)
    outputs = [fast.overlap_and_yaw(features[a], features[[b]]) for a, b in HELD_OUT]
    return np.array([o[0] for o, _ in outputs]), np.array([y[0] for _, y in outputs])


def test_fast_path_overlaps_match_the_reference_within_0_01(fitted, fast_outputs):
    reference = fitted[2]
    assert reference.max() - reference.min() > 0.5  # the comparison spans real outputs
    overlap = fast_outputs[0]
    print(f'max |fast - reference| overlap over {len(HELD_OUT)} pairs: '
          f'{np.abs(overlap - reference).max():.5f}')
    np.testing.assert_allclose(overlap, reference, atol=0.01)


def test_fast_path_yaw_matches_the_reference(fitted, fast_outputs, images):
    """
    The bf16 fast path's yaw is the reference's wherever the reference has a peak.

    bfloat16 keeps 3 significant digits, so where an untrained correlation is flat (its two
    best bins within 0.5 % of the score range) the argmax may move; everywhere else the bin
    must be the same. The float32 fast path agrees on every pair (next test).
    """
    scores = fitted[3]
    reference = yaw_bin_to_deg(scores.argmax(-1))
    ordered = np.sort(scores, axis=-1)
    peaked = (ordered[:, -1] - ordered[:, -2]) > 0.005 * (ordered[:, -1] - ordered[:, 0])
    assert peaked.sum() >= len(HELD_OUT) // 2  # the check covers most pairs
    error = np.abs(wrap_deg(fast_outputs[1] - reference))
    print(f'yaw: {(error == 0).sum()} of {len(error)} pairs identical, '
          f'{peaked.sum()} with a peak')
    np.testing.assert_array_equal(error[peaked], 0.0)


def test_float32_fast_path_is_the_reference_function(fitted):
    model, features, reference, _ = fitted
    fast = FastOverlapNet(model, bf16=False, rows_per_block=25)
    overlap = np.array([fast.overlap(features[a], features[[b]])[0].item()
                        for a, b in HELD_OUT])
    np.testing.assert_allclose(overlap, reference, atol=2e-5)
    left = features[[a for a, _ in HELD_OUT[:4]]]
    right = features[[b for _, b in HELD_OUT[:4]]]
    with torch.no_grad():
        scores = model.correlation_head(left[:1].expand(4, -1, -1), right)
    torch.testing.assert_close(fast.yaw_scores(left[0], right), scores, rtol=1e-5, atol=1e-3)
    reference = yaw_bin_to_deg(fitted[3].argmax(-1))
    yaws = np.array([fast.overlap_and_yaw(features[a], features[[b]])[1][0]
                     for a, b in HELD_OUT])
    np.testing.assert_array_equal(yaws, reference)  # float32: the same bins, every pair


def test_batched_candidates_equal_one_at_a_time(fitted):
    model, features, _, _ = fitted
    fast = FastOverlapNet(model)
    query, candidates = features[3], features[[0, 4, 11, 17, 19]]
    overlap, yaw = fast.overlap_and_yaw(query, candidates)
    assert overlap.shape == (5,) and yaw.shape == (5,)
    for k in range(5):
        one_overlap, one_yaw = fast.overlap_and_yaw(query, candidates[k])
        assert one_overlap[0] == pytest.approx(overlap[k], abs=1e-5)
        assert one_yaw[0] == yaw[k]
    empty = fast.overlap_and_yaw(query, features[:0])
    assert empty[0].shape == (0,) and empty[1].shape == (0,)


@pytest.fixture(scope='module')
def checkpoint(tmp_path_factory, fitted):
    return save_checkpoint(tmp_path_factory.mktemp('weights') / 'fitted.pt', fitted[0])


def test_cli_infer_prints_overlap_and_yaw_json(checkpoint, kitti_dir, tmp_path, capsys):
    scan_a = kitti_dir / 'velodyne' / '000000.bin'
    scan_b = tmp_path / 'scan_b.npy'
    np.save(scan_b, read_scan(kitti_dir / 'velodyne' / '000004.bin'))
    assert cli_main(['infer', '--weights', str(checkpoint), str(scan_a), str(scan_b)]) == 0
    fast = json.loads(capsys.readouterr().out)
    assert set(fast) == {'overlap', 'yaw_deg'}
    assert cli_main(['infer', '--reference', '--weights', str(checkpoint), str(scan_a),
                     str(scan_b)]) == 0
    reference = json.loads(capsys.readouterr().out)
    assert 0.0 <= reference['overlap'] <= 1.0
    assert fast['overlap'] == pytest.approx(reference['overlap'], abs=0.01)
    assert abs(wrap_deg(fast['yaw_deg'] - reference['yaw_deg'])) <= 1.0


def test_cli_infer_errors_name_the_problem(tmp_path, kitti_dir, checkpoint, capsys):
    scan = str(kitti_dir / 'velodyne' / '000000.bin')
    if not default_weights_path().is_file():
        assert cli_main(['infer', scan, scan]) == 2
        assert 'default.pt' in capsys.readouterr().err
    semantic = save_checkpoint(tmp_path / 'semantic.pt', OverlapNet(
        ModelConfig(channels=('range', 'semantic'))))
    assert cli_main(['infer', '--weights', str(semantic), scan, scan]) == 2
    assert 'probabilities' in capsys.readouterr().err
    assert cli_main(['infer', '--weights', str(checkpoint), scan, str(tmp_path / 'no.bin')]) == 2
    assert 'no.bin' in capsys.readouterr().err


def _turned(points, angle_deg):
    """Return the cloud of a sensor turned by -angle_deg about z in place, and its pose."""
    pose = np.eye(4)
    c, s = np.cos(np.radians(-angle_deg)), np.sin(np.radians(-angle_deg))
    pose[:2, :2] = [[c, -s], [s, c]]
    turned = points.copy()
    turned[:, :3] = points[:, :3] @ pose[:3, :3]  # p_sensor = R^T p_world
    return turned, pose


def _shipped_inputs(name, scans, labels):
    """Load the shipped model ``name``; build the inputs of (N, 4) scans with their labels."""
    from overlapnet_ros.core.images.semantics import label_classes
    from overlapnet_ros.core.network.checkpoint import load_checkpoint, weights_path
    model = load_checkpoint(weights_path(name))
    semantic = 'semantic' in model.config.channels
    return model, np.stack([scan_input(scan, model.config, label_classes(lab) if semantic
                                       else None) for scan, lab in zip(scans, labels)])


@pytest.mark.parametrize('name', ['default', 'all_cues'])
@pytest.mark.parametrize('frame', [0, 9])
def test_shipped_model_matches_a_real_scan_turned_all_round(kitti_dir, frame, name):
    """
    A shipped model (simulator-trained) on a real KITTI scan turned to 24 headings.

    Each turned copy is projected again (15 deg is 37.5 columns: no exact roll) and matched
    against the scan as it was: the predicted yaw is the true relative yaw within 1 deg
    (a bin is 0.8 deg) at every heading, reverse (180 deg) included, and the overlap stays
    within 0.05 of the scan's overlap with itself. The all-cues model reads the scan's
    SemanticKITTI labels (the same points, so the same labels, at every heading).
    """
    from overlapnet_ros.core.geometry.poses import relative_yaw_deg
    from overlapnet_ros.data.kitti import KittiSequence
    points, labels = KittiSequence(kitti_dir).labelled(frame)
    angles = np.arange(24) * 15.0
    turned = [_turned(points, a) for a in angles]
    model, inputs = _shipped_inputs(name, [cloud for cloud, _ in turned], [labels] * 24)
    fast = FastOverlapNet(model)
    features = fast.embed(inputs)
    overlap, yaw = fast.overlap_and_yaw(features[0], features)
    expected = np.array([relative_yaw_deg(np.eye(4), pose) for _, pose in turned])
    error = np.abs(wrap_deg(yaw - expected))
    print(f'\n{name}, frame {frame}: yaw error max {error.max():.2f} deg, overlap '
          f'{overlap.min():.3f}-{overlap.max():.3f}')
    assert error.max() <= 1.0, dict(zip(angles, np.round(error, 2)))
    assert overlap[0] - overlap.min() <= 0.05, dict(zip(angles, np.round(overlap, 3)))


# Measured on the 90 pairs (MODEL_CARD.md, MODEL_CARD_all_cues.md): default MAE 0.099,
# correlation 0.957, yaw error mean 0.54 / max 1.65 deg; all_cues 0.209, 0.965, 0.93 / 3.99.
# The bounds leave a margin: (overlap MAE, correlation, yaw error mean, yaw error max).
SAMPLE_BOUNDS = {'default': (0.12, 0.9, 1.0, 2.5), 'all_cues': (0.24, 0.9, 1.3, 5.0)}


@pytest.mark.parametrize('name', ['default', 'all_cues'])
def test_shipped_model_on_the_90_pairs_of_the_real_kitti_sample(kitti_dir, name):
    """
    Overlap and yaw of a shipped model on all ordered pairs of the 10 KITTI 00 scans.

    Ground truth by eq. 3 (overlaps 0.49-0.83); the all-cues model reads the scans'
    SemanticKITTI ground-truth labels. Measured: see SAMPLE_BOUNDS and the model cards.
    """
    from overlapnet_ros.core.images.ground_truth import overlap_and_yaw
    from overlapnet_ros.data.kitti import KittiSequence
    sequence = KittiSequence(kitti_dir)
    scans, labels = zip(*(sequence.labelled(i) for i in range(len(sequence))))
    model, inputs = _shipped_inputs(name, scans, labels)
    fast = FastOverlapNet(model)
    features = fast.embed(inputs)
    truth, predicted = [], []
    for i in range(len(scans)):
        overlap, yaw = fast.overlap_and_yaw(features[i], features)
        for j in range(len(scans)):
            if i != j:
                truth.append(overlap_and_yaw(scans[i], sequence.poses[i], scans[j],
                                             sequence.poses[j]))
                predicted.append((overlap[j], yaw[j]))
    truth, predicted = np.array(truth), np.array(predicted)
    mae = np.abs(predicted[:, 0] - truth[:, 0]).mean()
    correlation = np.corrcoef(predicted[:, 0], truth[:, 0])[0, 1]
    yaw_error = np.abs(wrap_deg(predicted[:, 1] - truth[:, 1]))
    print(f'\n{name}: {len(truth)} pairs: overlap MAE {mae:.3f}, correlation '
          f'{correlation:.3f}, yaw error mean {yaw_error.mean():.2f} max '
          f'{yaw_error.max():.2f} deg')
    max_mae, min_correlation, max_mean, max_max = SAMPLE_BOUNDS[name]
    assert mae <= max_mae and correlation >= min_correlation
    assert yaw_error.mean() <= max_mean and yaw_error.max() <= max_max


def test_bfloat16_only_where_the_cpu_has_it(images):
    """By default bfloat16 only with native support (emulated it was ~6x slower); both agree."""
    from overlapnet_ros.core.network.inference import native_bf16
    model = OverlapNet()
    auto = FastOverlapNet(model)
    assert auto.dtype == (torch.bfloat16 if native_bf16() else torch.float32)
    assert FastOverlapNet(model, bf16=True).dtype == torch.bfloat16  # asked for: honoured
    with torch.no_grad():
        reference = model.leg(torch.as_tensor(images[:1]))
    for bf16 in (False, True):
        got = FastOverlapNet(model, bf16=bf16).embed(images[:1])
        scale = reference.abs().max()
        assert (got - reference).abs().max() <= (0.05 if bf16 else 1e-4) * scale
