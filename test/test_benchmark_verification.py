"""
The verification ICP, kiss_icp vs small_gicp, side by side on the same pairs (issue 11).

Pairs: 80 of a simulated drive (seed 3, never used in training): 40 scan pairs under 8 m
apart and 40 at 15-40 m, at least 101 scans apart, each seeded with the true yaw plus 3 deg
of noise (the network's yaw error), judged by the ground-truth overlap (> 0.3: a loop); and
the real KITTI pairs of test_verification (true loops, borderline pairs, wrong places).
Both backends see the same stored candidate (0.75 m, float16) and the same translation
search, and are scored by the same fitness / RMSE test; printed per backend: time per
verification (p50, p95, max), loops accepted, their translation error against the truth,
false candidates accepted, and how often the two decisions agree.
numpy's BLAS runs on one thread, as in the detector (``DetectorConfig.blas_threads``).
Run: ``pytest -m benchmark -s test/test_benchmark_verification.py``.
"""

import numpy as np
from overlapnet_ros.core.detection.threads import limit_blas
from overlapnet_ros.core.detection.verification import VerificationConfig, Verifier
from overlapnet_ros.core.geometry.poses import pose_error, relative_pose, relative_yaw_deg
from overlapnet_ros.core.images.ground_truth import overlap_and_yaw
from overlapnet_ros.data.kitti import KittiSequence
from overlapnet_ros.data.simulator import SimulatedSequence, SimulatorConfig
import pytest

BACKENDS = ('kiss_icp', 'small_gicp')


def _simulated_pairs(seed=3, n_each=40):
    """(query points, candidate points, seed yaw, true pose, GT overlap) of a simulated drive."""
    sequence = SimulatedSequence(SimulatorConfig(seed=seed))
    rng = np.random.default_rng(0)
    positions = sequence.poses[:, :3, 3]
    query, reference = np.tril_indices(len(sequence), k=-101)
    distance = np.linalg.norm(positions[query] - positions[reference], axis=1)
    picks = np.r_[rng.choice(np.flatnonzero(distance < 8), n_each, replace=False),
                  rng.choice(np.flatnonzero((distance > 15) & (distance < 40)), n_each,
                             replace=False)]
    for i in picks:
        a, b = int(query[i]), int(reference[i])
        overlap = overlap_and_yaw(sequence[a], sequence.poses[a], sequence[b],
                                  sequence.poses[b])[0]
        yaw = float(relative_yaw_deg(sequence.poses[a], sequence.poses[b])) + rng.normal(0, 3)
        yield (sequence[a], sequence[b], yaw, relative_pose(sequence.poses[b], sequence.poses[a]),
               float(overlap))


def _kitti_pairs(kitti_dir):
    """Yield the real pairs of test_verification: GT overlap 1 for loops, 0 for wrong places."""
    from test_verification import _decision_pairs
    for _, query, candidate, yaw, truth in _decision_pairs(KittiSequence(kitti_dir), kitti_dir):
        yield query, candidate, yaw, truth, 0.0 if truth is None else 1.0


def _compare(pairs):
    verifiers = {name: Verifier(VerificationConfig(backend=name)) for name in BACKENDS}
    rows = []
    for query, candidate, yaw, truth, overlap in pairs:
        stored = verifiers['kiss_icp'].prepare_scan(candidate)
        row = {'loop': overlap > 0.3}
        for name, verifier in verifiers.items():
            result = verifier.verify(query, stored, yaw)
            error = pose_error(result.pose, truth)[0] if truth is not None else np.inf
            row[name] = (result.accepted, error, 1e3 * result.time_s)
        rows.append(row)
    return rows


def _report(title, rows):
    print(f'\n{title}: {len(rows)} pairs, {sum(r["loop"] for r in rows)} loops')
    summary = {}
    for name in BACKENDS:
        ms = np.array([r[name][2] for r in rows])
        accepted = [r[name][1] for r in rows if r['loop'] and r[name][0]]
        false = sum(r[name][0] for r in rows if not r['loop'])
        summary[name] = (len(accepted), false, np.array(accepted))
        print(f'  {name:10s} ms p50 {np.median(ms):6.1f} p95 {np.percentile(ms, 95):6.1f} '
              f'max {ms.max():6.1f} | loops accepted {len(accepted)}, translation error '
              f'p50 {np.median(accepted):.3f} max {np.max(accepted):.3f} m | false accepted '
              f'{false}')
    agree = sum(r['kiss_icp'][0] == r['small_gicp'][0] for r in rows)
    print(f'  decisions agree on {agree} of {len(rows)}')
    return summary


@pytest.mark.benchmark
@pytest.mark.timeout(1800)
def test_benchmark_verification_backends(kitti_dir):
    limit_blas(1)
    for title, pairs in (('simulated, seed 3', _simulated_pairs()),
                         ('real KITTI', _kitti_pairs(kitti_dir))):
        summary = _report(title, _compare(pairs))
        kiss, gicp = summary['kiss_icp'], summary['small_gicp']
        # The shipped backend keeps what the previous one found, no less accurately.
        assert gicp[0] >= kiss[0] - 1 and gicp[1] <= kiss[1]
        assert np.median(gicp[2]) <= np.median(kiss[2]) + 0.01
