"""
A bounded queue served by one worker thread: the hand-over from intake to the loop search.

The detector node's cloud callback must never wait for the search, and the search must see
the scans in order; ``QueueWorker`` is that hand-over, with no ROS in it. A full queue
drops a scan (the oldest waiting, or the new one) and counts it, so that an overloaded
search sheds load instead of lagging ever further behind.
"""

from collections import deque
import threading
import time

DROP_POLICIES = ('drop_oldest', 'drop_newest', 'thin')


class QueueWorker:
    """
    A thread that runs ``process(item)`` on queued items in order, from a bounded queue.

    ``submit`` never blocks: on a full queue it drops the oldest waiting item (or refuses the
    new one with 'drop_newest', or with 'thin' the waiting item whose loss leaves the
    smallest gap, so that what is lost is spread evenly) and counts it in ``dropped``.
    ``ready(item)``, if given, is polled up to ``wait_s`` before an item is processed.
    Exceptions are counted in ``errors`` and passed to ``on_error``; the thread keeps going.
    ``processed`` counts the items that ran without error.
    """

    def __init__(self, process, queue_size: int, drop_policy: str = 'drop_oldest',
                 ready=None, wait_s: float = 0.0, on_error=None, name: str = 'queue_worker'):
        if queue_size < 1:
            raise ValueError(f'queue_size must be >= 1, got {queue_size}')
        if drop_policy not in DROP_POLICIES:
            raise ValueError(f"drop_policy must be one of {', '.join(DROP_POLICIES)}, "
                             f'got {drop_policy!r}')
        self._process, self._ready, self._wait_s = process, ready, wait_s
        self._on_error = on_error or (lambda error: None)
        self._queue, self._size, self._policy = deque(), queue_size, drop_policy
        self._submitted = 0  # a number per item, in order: where 'thin' loses least
        self._condition = threading.Condition()
        self._stopping = self._busy = False
        self.dropped = self.processed = self.errors = 0
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def __len__(self) -> int:
        """Return the number of items waiting."""
        return len(self._queue)

    def submit(self, item) -> bool:
        """Queue an item; False when the queue was full and an item was dropped."""
        with self._condition:
            full = len(self._queue) >= self._size
            if full:
                self.dropped += 1
                if self._policy == 'drop_newest':
                    return False
                if self._policy == 'thin' and len(self._queue) > 2:
                    del self._queue[self._thinnest()]
                else:
                    self._queue.popleft()
            self._submitted += 1
            self._queue.append((self._submitted, item))
            self._condition.notify()
        return not full

    def _thinnest(self) -> int:
        """Return the waiting item (not the oldest or newest) whose loss leaves the least gap."""
        numbers = [number for number, _ in self._queue]
        gaps = [numbers[i + 1] - numbers[i - 1] for i in range(1, len(numbers) - 1)]
        return 1 + gaps.index(min(gaps))

    def idle(self) -> bool:
        """Whether nothing is queued or being processed."""
        with self._condition:
            return not self._queue and not self._busy

    def alive(self) -> bool:
        """Whether the thread still runs (False once ``stop`` has returned in time)."""
        return self._thread.is_alive()

    def stop(self, timeout_s: float = 30.0) -> int:
        """Finish the current item, discard the waiting ones; returns how many were discarded."""
        with self._condition:
            self._stopping = True
            discarded = len(self._queue)
            self._queue.clear()
            self._condition.notify_all()
        self._thread.join(timeout_s)
        return discarded

    def _run(self):
        while True:
            with self._condition:
                while not self._queue and not self._stopping:
                    self._condition.wait()
                if self._stopping:
                    return
                (_, item), self._busy = self._queue.popleft(), True
            deadline = time.monotonic() + self._wait_s
            while (self._ready is not None and not self._ready(item) and not self._stopping
                   and time.monotonic() < deadline):
                time.sleep(0.005)
            try:
                self._process(item)
                self.processed += 1
            except Exception as error:  # one bad item must not end the thread
                self.errors += 1
                self._on_error(error)
            finally:
                with self._condition:
                    self._busy = False
