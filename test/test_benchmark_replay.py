"""
``overlapnet replay`` timing over real DDS: how far each cloud arrives from its schedule.

The 10 real KITTI 00 scans (~124k points, 2 MB each) replayed at rates 1 and 5 into a
listener in this process; the error of a cloud is its arrival after the first one minus
``(stamp - first stamp) / rate``. Prints numbers; asserts only that every cloud came.
Run: ``pytest -m benchmark -s test/test_benchmark_replay.py``.
"""

import json
import subprocess

import numpy as np
from overlapnet_ros.data.kitti import KittiSequence
from overlapnet_ros.data.rosbag import write_sequence_bag
import pytest
from test_replay import env_for, Listener, replay_command


@pytest.mark.benchmark
@pytest.mark.parametrize('rate,domain_id', [(1.0, 65), (5.0, 66)])
def test_replay_timing_error_on_real_scans(kitti_dir, tmp_path, rate, domain_id, monkeypatch):
    monkeypatch.setenv('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    sequence = KittiSequence(kitti_dir)
    bag = write_sequence_bag(sequence, tmp_path / 'bag', progress=False)
    listener = Listener(domain_id)
    process = subprocess.Popen(
        replay_command(bag, '--rate', rate, '--topics', '/points', '--wait-for-subscribers', 1),
        env=env_for(domain_id), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        listener.spin_while(lambda: process.poll() is None, 120)
        listener.spin_while(lambda: len(listener.clouds) < len(sequence), 5)
    finally:
        if process.poll() is None:
            process.kill()
        out, err = process.communicate(timeout=30)
        listener.close()
    assert process.returncode == 0, err
    assert len(listener.clouds) == len(sequence)
    arrivals = np.array([t for t, _ in listener.clouds])
    stamps = np.array([m.header.stamp.sec + 1e-9 * m.header.stamp.nanosec
                       for _, m in listener.clouds])
    error_ms = 1e3 * ((arrivals - arrivals[0]) - (stamps - stamps[0]) / rate)
    summary = json.loads(out)
    print(f'\nreplay at rate {rate:g}, {len(sequence)} KITTI scans: timing error after the '
          f'first cloud p50 {np.median(np.abs(error_ms)):.1f} ms, max '
          f'{np.abs(error_ms).max():.1f} ms (signed {np.round(error_ms, 1).tolist()}); '
          f"wall {summary['wall_s']:.3f} s for {summary['bag_s']:.3f} s of bag")
