"""
Resume and checkpoint a ``LoopDetector``: its feature cache and stored clouds on disk.

``DetectorPersistence`` is the detector's part that reads ``persistence_dir``'s last
checkpoint at start (or refuses it and starts a fresh root beside it, never overwriting
what it could not read) and writes a new one every ``checkpoint_every_scans`` searched
scans or ``checkpoint_every_s`` seconds, and at shutdown (``save``).
"""

from datetime import datetime
import logging
from pathlib import Path
import time

from overlapnet_ros.core.detection.checkpoints import CheckpointError, CheckpointStore

LOG = logging.getLogger(__name__)


class DetectorPersistence:
    """Mixed into ``LoopDetector``: needs its config, cache, scans, verifier, counters, lock."""

    def _restore(self, shape, fingerprint: str):
        """Resume from persistence_dir's last checkpoint, or refuse it and start beside it."""
        self.fingerprint, self.store, self.restored = fingerprint, None, None
        self._checkpointed = (0, time.monotonic())  # scans searched, when
        self.persistence_message = None
        if not self.config.persistence_dir:
            return
        self.store = CheckpointStore(self.config.persistence_dir)
        try:
            self.restored = self.store.read(self.config.cache, fingerprint, shape,
                                            self.verifier.prepare_scan)
        except CheckpointError as error:
            # never overwrite what could not be read: a fresh root beside it
            fresh = f'{self.store.root}-fresh-{datetime.now():%Y%m%dT%H%M%S}'
            self.store = CheckpointStore(fresh)
            self.persistence_message = f'refused {error}; starting a fresh cache in {fresh}'
            LOG.warning(self.persistence_message)
        if self.restored is not None:
            self.cache, self.scans = self.restored.cache, self.restored.scans
            self.persistence_message = (f'restored {len(self.cache)} cached scans from '
                                        f'{self.restored.folder}')
            LOG.info(self.persistence_message)

    def _maybe_checkpoint(self) -> float | None:
        """Checkpoint when one is due; returns its time (ms), None when none was written."""
        c = self.config
        if self.store is None:
            return None
        done, when = self._checkpointed
        new = self.counters['scans'] - done
        due = ((c.checkpoint_every_scans and new >= c.checkpoint_every_scans)
               or (c.checkpoint_every_s and new and
                   time.monotonic() - when >= c.checkpoint_every_s))
        if not due:
            return None
        start = time.perf_counter()
        try:
            self.save()
        except OSError as error:  # a full or read-only disk: keep searching, retry a period on
            self._checkpointed = (self.counters['scans'], time.monotonic())
            self.counters['checkpoint_errors'] += 1
            LOG.error(f'checkpoint #{self.counters["checkpoint_errors"]} into '
                      f'{self.store.root} failed ({error}); the last complete one stays')
            return None
        return 1e3 * (time.perf_counter() - start)

    def save(self, directory=None) -> Path | None:
        """Checkpoint the cache and stored scans atomically (into directory or the store)."""
        store = CheckpointStore(directory) if directory is not None else self.store
        if store is None:
            return None
        folder = store.write(self.cache, self.scans, self.fingerprint, self._lock)
        self._checkpointed = (self.counters['scans'], time.monotonic())
        self.counters['checkpoints'] += 1
        return folder
