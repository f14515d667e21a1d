"""
Detector speed at the sensor rate: intake and search latency on a 10 Hz replay.

The 10 real KITTI 00 scans (~124k points each) are replayed forth and back (0-9, 9-0, ...),
so that after the first 100 scans (exclude_recent) every query has revisits to score and
verify, with the node's defaults otherwise (KISS-ICP odometry, position gate, top_k 10). Two
variants: in-process (the node's intake + QueueWorker, no DDS) and the node over DDS.
Targets: intake <= 50 ms median, search <= 500 ms p95, no scan dropped at 1x.
Run: ``pytest -m benchmark -s test/test_benchmark_detector.py``.
"""

import signal
import time
from types import SimpleNamespace

import numpy as np
from overlapnet_ros.core.detection.detector import DetectorConfig, LoopDetector
from overlapnet_ros.core.detection.worker import QueueWorker
from overlapnet_ros.core.images.pointcloud import decode_fields, encode_xyzi
from overlapnet_ros.core.network.checkpoint import (default_weights_path, load_checkpoint,
                                                    save_checkpoint)
from overlapnet_ros.core.network.model import OverlapNet
from overlapnet_ros.data.scan_files import read_scan
from overlapnet_ros.ros.detector_messages import LatencyWindow
from overlapnet_ros.ros.detector_node import Intake
import pytest
from test_detector_node import cloud_message, Listener, ros, spin_until, start_node, stop, T0
import torch

N_SCANS = 200
RATE_HZ = 10.0
TARGET_INTAKE_P50_MS, TARGET_SEARCH_P95_MS = 50.0, 500.0

__all__ = ['ros']  # the fixture, imported for the DDS variant


def ping_pong(n):
    """Scan order 0..9, 9..0, 0..9, ... of length n."""
    one = list(range(10)) + list(range(9, -1, -1))
    return (one * (n // len(one) + 1))[:n]


def model():
    """Return the shipped model if trained, else random weights (the cost is the same)."""
    if default_weights_path().is_file():
        return load_checkpoint(default_weights_path()), 'default model'
    torch.manual_seed(0)
    return OverlapNet(), 'random weights (default model not trained yet)'


def report(name, intake, search, dropped, extra=''):
    i, s = intake.percentiles(), search.percentiles()
    print(f'\n{name}: intake p50 {i["p50"]:.1f} / p95 {i["p95"]:.1f} / max {i["max"]:.1f} ms; '
          f'search p50 {s["p50"]:.1f} / p95 {s["p95"]:.1f} / max {s["max"]:.1f} ms; '
          f'{dropped} dropped{extra}')
    return i, s


@pytest.mark.benchmark
def test_in_process_intake_and_search_keep_up_at_10_hz(kitti_dir):
    scans = [read_scan(p) for p in sorted((kitti_dir / 'velodyne').glob('*.bin'))]
    encoded = [SimpleNamespace(**encode_xyzi(s)) for s in scans]
    net, which = model()
    detector = LoopDetector(DetectorConfig(threads=1), model=net)  # the node's default
    intake, search = LatencyWindow(), LatencyWindow()
    stages = {k: LatencyWindow() for k in ('odometry', 'heads', 'verify')}
    loops, gated, revisits = [], [], LatencyWindow()

    def process(item):
        start = time.perf_counter()
        result = detector.search(item.scan)
        search.add(1e3 * (time.perf_counter() - start))
        if item.scan.index >= 100:  # past exclude_recent: every scan is a revisit
            revisits.add(1e3 * (time.perf_counter() - start))
        for key, window in stages.items():
            window.add(result.timings_ms[key])
        gated.append(result.n_gated)
        loops.append(result.loop is not None)

    worker = QueueWorker(process, queue_size=5)
    start = time.perf_counter()
    late = 0
    for k, scan_id in enumerate(ping_pong(N_SCANS)):
        due = start + k / RATE_HZ
        late += time.perf_counter() > due + 1.0 / RATE_HZ
        time.sleep(max(0.0, due - time.perf_counter()))
        tick = time.perf_counter()
        m = encoded[scan_id]
        cloud = decode_fields(m.fields, m.data, m.height, m.width, m.point_step, m.row_step)
        scan = detector.embed(cloud.points, T0 + k / RATE_HZ)
        intake_ms = 1e3 * (time.perf_counter() - tick)
        intake.add(intake_ms)
        worker.submit(Intake(scan, 'velodyne', tick, intake_ms))
    while not worker.idle():
        time.sleep(0.01)
    worker.stop()
    stage_text = ', '.join(f'{k} p50 {w.percentiles()["p50"]:.0f} / max '
                           f'{w.percentiles()["max"]:.0f} ms' for k, w in stages.items())
    i, s = report(f'in-process, {N_SCANS} KITTI scans at {RATE_HZ:g} Hz, top_k 10, {which}',
                  intake, search, worker.dropped,
                  f'; {late} ticks late; after scan 100: search p50 '
                  f'{revisits.percentiles()["p50"]:.0f} ms, {np.mean(gated[100:]):.1f} '
                  f'candidates gated on average; {sum(loops)} loops; {stage_text}')
    assert worker.processed == N_SCANS - worker.dropped
    assert worker.dropped == 0
    assert i['p50'] <= TARGET_INTAKE_P50_MS
    assert s['p95'] <= TARGET_SEARCH_P95_MS


@pytest.mark.benchmark
def test_node_over_dds_keeps_up_at_10_hz(ros, tmp_path, kitti_dir):
    scans = [read_scan(p) for p in sorted((kitti_dir / 'velodyne').glob('*.bin'))]
    weights = default_weights_path()
    if not weights.is_file():
        torch.manual_seed(0)
        weights = save_checkpoint(tmp_path / 'random.pt', OverlapNet())
    node, executor = ros
    log_path = tmp_path / 'node.log'
    process = start_node(log_path, f'weights:={weights}', 'cloud_reliability:=reliable',
                         'diagnostics_period_s:=0.5')
    try:
        io = Listener(node)
        io.wait_ready(executor, process)
        messages = [cloud_message(scans[s], T0 + k / RATE_HZ)
                    for k, s in enumerate(ping_pong(N_SCANS))]
        start = time.perf_counter()
        for k, msg in enumerate(messages):
            spin_until(executor, lambda: time.perf_counter() >= start + k / RATE_HZ, 5,
                       'the next tick')
            io.cloud_pub.publish(msg)
        settle = time.monotonic() + 2.0  # what DDS delivers arrives within this
        spin_until(executor, lambda: time.monotonic() > settle, 5, 'the last clouds')
        spin_until(executor, lambda: io.count('scans_searched') + io.count(
            'scans_dropped_load') == io.count('scans_received')
            and io.values()['queue_length'] == '0', 120, 'the search to finish', process)
        values = io.values()
        code, log = stop(process, log_path, signal.SIGINT)
    finally:
        if process.poll() is None:
            process.kill()
    assert code == 0, log
    v = SimpleNamespace(**values)
    print(f'\nnode over DDS, {N_SCANS} KITTI scans at {RATE_HZ:g} Hz: intake p50 '
          f'{v.intake_ms_p50} / p95 {v.intake_ms_p95} / max {v.intake_ms_max} ms; search p50 '
          f'{v.search_ms_p50} / p95 {v.search_ms_p95} / max {v.search_ms_max} ms; queue wait '
          f'p95 {v.queue_wait_ms_p95} ms; received {v.scans_received} (missed upstream, '
          f'from stamp gaps: {v.scans_missed_upstream}), dropped {v.scans_dropped_load}, '
          f'loops {v.loops_published}')
    assert values['scans_received'] == str(N_SCANS)
    assert values['scans_dropped_load'] == '0'
    assert float(values['intake_ms_p50']) <= TARGET_INTAKE_P50_MS
    assert float(values['search_ms_p95']) <= TARGET_SEARCH_P95_MS
