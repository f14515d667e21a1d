"""Training: losses, metrics, yaw augmentation, a real run with checkpoints, resume and DDP."""

import json
import math
import os
from pathlib import Path
import subprocess
import sys

import numpy as np
from overlapnet_ros.cli import main
from overlapnet_ros.core.geometry.poses import relative_yaw_deg, wrap_deg
from overlapnet_ros.core.images.channels import scan_input
from overlapnet_ros.core.network.checkpoint import load_checkpoint, read_checkpoint
from overlapnet_ros.core.network.model import ModelConfig, OverlapNet
from overlapnet_ros.core.network.yaw_bins import yaw_bin_to_deg, yaw_deg_to_bin
from overlapnet_ros.data.kitti import KittiSequence
from overlapnet_ros.data.simulator import SimulatedSequence, SimulatorConfig
from overlapnet_ros.training.config import load_config, TrainConfig
from overlapnet_ros.training.dataset import (add_sensor_effects, AugmentConfig, PairDataset,
                                             PairSampler, SensorAugmentConfig, turn_sensor,
                                             turned_yaw_deg)
from overlapnet_ros.training.losses import (combined_loss, LossConfig, overlap_loss,
                                            weighted_overlap_loss, yaw_loss, yaw_targets)
from overlapnet_ros.training.metrics import f1_max, pr_auc, validation_metrics
from overlapnet_ros.training.pairs import PairSamplingConfig, prepare_sequence
from overlapnet_ros.training.step import PairForward, train_step
import pytest
import torch
from torch.utils.data import default_collate
import yaml

ROOT = Path(__file__).resolve().parents[1]
TINY_SAMPLING = {'pairs_per_bin': 3, 'far_fraction': 0.0}


def _sigmoid(x):
    return 1.0 / (1.0 + math.exp(-x))


def _rz(theta):
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


@pytest.fixture(scope='module')
def kitti_prepared(kitti_dir, tmp_path_factory):
    """Prepare the 10-scan KITTI sample: 12 pairs, overlap 0.52-0.82, yaw -2.2-0 deg."""
    return prepare_sequence(KittiSequence(kitti_dir), tmp_path_factory.mktemp('kitti') / 'p',
                            sampling=PairSamplingConfig(**TINY_SAMPLING))


@pytest.fixture(scope='module')
def sim_prepared(tmp_path_factory):
    """Prepare a 12-scan simulator drive as a second, validation sequence."""
    sequence = SimulatedSequence(SimulatorConfig(seed=4, n_scans=12))
    return prepare_sequence(sequence, tmp_path_factory.mktemp('sim') / 'p',
                            sampling=PairSamplingConfig(pairs_per_bin=2, max_candidates=40,
                                                        far_fraction=0.0))


# --- losses ---------------------------------------------------------------------------


def test_overlap_losses_paper_eq_8_and_bce():
    predicted, target = torch.tensor([0.5, 0.9, 0.3]), torch.tensor([0.5, 0.1, 0.4])
    eq8 = [_sigmoid(24 * (err + 0.25) - 12) for err in (0.0, 0.8, 0.1)]
    assert overlap_loss(predicted, target).item() == pytest.approx(np.mean(eq8), rel=1e-6)
    paper = LossConfig(overlap_loss='paper')
    assert weighted_overlap_loss(predicted, target, None, paper).item() == pytest.approx(
        np.mean(eq8), rel=1e-6)
    bce = [-(o * math.log(p) + (1 - o) * math.log(1 - p))
           for p, o in ((0.5, 0.5), (0.9, 0.1), (0.3, 0.4))]
    weight = torch.tensor([1.0, 2.0, 0.0])
    assert weighted_overlap_loss(predicted, target, weight).item() == pytest.approx(
        (bce[0] + 2 * bce[1]) / 3, rel=1e-5)
    # why bce is the default: eq. 8 stops correcting a confident false positive
    for name, config in (('paper', paper), ('bce', LossConfig())):
        p = torch.tensor([0.85], requires_grad=True)
        weighted_overlap_loss(p, torch.tensor([0.0]), None, config).backward()
        print(name, 'gradient at a 0.85 false positive', float(p.grad))
        if name == 'paper':
            assert float(p.grad) < 1e-3
        else:
            assert float(p.grad) > 1.0


def test_yaw_loss_raw_and_standardized_by_hand():
    logits = torch.tensor([[2.0, 0.0, -1.0, 1.0], [5.0, 5.0, 5.0, 5.0]])
    yaw = torch.tensor([0.0, 0.0])
    overlap = torch.tensor([0.8, 0.2])  # the second pair is no loop: no yaw loss
    # with 4 bins, yaw 0 is bin 2 (the bin order puts 0 degrees in the middle)
    assert yaw_deg_to_bin(0.0, 4) == 2

    def bce(x, positive, weight=3.0):  # pos_weight N - 1 = 3
        return -weight * math.log(_sigmoid(x)) if positive else -math.log(1 - _sigmoid(x))

    one_hot = {'yaw_label_sigma_deg': 0.0}
    raw = np.mean([bce(x, i == 2) for i, x in enumerate([2.0, 0.0, -1.0, 1.0])])
    got = yaw_loss(logits, yaw, overlap, LossConfig(yaw_loss='bce', yaw_logits='raw',
                                                    **one_hot)).item()
    assert got == pytest.approx(raw, rel=1e-6)
    x = np.array([2.0, 0.0, -1.0, 1.0])
    z = (x - x.mean()) / x.std(ddof=1) - 3.0
    standardized = np.mean([bce(v, i == 2) for i, v in enumerate(z)])
    assert yaw_loss(logits, yaw, overlap, LossConfig(yaw_loss='bce', **one_hot)).item() == \
        pytest.approx(standardized, rel=1e-5)
    # softmax (default): cross entropy against the normalised wrapped Gaussian of 1 degree
    # (bins 90 degrees apart here, so all but bin 2 get exp(-0.5 * 90^2) = 0)
    log_softmax = x - math.log(np.exp(x).sum())
    assert yaw_loss(logits, yaw, overlap).item() == pytest.approx(-log_softmax[2], rel=1e-5)


def test_combined_loss_weights_and_no_loop_batch():
    overlap_pred = torch.tensor([0.7, 0.1], requires_grad=True)
    logits = torch.randn(2, 360, requires_grad=True)
    overlap, yaw = torch.tensor([0.6, 0.0]), torch.tensor([10.0, -40.0])
    total, parts = combined_loss(overlap_pred, logits, overlap, yaw)
    assert total.item() == pytest.approx(5 * parts['overlap'] + parts['yaw'], rel=1e-6)
    # no pair above 0.3 overlap: yaw loss 0, still differentiable
    total, parts = combined_loss(overlap_pred, logits, torch.tensor([0.2, 0.0]), yaw)
    assert parts['yaw'] == 0.0
    total.backward()
    assert logits.grad is not None and float(logits.grad.abs().sum()) == 0.0


def test_yaw_targets_one_hot_and_gaussian():
    one_hot = yaw_targets([10.0, -40.0], 360)
    assert one_hot.sum(axis=1).tolist() == [1.0, 1.0]
    assert yaw_bin_to_deg(one_hot.argmax(axis=1)).tolist() == [10.0, -40.0]
    smooth = yaw_targets([10.0], 360, sigma_deg=2.0)[0]
    peak = yaw_deg_to_bin(10.0)
    assert smooth[peak] == pytest.approx(1.0)
    # neighbouring bins are 1 degree away, across the 0/359 seam too
    assert smooth[(peak + 1) % 360] == pytest.approx(math.exp(-1 / 8), rel=1e-5)
    wrap = yaw_targets([-180.0], 360, sigma_deg=2.0)[0]
    assert wrap[yaw_deg_to_bin(179.0)] == pytest.approx(math.exp(-1 / 8), rel=1e-5)


# --- metrics --------------------------------------------------------------------------


def test_pr_auc_and_f1_max_by_hand():
    scores, labels = [0.9, 0.8, 0.7, 0.6], [True, False, True, False]
    # (R, P) = (0, 1) (.5, 1) (.5, .5) (1, 2/3) (1, .5): trapezoids .5 + 0 + 7/24 + 0
    assert pr_auc(scores, labels) == pytest.approx(0.5 + 7 / 24)
    assert f1_max(scores, labels) == pytest.approx(0.8)  # top 3: P 2/3, R 1
    assert pr_auc([0.5, 0.5], [True, False]) == pytest.approx(0.75)  # a tie is one step
    assert math.isnan(pr_auc([0.1, 0.2], [False, False]))


def test_validation_metrics_numbers():
    metrics = validation_metrics([0.9, 0.2, 0.5], [179.0, 0.0, 10.0], [0.8, 0.1, 0.4],
                                 [-179.0, 50.0, 4.0])
    assert metrics['overlap_mae'] == pytest.approx(0.1)
    assert metrics['loops'] == 2 and metrics['auc'] == pytest.approx(1.0)
    assert metrics['yaw_error_mean_deg'] == pytest.approx(4.0)  # 2 (wrapped) and 6
    assert metrics['yaw_error_std_deg'] == pytest.approx(2.0)


# --- yaw augmentation -----------------------------------------------------------------


@pytest.mark.parametrize('columns', [35, -100, 450])
def test_turned_reference_is_the_image_of_a_turned_sensor(kitti_dir, columns):
    """Pair (9, 0): turning the reference by columns * 0.4 deg, image and label both move."""
    sequence = KittiSequence(kitti_dir)
    points = sequence[0]
    stored = scan_input(points, ModelConfig())  # range, nx, ny, nz
    theta = 2 * math.pi * columns / 900
    turned_points = points.copy()
    turned_points[:, :3] = points[:, :3] @ _rz(-theta).T  # the scan of a sensor turned +theta
    expected = scan_input(turned_points, ModelConfig())
    got = turn_sensor(stored, columns, normal_offset=1)
    for plane in range(4):
        assert np.isclose(got[plane], expected[plane], atol=1e-3).mean() > 0.9995
    # rolling alone leaves the normals in the old sensor frame: wrong
    assert np.isclose(np.roll(stored, columns, -1)[1], expected[1], atol=1e-3).mean() < 0.5
    turned_pose = sequence.poses[0].copy()
    turned_pose[:3, :3] = turned_pose[:3, :3] @ _rz(theta)
    yaw = relative_yaw_deg(sequence.poses[9], sequence.poses[0])
    assert yaw == pytest.approx(-2.2, abs=0.05)
    assert turned_yaw_deg(yaw, columns, 900) == pytest.approx(
        relative_yaw_deg(sequence.poses[9], turned_pose), abs=1e-3)


def test_dataset_augmentation_label_follows_the_image(kitti_prepared):
    plain = PairDataset([kitti_prepared])
    rolls_only = AugmentConfig(sensor=None)
    augmented = PairDataset([kitti_prepared], augment=rolls_only, seed=3)
    inputs = np.load(kitti_prepared / 'inputs.npy')[:, :4]  # range, normal of 5 planes
    shifts = []
    for index in range(len(plain)):
        item = augmented[index]
        delta = float(item['yaw_deg'] - plain.yaw_deg[index])
        columns = int(round(((delta + 180) % 360 - 180) * 900 / 360))
        assert turned_yaw_deg(plain.yaw_deg[index], columns, 900) == pytest.approx(
            float(item['yaw_deg']), abs=1e-4)  # a whole number of columns
        current, reference = plain.pairs[index]
        assert torch.equal(item['left'], torch.from_numpy(inputs[current].astype(np.float32)))
        np.testing.assert_allclose(item['right'].numpy(),
                                   turn_sensor(inputs[reference], columns, 1), atol=1e-6)
        assert item['overlap'] == plain.overlap[index]
        shifts.append(columns)
    assert len(set(shifts)) > 6  # random per pair
    assert torch.equal(augmented[0]['right'], augmented[0]['right'])  # fixed within an epoch
    augmented.set_epoch(1)
    assert augmented[0]['yaw_deg'] != PairDataset([kitti_prepared], augment=rolls_only,
                                                  seed=3)[0]['yaw_deg']
    # rolls are drawn over the whole circle
    many = PairDataset([kitti_prepared] * 20, augment=rolls_only, seed=4)
    turns = [wrap_deg(float(many[i]['yaw_deg'] - many.yaw_deg[i])) for i in range(len(many))]
    assert min(turns) < -150 and max(turns) > 150


def test_sensor_effects_empty_beams_and_sectors_and_add_noise(kitti_prepared):
    image = np.load(kitti_prepared / 'inputs.npy')[0].astype(np.float32)
    valid = image[0] > 0
    every = SensorAugmentConfig(range_noise_m=0.05, dead_beams_probability=1.0,
                                max_dead_beams=3, sector_probability=1.0, max_sector_deg=90,
                                max_pixel_dropout=0.0)
    out = add_sensor_effects(image, every, np.random.default_rng(0))
    emptied = valid & (out[0] < 0)
    assert (out[:, emptied] == -1).all()  # every plane empty where a return was dropped
    dead_rows = np.flatnonzero((out[0] < 0).all(axis=1) & valid.any(axis=1))
    assert 1 <= len(dead_rows) <= 3
    dead_columns = (out[0] < 0).all(axis=0) & valid.any(axis=0)
    assert 0 < dead_columns.sum() <= 225  # one sector of at most 90 degrees
    kept = valid & (out[0] > 0)
    noise = out[0][kept] - image[0][kept]
    assert abs(noise.std() - 0.05) < 0.005 and abs(noise.mean()) < 0.005
    assert not (out[0] > 0)[~valid].any()  # no return appears where there was none
    none = SensorAugmentConfig(range_noise_m=0, dead_beams_probability=0, sector_probability=0,
                               max_pixel_dropout=0)
    np.testing.assert_array_equal(add_sensor_effects(image, none, np.random.default_rng(0)),
                                  image)


def test_correlation_head_moves_with_the_label(kitti_scan):
    """Sign check end to end: turning the reference moves the model's yaw with the label."""
    image = scan_input(kitti_scan, ModelConfig())
    for architecture in ('paper', 'circular'):
        torch.manual_seed(0)
        model = OverlapNet(ModelConfig(architecture=architecture)).eval()
        for columns in (25, 50, -50, 300, -449):
            turned = turn_sensor(image, columns, 1)
            with torch.no_grad():
                features = model.embed(torch.from_numpy(np.stack([image, turned])))
                _, logits = model.heads(features[:1], features[1:])
            predicted = float(model.yaw_deg(logits)[0])
            label = float(turned_yaw_deg(0.0, columns, 900))
            if architecture == 'circular':  # even columns: an exact roll of the features
                assert abs(wrap_deg(predicted - label)) <= (0.05 if columns % 2 == 0 else 0.8)
            elif abs(columns) <= 50:  # the paper leg reads 1.25 x before training
                assert np.sign(predicted) == np.sign(label)
                assert abs(label) <= abs(predicted) <= 1.3 * abs(label)


def test_sampler_shards_caps_and_skips(kitti_prepared):
    dataset = PairDataset([kitti_prepared])
    shards = [list(PairSampler(dataset, 2, rank, seed=1)) for rank in (0, 1)]
    assert not set(shards[0]) & set(shards[1]) and len(shards[0]) == len(dataset) // 2
    sampler = PairSampler(dataset, seed=1, samples_per_replica=8)
    first = list(sampler)
    sampler.set_start(3)
    assert list(sampler) == first[3:] and len(sampler) == 5
    sampler.set_epoch(1)
    sampler.set_start(0)
    assert list(sampler) != first


# --- config ---------------------------------------------------------------------------


def test_default_yaml_is_the_builtin_default(tmp_path):
    assert load_config(ROOT / 'config' / 'train.yaml') == TrainConfig()
    bad = tmp_path / 'bad.yaml'
    bad.write_text(yaml.safe_dump({'optim': {'learning_rate': 0.1}}))
    with pytest.raises(ValueError, match='optim.learning_rate'):
        load_config(bad)


# --- training -------------------------------------------------------------------------


def _two_pair_setup(kitti_prepared):
    """Return a fresh model, its PairForward (bf16, blocked), Adam 1e-3, a 2-pair batch."""
    torch.manual_seed(0)
    dataset = PairDataset([kitti_prepared])
    model = OverlapNet()
    forward = PairForward(model, bf16=True, blocked=True)
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-3)
    return model, forward, optimizer, default_collate([dataset[0], dataset[7]])


def test_overfits_a_fixed_batch(kitti_prepared):
    """30 steps on 2 real pairs (bf16 leg): overlaps reach the labels, the yaw loss falls."""
    model, forward, optimizer, batch = _two_pair_setup(kitti_prepared)
    config = LossConfig()

    def errors():
        with torch.no_grad():
            overlap, _ = forward(batch['left'], batch['right'])
        return (overlap - batch['overlap']).abs().max().item()

    first_error = errors()
    parts = [train_step(forward, optimizer, batch, config, torch.device('cpu'))[1]
             for _ in range(30)]
    print('overfit: overlap error', first_error, '->', errors(),
          'yaw loss', parts[0]['yaw'], '->', parts[-1]['yaw'])
    assert errors() < min(0.1, 0.35 * first_error)
    # the yaw loss falls to its floor: the entropy of the Gaussian labels (the KL part -> 0)
    targets = yaw_targets(batch['yaw_deg'].numpy(), 450, config.yaw_label_sigma_deg)
    targets /= targets.sum(axis=1, keepdims=True)
    floor = float(-(targets * np.log(np.maximum(targets, 1e-30))).sum(axis=1).mean())
    assert parts[-1]['yaw'] - floor < 0.25 * (parts[0]['yaw'] - floor)


def test_a_non_finite_batch_leaves_the_weights_alone(kitti_prepared):
    """A NaN image (non-finite loss) or an infinite gradient (finite loss): no update."""
    model, forward, optimizer, batch = _two_pair_setup(kitti_prepared)
    before = {k: v.clone() for k, v in model.state_dict().items()}
    poisoned = dict(batch, left=batch['left'].clone())
    poisoned['left'][0, 0, 10, 10] = float('nan')
    loss, parts = train_step(forward, optimizer, poisoned, LossConfig(), torch.device('cpu'))
    assert not np.isfinite(loss) and parts['skipped']
    out = model.circular_heads.overlap_head.out
    hook = out.weight.register_hook(lambda grad: grad * float('inf'))
    loss, parts = train_step(forward, optimizer, batch, LossConfig(), torch.device('cpu'))
    assert np.isfinite(loss) and parts['skipped']
    for key, value in model.state_dict().items():
        assert torch.equal(value, before[key]), key
    hook.remove()
    loss, parts = train_step(forward, optimizer, batch, LossConfig(), torch.device('cpu'))
    assert not parts['skipped']
    key = 'circular_heads.overlap_head.out.weight'
    assert not torch.equal(out.weight, before[key])


def _run_args(run_dir, kitti_dir, val_dir, config, steps):
    return ['train', '--data', str(kitti_dir), '--val', str(val_dir), '--out', str(run_dir),
            '--config', str(config), '--max-steps', str(steps)]


def _tiny_config(tmp_path, **runtime):
    path = tmp_path / 'tiny.yaml'
    path.write_text(yaml.safe_dump({
        'data': {'sampling': TINY_SAMPLING, 'val_max_pairs': 4},
        'optim': {'batch_size': 2}, 'runtime': {'checkpoint_every_steps': 1, **runtime}}))
    return path


def test_train_cli_checkpoints_and_resume(kitti_dir, sim_prepared, tmp_path, capsys):
    config = _tiny_config(tmp_path)
    run = tmp_path / 'run'
    assert main(_run_args(run, kitti_dir, sim_prepared, config, 2)) == 0
    for name in ('config.yaml', 'last.pt', 'best.pt', 'train_state.pt', 'metrics.jsonl'):
        assert (run / name).is_file(), name
    assert len(list((run / 'cache').iterdir())) == 1  # the raw KITTI folder, prepared once
    model = load_checkpoint(run / 'last.pt')
    assert model.config == ModelConfig()
    assert read_checkpoint(run / 'last.pt')['meta']['step'] == 2
    record = json.loads((run / 'metrics.jsonl').read_text().splitlines()[-1])
    assert record['step'] == 2 and record['pairs'] == 4 and 0 <= record['overlap_mae'] <= 1
    # an existing run is not overwritten by accident
    assert main(_run_args(run, kitti_dir, sim_prepared, config, 3)) == 2
    assert main(['train', '--out', str(run), '--resume', '--max-steps', '3']) == 0
    assert torch.load(run / 'train_state.pt', weights_only=True)['step'] == 3
    lines = (run / 'metrics.jsonl').read_text().splitlines()
    assert [json.loads(line)['step'] for line in lines] == [2, 3]
    # 2 steps + resume + 1 step is the same training as 3 steps in one go
    straight = tmp_path / 'straight'
    assert main(_run_args(straight, kitti_dir, sim_prepared, config, 3)) == 0
    resumed = read_checkpoint(run / 'last.pt')['state_dict']
    direct = read_checkpoint(straight / 'last.pt')['state_dict']
    assert all(torch.equal(resumed[k], direct[k]) for k in direct)
    assert not torch.equal(resumed['leg.layers.conv1.weight'],
                           model.state_dict()['leg.layers.conv1.weight'])
    assert '"stopped_by": "max_steps"' in capsys.readouterr().out


DDP_SCRIPT = """
import sys
import torch
from overlapnet_ros.training.config import load_config
from overlapnet_ros.training.trainer import Trainer
config = load_config(sys.argv[1], {'data.train': [sys.argv[2]], 'data.val': [sys.argv[3]]})
trainer = Trainer(config, sys.argv[4])
result = trainer.run()
torch.save(result.model.state_dict(), f'{sys.argv[4]}/rank{trainer.ctx.rank}.pt')
"""


def test_ddp_two_processes_gloo(kitti_prepared, sim_prepared, tmp_path):
    script = tmp_path / 'ddp_train.py'
    script.write_text(DDP_SCRIPT)
    config = _tiny_config(tmp_path, max_steps=2, threads=1)
    run = tmp_path / 'ddp'
    env = dict(os.environ, OMP_NUM_THREADS='1')
    done = subprocess.run(
        [sys.executable, '-m', 'torch.distributed.run', '--standalone', '--nproc_per_node', '2',
         str(script), str(config), str(kitti_prepared), str(sim_prepared), str(run)],
        env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    ranks = [torch.load(run / f'rank{r}.pt', weights_only=True) for r in (0, 1)]
    assert all(torch.equal(ranks[0][k], ranks[1][k]) for k in ranks[0])
    saved = read_checkpoint(run / 'last.pt')['state_dict']
    assert all(torch.equal(saved[k], ranks[0][k]) for k in saved)
    torch.manual_seed(0)
    initial = OverlapNet().state_dict()
    key = 'circular_heads.overlap_head.out.weight'
    assert not torch.equal(saved[key], initial[key])
    records = (run / 'metrics.jsonl').read_text().splitlines()
    assert len(records) == 1 and json.loads(records[0])['step'] == 2  # rank 0 writes alone


@pytest.mark.benchmark
@pytest.mark.parametrize('blocked', [True, False])
def test_benchmark_training_step(blocked):
    """Seconds per training step of 8 pairs, bf16 autocast on CPU (after 2 warm-up steps)."""
    import time
    torch.manual_seed(0)
    model = OverlapNet()
    forward = PairForward(model, bf16=True, blocked=blocked)
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-3)
    batch = {'left': torch.rand(8, 4, 64, 900), 'right': torch.rand(8, 4, 64, 900),
             'overlap': torch.rand(8), 'yaw_deg': torch.rand(8) * 360 - 180}
    times = []
    for _ in range(7):
        start = time.perf_counter()
        train_step(forward, optimizer, batch, LossConfig(), torch.device('cpu'))
        times.append(time.perf_counter() - start)
    print(f'training step, 8 pairs, bf16, blocked={blocked}: median '
          f'{np.median(times[2:]):.2f} s, min {min(times[2:]):.2f} s '
          f'(all: {np.round(times, 2).tolist()}), {torch.get_num_threads()} threads')


def test_inbatch_negatives_are_the_cross_pairs_known_not_to_overlap():
    from overlapnet_ros.training.step import inbatch_negatives
    sequence = torch.tensor([0, 0, 1, 0])
    nan = float('nan')
    positions = torch.tensor([[[0.0, 0, 0], [5.0, 0, 0]],       # pair 0 near the origin
                              [[200.0, 0, 0], [210.0, 0, 0]],   # pair 1, 200 m away
                              [[0.0, 0, 0], [0.0, 0, 0]],       # pair 2, another town
                              [[nan, nan, nan], [nan, nan, nan]]])  # pair 3, unknown poses
    pairs = {tuple(p) for p in inbatch_negatives(sequence, positions, 150.0).tolist()}
    # (i, j): current scan of pair i with the reference scan of pair j
    assert pairs == {(0, 1), (1, 0), (0, 2), (2, 0), (1, 2), (2, 1), (2, 3), (3, 2)}


def test_retrieval_validation_scores_the_best_candidate_per_query(tmp_path, kitti_prepared):
    """An oracle-like model (identical scans overlap) answers every query with a true loop."""
    from overlapnet_ros.training.retrieval import retrieval_database, retrieval_metrics
    from overlapnet_ros.training.retrieval import RetrievalConfig
    inputs = np.load(kitti_prepared / 'inputs.npy')[:, :4]  # range and normal planes
    poses = np.load(kitti_prepared / 'poses.npy')
    drive = np.concatenate([inputs, inputs])  # the 10 scans driven twice
    drive_poses = np.concatenate([poses, poses])
    config = RetrievalConfig(query_stride=1, exclude_recent=9, max_candidates=50)
    queries, databases = retrieval_database(len(drive), config)
    assert queries.tolist() == list(range(10, 20))
    assert [len(d) for d in databases] == list(range(1, 11))
    # ground truth: a query overlaps (0.9) only with its own first pass
    pairs = np.array([(q, j) for q, d in zip(queries, databases) for j in d])
    overlap = np.where(pairs[:, 1] == pairs[:, 0] - 10, 0.9, 0.0)
    truth = {'pairs': pairs, 'overlap': overlap, 'config': np.array(config.model_dump_json())}
    torch.manual_seed(0)
    model = OverlapNet().eval()
    metrics = retrieval_metrics(model, drive, drive_poses, truth)
    assert metrics['retrieval_queries_with_loop'] == 10
    # the untrained circular network still finds identical scans (aligned features are equal)
    assert metrics['retrieval_recall_at_1'] == 1.0 and metrics['retrieval_auc'] == 1.0
    assert metrics['retrieval_yaw_error_mean_deg'] < 0.5
    shuffled = dict(truth, overlap=np.where(pairs[:, 1] == 0, 0.9, 0.0))
    worse = retrieval_metrics(model, drive, drive_poses, shuffled)
    assert worse['retrieval_recall_at_1'] < 0.5
    assert 0.0 <= metrics['retrieval_detector_recall_at_1'] <= 1.0


def test_retrieval_detector_recall_takes_the_nodes_first_candidate():
    """Shortlist, overlap + weight x cosine, min_overlap: as the node's shipped selector."""
    from overlapnet_ros.training.retrieval import _detector_first_is_loop, DETECTOR
    assert (DETECTOR.descriptor_top_k, DETECTOR.descriptor_weight, DETECTOR.min_overlap) == (
        25, 0.5, 0.3)
    loop = np.array([False, True, True])
    assert not _detector_first_is_loop(np.array([0.9, 0.2, 0.5]), None, loop)
    assert _detector_first_is_loop(np.array([0.4, 0.9, 0.5]), None, loop)
    # the best true candidate under min_overlap is not accepted
    assert not _detector_first_is_loop(np.array([0.29, 0.25]), None, np.array([True, False]))
    # the descriptor weight decides between close overlaps
    overlap, loop = np.array([0.40, 0.45]), np.array([True, False])
    assert _detector_first_is_loop(overlap, np.array([1.0, 0.0]), loop)
    assert not _detector_first_is_loop(overlap, np.array([0.0, 0.0]), loop)
    # a true loop outside the descriptor's top 25 never reaches the heads
    overlap = np.full(30, 0.35)
    overlap[29] = 0.95
    similarity = np.linspace(1.0, 0.0, 30)
    loop = np.zeros(30, bool)
    loop[29] = True
    assert not _detector_first_is_loop(overlap, similarity, loop)
    assert _detector_first_is_loop(overlap, None, loop)


def test_descriptor_loss_by_hand():
    from overlapnet_ros.training.losses import descriptor_loss
    # 3 pairs: 0 and 1 are loops, 2 is a far pair (overlap 0); cross (0, 1) is known negative
    current = torch.nn.functional.normalize(torch.tensor([[1.0, 0.0], [0.0, 1.0], [1.0, 1.0]]),
                                            dim=1)
    reference = torch.nn.functional.normalize(torch.tensor([[1.0, 0.2], [0.3, 1.0],
                                                            [-1.0, 0.0]]), dim=1)
    overlap = torch.tensor([0.8, 0.6, 0.0])
    negatives = torch.tensor([[0, 1]])
    config = LossConfig(descriptor_temperature=0.5)
    got = descriptor_loss(current, reference, overlap, negatives, config).item()
    s = (current @ reference.T / 0.5).numpy()
    # row 0: positive (0, 0); negatives (0, 1) known, (0, 2) the far pair's reference
    row0 = -s[0, 0] + np.log(np.exp(s[0, [0, 1, 2]]).sum())
    # row 1: positive (1, 1); negative (1, 2) only ((1, 0) is unknown: may overlap)
    row1 = -s[1, 1] + np.log(np.exp(s[1, [1, 2]]).sum())
    assert got == pytest.approx((row0 + row1) / 2, rel=1e-5)
    none = descriptor_loss(current, reference, torch.zeros(3), negatives, config)
    assert none.item() == 0.0


def test_descriptor_head_is_invariant_to_rolls_and_unit_length():
    torch.manual_seed(0)
    model = OverlapNet().eval()
    features = torch.randn(2, 128, 450)
    with torch.no_grad():
        d = model.describe(features)
        rolled = model.describe(torch.roll(features, 123, -1))
    torch.testing.assert_close(d, rolled, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(d.norm(dim=1), torch.ones(2))
    assert d.shape == (2, 256)
    with pytest.raises(ValueError, match='no descriptor'):
        OverlapNet(ModelConfig(descriptor_dim=0)).describe(features)


def test_a_descriptor_head_starts_on_trained_legs_kept_frozen(kitti_dir, sim_prepared,
                                                              tmp_path):
    """init_weights without a descriptor head: the head is new, frozen parts stay as loaded."""
    from overlapnet_ros.core.network.checkpoint import save_checkpoint
    from overlapnet_ros.training.trainer import train
    torch.manual_seed(1)
    plain = OverlapNet(ModelConfig(descriptor_dim=0))
    source = save_checkpoint(tmp_path / 'plain.pt', plain)
    # two sequences, so that a batch has cross pairs known not to overlap (negatives)
    config = load_config(_tiny_config(tmp_path, max_steps=3), {
        'data.train': [str(kitti_dir), str(sim_prepared)], 'data.val': [],
        'optim.batch_size': 4, 'init_weights': str(source),
        'optim.frozen': ['leg', 'circular_heads'], 'data.retrieval': None})
    torch.manual_seed(config.runtime.seed)  # what the trainer builds before loading
    initial_head = OverlapNet(config.model).descriptor_head.state_dict()
    result = train(config, tmp_path / 'run')
    state = result.model.state_dict()
    for key, value in plain.state_dict().items():
        assert torch.equal(state[key], value), key
    head = {k[len('descriptor_head.'):]: v for k, v in state.items()
            if k.startswith('descriptor_head.')}
    assert head.keys() == initial_head.keys()
    assert not all(torch.equal(head[k], initial_head[k]) for k in head)  # it trained
    record = json.loads((tmp_path / 'run' / 'metrics.jsonl').read_text().splitlines()[-1])
    assert record['train_descriptor_loss'] > 0
