"""
Nearest-neighbour index for the global descriptors beyond the exact product: faiss vs exact.

The detector's shortlist is an exact float32 product over every cached descriptor (as
``CandidateSelector.shortlist``). This measures it against faiss-cpu (PyPI wheel,
abi3) at city scale: IndexFlatIP (exact, BLAS) and IndexHNSWFlat (graph, inner product) at
25,000 to 200,000 entries of 256 values. Descriptors are drive-like, not uniform: a random
walk on the sphere (consecutive scans alike) that jumps to a new street every 300 entries;
queries are noisy copies of random entries (a revisit). Recall is that of the exact float32
top 25, so the detector's own is 1 by definition; the float16 row shows what halving the
storage would cost (a street's scans are near-ties, which float16 reorders).
Run: ``pytest -m benchmark -s test/test_benchmark_ann.py`` (skipped without faiss-cpu).
"""

import time

import numpy as np
import pytest

DIM, K, QUERIES = 256, 25, 200


def drive_descriptors(n: int, rng) -> np.ndarray:
    """(n, DIM) unit float32 descriptors along streets of 300 scans each."""
    steps = rng.normal(size=(n, DIM)).astype(np.float32) * 0.08
    steps[::300] = rng.normal(size=(len(steps[::300]), DIM)) * 10.0  # a new street
    walk = np.cumsum(steps, axis=0)
    walk += rng.normal(size=(n, DIM)).astype(np.float32) * 0.3
    return (walk / np.linalg.norm(walk, axis=1, keepdims=True)).astype(np.float32)


def timed(search, queries) -> tuple:
    """Per-query times (ms) and the (Q, K) results of ``search`` one query at a time."""
    times, found = [], []
    for q in queries:
        tick = time.perf_counter()
        found.append(search(q))
        times.append(1e3 * (time.perf_counter() - tick))
    return np.array(times), np.array(found)


@pytest.mark.benchmark
@pytest.mark.parametrize('n', [25_000, 100_000, 200_000])
def test_benchmark_descriptor_index(n):
    faiss = pytest.importorskip('faiss')
    rng = np.random.default_rng(0)
    base = drive_descriptors(n, rng)
    half = base.astype(np.float16)
    picks = rng.choice(n, QUERIES, replace=False)
    queries = base[picks] + rng.normal(size=(QUERIES, DIM)).astype(np.float32) * 0.02
    queries /= np.linalg.norm(queries, axis=1, keepdims=True)

    def exact(rows):
        return lambda q: np.sort(np.argpartition(-(rows @ q), K - 1)[:K])

    truth = np.array([np.sort(np.argpartition(-(base @ q), K - 1)[:K]) for q in queries])
    rows = []
    for name, stored in (('exact float32 product (the detector)', base),
                         ('exact product of float16 rows', half)):
        t_exact, got = timed(exact(stored.astype(np.float32) if stored is half else stored),
                             queries)
        rows.append((name, 0.0, t_exact, _recall(got, truth)))
    flat = faiss.IndexFlatIP(DIM)
    flat.add(base)
    t_flat, got = timed(lambda q: np.sort(flat.search(q[None], K)[1][0]), queries)
    rows.append(('faiss IndexFlatIP', 0.0, t_flat, _recall(got, truth)))
    tick = time.perf_counter()
    hnsw = faiss.IndexHNSWFlat(DIM, 32, faiss.METRIC_INNER_PRODUCT)
    hnsw.hnsw.efConstruction = 80
    hnsw.add(base)
    build = time.perf_counter() - tick
    for ef in (64, 128):
        hnsw.hnsw.efSearch = ef
        t_hnsw, got = timed(lambda q: np.sort(hnsw.search(q[None], K)[1][0]), queries)
        rows.append((f'faiss HNSW32 ef {ef}', build, t_hnsw, _recall(got, truth)))
    print(f'\n{n} entries x {DIM}, top {K}, {QUERIES} queries, faiss threads '
          f'{faiss.omp_get_max_threads()}')
    print('index | build s | query p50 ms | p95 ms | recall of the exact top 25')
    for name, seconds, times, recall in rows:
        print(f'{name} | {seconds:.1f} | {np.median(times):.2f} | '
              f'{np.percentile(times, 95):.2f} | {recall:.3f}')
    assert rows[0][3] == 1.0 and rows[2][3] > 0.99  # both exact indexes are exact


def _recall(got, truth) -> float:
    return float(np.mean([len(set(a) & set(b)) / K for a, b in zip(got, truth)]))
