"""The soak's memory sampling: per process from /proc, summed over a process tree."""

import math
import os
import subprocess
import sys
import time

from overlapnet_ros.ros.detector_messages import resident_mb
from overlapnet_ros.ros.soak_run import summarise, tree_rss_mb


def test_tree_rss_counts_each_child_and_a_gone_process_reads_nan():
    child = subprocess.Popen([sys.executable, '-c',
                              "import time; b = b'x' * 60_000_000; time.sleep(60)"])
    try:
        deadline = time.monotonic() + 30
        while not resident_mb(child.pid) > 60 and time.monotonic() < deadline:
            time.sleep(0.1)
        assert resident_mb(child.pid) > 60  # the 60 MB it wrote are resident
        mine, theirs = resident_mb(), resident_mb(child.pid)
        assert tree_rss_mb(os.getpid()) >= mine + theirs - 5
        assert tree_rss_mb(child.pid) < tree_rss_mb(os.getpid())
    finally:
        child.kill()
        child.wait()
    assert math.isnan(resident_mb(child.pid))
    assert tree_rss_mb(child.pid) == 0.0


def test_summary_compares_the_first_and_last_third_of_each_process():
    samples = [{'t_s': 10.0 * k, 'rss_mb_detector': 1000.0 + k, 'rss_mb': 500.0,
                'rss_mb_odometry_process': 300.0 + 2 * k} for k in range(9)]
    out = summarise(samples)
    assert out['rss_mb_detector'] == {'first_third_median': 1001.0,
                                      'last_third_median': 1007.0, 'max': 1008.0}
    assert out['rss_mb']['first_third_median'] == out['rss_mb']['last_third_median'] == 500.0
    assert out['rss_mb_odometry_process']['last_third_median'] == 314.0
    assert 'rss_mb_verification_process' not in out  # not sampled: not reported
    assert out['final'] == samples[-1]


def test_summary_past_the_cache_bound_gives_each_memory_its_slope():
    # the cache fills for 5 samples, then holds 100 entries; the node grows 3 MB a minute,
    # the KISS-ICP child only until the middle of that span, then stays flat
    samples = [{'t_s': 60.0 * k, 'cache_entries': min(20 * k, 100), 'rss_mb': 500.0 + 3 * k,
                'rss_mb_odometry_process': 300.0 + min(k, 9), 'search_ms_p95': 100.0 + k}
               for k in range(14)]
    out = summarise(samples, bound=100)
    assert out['bound_reached_min'] == 5.0 and out['past_bound']['minutes'] == 8.0
    node, child = out['past_bound']['rss_mb'], out['past_bound']['rss_mb_odometry_process']
    assert node['slope_mb_per_min'] == node['second_half_slope_mb_per_min'] == 3.0
    assert (node['min'], node['max']) == (515.0, 539.0)
    assert child['slope_mb_per_min'] > 0.3 and child['second_half_slope_mb_per_min'] == 0.0
    assert out['past_bound']['search_ms_p95'] == {'first_quarter_median': 105.5,
                                                  'last_quarter_median': 112.5}
    assert 'past_bound' not in summarise(samples, bound=101)  # never reached
    assert 'past_bound' not in summarise(samples)
