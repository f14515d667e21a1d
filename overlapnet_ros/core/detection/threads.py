"""
The thread pools of numpy's BLAS and of OpenMP in a detector process and its children.

OpenBLAS (numpy's PyPI wheels) starts one thread per core for its larger products, and after
each call those threads stay busy-waiting for a while before they sleep. On a machine with
few cores they take the cores from whatever runs next: small_gicp's OpenMP threads in a
verification, kiss-icp's TBB ones, torch, the other node. On the 2-core test machine one
matrix-vector product of the descriptor stage (5,000 x 256) right before a yaw-seeded ICP of
KITTI 00 made the ICP take 103-118 ms instead of 54-61. Every product the detector computes
is small (the descriptor shortlist of 5,000 rows takes well under a millisecond on one
thread), so one BLAS thread costs it nothing. ``threadpoolctl`` sets the limit at run time,
after numpy is loaded, for whichever BLAS it is.

OpenMP (small_gicp's VGICP in the verification process) has the same habit: each of its
threads spins after a parallel region, and a region waits for its slowest thread. Beside
the odometry and the intake on 2 cores, one of the two threads is often descheduled, and
the other spins on. Worker processes therefore start with ``OMP_WAIT_POLICY=PASSIVE``
(``worker_environment``), read by each OpenMP runtime when it loads: idle threads sleep at
once. In the demo at 1.0x (README) a followed loop's search then took p50 90 instead of
201 ms, and 1,040 instead of 847 of the 1,088 scans were searched.
"""

from contextlib import contextmanager
import os

import numpy  # noqa: F401 (its BLAS is loaded, so that the limit reaches it)
import threadpoolctl

# What a worker process starts with, unless the user's environment already sets it.
WORKER_ENVIRONMENT = {'OMP_WAIT_POLICY': 'PASSIVE'}


def limit_blas(threads: int) -> None:
    """Let numpy's BLAS use at most ``threads`` threads in this process; 0 leaves it as is."""
    if threads:
        threadpoolctl.threadpool_limits(limits=threads, user_api='blas')


def blas_threads() -> list[int]:
    """Return the thread count of each BLAS library loaded in this process."""
    return [pool['num_threads'] for pool in threadpoolctl.threadpool_info()
            if pool['user_api'] == 'blas']


@contextmanager
def worker_environment():
    """Set ``WORKER_ENVIRONMENT`` (where unset) while a child process starts; then restore."""
    added = {key: value for key, value in WORKER_ENVIRONMENT.items() if key not in os.environ}
    os.environ.update(added)
    try:
        yield
    finally:
        for key in added:
            os.environ.pop(key, None)
