"""
The C heap of a long-running process: what malloc holds in use; its free pages given back.

glibc keeps freed memory in its arenas (one per thread that allocates) for reuse; with
temporaries of many sizes, allocated by several threads, the free holes add up and the
resident memory creeps up although nothing leaks. ``trim`` (``malloc_trim(0)``) returns the
free pages of every arena to the system (``Trimmer``: at most once a period); ``in_use_mb``
(``mallinfo2``) says how much the process really holds, so that a leak can be told from
retained free memory. Elsewhere than glibc both are no-ops (False, NaN).
"""

import ctypes
import ctypes.util
import sys
import time


class _Mallinfo2(ctypes.Structure):
    _fields_ = [(name, ctypes.c_size_t) for name in (
        'arena', 'ordblks', 'smblks', 'hblks', 'hblkhd', 'usmblks', 'fsmblks', 'uordblks',
        'fordblks', 'keepcost')]


def _glibc():
    if not sys.platform.startswith('linux'):
        return None
    try:
        libc = ctypes.CDLL(ctypes.util.find_library('c') or 'libc.so.6')
        libc.malloc_trim.argtypes, libc.malloc_trim.restype = [ctypes.c_size_t], ctypes.c_int
    except (OSError, AttributeError):  # not glibc (musl)
        return None
    if hasattr(libc, 'mallinfo2'):  # glibc >= 2.33
        libc.mallinfo2.restype = _Mallinfo2
    return libc


_LIBC = _glibc()


def trim() -> bool:
    """Give the free pages of all malloc arenas back to the system; whether any were."""
    return bool(_LIBC.malloc_trim(0)) if _LIBC is not None else False


class Trimmer:
    """``trim`` at most once every ``period_s`` seconds (0: at every call, inf: never)."""

    def __init__(self, period_s: float):
        self.period_s = float(period_s)
        self._last = time.monotonic()

    def maybe(self) -> bool:
        """Trim when the period has passed since the last trim; whether it did."""
        now = time.monotonic()
        if now - self._last < self.period_s:
            return False
        self._last = now
        trim()
        return True


def in_use_mb() -> float:
    """C heap in use (MB): allocated chunks in all arenas plus mmap-ed blocks; NaN off glibc."""
    if _LIBC is None or not hasattr(_LIBC, 'mallinfo2'):
        return float('nan')
    info = _LIBC.mallinfo2()
    return round((info.uordblks + info.hblkhd) / 2 ** 20, 1)
