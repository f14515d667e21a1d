"""
An object that lives in a spawned child process: the node's registrations, off its GIL.

kiss-icp's bindings keep the GIL while they register (odometry 50-110 ms a scan, a loop
verification 100-500 ms), and so stall the node's other threads. ``Remote`` builds an object
in a child process (spawned: forking a process with DDS threads is unsafe) and forwards
method calls over a pipe; the caller blocks in ``recv``, which releases the GIL. Results,
arguments and errors travel by pickle; an exception in the child is raised in the caller as
a RuntimeError carrying its message, and the child goes on. Between requests, at most every
``trim_period_s``, the child gives its C heap's free pages back (``heap.trim``): KISS-ICP's
voxel map and the verification's temporaries otherwise keep the memory they once peaked at.
The child's numpy BLAS runs on one thread (``threads.limit_blas``), and its OpenMP threads
wait passively (``threads.worker_environment``): spinning idle threads would compete with
the registration's own threads.
"""

import importlib
import multiprocessing
import os

from overlapnet_ros.core.detection import heap, threads

TRIM_PERIOD_S = 10.0  # the default; the node's own heap: heap_trim_period_s


def _serve(connection, factory: str, args: tuple, niceness: int = 0,
           trim_period_s: float = TRIM_PERIOD_S):
    """Child: build ``factory(*args)``, then answer (method, args) requests until None."""
    try:
        if niceness:
            os.nice(niceness)
        module, name = factory.split(':')
        target = getattr(importlib.import_module(module), name)(*args)
        threads.limit_blas(1)  # after the target's imports: every BLAS they loaded (scipy's)
        connection.send(('ready', None))
    except Exception as error:  # a bad configuration: say so to the parent
        connection.send(('error', f'{type(error).__name__}: {error}'))
        return
    trimmer = heap.Trimmer(trim_period_s)
    while True:
        if not connection.poll():  # while no request waits
            trimmer.maybe()
        try:
            request = connection.recv()
        except EOFError:  # the parent went away
            return
        if request is None:
            return
        method, call_args = request
        try:
            connection.send(('ok', getattr(target, method)(*call_args)))
        except Exception as error:
            connection.send(('error', f'{type(error).__name__}: {error}'))


class Remote:
    """``factory(*args)`` ('module:callable') built in a child process; ``call`` its methods."""

    def __init__(self, factory: str, args: tuple = (), name: str = 'remote',
                 start_timeout_s: float = 60.0, niceness: int = 0,
                 trim_period_s: float = TRIM_PERIOD_S):
        """
        niceness: added to the child's (os.nice): it then yields the CPU to the rest.

        trim_period_s: least seconds between two ``heap.trim`` in the child (inf: never).
        """
        self.name = name
        context = multiprocessing.get_context('spawn')
        self._connection, child = context.Pipe()
        self._process = context.Process(target=_serve, name=name, daemon=True,
                                        args=(child, factory, args, niceness, trim_period_s))
        with threads.worker_environment():  # what the spawned interpreter inherits
            self._process.start()
        child.close()
        if not self._connection.poll(start_timeout_s):
            self.close()
            raise RuntimeError(f'{name}: the worker process did not start in {start_timeout_s} s')
        try:
            kind, message = self._connection.recv()
        except EOFError:
            self.close()
            raise RuntimeError(f'{name}: the worker process exited at start (spawned processes '
                               're-run the main module: does it lack an `if __name__ == '
                               "'__main__'` guard?)") from None
        if kind != 'ready':
            self.close()
            raise ValueError(f'{name}: {message}')

    def call(self, method: str, *args):
        """Run ``method(*args)`` in the child; returns its result or raises its error."""
        self._connection.send((method, args))
        kind, value = self._connection.recv()
        if kind == 'error':
            raise RuntimeError(f'{self.name}: {value}')
        return value

    @property
    def pid(self) -> int | None:
        """Return the child's process id; None once it has stopped."""
        return self._process.pid if self._process.is_alive() else None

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
