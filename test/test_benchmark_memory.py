"""
Memory of the detector: bytes per cached scan, and the peak RSS of a KITTI 00-long run.

Two measurements, before (float16 embeddings, 0.25 m float32 clouds, every scan cached) and
after (the defaults: uint8 embeddings, 0.75 m float16 clouds, a scan per metre or 10 deg):

- bytes per cached scan, embedding, stored cloud and row metadata apart, on the real KITTI
  scans (00: 0-9, 01-10: 0, 5, 9) and on simulated ones (``town`` and ``open``), for the
  shipped network's embedding and for the circular one's (128 x 450);
- peak RSS of ``LoopDetector`` with the default config (threads 1, as the node) over one
  simulated drive as long as KITTI 00 (4,541 scans: the default route four times round in
  one town, its loops revisited again and again), in a fresh process, sampled every 100
  scans, with the C heap really in use beside the RSS (``heap.in_use_mb``: a leak raises
  both, free memory that the allocator keeps only the RSS). ``OVERLAPNET_MEMORY_SCANS``
  shortens the drive; the RSS growth per scan over the second half of a shorter run is then
  extrapolated to 4,541 scans.

Run: ``pytest -m benchmark -s test/test_benchmark_memory.py``.
"""

import json
import os
from pathlib import Path
import subprocess
import sys
import time

import numpy as np
import pytest

KITTI_00_SCANS = 4541
TARGET_BYTES_PER_SCAN, TARGET_PEAK_RSS_MB = 120_000, 1000.0
WIDTHS = {'shipped (paper, 128 x 360)': (128, 360), 'circular (128 x 450)': (128, 450)}


def long_drive(n_scans: int):
    """Return the config of the default route driven four times (5,887 scans), cut to n."""
    from overlapnet_ros.data.route import DEFAULT_LANES, DEFAULT_WAYPOINTS, RouteConfig
    from overlapnet_ros.data.simulator import SimulatorConfig
    waypoints, lanes = list(DEFAULT_WAYPOINTS), list(DEFAULT_LANES)
    for _ in range(3):  # back to the start through the outskirts, no U-turn: (2,1)->(0,1)
        waypoints += [(1, 1), (1, 0), (0, 0), (0, 1)] + list(DEFAULT_WAYPOINTS[1:])
        lanes += [0, 0, 0, 0] + list(DEFAULT_LANES)
    return SimulatorConfig(seed=0, n_scans=n_scans,
                           route=RouteConfig(waypoints=waypoints, lanes=lanes))


def _status_mb() -> dict:
    """Read VmRSS and VmHWM (peak) of this process, MB."""
    values = {}
    for line in Path('/proc/self/status').read_text().splitlines():
        key, _, rest = line.partition(':')
        if key in ('VmRSS', 'VmHWM'):
            values[key] = int(rest.split()[0]) / 1024
    return values


def drive(path: str, n_scans: int):
    """Run the default pipeline over the long drive; append a JSON sample per 100 scans."""
    from overlapnet_ros.core.detection import heap
    from overlapnet_ros.core.detection.detector import DetectorConfig, LoopDetector
    from overlapnet_ros.data.simulator import SimulatedSequence
    sequence = SimulatedSequence(long_drive(n_scans))
    detector = LoopDetector(DetectorConfig(threads=1))
    sequence[0]  # the ray-casting scene is built on first use: part of the baseline
    timings, loops, start = {}, 0, time.perf_counter()
    with open(path, 'w') as out:
        def sample(scans):
            cache = detector.cache
            row = {'scans': scans, **_status_mb(), 'heap_mb': heap.in_use_mb(),
                   'entries': len(cache),
                   'cache_mb': len(cache) * cache.bytes_per_entry / 1e6,
                   'clouds_mb': detector.scans.nbytes / 1e6, 'loops': loops,
                   'elapsed_s': time.perf_counter() - start,
                   'ms': {k: float(np.mean(v)) for k, v in timings.items()}}
            out.write(json.dumps(row) + '\n')
            out.flush()
        sample(0)
        for i in range(len(sequence)):
            tick = time.perf_counter()
            points = sequence[i]
            timings.setdefault('raycast', []).append(1e3 * (time.perf_counter() - tick))
            result = detector.process(points, float(sequence.timestamps[i]))
            loops += result.loop is not None
            for key, value in result.timings_ms.items():
                timings.setdefault(key, []).append(value)
            if (i + 1) % 100 == 0 or i + 1 == len(sequence):
                sample(i + 1)
                timings = {}


def _bytes_rows(scans, verifier_now, verifier_before):
    """(cloud bytes after, cloud bytes before, points after) per scan."""
    return np.array([(verifier_now.prepare_scan(s).nbytes, verifier_before.prepare_scan(s).nbytes,
                      len(verifier_now.prepare_scan(s))) for s in scans])


@pytest.mark.benchmark
def test_benchmark_bytes_per_cached_scan(kitti_dir):
    from overlapnet_ros.core.detection.feature_cache import FeatureCache, FeatureCacheConfig
    from overlapnet_ros.core.detection.verification import VerificationConfig, Verifier
    from overlapnet_ros.data.kitti import KittiSequence
    from overlapnet_ros.data.simulator import parse_simulator_spec, SimulatedSequence
    now = Verifier()
    before = Verifier(VerificationConfig(candidate_voxel_m=0.25, candidate_dtype='float32'))
    sources = {'KITTI 00 (10 scans)': [KittiSequence(kitti_dir)[i] for i in range(10)],
               'KITTI 01-10 (30 scans)': [KittiSequence(kitti_dir.parent / f'{s:02d}')[k]
                                          for s in range(1, 11) for k in range(3)]}
    for spec, stride in (('sim:0', 100), ('sim:open:1', 150)):
        seq = SimulatedSequence(parse_simulator_spec(spec))
        sources[f'{spec} ({len(range(0, len(seq), stride))} scans)'] = [
            seq[i] for i in range(0, len(seq), stride)]
    old_meta = 5 * 8 + 16 * 8 + 36 * 8  # stamp, index, session; pose; covariance
    print(f'\n{"":24s} {"cloud before":>14s} {"cloud after":>14s} | per cached scan, '
          'before -> after (features + metadata + cloud)')
    worst = 0
    for name, scans in sources.items():
        rows = _bytes_rows(scans, now, before)
        cloud, cloud_before, points = rows.mean(0)
        line = f'{name:24s} {cloud_before / 1e3:9.1f} kB   {cloud / 1e3:6.1f} kB   '
        line += f'({points:.0f} points, max {rows[:, 0].max() / 1e3:.1f} kB) |'
        for label, shape in WIDTHS.items():
            after = FeatureCache(shape)
            half = FeatureCache(shape, FeatureCacheConfig(feature_storage='float16'))
            meta = after.bytes_per_entry - after.codec.bytes_per_row
            total = after.bytes_per_entry + rows[:, 0]
            worst = max(worst, total.max()) if name.startswith('KITTI 00') else worst
            line += (f' {label}: {(half.codec.bytes_per_row + old_meta + cloud_before) / 1e3:.0f}'
                     f' -> {after.codec.bytes_per_row / 1e3:.1f} + {meta / 1e3:.2f} + '
                     f'{cloud / 1e3:.1f} = {total.mean() / 1e3:.1f} kB;')
        print(line)
    print(f'worst KITTI 00 scan, circular embedding: {worst / 1e3:.1f} kB '
          f'(target {TARGET_BYTES_PER_SCAN / 1e3:.0f} kB)')
    assert worst <= TARGET_BYTES_PER_SCAN


@pytest.mark.benchmark
@pytest.mark.timeout(4 * 3600)
def test_benchmark_peak_rss_of_a_kitti_00_long_drive(tmp_path):
    n_scans = int(os.environ.get('OVERLAPNET_MEMORY_SCANS', KITTI_00_SCANS))
    samples_path = tmp_path / 'rss.jsonl'
    code = (f'import sys; sys.path.insert(0, {str(Path(__file__).parent)!r}); '
            f'import test_benchmark_memory as b; b.drive({str(samples_path)!r}, {n_scans})')
    subprocess.run([sys.executable, '-c', code], check=True)
    samples = [json.loads(line) for line in samples_path.read_text().splitlines()]
    print(f'\n{"scans":>6s} {"RSS MB":>7s} {"peak MB":>8s} {"heap MB":>7s} {"entries":>7s} '
          f'{"cache MB":>8s} '
          f'{"clouds MB":>9s} {"loops":>5s} {"s":>6s}  ms per scan (last 100)')
    for s in samples[::5] + ([samples[-1]] if (len(samples) - 1) % 5 else []):
        ms = ' '.join(f'{k} {v:.0f}' for k, v in s['ms'].items())
        print(f'{s["scans"]:6d} {s["VmRSS"]:7.0f} {s["VmHWM"]:8.0f} {s["heap_mb"]:7.0f} '
              f'{s["entries"]:7d} '
              f'{s["cache_mb"]:8.1f} {s["clouds_mb"]:9.1f} {s["loops"]:5d} '
              f'{s["elapsed_s"]:6.0f}  {ms}')
    last = samples[-1]
    late = [s for s in samples if s['scans'] >= last['scans'] / 2]
    slope = np.polyfit([s['scans'] for s in late], [s['VmRSS'] for s in late], 1)[0]
    heaps = np.array([s['heap_mb'] for s in late])  # NaN off glibc >= 2.33
    heap_slope = (np.polyfit([s['scans'] for s in late], heaps, 1)[0]
                  if np.isfinite(heaps).all() else float('nan'))
    per_entry = 1e6 * (last['cache_mb'] + last['clouds_mb']) / max(last['entries'], 1)
    peak = last['VmHWM']
    print(f'baseline {samples[0]["VmRSS"]:.0f} MB (model, torch, kiss-icp, simulator scene); '
          f'RSS growth {1e3 * slope:.0f} kB a scan over scans {late[0]["scans"]}-'
          f'{last["scans"]} (C heap in use: {1e3 * heap_slope:.0f} kB a scan); '
          f'{last["entries"]} of {last["scans"]} scans cached, '
          f'{per_entry / 1e3:.1f} kB each (embedding + metadata + cloud); '
          f'peak {peak:.0f} MB after {last["scans"]} scans')
    if last['scans'] < KITTI_00_SCANS:
        growth = max(slope, heap_slope) if np.isfinite(heap_slope) else slope  # RSS is noisy
        peak = max(peak, last['VmRSS'] + growth * (KITTI_00_SCANS - last['scans']))
        print(f'extrapolated to {KITTI_00_SCANS} scans: peak {peak:.0f} MB')
    assert peak <= TARGET_PEAK_RSS_MB


if __name__ == '__main__':
    drive(sys.argv[1], int(sys.argv[2]))
