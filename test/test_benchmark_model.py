"""
Speed of the reference and fast paths: leg per scan, heads per candidate pair.

Opt-in: ``pytest -m benchmark -s test/test_benchmark_model.py``. Prints two tables, best of a
few runs each: wall-clock time on 2 threads (targets: <= 5 ms per scan for the leg, <= 10 ms
per candidate pair for the heads), and CPU time on 1 thread, which other processes on a
shared machine hardly disturb (time spent descheduled is not counted).
"""

import os
import time

from overlapnet_ros.core.network.inference import FastOverlapNet
from overlapnet_ros.core.network.model import OverlapNet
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


def _measure(model, fast, clock, scale: float = 1.0):
    """Return [(stage, reference ms, fast ms)] and the total of both heads for 50 candidates."""
    rows = []
    with torch.no_grad():
        for batch in (1, 8):
            images = torch.rand(batch, 4, 64, 900) * 40
            reference = _best_ms(lambda: model.embed(images), int(10 * scale), clock) / batch
            quick = _best_ms(lambda: fast.embed(images), int(20 * scale), clock) / batch
            rows.append((f'leg per scan, batch {batch}', reference, quick))
        features = torch.rand(51, 128, 360)
        query = features[0]
        reference = _best_ms(lambda: model.delta_head(query[None], features[1:2]),
                             int(8 * scale), clock)
        for k, repeats in ((1, 30), (10, 8), (50, 2)):
            quick = _best_ms(lambda: fast.overlap(query, features[1:k + 1]),
                             max(1, int(repeats * scale)), clock) / k
            rows.append((f'delta head per pair, K={k}', reference, quick))
        reference = _best_ms(lambda: model.correlation_head(query[None], features[1:11]),
                             int(10 * scale), clock) / 10
        quick = _best_ms(lambda: fast.yaw_scores(query, features[1:11]), int(10 * scale),
                         clock) / 10
        rows.append(('correlation head per pair, K=10', reference, quick))
        both = _best_ms(lambda: fast.overlap_and_yaw(query, features[1:51]), 2, clock)
    return rows, both


def _print(title, rows, both):
    print(f'\n{title}')
    print(f'{"stage":36s} {"reference ms":>13s} {"fast ms":>9s} {"ratio":>7s}')
    for name, reference, quick in rows:
        print(f'{name:36s} {reference:13.2f} {quick:9.2f} {reference / quick:6.1f}x')
    print(f'{"both heads, 50 candidates (total)":36s} {"":13s} {both:9.2f}')


@pytest.mark.benchmark
def test_benchmark_reference_vs_fast():
    threads = torch.get_num_threads()
    torch.manual_seed(0)
    model = OverlapNet().eval()
    fast = FastOverlapNet(model)
    try:
        torch.set_num_threads(2)
        load = os.getloadavg()[0]
        wall = _measure(model, fast, time.perf_counter)
        _print(f'wall clock, 2 threads (load average {load:.2f} -> {os.getloadavg()[0]:.2f})',
               *wall)
        torch.set_num_threads(1)
        cpu = _measure(model, fast, time.process_time, scale=0.5)
        _print('CPU time, 1 thread', *cpu)
    finally:
        torch.set_num_threads(threads)
    for rows in (wall[0], cpu[0]):
        assert all(quick < reference for _, reference, quick in rows[2:5])
