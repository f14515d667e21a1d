"""
Playback timing of a recorded log: bag time to wall time at a rate, with a clock between.

Pure Python, no rclpy, so that the schedule can be tested with a fake clock. The first
message anchors playback: a message stamped ``t`` is due ``(t - t_first) / rate`` seconds
of wall time after the first one went out. Stamps going backwards are due at once.
"""

import time


class Pacer:
    """
    Wait until each message's moment; optionally tick a clock in between.

    rate: bag seconds per wall second (> 0). clock_hz: wall-time frequency of the clock
    ticks (0: none); a tick reports the bag time now, never above the next message's stamp
    and never below the previous tick, so a clock driven by it only moves forward.
    now/sleep: wall clock in seconds and sleep function (defaults: monotonic, time.sleep).
    """

    def __init__(self, rate: float = 1.0, clock_hz: float = 0.0, now=time.monotonic,
                 sleep=time.sleep):
        if not rate > 0:
            raise ValueError(f'playback rate must be positive, got {rate}')
        if clock_hz < 0:
            raise ValueError(f'clock frequency must be >= 0 Hz, got {clock_hz}')
        self.rate, self.clock_hz = float(rate), float(clock_hz)
        self._now, self._sleep = now, sleep
        self.reset()

    def reset(self) -> None:
        """Forget the anchor: the next message starts playback anew (e.g. a new loop)."""
        self._anchor = None  # (wall seconds, bag ns) of the first message
        self._last_tick_ns = None
        self._next_tick = None

    def wall_of(self, stamp_ns: int) -> float:
        """Return the wall time (seconds) at which a message stamped ``stamp_ns`` is due."""
        wall0, bag0 = self._anchor
        return wall0 + (stamp_ns - bag0) * 1e-9 / self.rate

    def bag_time_ns(self, wall: float) -> int:
        """Return the bag time (ns) that corresponds to wall time ``wall``."""
        wall0, bag0 = self._anchor
        return bag0 + int(round((wall - wall0) * self.rate * 1e9))

    def wait(self, stamp_ns: int, on_tick=None) -> float:
        """
        Sleep until the message stamped ``stamp_ns`` is due, ticking ``on_tick(bag_ns)``.

        Returns how late (seconds) the message is when this returns (>= 0 but for float
        noise, larger when the caller is slower than the rate).
        """
        now = self._now()
        if self._anchor is None:
            self._anchor = (now, int(stamp_ns))
            self._next_tick = now
        due = self.wall_of(stamp_ns)
        ticking = self.clock_hz > 0 and on_tick is not None
        while True:
            if ticking and now >= self._next_tick:
                self._tick(min(self.bag_time_ns(now), int(stamp_ns)), on_tick)
                # Skip missed ticks rather than bursting them after a slow message.
                while self._next_tick <= now:
                    self._next_tick += 1.0 / self.clock_hz
            if now >= due:
                return now - due
            wake = min(due, self._next_tick) if ticking else due
            self._sleep(max(wake - now, 0.0))
            now = self._now()

    def tick_at_stamp(self, stamp_ns: int, on_tick) -> None:
        """Tick the clock to a message's own stamp (just before it is sent)."""
        self._tick(int(stamp_ns), on_tick)

    def _tick(self, bag_ns: int, on_tick) -> None:
        if self._last_tick_ns is not None and bag_ns <= self._last_tick_ns:
            return  # nothing new, or stamps went backwards: hold the clock, never rewind
        self._last_tick_ns = bag_ns
        on_tick(bag_ns)
