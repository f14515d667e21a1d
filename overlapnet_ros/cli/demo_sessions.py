"""
``overlapnet demo --sessions 2``: the town driven twice, from two starts, no odometry shared.

Session 1 is the demo's drive. Session 2 is another route through the same town
(``SESSION_2_WAYPOINTS``): it starts at a corner that session 1 never reaches, drives some
of its streets again (one the same way, others the other way) and some new ones, and is
stamped ``GAP_S`` after session 1 ends. The detector runs once per session with
``persistence_dir``: the second run restores the first run's cache and starts its own
odometry at the identity, in a new cache session, so the old scans pass the gate ungated and
the descriptor shortlist picks among them. One pose graph runs throughout; the second
session's odometry starts a new chain there (``core.mapping.sessions``), which the loops
between the sessions place.

Scored against the simulator: loops between the sessions (true when the ground-truth
overlap is above 0.3), which revisited streets got one, and the ATE of the joint graph
under one alignment for both sessions.
"""

import json
from pathlib import Path
import time

import numpy as np

# Grid intersections of session 2 (default town: 4 x 3 blocks); one lane per leg.
SESSION_2_WAYPOINTS = [(0, 2), (3, 2), (3, 0), (2, 0), (2, 2)]
GAP_S = 60.0  # between the end of session 1 and the start of session 2


class _Joint:
    """Two recorded sessions as one sequence: scans, poses and stamps, session 1 first."""

    def __init__(self, first, second):
        self.parts, self.n_first = (first, second), len(first)
        self.poses = np.concatenate([first.poses, second.poses])
        self.timestamps = np.concatenate([first.timestamps, second.timestamps])

    def __len__(self):
        return len(self.poses)

    def __getitem__(self, index):
        first, second = self.parts
        return first[index] if index < self.n_first else second[index - self.n_first]


def _street(route, index: int) -> str:
    """Name the street (undirected grid edge) that scan ``index`` of a route is on."""
    a, b = sorted(tuple(int(v) for v in node) for node in route.street[index])
    return f'{a}-{b}'


def run_sessions(args, weights: Path, out: Path, start: float) -> int:
    """Simulate both sessions, replay them one after the other, score, report."""
    from overlapnet_ros.cli.demo_truth import Recorded, score_loops, true_loop_queries
    from overlapnet_ros.core.network.checkpoint import read_checkpoint
    from overlapnet_ros.data.rosbag import write_sequence_bag
    from overlapnet_ros.data.route import RouteConfig
    from overlapnet_ros.data.simulator import SimulatedSequence, SimulatorConfig
    from overlapnet_ros.ros.demo_run import run_nodes_on_bags

    scans = {'n_scans': args.scans} if args.scans else {}
    first = Recorded(SimulatedSequence(SimulatorConfig(seed=args.seed, **scans)))
    route = RouteConfig(waypoints=SESSION_2_WAYPOINTS, lanes=[0] * (len(SESSION_2_WAYPOINTS) - 1))
    simulated = SimulatedSequence(SimulatorConfig(seed=args.seed, route=route, **scans))
    second = Recorded(simulated, t0=float(first.timestamps[-1]) + GAP_S)
    joint = _Joint(first, second)
    print(f'[1/5] synthetic town, seed {args.seed}: session 1 {len(first)} scans, session 2 '
          f'{len(second)} scans (another route, {GAP_S:g} s later); writing two rosbag2')
    semantic = 'semantic' in read_checkpoint(weights)['config']['channels']
    for i, sequence in enumerate((first, second), 1):
        write_sequence_bag(sequence, out / f'bag_{i}', storage='mcap', labels=semantic)

    truth, pairs, overlap = true_loop_queries(joint, args.exclude_recent, args.radius)
    n1 = len(first)
    between_truth = pairs[(pairs[:, 0] >= n1) & (pairs[:, 1] < n1) & (overlap > 0.3)]
    revisits = set(between_truth[:, 0].tolist())
    streets = {_street(simulated.route, q - n1) for q in revisits}
    print(f'[2/5] ground truth: {len(revisits)} scans of session 2 revisit session 1 '
          f'(overlap > 0.3), on {len(streets)} streets')

    params = {'weights': str(weights), 'cloud_reliability': 'reliable',
              'exclude_recent': args.exclude_recent, 'threads': 1,
              'max_candidates': args.max_candidates, 'verify_top': 1,
              'persistence_dir': str(out / 'cache')}
    print(f'[3/5] replaying session 1, then session 2 into a restarted detector (restored '
          f'from {out / "cache"}), at {args.rate}x, one pose graph throughout')
    result = run_nodes_on_bags([(out / 'bag_1', len(first)), (out / 'bag_2', len(second))],
                               out, params, args.rate)
    stamp_index = {round(float(s), 6): i for i, s in enumerate(joint.timestamps)}
    loops = score_loops(result['loops'], joint, lambda t: stamp_index[round(float(t), 6)])
    between = [row for row in loops if row['match'] < n1 <= row['query']]
    true_between = [row for row in between if row['true']]
    found = {_street(simulated.route, row['query'] - n1) for row in true_between}
    summary = {
        'scans': [len(first), len(second)], 'loops_published': len(loops),
        'loops_true': sum(row['true'] for row in loops),
        'between_sessions': {
            'loops': len(between), 'true': len(true_between),
            'false': len(between) - len(true_between),
            'revisiting_scans': len(revisits),
            'recall': round(len({r['query'] for r in true_between} & revisits)
                            / len(revisits), 3) if revisits else None,
            'streets_revisited': sorted(streets), 'streets_with_a_true_loop': sorted(found),
            'per_street': {s: sum(_street(simulated.route, r['query'] - n1) == s
                                  for r in true_between) for s in sorted(streets)}},
        'ate_m': _joint_ate(result, joint, out),
        'pose_graph': {k: result['graph_diagnostics'].get(k) for k in (
            'sessions', 'loops_between_sessions', 'loops_added', 'loops_rejected')},
        'detector_runs': [{k: run['diagnostics'].get(k) for k in (
            'scans_received', 'scans_tracked', 'scans_searched', 'scans_dropped_load',
            'scans_yielded_to_odometry', 'cache_entries', 'loops_published', 'loops_followed',
            'heads_evaluated', 'icp_accepted', 'icp_accepted_on_retry', 'icp_rejected',
            'search_ms_p50', 'search_ms_p95', 'loop_ms_p50', 'loop_ms_p95')}
            for run in result['runs']],
        'exit_codes': result['exit_codes'], 'wall_s': round(time.perf_counter() - start, 1)}
    (out / 'loops.json').write_text(json.dumps(loops, indent=1))
    (out / 'summary.json').write_text(json.dumps(summary, indent=2))
    _print(summary, out)
    return 0


def _joint_ate(result, joint, out: Path) -> dict:
    """
    ATE (m) of the pose graph over both sessions under one alignment, and for reference.

    odometry: each session's own odometry, aligned on its own (the best it can look alone);
    unplaced: both odometries as they came (session 2 where its odometry started), aligned
    together: what the joint map is without loops between the sessions.
    """
    from overlapnet_ros.core.mapping.trajectory import align, ate_rmse, read_tum
    tum = out / 'pose_graph' / 'trajectory_tum.txt'
    if not tum.is_file():
        return {}
    graph_stamps, graph_poses = read_tum(tum)
    graph = dict(zip(np.round(graph_stamps, 6), graph_poses))
    stamps = np.round(joint.timestamps, 6)
    both = [i for i, s in enumerate(stamps) if s in graph and s in result['odometry']]
    if not both:
        return {}
    gt = joint.poses[both]
    optimised = np.stack([graph[stamps[i]] for i in both])
    odometry = np.stack([result['odometry'][stamps[i]] for i in both])
    second = np.asarray(both) >= joint.n_first
    aligned = align(optimised, gt)
    error = np.linalg.norm(aligned[:, :3, 3] - gt[:, :3, 3], axis=1)
    return {'pose_graph': round(float(np.sqrt(np.mean(error ** 2))), 3),
            'pose_graph_session_2': round(float(np.sqrt(np.mean(error[second] ** 2))), 3)
            if second.any() else None,
            'unplaced': round(ate_rmse(odometry, gt), 3),
            'odometry': [round(ate_rmse(odometry[part], gt[part]), 3) if part.sum() > 2
                         else None for part in (~second, second)]}


def _print(summary: dict, out: Path):
    b, ate = summary['between_sessions'], summary['ate_m']
    print(f'[4/5] stopped the nodes (exit codes {summary["exit_codes"]["detector"]}, '
          f'{summary["exit_codes"]["pose_graph"]})')
    print('[5/5] summary')
    for i, run in enumerate(summary['detector_runs'], 1):
        print(f'  session {i}               received {run["scans_received"]}, tracked '
              f'{run["scans_tracked"]}, searched {run["scans_searched"]}, cache '
              f'{run["cache_entries"]}')
    print(f'  loops                   {summary["loops_published"]} published, '
          f'{summary["loops_true"]} true (GT overlap > 0.3)')
    print(f'  between the sessions    {b["loops"]} loops: {b["true"]} true, {b["false"]} '
          f'false; recall {b["recall"]} of {b["revisiting_scans"]} revisiting scans; '
          f'streets with a true loop {len(b["streets_with_a_true_loop"])} of '
          f'{len(b["streets_revisited"])}')
    if ate:
        print(f'  ATE (one alignment)     {ate["unplaced"]:.3f} m without the loops between '
              f'sessions -> {ate["pose_graph"]:.3f} m joint pose graph (session 2: '
              f'{ate["pose_graph_session_2"]} m; each odometry alone: {ate["odometry"]})')
    print(f'  report                  {out}/summary.json, loops.json ({summary["wall_s"]} s)')
