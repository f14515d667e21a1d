"""
The thread pool of numpy's BLAS in a detector process and its children.

OpenBLAS (numpy's PyPI wheels) starts one thread per core for its larger products, and after
each call those threads stay busy-waiting for a while before they sleep. On a machine with
few cores they take the cores from whatever runs next: small_gicp's OpenMP threads in a
verification, kiss-icp's TBB ones, torch, the other node. On the 2-core test machine one
matrix-vector product of the descriptor stage (5,000 x 256) right before a yaw-seeded ICP of
KITTI 00 made the ICP take 103-118 ms instead of 54-61. Every product the detector computes
is small (the descriptor shortlist of 5,000 rows takes well under a millisecond on one
thread), so one BLAS thread costs it nothing. ``threadpoolctl`` sets the limit at run time,
after numpy is loaded, for whichever BLAS it is.
"""

import numpy  # noqa: F401 (its BLAS is loaded, so that the limit reaches it)
import threadpoolctl


def limit_blas(threads: int) -> None:
    """Let numpy's BLAS use at most ``threads`` threads in this process; 0 leaves it as is."""
    if threads:
        threadpoolctl.threadpool_limits(limits=threads, user_api='blas')


def blas_threads() -> list[int]:
    """Return the thread count of each BLAS library loaded in this process."""
    return [pool['num_threads'] for pool in threadpoolctl.threadpool_info()
            if pool['user_api'] == 'blas']
