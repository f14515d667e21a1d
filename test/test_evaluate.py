"""
``overlapnet evaluate`` end to end: a small simulated loop, the real KITTI sample, sim:SEED.

The loop: a 2 x 2-block town driven once around a block and on (2.5 scans/s, ~3 m apart),
written once per session as a KITTI folder, with a random-weights model on 64 x 300 images
(heads ~10x cheaper than 64 x 900). Random weights make our own scores meaningless, so the
assertions on them are about structure, ranges and invariants; the baselines must find the
revisits.
"""

import json

import numpy as np
from overlapnet_ros.cli import main
from overlapnet_ros.cli.evaluate import load_configs
import pytest
import yaml

METHODS = ('ours_no_prior', 'ours_prior', 'scan_context', 'm2dp', 'histogram')
PLOTS = ('pr_curves.png', 'recall_at_n.png', 'overlap_map.png', 'trajectories.png',
         'yaw_error.png', 'icp_error.png')


@pytest.fixture(scope='session')
def loop_kitti(tmp_path_factory):
    """Write a KITTI folder of a small simulated loop, a random checkpoint, a config YAML."""
    import torch
    from overlapnet_ros.core.network.checkpoint import save_checkpoint
    from overlapnet_ros.core.network.model import ModelConfig, OverlapNet
    from overlapnet_ros.data.kitti import write_kitti_sequence
    from overlapnet_ros.data.lidar_sim import LidarConfig
    from overlapnet_ros.data.route import RouteConfig
    from overlapnet_ros.data.simulator import SimulatedSequence, SimulatorConfig
    from overlapnet_ros.data.town import TownConfig
    root = tmp_path_factory.mktemp('evaluate')
    config = SimulatorConfig(
        seed=0, town=TownConfig(blocks_x=2, blocks_y=2, block_size_m=(40.0, 48.0)),
        route=RouteConfig(waypoints=[(0, 0), (1, 0), (1, 1), (0, 1), (0, 0), (1, 0)],
                          lanes=[0] * 5),
        lidar=LidarConfig(rate_hz=2.5, n_columns=1024))
    write_kitti_sequence(SimulatedSequence(config), root / 'loop', progress=False)
    torch.manual_seed(0)
    weights = save_checkpoint(root / 'random.pt', OverlapNet(ModelConfig(width=300)))
    # The scans are ~3 m apart, so the nearest revisit can be 1.5 m off and a few degrees
    # turned: the position gate with 3 % per metre of drift holds it (the se(3) gate of
    # this short drive's tight covariance would not). M2DP on 5,000 points keeps it fast.
    # One torch thread: on a busy 2-core machine two spinning threads run the leg and heads
    # 5-10x slower than one.
    settings = root / 'evaluation.yaml'
    settings.write_text(yaml.safe_dump({
        'detector': {'selector': {'gate': 'position'}, 'threads': 1},
        'evaluation': {'drift': {'translation_per_m': 0.03},
                       'baseline_options': {'m2dp': {'max_points': 5000}}}}))
    (root / 'one_thread.yaml').write_text(yaml.safe_dump({'detector': {'threads': 1}}))
    return root / 'loop', weights, settings


def evaluate(argv) -> int:
    """Run ``overlapnet evaluate``; restore torch's thread count, which the detector sets."""
    import torch
    threads = torch.get_num_threads()
    try:
        return main(['evaluate'] + [str(a) for a in argv])
    finally:
        torch.set_num_threads(threads)


@pytest.fixture(scope='session')
def loop_report(loop_kitti, tmp_path_factory):
    """Evaluate the loop once; returns (report folder, metrics)."""
    folder, weights, settings = loop_kitti
    out = tmp_path_factory.mktemp('report')
    rc = evaluate([folder, '--out', out, '--weights', weights, '--config', settings,
                   '--exclude-recent', 20, '--query-stride', 3, '--max-candidates', 0,
                   '--max-icp', 6, '--odometry', 'drift', '--quiet'])
    assert rc == 0
    return out, json.loads((out / 'metrics.json').read_text())


def test_scoring_selector_thins_the_database_and_skips_non_queries():
    from overlapnet_ros.core.detection.feature_cache import FeatureCache
    from overlapnet_ros.eval.evaluate import ScoringSelector
    cache = FeatureCache((2, 3))
    for i in range(50):
        cache.append(0.1 * i, np.zeros((2, 3)), scan_index=i)
    selector = ScoringSelector(exclude_recent=10, queries=[45, 30], max_candidates=12)
    rows = selector.gate(cache, 45).rows
    # 34 eligible scans (0..34) thinned by a stride of ceil(35 / 12) = 3, oldest first.
    np.testing.assert_array_equal(cache.scan_indices[rows], np.arange(0, 35, 3))
    np.testing.assert_array_equal(cache.scan_indices[selector.gate(cache, 30).rows],
                                  np.arange(0, 20, 2))
    assert len(selector.gate(cache, 40).rows) == 0  # not a query: no head evaluations
    assert len(selector.rank(np.ones(3))) == 0  # and the pass verifies nothing
    assert len(ScoringSelector(10, [45]).gate(cache, 45).rows) == 35


def test_drift_odometry_covariance_matches_its_errors():
    from overlapnet_ros.core.geometry import lie
    from overlapnet_ros.eval.evaluate import drift_odometry, DriftConfig
    # A 100-step drive with a turn; the final error, in the left (world) perturbation the
    # cumulative covariance describes, must be chi-square with 6 dof: mean 6.
    step = lie.exp(np.array([1.0, 0.0, 0.0, 0.0, 0.0, 0.01]))
    gt = np.stack([np.linalg.matrix_power(step, k) for k in range(101)])
    chi2 = []
    for seed in range(100):
        poses, covs = drift_odometry(gt, DriftConfig(seed=seed))
        xi = lie.log(poses[-1] @ lie.inverse(gt[-1]))
        chi2.append(xi @ np.linalg.solve(covs[-1], xi))
    assert np.mean(chi2) == pytest.approx(6.0, abs=1.0)
    poses, _ = drift_odometry(gt, DriftConfig(seed=0, translation_per_m=0.0,
                                              rotation_rad_per_m=0.0))
    assert np.abs(poses[-1] - gt[-1]).max() < 0.2  # only the floor (1 mm, 0.1 mrad) remains


def test_pair_truth_lookup():
    from overlapnet_ros.eval.evaluate import PairTruth
    truth = PairTruth(np.array([[5, 1], [3, 0], [5, 2]]), np.array([0.4, 0.9, 0.1]), 6)
    np.testing.assert_allclose(truth.lookup(5, [2, 1, 0]), [0.1, 0.4, np.nan])
    np.testing.assert_allclose(truth.lookup(3, [0]), [0.9])
    assert np.isnan(PairTruth(np.zeros((0, 2), int), np.zeros(0), 6).lookup(1, [0])).all()


def check_structure(metrics, methods=METHODS):
    """Assert the metrics.json contract and the ranges of its numbers."""
    assert set(metrics['methods']) == set(methods)
    for name, m in metrics['methods'].items():
        for key in ('auc', 'f1max', 'recall_at_1', 'recall_at_1pct'):
            assert m[key] is None or 0.0 <= m[key] <= 1.0, (name, key, m[key])
        recall = np.array([np.nan if v is None else v for v in m['recall_at_n']])
        assert len(recall) == 25
        if m['n_with_loop']:
            assert recall[0] == m['recall_at_1']
            assert np.all(np.diff(recall) >= 0), f'{name}: recall@N must not decrease'
        assert m['n_predicted'] <= m['n_queries'] == metrics['sequence']['queries']
    assert set(metrics['yaw_error_deg']) >= {'mean', 'std'}
    assert set(metrics['icp_error_m']) >= {'identity', 'yaw_seeded'}
    assert set(metrics['ate_m']) >= {'odometry', 'pose_graph'}
    for stage, t in metrics['runtime_ms'].items():
        assert 0 <= t['median'] <= t['p95'] <= t['max'], stage
    stages = {'embed', 'heads_no_prior', 'heads_per_candidate'}
    if metrics['ate_m']['odometry_source'] == 'internal':
        stages.add('odometry')
    assert stages <= set(metrics['runtime_ms'])
    assert set(metrics['config']) >= {'detector', 'evaluation'}


def test_loop_metrics_structure_and_ranges(loop_report):
    out, metrics = loop_report
    check_structure(metrics)
    seq = metrics['sequence']
    assert seq['scans'] == 71 and seq['queries'] == len(range(21, 71, 3))
    ours, prior = metrics['methods']['ours_no_prior'], metrics['methods']['ours_prior']
    # The second pass over the first block starts at scan ~55: those queries have loops.
    assert 5 <= ours['n_with_loop'] < seq['queries']
    # The gated candidates are a subset of all: no more queries with a loop among them.
    assert 0 < prior['n_with_loop'] <= ours['n_with_loop']
    gate = metrics['prior_gate']
    assert gate['queries_with_loop'] == ours['n_with_loop']
    assert gate['queries_keeping_a_loop'] == prior['n_with_loop']
    assert gate['true_loop_mahalanobis']['min'] <= 3.0
    yaw = metrics['yaw_error_deg']
    assert yaw['n'] >= seq['true_loop_pairs'] // 2 and 0 <= yaw['mean'] <= 180
    assert metrics['runtime_ms']['embed']['n'] == seq['scans']
    assert metrics['runtime_ms']['heads_no_prior']['n'] == seq['queries']


def test_baselines_find_the_revisits(loop_report):
    _, metrics = loop_report
    for name in ('scan_context', 'm2dp', 'histogram'):
        m = metrics['methods'][name]
        assert m['recall_at_1'] >= 0.6, (name, m)
        assert m['recall_at_n'][-1] == 1.0, (name, m)
        # Picking at random scores an AUC of ~0.01 here (a few loops among ~40 candidates).
        assert m['auc'] >= 0.3 and m['f1max'] >= 0.4, (name, m)
        assert metrics['runtime_ms'][f'{name}_describe']['n'] == metrics['sequence']['scans']
    # Scan Context on a same-direction revisit is near perfect.
    assert metrics['methods']['scan_context']['auc'] >= 0.8


def test_icp_and_pose_graph(loop_report):
    _, metrics = loop_report
    icp = metrics['icp_error_m']
    assert 1 <= icp['n'] <= 6
    for seed in ('identity', 'yaw_seeded'):
        assert icp[seed]['median'] >= 0 and 0 <= icp[seed]['within_1m'] <= 1
    ate = metrics['ate_m']
    assert ate['odometry_source'] == 'drift' and 0 < ate['odometry'] < 10
    assert np.isfinite(ate['pose_graph'])
    loops = metrics['loops']
    assert loops['true'] <= loops['verified'] and loops['in_graph'] <= loops['verified']
    if loops['verified']:
        assert metrics['runtime_ms']['verify']['n'] >= loops['verified']


def test_ground_truth_pairs_match_a_direct_computation(loop_report, loop_kitti):
    from overlapnet_ros.core.images.ground_truth import overlap_and_yaw
    from overlapnet_ros.data.kitti import KittiSequence
    out, _ = loop_report
    details = np.load(out / 'details.npz')
    sequence = KittiSequence(loop_kitti[0])
    pairs, overlaps = details['gt_pairs'], details['gt_overlaps']
    for row in (int(np.argmax(overlaps)), len(pairs) // 2):
        q, j = pairs[row]
        expected, _ = overlap_and_yaw(sequence[q], sequence.poses[q], sequence[j],
                                      sequence.poses[j])
        assert overlaps[row] == pytest.approx(expected, abs=1e-6)
    assert overlaps.max() > 0.5  # revisits of the same lane overlap well


def test_outputs_plots_report_and_config_round_trip(loop_report):
    from overlapnet_ros.core.detection.detector import DetectorConfig
    from overlapnet_ros.eval.evaluate import EvaluationConfig
    out, metrics = loop_report
    for name in PLOTS:
        data = (out / name).read_bytes()
        assert data[:8] == b'\x89PNG\r\n\x1a\n' and len(data) > 10_000, name
    report = (out / 'report.md').read_text()
    assert '| Scan Context |' in report and '![pr_curves.png](pr_curves.png)' in report
    detector, evaluation = load_configs(out / 'config.yaml')
    assert DetectorConfig.model_validate(detector).projection.width == 300
    assert EvaluationConfig.model_validate(evaluation).exclude_recent == 20
    assert metrics['config']['evaluation']['drift']['translation_per_m'] == 0.03
    assert metrics['config']['prior_selector']['gate'] == 'position'


def test_real_kitti_sample_with_kiss_icp(kitti_dir, loop_kitti, tmp_path):
    # 10 real scans: with exclude_recent 3 every candidate is a few metres back, so every
    # pair is a true loop and every method is perfect; KISS-ICP tracks to centimetres.
    _, weights, settings = loop_kitti
    out = tmp_path / 'kitti'
    assert evaluate([kitti_dir, '--out', out, '--weights', weights, '--config',
                     settings.parent / 'one_thread.yaml', '--exclude-recent', 3,
                     '--query-stride', 1, '--baselines', 'scan_context,histogram',
                     '--max-icp', 2, '--quiet']) == 0
    metrics = json.loads((out / 'metrics.json').read_text())
    check_structure(metrics, ('ours_no_prior', 'ours_prior', 'scan_context', 'histogram'))
    assert metrics['sequence']['queries'] == 6
    for name, m in metrics['methods'].items():
        if name != 'ours_prior':  # the gate may drop every candidate of a query
            assert m['n_with_loop'] == 6 and m['auc'] == pytest.approx(1.0), name
    assert metrics['ate_m']['odometry'] < 0.5
    assert metrics['config']['detector']['odometry']['source'] == 'internal'


def test_simulated_spec_and_errors(tmp_path, loop_kitti, capsys):
    _, weights, settings = loop_kitti
    out = tmp_path / 'sim'
    assert evaluate(['sim:0:14', '--out', out, '--weights', weights, '--config',
                     settings.parent / 'one_thread.yaml', '--exclude-recent', 8,
                     '--query-stride', 3, '--baselines', 'histogram', '--odometry', 'drift',
                     '--max-icp', 1, '--quiet']) == 0
    metrics = json.loads((out / 'metrics.json').read_text())
    assert metrics['sequence']['scans'] == 14 and metrics['sequence']['queries'] == 2
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert set(summary['methods']) == {'ours_no_prior', 'ours_prior', 'histogram'}
    assert evaluate(['sim:x', '--out', out]) == 2
    assert evaluate(['sim:0:5', '--out', out, '--weights', weights, '--baselines',
                     'sift']) == 2
    assert 'unknown baseline' in capsys.readouterr().err
