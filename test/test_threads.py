"""
numpy's BLAS on one thread in the detector, the pose graph and their worker processes.

Worker processes also start with OpenMP's idle threads waiting passively, unless the user's
environment says otherwise; the parent's environment is left as it was.

Its idle threads spin after each product and took the cores from the registration (see
``core.detection.threads``). The machine's own default (one thread per core) is forced to
two here with OPENBLAS_NUM_THREADS, so that each limit is seen on a one-core machine too.
"""

import os
import subprocess
import sys

from overlapnet_ros.core.detection.remote import Remote
from overlapnet_ros.core.detection.threads import blas_threads
import pytest


class BlasProbe:
    """Worker-process target: says the thread count of its BLAS."""

    def threads(self) -> list[int]:
        """Return the thread count of each BLAS library in the worker."""
        return blas_threads()

    def environment(self, key: str) -> str | None:
        """Return the worker's environment variable ``key``."""
        return os.environ.get(key)


def _run(code: str) -> list[str]:
    env = {**os.environ, 'OPENBLAS_NUM_THREADS': '2'}
    out = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True,
                         env=env, timeout=120)
    assert out.returncode == 0, out.stderr
    return out.stdout.split('\n')


def test_the_detector_limits_blas_unless_told_not_to():
    lines = _run(
        'from overlapnet_ros.core.detection.detector import DetectorConfig, LoopDetector\n'
        'from overlapnet_ros.core.detection.threads import blas_threads\n'
        'print(set(blas_threads()))\n'
        "config = {'odometry': {'source': 'none'}}\n"
        "LoopDetector(DetectorConfig.model_validate({**config, 'blas_threads': 0}))\n"
        'print(set(blas_threads()))\n'
        'LoopDetector(DetectorConfig.model_validate(config))\n'
        'print(set(blas_threads()))\n')
    assert lines[:3] == ['{2}', '{2}', '{1}']  # 0 leaves the library's default (numpy, scipy)


def test_the_pose_graph_node_limits_blas():
    lines = _run(
        'import rclpy\n'
        'from overlapnet_ros.ros.pose_graph_node import PoseGraphNode\n'
        'from overlapnet_ros.core.detection.threads import blas_threads\n'
        'rclpy.init()\n'
        'print(set(blas_threads()))\n'
        'node = PoseGraphNode()\n'
        'print(set(blas_threads()))\n'
        'node.destroy_node()\n'
        'rclpy.shutdown()\n')
    assert lines[:2] == ['{2}', '{1}']


def test_a_worker_process_runs_blas_on_one_thread(monkeypatch):
    monkeypatch.setenv('OPENBLAS_NUM_THREADS', '2')  # what the spawned child starts with
    worker = Remote('test_threads:BlasProbe', name='probe')
    try:
        assert set(worker.call('threads')) == {1}
    finally:
        worker.close()


@pytest.mark.parametrize('user, seen', [(None, 'PASSIVE'), ('ACTIVE', 'ACTIVE')])
def test_a_worker_process_starts_with_passive_openmp_threads(monkeypatch, user, seen):
    if user is None:
        monkeypatch.delenv('OMP_WAIT_POLICY', raising=False)
    else:  # the user's choice wins
        monkeypatch.setenv('OMP_WAIT_POLICY', user)
    worker = Remote('test_threads:BlasProbe', name='probe')
    try:
        assert worker.call('environment', 'OMP_WAIT_POLICY') == seen
        assert os.environ.get('OMP_WAIT_POLICY') == user  # the parent's own is unchanged
    finally:
        worker.close()
