"""
The two-stage search on a 5,000-entry feature cache: descriptor stage, heads, one ICP.

A synthetic cache of 5,000 entries (random uint8-coded embeddings, random unit descriptors,
no prior: gate none) and the shipped model. Per query, timed apart: the descriptor stage
(the selector's shortlist: one float32 matrix product over all rows and a top k),
the heads on the k = 10 shortlisted candidates (decode + delta and correlation heads) and one
yaw-seeded ICP verification of a real KITTI 00 pair (scans 0 and 3). Targets (issue 12):
descriptor stage <= 20 ms, end to end <= 150 ms on 2 cores.
Run: ``pytest -m benchmark -s test/test_benchmark_descriptor.py``.
"""

import os
import time

import numpy as np
from overlapnet_ros.core.detection.detector import DetectorConfig, LoopDetector
from overlapnet_ros.core.detection.threads import blas_threads
from overlapnet_ros.core.network.checkpoint import default_weights_path
from overlapnet_ros.data.scan_files import read_scan
import pytest
import torch

N_ENTRIES, K, REPEATS = 5000, 10, 30


@pytest.mark.benchmark
@pytest.mark.parametrize('blas', ['one', 'all_cores'])
@pytest.mark.parametrize('worker_process', [False, True], ids=['icp_in_process',
                                                               'icp_in_child'])
def test_benchmark_two_stage_search_on_5000_entries(kitti_dir, worker_process, blas):
    """
    The ICP in-process, or in a child process as the node runs it (its default).

    numpy's BLAS on one thread (the default, ``blas_threads`` 1) or on every core (the
    library's default before the detector limited it; a child always runs one).
    """
    if not default_weights_path().is_file():
        pytest.skip('no shipped model')
    torch.manual_seed(0)
    detector = LoopDetector(DetectorConfig.model_validate(
        {'selector': {'gate': 'none', 'descriptor_top_k': K, 'exclude_recent': 0},
         'odometry': {'source': 'none'}, 'threads': 1,  # the node's default
         'blas_threads': 1 if blas == 'one' else len(os.sched_getaffinity(0)),
         'verification': {'worker_process': worker_process}}))
    cache, rng = detector.cache, np.random.default_rng(0)
    assert cache.descriptor_dim, 'the shipped model has a descriptor head'
    shape = cache.feature_shape
    descriptors = rng.normal(size=(N_ENTRIES, cache.descriptor_dim)).astype(np.float32)
    descriptors /= np.linalg.norm(descriptors, axis=1, keepdims=True)
    for i in range(N_ENTRIES):
        cache.append(float(i), torch.rand(shape), scan_index=i, descriptor=descriptors[i])
    query = detector.embed(read_scan(kitti_dir / 'velodyne' / '000000.bin'), 1e6)
    match = read_scan(kitti_dir / 'velodyne' / '000003.bin')
    cloud = detector.verifier.prepare_scan(match)
    stages = {'descriptor': [], 'heads': [], 'icp': []}
    rows = np.arange(len(cache))
    for _ in range(REPEATS):
        tick = time.perf_counter()
        kept = detector.selector.shortlist(cache, rows, query.descriptor)
        tock = time.perf_counter()
        detector.heads.match(query.feature, cache.features(rows[kept]))
        tack = time.perf_counter()
        result = detector.verifier.verify(query.points, cloud, 0.0)
        stages['descriptor'].append(1e3 * (tock - tick))
        stages['heads'].append(1e3 * (tack - tock))
        stages['icp'].append(1e3 * (time.perf_counter() - tack))
        assert len(kept) == K
    describe = []
    for _ in range(REPEATS):  # what the descriptor head adds to the intake of every scan
        tick = time.perf_counter()
        detector.heads.describe(query.feature)
        describe.append(1e3 * (time.perf_counter() - tick))
    total = np.sum([stages[s] for s in stages], axis=0)
    detector.close()
    where = 'in a child process' if worker_process else 'in-process'
    print(f'\ntwo-stage search, {N_ENTRIES} cached entries, k = {K}, {REPEATS} queries '
          f'({torch.get_num_threads()} torch threads, BLAS threads {set(blas_threads())}, '
          f'ICP {where}); ICP accepted: '
          f'{result.accepted}')
    for name, values in list(stages.items()) + [('end to end', total)]:
        print(f'  {name:12s} p50 {np.median(values):7.1f} ms, p95 '
              f'{np.percentile(values, 95):7.1f} ms')
    print(f'  cache: {cache.descriptors.nbytes / N_ENTRIES:.0f} B of descriptor per entry; '
          f'the descriptor head at intake p50 {np.median(describe):.1f} ms')


@pytest.mark.benchmark
@pytest.mark.parametrize('n', [5_000, 50_000, 200_000])
def test_benchmark_exact_descriptor_index_by_size(n):
    """The shortlist's exact search alone (float32 rows and product, top 25) by size."""
    from overlapnet_ros.core.detection.selector import CandidateSelector, SelectorConfig
    rng = np.random.default_rng(0)

    class Rows:  # what shortlist reads of a FeatureCache
        descriptor_dim = 256
        descriptors = rng.normal(size=(n, 256)).astype(np.float32)
    selector = CandidateSelector(SelectorConfig(descriptor_top_k=25))
    query, rows = rng.normal(size=256).astype(np.float32), np.arange(n)
    times = []
    for _ in range(20):
        tick = time.perf_counter()
        selector.shortlist(Rows, rows, query)
        times.append(1e3 * (time.perf_counter() - tick))
    print(f'\nexact descriptor index, {n} entries: p50 {np.median(times):.1f} ms, '
          f'p95 {np.percentile(times, 95):.1f} ms ({Rows.descriptors.nbytes / 1e6:.0f} MB)')
