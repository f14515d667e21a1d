"""
What may enter the odometry and the feature cache: scan stamps in order, plausible motion.

``StampGuard`` refuses a scan stamped at or before the last accepted one (a duplicate, a
late or replayed message) and a scan stamped far ahead of it (a clock glitch, a corrupt
header): one far-future stamp, once accepted, would shut out every later scan. A jump is
taken only when ``confirm`` scans in a row, in order and close together, agree on the new
time line (a sensor restarted, a bag paused). ``ScanRefused`` says why, by kind, so that a
node counts each kind apart from malformed clouds.
"""

import math


class ScanRefused(ValueError):
    """A scan kept out of the odometry and the cache; ``kind`` names the reason."""

    def __init__(self, kind: str, message: str):
        super().__init__(message)
        self.kind = kind


class StampGuard:
    """Accept increasing stamps; a jump beyond ``max_jump_s`` only once ``confirm`` agree."""

    def __init__(self, max_jump_s: float = 600.0, confirm: int = 3):
        self.max_jump_s, self.confirm = max_jump_s, confirm
        self.last = -math.inf  # the last accepted stamp
        self._ahead: list[float] = []  # stamps of a jump waiting for confirmation
        self.timeline_changes = 0

    def check(self, stamp: float):
        """Accept ``stamp`` (s) or raise ScanRefused ('bad_stamp', 'stale_stamp', 'stamp_jump')."""
        if not math.isfinite(stamp):
            raise ScanRefused('bad_stamp', f'stamp {stamp} is not a finite time')
        if stamp <= self.last:
            raise ScanRefused('stale_stamp', f'stamp {stamp:.6f} s is not after the last '
                              f'accepted scan ({self.last:.6f} s): duplicate or out of order')
        if self.last == -math.inf or stamp - self.last <= self.max_jump_s:
            self.last, self._ahead = stamp, []
            return
        if self._ahead and 0 < stamp - self._ahead[-1] <= self.max_jump_s:
            self._ahead.append(stamp)
        else:
            self._ahead = [stamp]
        if len(self._ahead) >= self.confirm:  # a new time line: take it
            self.last, self._ahead = stamp, []
            self.timeline_changes += 1
            return
        raise ScanRefused('stamp_jump', f'stamp {stamp:.3f} s is {stamp - self.last:.1f} s '
                          f'after the last accepted scan (max_stamp_jump_s {self.max_jump_s:g}); '
                          f'taken as a new time line after {self.confirm} such scans in a row')
