"""``core.detection.worker.QueueWorker``: order kept, drops counted by policy, clean stop."""

import threading
import time

from overlapnet_ros.core.detection.worker import QueueWorker
import pytest


def wait_for(condition, timeout_s=10.0, what='the worker'):
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            pytest.fail(f'timed out after {timeout_s} s waiting for {what}')
        time.sleep(0.001)


class Held:
    """A ``process`` that blocks on each item until released; records what ran."""

    def __init__(self):
        self.gate, self.started, self.done = threading.Event(), threading.Event(), []

    def __call__(self, item):
        self.started.set()
        assert self.gate.wait(10), 'never released'
        if item == 'bad':
            raise RuntimeError('broken scan')
        self.done.append(item)


def holding(worker, held, item):
    """Submit ``item`` and wait until the worker has taken it (the queue is empty again)."""
    held.started.clear()
    assert worker.submit(item)
    wait_for(lambda: held.started.is_set() and len(worker) == 0, what='the first item')


def test_items_are_processed_in_submission_order():
    done = []
    worker = QueueWorker(done.append, queue_size=1000)
    for k in range(500):
        assert worker.submit(k)
    wait_for(worker.idle, what='500 items')
    assert done == list(range(500))
    assert (worker.processed, worker.dropped, worker.errors) == (500, 0, 0)
    assert worker.stop() == 0 and not worker.alive()


def test_drop_oldest_keeps_the_newest_and_counts_every_drop():
    held = Held()
    worker = QueueWorker(held, queue_size=3, drop_policy='drop_oldest')
    holding(worker, held, 0)  # in process: the queue itself is empty
    accepted = [worker.submit(k) for k in range(1, 9)]  # 8 into a queue of 3
    assert accepted == [True] * 3 + [False] * 5
    assert worker.dropped == 5 and len(worker) == 3
    held.gate.set()
    wait_for(worker.idle)
    assert held.done == [0, 6, 7, 8]  # the oldest waiting were dropped, order kept
    assert worker.processed == 4 and worker.errors == 0
    assert worker.stop() == 0


def test_drop_newest_keeps_the_oldest_and_counts_every_refusal():
    held = Held()
    worker = QueueWorker(held, queue_size=2, drop_policy='drop_newest')
    holding(worker, held, 0)
    assert [worker.submit(k) for k in range(1, 6)] == [True, True, False, False, False]
    assert worker.dropped == 3 and len(worker) == 2
    held.gate.set()
    wait_for(worker.idle)
    assert held.done == [0, 1, 2]
    assert worker.stop() == 0


def test_thin_spreads_the_drops_so_that_no_two_neighbours_are_lost():
    """The odometry's queue: a burst into a full queue loses single items, never a run."""
    held = Held()
    worker = QueueWorker(held, queue_size=10, drop_policy='thin')
    holding(worker, held, 0)
    accepted = [worker.submit(k) for k in range(1, 16)]  # 15 into a queue of 10
    assert accepted == [True] * 10 + [False] * 5 and worker.dropped == 5
    held.gate.set()
    wait_for(worker.idle)
    assert held.done[:2] == [0, 1] and held.done[-1] == 15  # oldest and newest kept
    assert len(held.done) == 11
    assert max(b - a for a, b in zip(held.done, held.done[1:])) == 2  # gaps of one item


def test_an_error_is_counted_and_reported_and_the_thread_goes_on():
    held, errors = Held(), []
    held.gate.set()
    worker = QueueWorker(held, queue_size=10, on_error=errors.append)
    for item in (1, 'bad', 3):
        worker.submit(item)
    wait_for(lambda: worker.idle() and worker.processed + worker.errors == 3)
    assert held.done == [1, 3]
    assert (worker.processed, worker.errors) == (2, 1)
    assert [str(e) for e in errors] == ['broken scan']
    assert worker.stop() == 0


def test_stop_finishes_the_current_item_and_discards_the_waiting_ones():
    held = Held()
    worker = QueueWorker(held, queue_size=5)
    holding(worker, held, 'current')
    for k in range(3):
        worker.submit(k)
    stopped = []
    stopper = threading.Thread(target=lambda: stopped.append(worker.stop(timeout_s=10)))
    stopper.start()
    wait_for(lambda: len(worker) == 0, what='the queue to be cleared')
    assert worker.alive()  # still inside 'current'
    held.gate.set()
    stopper.join(10)
    assert stopped == [3] and not worker.alive()
    assert held.done == ['current'] and worker.processed == 1


def test_stop_of_an_idle_worker_ends_its_thread_at_once():
    worker = QueueWorker(lambda item: None, queue_size=1)
    start = time.monotonic()
    assert worker.stop(timeout_s=5) == 0
    assert not worker.alive() and time.monotonic() - start < 1.0


def test_ready_is_polled_up_to_wait_s_before_an_item_runs():
    done, ready_after = [], time.monotonic() + 0.2

    def ready(item):  # e.g. odometry has reached the scan's stamp
        return time.monotonic() > ready_after

    worker = QueueWorker(done.append, queue_size=5, ready=ready, wait_s=5.0)
    worker.submit('waits')
    wait_for(worker.idle)
    assert done == ['waits'] and time.monotonic() >= ready_after
    never = QueueWorker(done.append, queue_size=5, ready=lambda item: False, wait_s=0.05)
    never.submit('late')
    wait_for(never.idle)  # not ready in time: processed anyway once wait_s is over
    assert done == ['waits', 'late']
    assert worker.stop() == 0 and never.stop() == 0


@pytest.mark.parametrize('kwargs, message', [
    ({'queue_size': 0}, 'queue_size must be >= 1'),
    ({'queue_size': 1, 'drop_policy': 'drop_random'}, 'drop_policy must be one of'),
])
def test_bad_settings_are_refused(kwargs, message):
    with pytest.raises(ValueError, match=message):
        QueueWorker(lambda item: None, **kwargs)
