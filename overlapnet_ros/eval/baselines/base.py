"""
The contract every loop-closure baseline follows, and input checks shared by all.

A baseline turns a scan into a descriptor (``describe``) and compares one query descriptor
with a stack of candidate descriptors (``distances``, lower = more similar). Descriptors of
one baseline all have the same shape, so a database is one stacked array.
"""

import numpy as np
from overlapnet_ros.core.images.projection import finite_rows


def xyz_of(points: np.ndarray) -> np.ndarray:
    """Return the finite x, y, z rows of (N, 3+) points as (M, 3) float64, metres."""
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] < 3:
        raise ValueError(f'points must be (N, 3) or (N, 4), got shape {points.shape}')
    xyz = points[:, :3].astype(np.float64)
    return xyz[finite_rows(xyz)]


class Baseline:
    """
    Base of the baselines: ``describe`` one scan, ``distances`` to many candidates.

    Subclasses set ``name`` and ``config_class`` (a pydantic model) and implement
    ``describe(points) -> np.ndarray`` and ``distances(query, candidates) -> (K,) float``.
    """

    name = 'baseline'
    config_class = None

    def __init__(self, config=None):
        self.config = config if config is not None else self.config_class()

    def describe(self, points: np.ndarray) -> np.ndarray:
        """Return the descriptor of one (N, 4) scan."""
        raise NotImplementedError

    def distances(self, query: np.ndarray, candidates: np.ndarray) -> np.ndarray:
        """Return (K,) distances of one descriptor to (K, ...) candidates; lower is closer."""
        raise NotImplementedError

    def describe_many(self, scans) -> np.ndarray:
        """Stack the descriptors of an iterable of scans into (K, ...)."""
        return np.stack([self.describe(scan) for scan in scans])

    def distance(self, desc_a: np.ndarray, desc_b: np.ndarray) -> float:
        """Return the distance between two descriptors."""
        return float(self.distances(desc_a, np.asarray(desc_b)[None])[0])

    def _stack(self, query: np.ndarray, candidates: np.ndarray, shape: tuple):
        """Check descriptor shapes; returns (query, candidates (K, ...)) as arrays."""
        query, candidates = np.asarray(query), np.asarray(candidates)
        if query.shape != shape or candidates.shape[1:] != shape:
            raise ValueError(f'{self.name}: descriptors must be {shape}, got query '
                             f'{query.shape} and candidates {candidates.shape}')
        return query, candidates
