"""
Speed of the networks: the circular default against the paper's network (the first shipped one).

Opt-in: ``pytest -m benchmark -s test/test_benchmark_model.py``. In one run, on the same
machine: the leg per scan and the heads per candidate pair of both architectures through
``FastOverlapNet`` (what the detector and the evaluator run), and the paper network's eager
reference heads. Two tables, best of a few runs each: wall-clock time on 2 threads (targets:
<= 5 ms per scan for the leg, <= 10 ms per candidate pair for the heads) and CPU time on 1
thread, which other processes on a shared machine hardly disturb.
"""

import os
import time

from overlapnet_ros.core.network.inference import FastOverlapNet
from overlapnet_ros.core.network.model import ModelConfig, OverlapNet
import pytest
import torch


def _best_ms(fn, repeats: int, clock=time.perf_counter) -> float:
    """Time fn: the best of ``repeats`` runs after a warm-up."""
    fn()  # warm-up: allocations, oneDNN primitive creation
    times = []
    for _ in range(repeats):
        start = clock()
        fn()
        times.append(clock() - start)
    return 1e3 * min(times)


def _stages(fast: FastOverlapNet, clock, scale: float) -> dict:
    """Milliseconds per scan (leg) and per candidate pair (both heads) of one network."""
    out = {}
    width = fast.model.config.feature_width
    with torch.no_grad():
        for batch in (1, 8):
            images = torch.rand(batch, 4, 64, 900) * 40
            out[f'leg per scan, batch {batch}'] = _best_ms(
                lambda: fast.embed(images), max(2, int(10 * scale)), clock) / batch
        features = torch.rand(51, 128, width)
        for k, repeats in ((1, 20), (10, 6), (50, 2)):
            out[f'heads per pair, K={k}'] = _best_ms(
                lambda: fast.overlap_and_yaw(features[0], features[1:k + 1]),
                max(1, int(repeats * scale)), clock) / k
    return out


def _measure(clock, scale: float = 1.0):
    torch.manual_seed(0)
    paper = OverlapNet(ModelConfig(architecture='paper')).eval()
    circular = OverlapNet().eval()
    rows = {'paper (first shipped)': _stages(FastOverlapNet(paper), clock, scale),
            'circular (default)': _stages(FastOverlapNet(circular), clock, scale)}
    features = torch.rand(2, 128, 360)
    with torch.no_grad():
        eager = _best_ms(lambda: paper.heads(features[:1], features[1:]), max(2, int(4 * scale)),
                         clock)
    return rows, eager


def _print(title: str, rows: dict, eager: float):
    old, new = rows['paper (first shipped)'], rows['circular (default)']
    print(f'\n{title}')
    print(f'{"stage":28s} {"paper ms":>10s} {"circular ms":>12s} {"circular/paper":>15s}')
    for stage in old:
        ratio = new[stage] / old[stage]
        print(f'{stage:28s} {old[stage]:10.2f} {new[stage]:12.2f} {ratio:14.2f}x')
    print(f'{"paper heads, eager reference":28s} {eager:10.2f}')


@pytest.mark.benchmark
def test_benchmark_circular_vs_paper_network():
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        load = os.getloadavg()[0]
        wall = _measure(time.perf_counter)
        _print(f'wall clock, 2 threads (load average {load:.2f} -> {os.getloadavg()[0]:.2f})',
               *wall)
        torch.set_num_threads(1)
        cpu = _measure(time.process_time, scale=0.5)
        _print('CPU time, 1 thread', *cpu)
    finally:
        torch.set_num_threads(threads)
    circular = wall[0]['circular (default)']
    assert circular['heads per pair, K=50'] < wall[0]['paper (first shipped)'][
        'heads per pair, K=50']
