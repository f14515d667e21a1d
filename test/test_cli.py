"""
Every ``overlapnet`` verb, run as a user runs it: the installed console script, tiny inputs.

Each test asserts what the verb really produces (files and their contents, the JSON it
prints) or, on bad input, exit code 2 and a message naming the problem. Runtimes are a few
seconds each; ``demo`` and ``replay`` into live nodes take minutes, so only their argument
handling is run here (the full system run is test_end_to_end.py and ``overlapnet demo``).
"""

import json
import os
from pathlib import Path
import subprocess
import sys

import numpy as np
import pytest
import yaml

# The console script that setup.py installs next to the interpreter (the user's command).
OVERLAPNET = Path(sys.executable).with_name('overlapnet')
VERBS = ('convert', 'convert-keras', 'demo', 'evaluate', 'export', 'ground-truth', 'infer',
         'preprocess', 'replay', 'simulate', 'soak', 'train')
PNG_MAGIC = b'\x89PNG\r\n\x1a\n'
ROS_DOMAIN = 57  # not used by the other tests that start DDS participants


def overlapnet(*args, cwd=None, env=None, timeout=300):
    return subprocess.run([str(OVERLAPNET), *map(str, args)], capture_output=True, text=True,
                          cwd=cwd, env=env, timeout=timeout)


def last_json(stdout: str) -> dict:
    """Parse the JSON summary a verb prints last (training prints metrics lines before it)."""
    return json.loads(stdout.strip().splitlines()[-1])


def test_help_lists_every_verb():
    assert OVERLAPNET.is_file(), f'console script missing: {OVERLAPNET}'
    result = overlapnet('--help')
    assert result.returncode == 0
    listed = result.stdout.split('VERB', 2)[-1]
    for verb in VERBS:
        assert f'\n    {verb} ' in listed or f'\n    {verb}\n' in listed, verb


@pytest.mark.parametrize('verb,option', [
    ('convert', 'SOURCE'), ('convert-keras', '--channels'), ('demo', '--scans'),
    ('evaluate', '--query-stride'), ('export', '--fp32'), ('ground-truth', '--pairs'),
    ('infer', '--weights'), ('preprocess', '--fov-up'), ('replay', '--rate'),
    ('simulate', '--seed'), ('soak', '--minutes'), ('train', '--max-steps')])
def test_every_verb_has_its_own_help(verb, option, capsys):
    from overlapnet_ros.cli import main
    with pytest.raises(SystemExit) as done:
        main([verb, '--help'])
    assert done.value.code == 0
    out = capsys.readouterr().out
    assert out.startswith(f'usage: overlapnet {verb}') and option in out


def test_preprocess_writes_golden_images(kitti_dir, tmp_path):
    result = overlapnet('preprocess', kitti_dir / 'velodyne' / '000001.bin', '--out', tmp_path)
    assert result.returncode == 0, result.stderr
    summary = json.loads(result.stdout)
    assert summary['points'] > 120_000 and 0.75 < summary['valid_pixels'] < 0.8
    depth = np.load(tmp_path / 'range.npy')
    assert depth.shape == (64, 900) and depth.dtype == np.float32
    golden = np.load(kitti_dir / 'reference' / 'depth' / '000001.npy')
    assert np.isclose(depth, golden, atol=1e-4).mean() > 0.999
    assert np.load(tmp_path / 'normal.npy').shape == (64, 900, 3)
    assert np.load(tmp_path / 'intensity.npy').shape == (64, 900)
    assert (tmp_path / 'images.png').stat().st_size > 10_000


def test_preprocess_options_and_errors(kitti_dir, tmp_path):
    result = overlapnet('preprocess', kitti_dir / 'velodyne' / '000000.bin', '--out', tmp_path,
                        '--height', 32, '--width', 450, '--max-range', 30)
    assert result.returncode == 0, result.stderr
    assert np.load(tmp_path / 'range.npy').shape == (32, 450)
    assert np.load(tmp_path / 'range.npy').max() < 30
    missing = overlapnet('preprocess', tmp_path / 'nope.bin', '--out', tmp_path)
    assert missing.returncode == 2 and 'scan file not found' in missing.stderr
    bad = overlapnet('preprocess', kitti_dir / 'velodyne' / '000000.bin', '--out', tmp_path,
                     '--fov-up', '-40')
    assert bad.returncode == 2 and 'fov_up_deg' in bad.stderr


@pytest.mark.parametrize('pairs,count', [('all', 45), ('window:2', 17)])
def test_ground_truth_and_convert(kitti_dir, tmp_path, pairs, count):
    out = tmp_path / 'gt.npz'
    result = overlapnet('ground-truth', kitti_dir, '--out', out, '--pairs', pairs)
    assert result.returncode == 0, result.stderr
    data = np.load(out)
    assert data['pairs'].shape == (count, 2) and (data['pairs'][:, 0] > data['pairs'][:, 1]).all()
    assert data['overlap'].shape == (count,) and data['yaw_deg'].shape == (count,)
    row = np.flatnonzero((data['pairs'][:, 0] == 2) & (data['pairs'][:, 1] == 0))[0]
    assert 0.7 < data['overlap'][row] < 0.95
    bag = tmp_path / 'bag'
    converted = overlapnet('convert', 'kitti', kitti_dir, '--out', bag, '--scans', 4,
                           '--storage', 'sqlite3')
    assert converted.returncode == 0, converted.stderr
    again = overlapnet('ground-truth', bag, '--out', tmp_path / 'bag_gt.npz')
    assert again.returncode == 0, again.stderr
    bag_data = np.load(tmp_path / 'bag_gt.npz')
    reference = data['overlap'][(data['pairs'][:, 0] < 4)] if pairs == 'all' else None
    if reference is not None:
        np.testing.assert_allclose(bag_data['overlap'], reference, atol=1e-3)


def test_simulate_writes_the_simulators_scans(tmp_path):
    from overlapnet_ros.data.simulator import SimulatedSequence, SimulatorConfig
    out = tmp_path / 'sim'
    result = overlapnet('simulate', '--scans', 3, '--seed', 2, '--out', out)
    assert result.returncode == 0, result.stderr
    summary = json.loads(result.stdout)
    assert (summary['scans'], summary['seed'], summary['format']) == (3, 2, 'kitti')
    assert sorted(p.name for p in (out / 'velodyne').iterdir()) == [
        '000000.bin', '000001.bin', '000002.bin']
    expected = SimulatedSequence(SimulatorConfig(seed=2, n_scans=3))
    written = np.fromfile(out / 'velodyne' / '000002.bin', dtype=np.float32).reshape(-1, 4)
    np.testing.assert_array_equal(written, expected[2])
    poses = np.loadtxt(out / 'poses.txt').reshape(-1, 3, 4)
    np.testing.assert_allclose(poses, expected.poses[:, :3, :], atol=1e-6)
    used = yaml.safe_load((out / 'simulator.yaml').read_text())
    assert used['seed'] == 2 and used['n_scans'] == 3
    assert (out / 'map.png').read_bytes()[:8] == PNG_MAGIC
    # A second run into the same folder is refused and leaves it as it was.
    again = overlapnet('simulate', '--scans', 1, '--out', out)
    assert again.returncode == 2 and 'exists and is not empty' in again.stderr
    assert str(out) in again.stderr and len(list((out / 'velodyne').iterdir())) == 3


# A few pairs per drive, and a retrieval database small enough for an 8-scan drive.
TINY_TRAINING = {'data': {'sampling': {'max_candidates': 40, 'pairs_per_bin': 4,
                                       'far_fraction': 0.0}, 'val_max_pairs': 6,
                          'retrieval': {'query_stride': 2, 'exclude_recent': 2,
                                        'max_candidates': 4}},
                 'optim': {'batch_size': 2}, 'runtime': {'threads': 2}}


@pytest.fixture(scope='module')
def trained_run(tmp_path_factory):
    """One optimiser step on 12 simulated scans, validated on 8 others (7-18 s on 2 cores)."""
    folder = tmp_path_factory.mktemp('train')
    (folder / 'tiny.yaml').write_text(yaml.safe_dump(TINY_TRAINING))
    result = overlapnet('train', '--data', 'sim:0:12', '--val', 'sim:1:8', '--out', 'run',
                        '--config', 'tiny.yaml', '--max-steps', 1, '--device', 'cpu',
                        cwd=folder)
    return folder, result


def test_train_one_step_writes_a_complete_run(trained_run):
    import torch
    folder, result = trained_run
    assert result.returncode == 0, result.stderr[-2000:]
    summary = last_json(result.stdout)
    assert summary['step'] == 1 and summary['stopped_by'] == 'max_steps'
    assert summary['run_dir'] == 'run' and 0.0 <= summary['metrics']['auc'] <= 1.0
    run = folder / 'run'
    config = yaml.safe_load((run / 'config.yaml').read_text())
    assert config['data']['train'] == ['sim:0:12'] and config['data']['val'] == ['sim:1:8']
    assert config['optim']['batch_size'] == 2 and config['runtime']['max_steps'] == 1
    metrics = [json.loads(line) for line in (run / 'metrics.jsonl').read_text().splitlines()]
    assert metrics[-1]['step'] == 1 and metrics[-1]['pairs'] == 6
    assert np.isfinite(metrics[-1]['train_loss'])
    best = torch.load(run / 'best.pt', weights_only=True)
    assert {'state_dict', 'config', 'version'} <= set(best)
    assert best['config']['channels'] == ['range', 'normal'] and best['meta']['step'] == 1
    assert (run / 'last.pt').is_file() and (run / 'train_state.pt').is_file()


def test_train_refuses_to_mix_runs_and_names_bad_settings(tmp_path):
    # Each call fails while reading its settings; --max-steps 1 bounds it if one did not.
    (tmp_path / 'run').mkdir()
    (tmp_path / 'run' / 'last.pt').write_bytes(b'')
    (tmp_path / 'typo.yaml').write_text('optim: {bach_size: 2}\n')
    for args, message in (
            (('--out', 'run'), 'run already holds a run: pass --resume'),
            (('--out', 'other', '--config', 'typo.yaml'),
             'typo.yaml: optim.bach_size: Extra inputs are not permitted'),
            (('--out', 'nothing', '--resume'), 'cannot resume: nothing/last.pt does not exist')):
        result = overlapnet('train', '--data', 'sim:0:3', '--max-steps', 1, *args,
                            cwd=tmp_path, timeout=120)
        assert result.returncode == 2 and message in result.stderr, result.stderr[-2000:]
    assert not (tmp_path / 'other').exists()


def test_export_halves_the_trained_checkpoint_and_keeps_its_predictions(trained_run,
                                                                        kitti_dir):
    import torch
    folder, trained = trained_run
    assert trained.returncode == 0, trained.stderr[-2000:]
    best = folder / 'run' / 'best.pt'
    result = overlapnet('export', best, '--out', folder / 'small.pt')
    assert result.returncode == 0, result.stderr
    summary = json.loads(result.stdout)
    assert summary['dtype'] == 'float16' and summary['step'] == 1
    assert summary['bytes'] == (folder / 'small.pt').stat().st_size < 0.6 * best.stat().st_size
    assert 0.0 < summary['max_weight_change'] < 1e-2  # float16 rounding, nothing more
    small = torch.load(folder / 'small.pt', weights_only=True)
    assert {v.dtype for v in small['state_dict'].values()} == {torch.float16}
    assert small['meta']['source'] == 'best.pt'
    scans = [kitti_dir / 'velodyne' / f'00000{i}.bin' for i in (0, 3)]
    full, half = (last_json(overlapnet('infer', *scans, '--weights', weights).stdout)
                  for weights in (best, folder / 'small.pt'))
    assert abs(full['overlap'] - half['overlap']) < 0.01
    (folder / 'junk.pt').write_bytes(b'not a checkpoint')
    junk = overlapnet('export', folder / 'junk.pt', '--out', folder / 'x.pt')
    assert junk.returncode == 2 and 'junk.pt: not a readable OverlapNet checkpoint' in junk.stderr
    assert not (folder / 'x.pt').exists()


def test_infer_on_real_kitti_scans_with_the_shipped_model(kitti_dir, tmp_path):
    velodyne = kitti_dir / 'velodyne'
    near = overlapnet('infer', velodyne / '000000.bin', velodyne / '000001.bin')
    assert near.returncode == 0, near.stderr
    near = json.loads(near.stdout)
    assert set(near) == {'overlap', 'yaw_deg'}
    # Consecutive scans ~1 m apart, driving straight: large overlap, next to no yaw.
    assert 0.6 < near['overlap'] <= 1.0 and abs(near['yaw_deg']) <= 2.0
    far = json.loads(overlapnet('infer', velodyne / '000000.bin', velodyne / '000009.bin').stdout)
    assert far['overlap'] < near['overlap'] - 0.2
    missing = overlapnet('infer', velodyne / '000000.bin', tmp_path / 'nope.bin')
    assert missing.returncode == 2
    assert f'scan file not found: {tmp_path / "nope.bin"}' in missing.stderr


def test_infer_with_the_all_cues_model_reads_semantickitti_labels(kitti_dir):
    velodyne, labels = kitti_dir / 'velodyne', kitti_dir / 'labels'
    results = {}
    for far in (1, 9):
        run = overlapnet('infer', velodyne / '000000.bin', velodyne / f'00000{far}.bin',
                         '--weights', 'all_cues', '--labels', labels / '000000.label',
                         labels / f'00000{far}.label')
        assert run.returncode == 0, run.stderr
        results[far] = json.loads(run.stdout)
    assert results[9]['overlap'] < results[1]['overlap'] - 0.2
    assert abs(results[1]['yaw_deg']) <= 2.0
    bare = overlapnet('infer', velodyne / '000000.bin', velodyne / '000001.bin', '--weights',
                      'all_cues')
    assert bare.returncode == 2 and "uses channel 'semantic'" in bare.stderr
    wrong = overlapnet('infer', velodyne / '000000.bin', velodyne / '000001.bin', '--weights',
                       'all_cues', '--labels', labels / '000001.label', labels / '000001.label')
    assert wrong.returncode == 2 and '000001.label: ' in wrong.stderr and 'labels for a scan' \
        in wrong.stderr


def test_convert_keras_names_what_is_wrong_with_the_file(tmp_path):
    """A real conversion is test_keras_weights.py (it builds a full Keras file)."""
    import h5py
    with h5py.File(tmp_path / 'empty.weight', 'w') as handle:
        handle.attrs['keras_version'] = b'2.2.4'
        handle.attrs['layer_names'] = [b'input_1']
        handle.create_group('input_1').attrs['weight_names'] = []
    (tmp_path / 'text.weight').write_text('not hdf5')
    out = tmp_path / 'model.pt'
    for name, message in (('empty.weight', "empty.weight: no Keras layers ['s_conv1'"),
                          ('text.weight', 'text.weight: not an HDF5 file'),
                          ('none.weight', 'Keras weights file not found')):
        result = overlapnet('convert-keras', tmp_path / name, '--out', out)
        assert result.returncode == 2 and message in result.stderr, result.stderr
    assert not out.exists()


def test_evaluate_on_the_kitti_sample_writes_the_report(kitti_dir, tmp_path):
    """Demo-sized: 10 real scans, queries every 3rd, no baselines (~6 s; the protocol: hours)."""
    out = tmp_path / 'report'
    result = overlapnet('evaluate', kitti_dir, '--out', out, '--exclude-recent', 2,
                        '--query-stride', 3, '--baselines', '', '--max-icp', 1, '--workers', 1,
                        '--quiet', '--device', 'cpu')
    assert result.returncode == 0, result.stderr
    summary = json.loads(result.stdout)
    ours = summary['methods']['ours_no_prior']
    assert 0.0 <= ours['auc'] <= 1.0 and 0.0 <= ours['recall_at_1'] <= 1.0
    assert summary['ate_m']['odometry'] < 0.5  # KISS-ICP over ~10 m of KITTI 00
    metrics = json.loads((out / 'metrics.json').read_text())
    assert metrics['methods']['ours_no_prior']['auc'] == ours['auc']
    used = yaml.safe_load((out / 'config.yaml').read_text())
    assert used['evaluation']['exclude_recent'] == 2 and used['evaluation']['query_stride'] == 3
    assert summary['report'] == str(out / 'report.md') and (out / 'report.md').stat().st_size
    for plot in ('pr_curves.png', 'trajectories.png'):
        assert (out / plot).read_bytes()[:8] == PNG_MAGIC, plot


def test_evaluate_names_bad_sequences_and_settings(kitti_dir, tmp_path):
    no_poses = tmp_path / 'no_poses'
    no_poses.mkdir()
    (no_poses / 'velodyne').symlink_to(kitti_dir / 'velodyne')
    for name in ('calib.txt', 'times.txt'):
        (no_poses / name).write_bytes((kitti_dir / name).read_bytes())
    for sequence, extra, message in (
            ('sim:x', (), "'sim:x': a simulated sequence is sim:"),
            (kitti_dir, ('--baselines', 'nope'), 'unknown baseline(s) nope'),
            (no_poses, (), f'{no_poses}: no ground-truth poses')):
        result = overlapnet('evaluate', sequence, '--out', tmp_path / 'out', *extra)
        assert result.returncode == 2 and message in result.stderr, result.stderr
    assert not (tmp_path / 'out').exists()


def test_replay_publishes_a_converted_kitti_bag(kitti_dir, tmp_path):
    """Publishes to nobody (a live subscriber is test_replay.py); 2 scans at 10x, ~1 s."""
    bag = tmp_path / 'bag'
    converted = overlapnet('convert', 'kitti', kitti_dir, '--out', bag, '--scans', 2)
    assert converted.returncode == 0, converted.stderr
    env = dict(os.environ, ROS_DOMAIN_ID=str(ROS_DOMAIN),
               ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST')
    result = overlapnet('replay', bag, '--rate', 10, '--ack-timeout', 0.1, env=env)
    assert result.returncode == 0, result.stderr
    summary = last_json(result.stdout)
    assert summary['messages'] == {'/points': 2, '/ground_truth': 2} and summary['total'] == 4
    assert summary['rate'] == 10.0
    for args, message in (((tmp_path / 'none',), f'rosbag2 not found: {tmp_path / "none"}'),
                          ((bag, '--rate', 0), 'rate must be positive'),
                          ((bag, '--topics', '/nope'), 'no topic /nope')):
        failed = overlapnet('replay', *args, env=env)
        assert failed.returncode == 2 and message in failed.stderr, failed.stderr


def test_demo_checks_its_weights_before_replacing_the_output(tmp_path):
    """A full demo (simulate, replay over DDS into both nodes, score) takes minutes."""
    out = tmp_path / 'demo'
    out.mkdir()
    (out / 'keep.txt').write_text('earlier results')
    result = overlapnet('demo', '--weights', tmp_path / 'missing.pt', '--out', out)
    assert result.returncode == 2
    assert f'weights file not found: {tmp_path / "missing.pt"}' in result.stderr
    assert (out / 'keep.txt').read_text() == 'earlier results'
