"""
KISS-ICP in a worker process, so that its registration does not hold this process's GIL.

kiss-icp's bindings keep the GIL while they register a scan (60-110 ms on a KITTI scan), and
so stall the node's intake and search threads. ``ProcessOdometry`` runs ``KissOdometry`` in
a child process (spawned: forking a process with DDS threads is unsafe) and forwards each
``update`` over a pipe; the caller blocks in ``recv``, which releases the GIL. Same
interface and results as ``KissOdometry`` (the child runs exactly it).
"""

import multiprocessing

import numpy as np
from overlapnet_ros.core.detection.odometry.config import OdometryConfig


def _serve(connection, config_json: str):
    """Child: build KissOdometry, then answer (points, stamp, times) with estimates."""
    try:
        from overlapnet_ros.core.detection.odometry.kiss import KissOdometry
        odometry = KissOdometry(OdometryConfig.model_validate_json(config_json))
        connection.send(('ready', None))
    except Exception as error:  # a bad configuration: say so to the parent
        connection.send(('error', f'{type(error).__name__}: {error}'))
        return
    while True:
        try:
            request = connection.recv()
        except EOFError:  # the parent went away
            return
        if request is None:
            return
        try:
            connection.send(('ok', odometry.update(*request)))
        except Exception as error:  # one scan failed; the chain stays as it was
            connection.send(('error', f'{type(error).__name__}: {error}'))


class ProcessOdometry:
    """``KissOdometry`` in a child process; ``update`` blocks (GIL released) until it answers."""

    def __init__(self, config: OdometryConfig, start_timeout_s: float = 60.0):
        self.config = config
        context = multiprocessing.get_context('spawn')
        self._connection, child = context.Pipe()
        self._process = context.Process(target=_serve, name='kiss_icp_odometry', daemon=True,
                                        args=(child, config.model_dump_json()))
        self._process.start()
        child.close()
        if not self._connection.poll(start_timeout_s):
            self.close()
            raise RuntimeError(f'the odometry process did not start in {start_timeout_s} s')
        try:
            kind, message = self._connection.recv()
        except EOFError:
            self.close()
            raise RuntimeError('the odometry process exited at start (spawned processes re-run '
                               "the main module: does it lack an `if __name__ == '__main__'` "
                               'guard?)') from None
        if kind != 'ready':
            self.close()
            raise ValueError(f'odometry process: {message}')

    def update(self, points_xyz: np.ndarray, stamp: float, point_times=None):
        """Register one scan in the child; returns its OdometryEstimate (or raises its error)."""
        points = np.ascontiguousarray(np.asarray(points_xyz)[:, :3], dtype=np.float32)
        self._connection.send((points, float(stamp), point_times))
        kind, value = self._connection.recv()
        if kind == 'error':
            raise RuntimeError(f'odometry process: {value}')
        return value

    def close(self):
        """Stop the child (idempotent)."""
        if self._process.is_alive():
            try:
                self._connection.send(None)
            except (BrokenPipeError, OSError):
                pass
            self._process.join(5.0)
            if self._process.is_alive():
                self._process.kill()
        self._connection.close()

    def __del__(self):
        try:
            self.close()
        except Exception:
            pass
