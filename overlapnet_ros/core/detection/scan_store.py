"""
The stored scans: the cloud of each cached scan, kept for the ICP verification of loops.

One prepared cloud per feature-cache entry, by scan index (``Verifier.prepare_scan``: cropped,
one point per 0.75 m voxel, float16 by default, ~36 kB for a KITTI 00 scan instead of
~300 kB at 0.25 m in float32). ``retain`` follows the cache when it drops its oldest
entries; ``save``/``load`` write and read ``scans.npz`` beside the cache's files.
"""

from pathlib import Path
from typing import Callable, Iterable

import numpy as np

SCANS_FILE = 'scans.npz'


class ScanStore:
    """Prepared (M, 3) clouds by scan index; a dict with ``retain``, byte counts and files."""

    def __init__(self, clouds: dict | None = None):
        self._clouds: dict[int, np.ndarray] = dict(clouds or {})

    def __len__(self) -> int:
        """Return the number of stored clouds."""
        return len(self._clouds)

    def __contains__(self, index) -> bool:
        """Whether scan ``index`` has a stored cloud."""
        return int(index) in self._clouds

    def __getitem__(self, index) -> np.ndarray:
        """Return the stored cloud of scan ``index``; KeyError if none."""
        return self._clouds[int(index)]

    def __setitem__(self, index, cloud: np.ndarray):
        """Store the prepared cloud of scan ``index``."""
        self._clouds[int(index)] = np.ascontiguousarray(cloud)

    def get(self, index, default=None):
        """Return the stored cloud of scan ``index``, or ``default``."""
        return self._clouds.get(int(index), default)

    def indices(self) -> list:
        """Scan indices with a stored cloud, in insertion order."""
        return list(self._clouds)

    @property
    def nbytes(self) -> int:
        """Bytes of the stored points."""
        return sum(cloud.nbytes for cloud in self._clouds.values())

    def retain(self, live: Iterable[int]):
        """Drop the clouds of scans not in ``live`` (the cache's scan indices)."""
        live = {int(i) for i in live}
        for index in [i for i in self._clouds if i not in live]:
            del self._clouds[index]

    def save(self, directory) -> Path:
        """Write ``scans.npz`` (one array per scan index) into ``directory``; returns its path."""
        path = Path(directory) / SCANS_FILE
        np.savez(path, **{str(k): v for k, v in self._clouds.items()})
        return path

    @classmethod
    def load(cls, directory, prepare: Callable[[np.ndarray], np.ndarray] | None = None):
        """
        Read ``scans.npz`` from ``directory``; FileNotFoundError when there is none.

        prepare: applied to each cloud, e.g. ``Verifier.prepare_scan``, so that clouds saved
        with other settings (a finer voxel, float32) are kept as the verifier stores them now.
        """
        with np.load(Path(directory) / SCANS_FILE, allow_pickle=False) as stored:
            return cls({int(k): stored[k] if prepare is None else prepare(stored[k])
                        for k in stored.files})
