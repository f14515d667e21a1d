"""
The soak run: a bag replayed in a loop into both nodes for a long time, sampled as it goes.

``soak`` starts the pose graph and the detector (demo_run's helpers), replays the bag with
``overlapnet replay --loop`` (each lap's stamps moved on, so they keep increasing), and
every ``every_s`` seconds records the resident memory of each node with its worker
processes, the detector's latency percentiles and both nodes' counters, one JSON line per
sample. Its summary compares the first and the last third of the run.
"""

import json
from pathlib import Path
import signal
import subprocess
import sys
import time

import numpy as np
from overlapnet_ros.ros.demo_run import (collecting, node_environment, start_node, stop_node,
                                         wait_for_pose_graph)
from overlapnet_ros.ros.detector_messages import resident_mb

DETECTOR_KEYS = ('scans_received', 'scans_tracked', 'scans_searched', 'scans_dropped_load',
                 'scans_dropped_odometry', 'odometry_queue_length', 'cache_entries',
                 'loops_published', 'scans_stale_stamp', 'scans_odometry_rejected',
                 'intake_ms_p95', 'search_ms_p95', 'odometry_ms_p95', 'rss_mb',
                 'rss_mb_odometry_process', 'rss_mb_verification_process', 'heap_in_use_mb',
                 'checkpoints', 'checkpoint_errors', 'checkpoint_ms_p50', 'checkpoint_ms_max')
GRAPH_KEYS = ('odometry_nodes', 'loops_received', 'loops_added', 'loops_rejected',
              'last_update_ms')


def tree_rss_mb(pid: int) -> float:
    """Resident memory (MB) of a process and its descendants, from /proc."""
    total, todo = 0.0, [pid]
    while todo:
        current = todo.pop()
        try:
            for task in Path(f'/proc/{current}/task').iterdir():
                todo += [int(c) for c in (task / 'children').read_text().split()]
        except OSError:  # gone meanwhile
            continue
        total += np.nan_to_num(resident_mb(current))
    return total


def soak(bag: Path, out: Path, minutes: float, rate: float, every_s: float,
         detector_params: dict, report=print) -> dict:
    """Run the soak; returns the summary (also written to out/summary.json)."""
    env = node_environment()
    with collecting() as collector:
        samples, codes = _sample(bag, out, minutes, rate, every_s, detector_params, report,
                                 env, collector)
    summary = {'minutes': minutes, 'rate': rate, 'samples': len(samples),
               'exit_codes': codes,
               **summarise(samples, detector_params.get('cache.max_entries'))}
    (out / 'summary.json').write_text(json.dumps(summary, indent=2))
    return summary


def _sample(bag, out, minutes, rate, every_s, detector_params, report, env, collector):
    """Start the nodes and the replay, sample until the time is up; (samples, exit codes)."""
    nodes = {'pose_graph': start_node('overlapnet_ros.ros.pose_graph_node',
                                      {'trajectory_out': str(out / 'pose_graph')},
                                      out / 'pose_graph.log', env),
             'detector': start_node('overlapnet_ros.ros.detector_node', detector_params,
                                    out / 'detector.log', env)}
    samples, replay = [], None
    try:
        wait_for_pose_graph(collector, nodes, timeout_s=120.0)
        replay = subprocess.Popen(
            [sys.executable, '-m', 'overlapnet_ros.cli', 'replay', str(bag), '--rate', str(rate),
             '--topics', '/points', '--loop', '--wait-for-subscribers', '1'],
            env=env, stdout=(out / 'replay.json').open('w'), stderr=subprocess.STDOUT)
        start = time.monotonic()
        with (out / 'samples.jsonl').open('w') as file:
            while time.monotonic() - start < 60.0 * minutes:
                time.sleep(every_s)
                for name, process in nodes.items():
                    if process.poll() is not None:
                        raise RuntimeError(f'the {name} node exited with {process.returncode}')
                d, g = collector.diagnostics, collector.graph_diagnostics
                sample = {'t_s': round(time.monotonic() - start, 1),
                          **{f'rss_mb_{n}': round(tree_rss_mb(p.pid), 1)
                             for n, p in nodes.items()},
                          **{k: float(d[k]) for k in DETECTOR_KEYS if k in d},
                          **{f'graph_{k}': float(g[k]) for k in GRAPH_KEYS if k in g}}
                samples.append(sample)
                file.write(json.dumps(sample) + '\n')
                file.flush()
                report(json.dumps(sample))
    finally:
        if replay is not None and replay.poll() is None:
            replay.send_signal(signal.SIGINT)
            replay.wait(30)
        codes = {name: stop_node(process) for name, process in nodes.items()}
    return samples, codes


MEMORY_KEYS = ('rss_mb_detector', 'rss_mb', 'rss_mb_odometry_process',
               'rss_mb_verification_process', 'heap_in_use_mb', 'rss_mb_pose_graph')
LATENCY_KEYS = ('intake_ms_p95', 'search_ms_p95', 'graph_last_update_ms', 'checkpoint_ms_max')


def summarise(samples: list, bound: int | None = None) -> dict:
    """
    Summarise the samples: medians of their first and last third, and the final counters.

    Once the cache holds ``bound`` entries, also each memory's range and slope past it (MB a
    minute, over all of that span and over its second half) and each latency's first and
    last quarter there.
    """
    third = max(len(samples) // 3, 1)
    out = {}
    for key in MEMORY_KEYS + LATENCY_KEYS:
        values = _finite(samples, key)
        if values:
            out[key] = {'first_third_median': float(np.median(values[:third])),
                        'last_third_median': float(np.median(values[-third:])),
                        'max': float(max(values))}
    past = [s for s in samples if bound is not None and s.get('cache_entries', 0) >= bound]
    if len(past) >= 4:
        out['bound_reached_min'] = round(past[0]['t_s'] / 60.0, 1)
        out['past_bound'] = {'minutes': round((past[-1]['t_s'] - past[0]['t_s']) / 60.0, 1),
                             **_past_bound(past)}
    out['final'] = samples[-1] if samples else {}
    return out


def _has(sample: dict, key: str) -> bool:
    """Whether a sample holds a finite value of key (NaN: heap_in_use_mb off glibc, a time)."""
    return bool(np.isfinite(sample.get(key, np.nan)))


def _finite(samples: list, key: str) -> list:
    """Return the samples' finite values of key."""
    return [s[key] for s in samples if _has(s, key)]


def _past_bound(past: list) -> dict:
    out, quarter = {}, len(past) // 4
    for key in MEMORY_KEYS:
        rows = np.array([(s['t_s'] / 60.0, s[key]) for s in past if _has(s, key)])
        if len(rows) >= 4:
            half = rows[len(rows) // 2:]
            out[key] = {'min': float(rows[:, 1].min()), 'max': float(rows[:, 1].max()),
                        'slope_mb_per_min': round(float(np.polyfit(*rows.T, 1)[0]), 2),
                        'second_half_slope_mb_per_min':
                            round(float(np.polyfit(*half.T, 1)[0]), 2)}
    for key in LATENCY_KEYS:
        values = _finite(past, key)
        if len(values) >= 4:
            out[key] = {'first_quarter_median': float(np.median(values[:quarter])),
                        'last_quarter_median': float(np.median(values[-quarter:]))}
    return out
