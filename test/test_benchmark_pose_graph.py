"""
Pose-graph speed (opt-in: ``pytest -m benchmark -s``): 5,000 nodes, and thousands of loops.

Then how ``add_loop`` grows as loops accumulate, as in a long soak; and what the node's
path timer costs (building and serialising ``/pose_graph/path``).

Laps of a 250 m square, 1 m steps, odometry drifting ~0.4 % (yaw bias and noise). Each step
is what the node does per message: ``add_odometry`` and, where one closes, ``add_loop``
(gate, update, consistency or residual test).
"""

import os
import time

import numpy as np
from overlapnet_ros.core.geometry import lie
from overlapnet_ros.core.mapping.pose_graph import PoseGraph, PoseGraphConfig
from overlapnet_ros.core.mapping.trajectory import ate_rmse
from overlapnet_ros.ros.messages import path_message, thinned_path_indices
import pytest
from rclpy.serialization import serialize_message
from test_pose_graph import (drifted, DT, ODOMETRY_COV, record, se3, square_route,
                             true_loops)


@pytest.mark.benchmark
@pytest.mark.parametrize('kernel, consistency', [('huber', 'pcm'), ('cauchy', 'pcm'),
                                                 ('huber', 'none')])
def test_benchmark_pose_graph_5000_nodes_100_loops(kernel, consistency):
    rng = np.random.default_rng(0)
    gt, per_lap = square_route(side=250, laps=5)
    odometry = drifted(gt, rng, yaw_bias=5e-5, sigma_r=0.001)
    loops = {query: (query, match, rel) for query, match, rel in
             true_loops(gt, per_lap, rng, every=40)}
    graph = PoseGraph(PoseGraphConfig(odometry_covariance='increment', robust_kernel=kernel,
                                      loop_consistency=consistency))
    step_ms, loop_steps = np.zeros(len(gt)), []
    for k, pose in enumerate(odometry):
        start = time.perf_counter()
        graph.add_odometry(k * DT, pose, ODOMETRY_COV)
        if k in loops:
            graph.add_loop(record(*loops[k]))
            loop_steps.append(k)
        step_ms[k] = 1e3 * (time.perf_counter() - start)
    loop_ms = step_ms[loop_steps]
    after_ms = step_ms[np.array(loop_steps) + 1]
    plain = np.delete(step_ms, np.concatenate([loop_steps, np.array(loop_steps) + 1]))
    start = time.perf_counter()
    poses = graph.poses()
    poses_ms = 1e3 * (time.perf_counter() - start)
    start = time.perf_counter()
    graph.latest_covariance()
    cov_ms = 1e3 * (time.perf_counter() - start)
    path_publish_ms(graph, 10)  # the message types' first use loads their C support
    path_ms = {n: path_publish_ms(graph, n) for n in (2000, len(gt))}
    print(f'\npose graph ({kernel}, {consistency}), {len(gt)} nodes, {len(loop_steps)} loops '
          f'({graph.stats.loops_added} added, {graph.stats.loops_rejected} rejected):')
    print(f'  all steps        mean {step_ms.mean():6.2f} ms, median {np.median(step_ms):.2f}, '
          f'p99 {np.percentile(step_ms, 99):.2f}, max {step_ms.max():.1f}')
    print(f'  odometry steps   mean {plain.mean():6.2f} ms, median {np.median(plain):.2f}, '
          f'p99 {np.percentile(plain, 99):.2f}')
    print(f'  loop steps       mean {loop_ms.mean():6.2f} ms, median {np.median(loop_ms):.2f}, '
          f'max {loop_ms.max():.1f}')
    print(f'  step after loop  mean {after_ms.mean():6.2f} ms, median {np.median(after_ms):.2f}, '
          f'max {after_ms.max():.1f}  (relinearisation + swap to the robust factor)')
    print(f'  all poses {poses_ms:.1f} ms, newest marginal covariance {cov_ms:.2f} ms')
    for n, (build, serialise) in path_ms.items():
        print(f'  /pose_graph/path of {n} poses: message {build:.1f} ms, '
              f'serialised {serialise:.1f} ms')
    print(f'  ATE odometry {ate_rmse(odometry, gt):.2f} m -> {ate_rmse(poses, gt):.3f} m')
    assert graph.stats.loops_added == len(loop_steps)
    assert step_ms.mean() < 10.0


def path_publish_ms(graph, max_poses):
    """Time the node's path timer: thinned poses to a Path message, then its CDR bytes."""
    start = time.perf_counter()
    stamps, poses = graph.stamps, graph.poses()
    keep = thinned_path_indices(len(poses), max_poses)
    msg = path_message(stamps[keep], poses[keep], 'map')
    built = time.perf_counter()
    serialize_message(msg)
    return 1e3 * (built - start), 1e3 * (time.perf_counter() - built)


@pytest.mark.benchmark
def test_benchmark_pose_graph_add_loop_with_thousands_of_loops():
    """
    Time add_loop and add_odometry over OVERLAPNET_GRAPH_LAPS laps (default 8) of 1,000 nodes.

    Every OVERLAPNET_GRAPH_LOOP_EVERY-th node (default 3) from lap 2 on closes a loop on the
    lap before, as a looped soak does; the shipped PoseGraphConfig, but for
    OVERLAPNET_GRAPH_PCM_WINDOW where given.
    """
    laps = int(os.environ.get('OVERLAPNET_GRAPH_LAPS', '8'))
    every = int(os.environ.get('OVERLAPNET_GRAPH_LOOP_EVERY', '3'))
    window = os.environ.get('OVERLAPNET_GRAPH_PCM_WINDOW')
    rng = np.random.default_rng(0)
    gt, per_lap = square_route(side=250, laps=laps)
    odometry = drifted(gt, rng, yaw_bias=5e-5, sigma_r=0.001)
    loops = {}
    for query in range(per_lap, len(gt), every):
        match, noise = query - per_lap, se3(rng.normal(0, 0.005), rng.normal(0, 0.05, 3))
        loops[query] = (query, match, lie.inverse(gt[match]) @ gt[query] @ noise)
    config = PoseGraphConfig() if window is None else PoseGraphConfig(pcm_window=int(window))
    graph = PoseGraph(config)
    loop_ms, odometry_ms = [], []
    print(f'\nadd_loop, a loop every {every} nodes ({config.loop_consistency}, pcm_window '
          f'{config.pcm_window}, {config.robust_kernel}), by lap of {per_lap} nodes:')
    for k, pose in enumerate(odometry):
        start = time.perf_counter()
        graph.add_odometry(k * DT, pose, ODOMETRY_COV)
        odometry_ms.append(1e3 * (time.perf_counter() - start))
        if k in loops:
            start = time.perf_counter()
            graph.add_loop(record(*loops[k]))
            loop_ms.append(1e3 * (time.perf_counter() - start))
        if (k + 1) % per_lap == 0 and k >= per_lap:
            block, steps = np.array(loop_ms[-(per_lap // every):]), odometry_ms[-per_lap:]
            print(f'  {k + 1:6d} nodes, {len(loop_ms):5d} loops: add_loop median '
                  f'{np.median(block):6.1f} ms, p95 {np.percentile(block, 95):6.1f}, max '
                  f'{block.max():6.1f}; add_odometry median {np.median(steps):5.1f}, p95 '
                  f'{np.percentile(steps, 95):5.1f}')
    print(f'  ATE odometry {ate_rmse(odometry, gt):.2f} m -> {ate_rmse(graph.poses(), gt):.3f} m')
    assert graph.stats.loops_added == len(loops)
