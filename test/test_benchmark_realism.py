"""
Realism of the default synthetic town against the real KITTI 00 sample (±15 % per statistic).

The fast test checks five evenly spaced default scans against the ten real scans, so the
promise is checked in CI; the benchmark (``pytest -m benchmark -s``) prints the side-by-side
table over forty scans and the ray-casting time per scan.
"""

import time

import numpy as np
from overlapnet_ros.core.images.projection import project
from overlapnet_ros.data.scan_files import read_scan
from overlapnet_ros.data.simulator import SimulatedSequence, SimulatorConfig
import pytest

STATISTICS = ('points per scan', 'valid pixels (64x900)', 'valid normals', 'range p10 (m)',
              'range p50 (m)', 'range p90 (m)', 'mean intensity', 'sensor above median (m)')
BAND = 0.15


def scan_statistics(points: np.ndarray) -> np.ndarray:
    """Compute the compared statistics of one (N, 4) scan, in the order of ``STATISTICS``."""
    ranges = np.linalg.norm(points[:, :3], axis=1)
    images = project(points)
    return np.array([len(points), images.valid.mean(), images.valid_normal.mean(),
                     *np.percentile(ranges, [10, 50, 90]), points[:, 3].mean(),
                     -np.median(points[:, 2])])


def mean_statistics(sequence, indices) -> np.ndarray:
    """Average ``scan_statistics`` over the scans ``indices`` of a sequence."""
    return np.mean([scan_statistics(sequence[i]) for i in indices], axis=0)


def real_statistics(kitti_dir) -> np.ndarray:
    """Average the statistics of the real KITTI 00 scans in the shared sample."""
    files = sorted((kitti_dir / 'velodyne').glob('*.bin'))
    assert len(files) == 10
    return np.mean([scan_statistics(read_scan(f)) for f in files], axis=0)


def table(simulated: np.ndarray, real: np.ndarray) -> str:
    """Format simulated and real statistics side by side with their ratio."""
    lines = [f'{"statistic":26s} {"simulated":>11s} {"KITTI 00":>11s} {"ratio":>7s}']
    for name, s, r in zip(STATISTICS, simulated, real):
        lines.append(f'{name:26s} {s:11.3f} {r:11.3f} {s / r:7.3f}')
    return '\n'.join(lines)


def evenly_spaced(n_scans: int, k: int) -> np.ndarray:
    """Pick ``k`` scan indices spread evenly over a route, ends excluded."""
    return np.linspace(0, n_scans - 1, k + 2)[1:-1].astype(int)


def test_default_town_is_within_band_of_kitti(kitti_dir):
    sequence = SimulatedSequence(SimulatorConfig())
    simulated = mean_statistics(sequence, evenly_spaced(len(sequence), 5))
    real = real_statistics(kitti_dir)
    ratio = simulated / real
    assert np.all(np.abs(ratio - 1.0) <= BAND), '\n' + table(simulated, real)


@pytest.mark.benchmark
def test_benchmark_realism_and_speed(kitti_dir):
    sequence = SimulatedSequence(SimulatorConfig())
    sequence[0]  # builds the Embree scene
    indices = evenly_spaced(len(sequence), 40)
    seconds, cpu_seconds, scans = [], [], []
    for i in indices:
        start, cpu_start = time.perf_counter(), time.process_time()
        scans.append(sequence[i])
        seconds.append(time.perf_counter() - start)
        cpu_seconds.append(time.process_time() - cpu_start)
    simulated = np.mean([scan_statistics(points) for points in scans], axis=0)
    real = real_statistics(kitti_dir)
    lidar = sequence.config.lidar
    print(f'\nsimulated: default town (seed 0), {len(indices)} of {len(sequence)} scans, '
          f'{lidar.n_beams}x{lidar.n_columns} rays; real: KITTI 00 scans 0-9')
    print(table(simulated, real))
    print(f'simulation per scan ({sequence.config.raycast_threads} ray-casting threads): '
          f'wall median {1e3 * np.median(seconds):.1f} ms (min {1e3 * np.min(seconds):.1f}, '
          f'max {1e3 * np.max(seconds):.1f}), CPU median {1e3 * np.median(cpu_seconds):.1f} ms')
    assert np.all(np.abs(simulated / real - 1.0) <= BAND)


# KITTI odometry sequences 00-10 by the kind of place they drive through (KITTI's own
# descriptions: urban, highway, residential, country roads).
KITTI_KIND = {'00': 'urban', '01': 'highway', '02': 'urban/country', '03': 'country',
              '04': 'country road', '05': 'residential', '06': 'residential',
              '07': 'urban', '08': 'residential', '09': 'residential/country',
              '10': 'country'}


def environment_statistics(environment: str, seed: int, k: int) -> np.ndarray:
    """Mean statistics of ``k`` evenly spaced scans of one simulated environment."""
    from overlapnet_ros.data.simulator import parse_simulator_spec
    sequence = SimulatedSequence(parse_simulator_spec(f'sim:{environment}:{seed}'))
    return mean_statistics(sequence, evenly_spaced(len(sequence), k))


def kitti_statistics(kitti_dir, name: str) -> np.ndarray:
    """Mean statistics of the shared scans of KITTI sequence ``name`` (0, 5, 9 for 01-10)."""
    files = sorted((kitti_dir.parent / name / 'velodyne').glob('*.bin'))
    return np.mean([scan_statistics(read_scan(f)) for f in files], axis=0)


@pytest.mark.benchmark
def test_benchmark_environments_against_kitti_00_to_10(kitti_dir):
    """
    Every simulated environment beside every real KITTI sequence of the shared sample.

    Prints one row per statistic and column per source, then which environment is nearest
    each real sequence (mean |log ratio| over the statistics). Asserts each environment
    lies within the span of the real sequences (widened by the band) on every statistic.
    """
    from overlapnet_ros.data.environments import ENVIRONMENTS
    real = {name: kitti_statistics(kitti_dir, name) for name in KITTI_KIND}
    simulated = {env: environment_statistics(env, 5, 10) for env in ENVIRONMENTS}
    columns = list(simulated) + list(real)
    print('\n' + f'{"statistic":24s}' + ''.join(f'{c:>9s}' for c in columns))
    for row, name in enumerate(STATISTICS):
        values = [simulated[c][row] if c in simulated else real[c][row] for c in columns]
        print(f'{name:24s}' + ''.join(f'{v:9.0f}' if v > 1000 else f'{v:9.3f}'
                                      for v in values))
    for name, stats in real.items():
        distance = {env: float(np.mean(np.abs(np.log(np.abs(s) / np.abs(stats)))))
                    for env, s in simulated.items()}
        best = min(distance, key=distance.get)
        print(f'KITTI {name} ({KITTI_KIND[name]}): nearest {best} '
              f'(mean |log ratio| {distance[best]:.3f})')
    stacked = np.stack(list(real.values()))
    low, high = stacked.min(axis=0) * (1 - BAND), stacked.max(axis=0) * (1 + BAND)
    for env, stats in simulated.items():
        outside = [n for n, s, lo, hi in zip(STATISTICS, stats, low, high) if not lo <= s <= hi]
        assert not outside, f'{env}: outside the real KITTI span on {outside}'
