"""
Loop tracking on and off over the demo's drive, every scan searched (no load shedding).

The default town (seed 0, 1,088 scans) through two in-process LoopDetectors side by side,
each with its own KISS-ICP: one with the shipped ``tracking`` (follow the last verified
loop), one with ``tracking.enabled: false`` (every scan the full search, as the paper).
Both take the demo's settings (``exclude_recent`` 100, ``max_candidates`` 10,
``verify_top`` 1) and each scan in turn, so that both see the machine's same minutes.
Printed per arm: loops (true: ground-truth overlap > 0.3), recall of the scans that revisit
a place, loops followed and failed follows, heads evaluated, the search's total time and
its p50 / p95 on the scans that closed a loop, and the loops' translation error.
Run: ``pytest -m benchmark -s test/test_benchmark_tracking.py`` (about 6 min on 2 cores).
"""

import time

import numpy as np
from overlapnet_ros.cli.demo_truth import Recorded, true_loop_queries
from overlapnet_ros.core.detection.detector import DetectorConfig, LoopDetector
from overlapnet_ros.core.geometry.poses import pose_error, relative_pose
from overlapnet_ros.core.images.ground_truth import overlap_and_yaw
from overlapnet_ros.core.network.checkpoint import default_weights_path, load_checkpoint
from overlapnet_ros.data.simulator import SimulatedSequence, SimulatorConfig
import pytest


def _config(tracking: bool) -> DetectorConfig:
    return DetectorConfig(threads=1, verify_top=1, tracking={'enabled': tracking},
                          selector={'exclude_recent': 100, 'max_candidates': 10})


@pytest.mark.benchmark
def test_following_loops_saves_search_time_at_the_same_loops():
    if not default_weights_path().is_file():
        pytest.skip('default model not trained yet')
    model = load_checkpoint(default_weights_path())
    sequence = Recorded(SimulatedSequence(SimulatorConfig(seed=0)))
    revisits, _, _ = true_loop_queries(sequence, 100, 10.0)
    arms = {'on': LoopDetector(_config(True), model=model),
            'off': LoopDetector(_config(False), model=model)}
    rows = {name: [] for name in arms}  # (scan, match, search ms, pose) of each loop
    search_ms = dict.fromkeys(arms, 0.0)
    for index in range(len(sequence)):
        points, stamp = sequence[index], float(sequence.timestamps[index])
        for name, detector in arms.items():
            scan = detector.embed(points, stamp)
            tracked = detector.track(scan)
            tick = time.perf_counter()
            result = detector.search(tracked)
            elapsed = 1e3 * (time.perf_counter() - tick)
            search_ms[name] += elapsed
            if result.loop is not None:
                rows[name].append((index, result.match_index, elapsed, result.loop.pose))
    loops = {}
    for name, detector in arms.items():
        true, errors = set(), []
        for query, match, _, pose in rows[name]:
            overlap = overlap_and_yaw(sequence[query], sequence.poses[query], sequence[match],
                                      sequence.poses[match])[0]
            if overlap > 0.3:
                true.add(query)
                truth = relative_pose(sequence.poses[match], sequence.poses[query])
                errors.append(pose_error(pose, truth)[0])
        times = np.array([row[2] for row in rows[name]])
        c = detector.counters
        recall = len(true & revisits) / len(revisits)
        print(f'\ntracking {name}: {len(rows[name])} loops, {len(true)} true, recall '
              f'{recall:.3f} of {len(revisits)} revisiting scans; followed '
              f'{c["followed"] - c["follow_failed"]}, failed follows {c["follow_failed"]}; '
              f'heads evaluated {c["evaluated"]}; search total {search_ms[name] / 1e3:.1f} s, '
              f'on loop scans p50 {np.percentile(times, 50):.1f} / p95 '
              f'{np.percentile(times, 95):.1f} ms; translation error p50 '
              f'{1e3 * np.median(errors):.1f} / max {1e3 * np.max(errors):.1f} mm')
        loops[name] = (len(rows[name]), len(true), recall, c['evaluated'])
    assert loops['on'][0] == loops['on'][1]  # no false loop
    assert loops['on'][2] >= loops['off'][2] - 0.02
    assert loops['on'][3] < loops['off'][3]
