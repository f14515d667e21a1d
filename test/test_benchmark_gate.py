"""
The Mahalanobis gate over a large cache (opt-in: ``pytest -m benchmark -s``); prints numbers.

A drive of laps around a 60 m circle, eq. 15 covariances chained along it, the query at
the end: the distances to the N - 101 eligible entries with the node's defaults (7.5 m
place extent), solved for every row, and with the gate's cutoff (the rows provably outside
the gate skipped, as ``gate_candidates`` does), in the same run.
"""

import numpy as np
from overlapnet_ros.core.detection.selector import gate_distances, SelectorConfig
import pytest
from test_benchmark_data import timed
from test_selector import _loop_trajectory


@pytest.mark.benchmark
@pytest.mark.parametrize('gate', ['position', 'se3'])
def test_benchmark_gate_over_the_cache(gate):
    config = SelectorConfig(gate=gate)
    print(f'\n{gate} gate distances, p50 of 20 runs:')
    for n in (500, 2000, 5000):
        poses, cums = _loop_trajectory(n=n, radius=60.0)
        eligible = slice(0, n - 1 - config.exclude_recent)
        args = (gate, poses[-1], cums[-1], poses[eligible], cums[eligible],
                config.place_radius_m)
        every_ms = np.median(timed(lambda: gate_distances(*args), 20))
        cut_ms = np.median(timed(lambda: gate_distances(*args, cutoff=config.gate_radius), 20))
        every, cut = gate_distances(*args), gate_distances(*args, cutoff=config.gate_radius)
        kept = every <= config.gate_radius
        assert np.array_equal(cut[kept], every[kept])
        assert not np.any(cut[~kept] <= config.gate_radius)
        print(f'  {n:5d} entries: every row {every_ms:6.2f} ms, with the cutoff {cut_ms:5.2f} ms '
              f'({np.isfinite(cut).sum()} solved, {kept.sum()} kept)')
