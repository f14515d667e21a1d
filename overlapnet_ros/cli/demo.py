"""
``overlapnet demo``: the whole system on the embedded default, over real DDS.

Simulates the default synthetic town, writes the drive as a rosbag2, starts the
``detector`` and ``pose_graph`` nodes as processes, replays the bag into them, collects
``/loop_closures`` and the optimised trajectory, stops everything, then scores the result
against the simulator's ground truth and writes a short report with plots.
"""

import json
from pathlib import Path
import shutil
import time

import numpy as np


def _trajectories(run, sequence, out: Path):
    """Odometry and pose-graph trajectories at the scans both cover, and their ATEs."""
    from overlapnet_ros.core.mapping.trajectory import ate_rmse, read_tum
    stamps = np.round(sequence.timestamps, 6)
    have = [i for i, s in enumerate(stamps) if s in run['odometry']]
    odometry = np.stack([run['odometry'][stamps[i]] for i in have]) if have else None
    tum = out / 'pose_graph' / 'trajectory_tum.txt'
    graph_stamps, graph = read_tum(tum) if tum.is_file() else (np.zeros(0), None)
    if odometry is None or graph is None or len(graph) == 0:
        return None, None, None, have
    lookup = dict(zip(np.round(graph_stamps, 6), graph))
    both = [k for k, i in enumerate(have) if stamps[i] in lookup]
    gt = sequence.poses[[have[k] for k in both]]
    odo = odometry[both]
    opt = np.stack([lookup[stamps[have[k]]] for k in both])
    return ate_rmse(odo, gt), ate_rmse(opt, gt), (gt, odo, opt), [have[k] for k in both]


def run(args) -> int:
    """Simulate, replay into the nodes, score, report."""
    from overlapnet_ros.cli.demo_truth import Recorded, score_loops, true_loop_queries
    from overlapnet_ros.core.network.checkpoint import read_checkpoint, weights_path
    from overlapnet_ros.data.rosbag import write_sequence_bag
    from overlapnet_ros.data.simulator import SimulatedSequence, SimulatorConfig
    from overlapnet_ros.ros.demo_run import run_nodes_on_bag

    start = time.perf_counter()
    weights = weights_path(args.weights)
    if not weights.is_file():
        raise FileNotFoundError(f'weights file not found: {weights}')
    out = Path(args.out)
    if out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True)
    if args.sessions == 2:
        from overlapnet_ros.cli.demo_sessions import run_sessions
        return run_sessions(args, weights, out, start)
    overrides = {'seed': args.seed} | ({'n_scans': args.scans} if args.scans else {})
    simulated = SimulatedSequence(SimulatorConfig(**overrides))
    simulated.plot_map(out / 'map.png')
    sequence = Recorded(simulated)
    print(f'[1/5] synthetic town, seed {args.seed}: {len(sequence)} scans; writing the rosbag2')
    # Labels only for a model that reads them: clouds stay 20 % smaller, as the bags that the
    # README's demo numbers were measured with.
    semantic = 'semantic' in read_checkpoint(weights)['config']['channels']
    write_sequence_bag(sequence, out / 'bag', storage='mcap', labels=semantic)

    truth_queries, _, _ = true_loop_queries(sequence, args.exclude_recent, args.radius)
    print(f'[2/5] ground truth: {len(truth_queries)} scans revisit a place seen >= '
          f'{args.exclude_recent} scans earlier (overlap > 0.3)')

    # The gate, the odometry and its drift model are the shipped defaults (config/detector.yaml).
    # max_candidates (nearest in the gate) and one ICP try per scan let the search keep up
    # with the replay on two cores; a bag replay is RELIABLE.
    params = {'weights': str(weights), 'cloud_reliability': 'reliable',
              'exclude_recent': args.exclude_recent, 'threads': 1,
              'max_candidates': args.max_candidates, 'verify_top': 1}
    print(f'[3/5] replaying the bag at {args.rate}x into the detector and pose_graph nodes '
          f'(logs in {out})')
    run_result = run_nodes_on_bag(out / 'bag', out, params, args.rate, len(sequence))
    stamp_index = {round(float(s), 6): i for i, s in enumerate(sequence.timestamps)}

    def index_of(stamp):
        return stamp_index[round(float(stamp), 6)]

    loops = score_loops(run_result['loops'], sequence, index_of)
    true_loops = [row for row in loops if row['true']]
    found = {row['query'] for row in true_loops} & truth_queries
    ate_odometry, ate_graph, trajectories, covered = _trajectories(run_result, sequence, out)
    diag = run_result['diagnostics']
    summary = {
        'scans': len(sequence), 'loops_published': len(loops), 'loops_true': len(true_loops),
        'precision': round(len(true_loops) / len(loops), 3) if loops else None,
        'queries_with_true_loop': len(truth_queries),
        'recall': round(len(found) / len(truth_queries), 3) if truth_queries else None,
        'loop_translation_error_m_median': float(np.median(
            [r['translation_error_m'] for r in true_loops])) if true_loops else None,
        'ate_m': {'odometry': ate_odometry, 'pose_graph': ate_graph},
        'detector': {k: diag.get(k) for k in sorted(diag) if k.startswith(
            ('scans_', 'candidates', 'heads', 'icp', 'loops', 'follow', 'intake_ms',
             'search_ms', 'odometry_ms', 'queue_wait_ms', 'verify_ms', 'loop_ms', 'rss_mb'))},
        'exit_codes': run_result['exit_codes'], 'replay': run_result['replay'],
        'wall_s': round(time.perf_counter() - start, 1),
    }
    (out / 'loops.json').write_text(json.dumps(loops, indent=1))
    (out / 'summary.json').write_text(json.dumps(summary, indent=2))
    if trajectories is not None:
        from overlapnet_ros.eval.plots import plot_trajectories
        position = {scan: k for k, scan in enumerate(covered)}
        pairs = [(position[r['query']], position[r['match']]) for r in true_loops
                 if r['query'] in position and r['match'] in position]
        plot_trajectories(out / 'trajectories.png', *trajectories, loops=pairs)
    _print_summary(summary, out)
    return 0


def _print_summary(summary: dict, out: Path):
    d = summary['detector']
    ate = summary['ate_m']
    print('[4/5] stopped the nodes (exit codes '
          f'{summary["exit_codes"]["detector"]}, {summary["exit_codes"]["pose_graph"]})')
    print('[5/5] summary')
    print(f'  scans replayed          {summary["scans"]} (received {d.get("scans_received")}, '
          f'tracked {d.get("scans_tracked")}, not tracked {d.get("scans_dropped_odometry")}; '
          f'searched {d.get("scans_searched")}, dropped for load {d.get("scans_dropped_load")})')
    print(f'  loops published         {summary["loops_published"]}, true (GT overlap > 0.3) '
          f'{summary["loops_true"]}: precision {summary["precision"]}; '
          f'{d.get("loops_followed")} of them followed from the last loop')
    print(f'  recall                  {summary["recall"]} of '
          f'{summary["queries_with_true_loop"]} revisiting scans')
    if ate['odometry'] is not None:
        print(f'  ATE                     {ate["odometry"]:.3f} m (KISS-ICP odometry) -> '
              f'{ate["pose_graph"]:.3f} m (pose graph)')
    print(f'  latency                 intake p50 {d.get("intake_ms_p50")} ms, '
          f'search p50 {d.get("search_ms_p50")} / p95 {d.get("search_ms_p95")} ms')
    print(f'  report                  {out}/summary.json, loops.json, trajectories.png, '
          f'map.png ({summary["wall_s"]} s)')


def register(subparsers):
    """Add the ``demo`` verb."""
    parser = subparsers.add_parser(
        'demo', help='run the whole system on the embedded default (synthetic town)',
        description='Simulate the default synthetic town, write it as a rosbag2, replay it '
                    'over DDS into the detector and pose_graph nodes, and score the loop '
                    'closures and the trajectory against the ground truth.')
    parser.add_argument('--out', default='out/demo', help='output folder (replaced)')
    parser.add_argument('--seed', type=int, default=0, help='simulator seed')
    parser.add_argument('--scans', type=int, help='number of scans (default: the route)')
    parser.add_argument('--rate', type=float, default=1.0,
                        help="replay rate (1.0: the bag's 10 Hz, in real time)")
    parser.add_argument('--weights', help='checkpoint or shipped model name, e.g. all_cues '
                                          '(default: the shipped geometric model)')
    parser.add_argument('--exclude-recent', type=int, default=100)
    parser.add_argument('--max-candidates', type=int, default=10,
                        help='nearest gated candidates per query run through the heads')
    parser.add_argument('--sessions', type=int, choices=(1, 2), default=1,
                        help='2: drive the town again from another start, into a restarted '
                             'detector (its cache restored) and the same pose graph, with no '
                             'shared odometry; report the loops between the sessions')
    parser.add_argument('--radius', type=float, default=10.0,
                        help='ground truth: revisit candidates within this distance, metres')
    parser.set_defaults(run=run)
