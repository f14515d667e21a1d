"""
The C heap of a long-running process: free pages given back, memory in use read.

A heap fragmented as a busy node fragments it (temporaries of many sizes, a few small
arrays that live on between them) keeps its freed memory resident; ``heap.trim`` gives it
back, in the process itself and in a ``Remote`` worker process between requests.
"""

import math
import subprocess
import sys
import time

import numpy as np
from overlapnet_ros.core.detection import heap
from overlapnet_ros.core.detection.remote import Remote
from overlapnet_ros.ros.detector_messages import resident_mb
import pytest

pytestmark = pytest.mark.skipif(not sys.platform.startswith('linux'), reason='glibc malloc')


class Fragmenter:
    """Worker-process target: fragments its heap by ~``mb`` MB and frees it."""

    def __init__(self):
        self.keep = []

    def fragment(self, mb: int) -> float:
        """Allocate temporaries of 8-240 kB (1 in 10 followed by a keeper), free them; RSS."""
        np.ones(2_000_000)  # a freed 16 MB block: malloc then keeps smaller ones in its heap
        rng = np.random.default_rng(0)
        temporaries = []
        while sum(t.nbytes for t in temporaries) < mb * 2 ** 20:
            temporaries.append(np.ones(int(rng.integers(1_000, 30_000))))
            if len(temporaries) % 10 == 0:
                self.keep.append(np.ones(10))
        del temporaries
        return resident_mb()

    def resident(self) -> float:
        """Return the resident memory now (MB)."""
        return resident_mb()


def test_trim_gives_a_fragmented_heap_back():
    code = ('from test_heap import Fragmenter\n'
            'from overlapnet_ros.core.detection import heap\n'
            'from overlapnet_ros.ros.detector_messages import resident_mb\n'
            'before = Fragmenter().fragment(400)\n'
            'print(before, heap.trim(), resident_mb())\n')
    out = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True,
                         check=True, cwd=__file__.rsplit('/', 1)[0]).stdout.split()
    before, trimmed, after = float(out[0]), out[1], float(out[2])
    assert before > 400  # the freed temporaries stayed resident
    assert trimmed == 'True' and after < before - 300


def test_in_use_counts_what_is_held():
    first = heap.in_use_mb()
    held = np.ones(50 * 2 ** 17)  # 50 MB
    assert heap.in_use_mb() - first == pytest.approx(50, abs=5)
    del held
    assert heap.in_use_mb() - first < 5


def test_a_worker_process_trims_between_requests():
    never = Remote('test_heap:Fragmenter', name='untrimmed', trim_period_s=math.inf)
    often = Remote('test_heap:Fragmenter', name='trimmed', trim_period_s=0.0)
    try:
        assert never.call('fragment', 300) > 300 and often.call('fragment', 300) > 300
        time.sleep(1.0)  # the trimmed one gives its free pages back while no request waits
        untrimmed = never.call('resident')
        assert untrimmed > 300 and often.call('resident') < untrimmed - 200
    finally:
        never.close()
        often.close()


def test_the_trimmer_trims_at_most_once_a_period(monkeypatch):
    clock, trims = [100.0], []
    monkeypatch.setattr(heap.time, 'monotonic', lambda: clock[0])
    monkeypatch.setattr(heap, 'trim', lambda: trims.append(clock[0]))
    every_10s, never, always = heap.Trimmer(10.0), heap.Trimmer(math.inf), heap.Trimmer(0.0)
    for t in np.arange(100.0, 131.0, 0.5):  # 30 s of calls, two a second
        clock[0] = t
        every_10s.maybe()
        never.maybe()
    assert trims == [110.0, 120.0, 130.0]
    assert always.maybe() and always.maybe() and len(trims) == 5
