"""
Ground-truth overlap and relative yaw of scan pairs from their poses (paper eq. 3).

The reference scan is reprojected into the current scan's frame and both are projected to
range images; the overlap counts the current scan's valid pixels whose two ranges agree
within ``epsilon_m``. The authors normalise by the current scan's valid pixels
(``normalization='current'``); eq. 3 as printed divides by the smaller of the two valid
counts (``normalization='min'``).
"""

from typing import Literal

import numpy as np
from overlapnet_ros.core.geometry.poses import relative_pose, relative_yaw_deg, transform_points
from overlapnet_ros.core.images.projection import _pixels, ProjectionConfig, squared_norms
from pydantic import BaseModel, ConfigDict, Field


class GroundTruthConfig(BaseModel):
    """Eq. 3 parameters; the projection is the authors' except for the 75 m range cap."""

    model_config = ConfigDict(extra='forbid', frozen=True)

    epsilon_m: float = Field(1.0, gt=0, description='range agreement threshold')
    max_range_m: float = Field(75.0, gt=0, description='points beyond are dropped')
    normalization: Literal['current', 'min'] = 'current'
    height: int = Field(64, gt=0)
    width: int = Field(900, gt=0)
    fov_up_deg: float = 3.0
    fov_down_deg: float = -25.0

    def projection(self) -> ProjectionConfig:
        """Return the projection geometry used for ground truth."""
        return ProjectionConfig(height=self.height, width=self.width,
                                fov_up_deg=self.fov_up_deg, fov_down_deg=self.fov_down_deg,
                                max_range_m=self.max_range_m)


def range_image(points_xyz: np.ndarray, config: GroundTruthConfig) -> np.ndarray:
    """
    Project points to a range image, nearest point per pixel, -1 where empty.

    points_xyz: (N, 3) float32, metres, sensor frame. Returns (H, W) float32. numpy on
    one thread: ~3 ms for a 124k-point scan, and no thread contention in parallel jobs.
    """
    projection = config.projection()
    rng = np.sqrt(squared_norms(points_xyz))
    keep = np.flatnonzero((rng > 0) & (rng < config.max_range_m))
    rows, cols = _pixels(points_xyz[keep], rng[keep], projection)
    best = np.full(config.height * config.width, np.inf, dtype=np.float32)
    np.minimum.at(best, rows * config.width + cols, rng[keep])
    best[np.isinf(best)] = -1.0
    return best.reshape(config.height, config.width)


def overlap_from_ranges(current: np.ndarray, reprojected: np.ndarray,
                        config: GroundTruthConfig) -> float:
    """
    Overlap of a reprojected reference range image with the current one (eq. 3).

    current, reprojected: (H, W) range images (-1 empty). Returns a float in [0, 1].
    """
    valid_current = current > 0
    valid_reprojected = reprojected > 0
    hits = np.count_nonzero((np.abs(reprojected - current) <= config.epsilon_m)
                            & valid_current & valid_reprojected)
    denominator = np.count_nonzero(valid_current)
    if config.normalization == 'min':
        denominator = min(denominator, np.count_nonzero(valid_reprojected))
    return hits / max(denominator, 1)


def overlap_and_yaw(points_current: np.ndarray, pose_current: np.ndarray,
                    points_reference: np.ndarray, pose_reference: np.ndarray,
                    config: GroundTruthConfig | None = None) -> tuple:
    """
    Overlap (0-1) and relative yaw (degrees) of one pair, current first.

    points_*: (N, >=3) sensor-frame points, metres; pose_*: (4, 4) T_world_sensor.
    The yaw is ``relative_yaw_deg(pose_current, pose_reference)``.
    """
    config = config or GroundTruthConfig()
    overlaps = sequence_pair_overlaps(
        [points_current, points_reference], np.stack([pose_current, pose_reference]),
        np.array([[0, 1]]), config)
    return float(overlaps[0]), float(relative_yaw_deg(pose_current, pose_reference))


def sequence_pair_overlaps(scans, poses: np.ndarray, pairs: np.ndarray,
                           config: GroundTruthConfig | None = None,
                           progress=None, workers: int = 1) -> np.ndarray:
    """
    Overlaps of many (current, reference) index pairs of one sequence.

    scans: indexable, ``scans[i]`` -> (N, >=3) points; poses: (S, 4, 4) T_world_sensor;
    pairs: (M, 2) int, grouped by current index for speed. Pairs whose sensors are more
    than twice the range cap apart cannot overlap and are set to 0 without projecting.
    progress: optional callable(n_done) for progress bars. workers > 1 splits the current
    scans over forked processes (POSIX). Returns (M,) float32.
    """
    config = config or GroundTruthConfig()
    pairs = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
    overlaps = np.zeros(len(pairs), dtype=np.float32)
    distance = np.linalg.norm(poses[pairs[:, 0], :3, 3] - poses[pairs[:, 1], :3, 3], axis=1)
    reachable = distance <= 2.0 * config.max_range_m
    if progress is not None and (~reachable).any():
        progress(int((~reachable).sum()))
    if workers > 1 and len(pairs):
        return _parallel_overlaps(scans, poses, pairs, config, progress, workers)
    cache = {}

    def points_of(index):
        if index not in cache:
            if len(cache) > 256:
                cache.pop(next(iter(cache)))
            cache[index] = np.ascontiguousarray(np.asarray(scans[index])[:, :3],
                                                dtype=np.float32)
        return cache[index]

    todo = np.flatnonzero(reachable)
    for current in np.unique(pairs[todo, 0]):
        rows = todo[pairs[todo, 0] == current]
        current_range = range_image(points_of(current), config)
        relative = relative_pose(poses[current], poses[pairs[rows, 1]])
        for k, row in enumerate(rows):
            moved = transform_points(relative[k], points_of(pairs[row, 1]))
            overlaps[row] = overlap_from_ranges(current_range, range_image(moved, config),
                                                config)
        if progress is not None:
            progress(len(rows))
    return overlaps


_FORKED = {}


def _overlaps_of_slice(rows):
    job = _FORKED['job']
    return rows, sequence_pair_overlaps(job[0], job[1], job[2][rows], job[3])


def _parallel_overlaps(scans, poses, pairs, config, progress, workers):
    import multiprocessing
    from concurrent.futures import as_completed, ProcessPoolExecutor
    overlaps = np.zeros(len(pairs), dtype=np.float32)
    currents = np.unique(pairs[:, 0])
    slices = [np.flatnonzero(np.isin(pairs[:, 0], chunk))
              for chunk in np.array_split(currents, min(len(currents), 8 * workers)) if len(chunk)]
    _FORKED['job'] = (scans, poses, pairs, config)  # inherited by the forked workers
    try:
        context = multiprocessing.get_context('fork')
        with ProcessPoolExecutor(workers, mp_context=context) as pool:
            for future in as_completed([pool.submit(_overlaps_of_slice, rows) for rows in slices]):
                rows, values = future.result()
                overlaps[rows] = values
                if progress is not None:
                    progress(len(rows))
    finally:
        _FORKED.clear()
    return overlaps


def make_pairs(n_scans: int, spec: str) -> np.ndarray:
    """
    Index pairs (current, reference) with current > reference.

    spec: ``'all'`` for every pair, or ``'window:K'`` for pairs at most K scans apart.
    Returns (M, 2) int64, sorted by current index.
    """
    if spec == 'all':
        current, reference = np.tril_indices(n_scans, k=-1)
    elif spec.startswith('window:'):
        try:
            window = int(spec.split(':', 1)[1])
        except ValueError:
            raise ValueError(f'bad pair spec {spec!r}: expected window:K with integer K')
        if window < 1:
            raise ValueError(f'bad pair spec {spec!r}: K must be at least 1')
        current, reference = np.tril_indices(n_scans, k=-1)
        near = current - reference <= window
        current, reference = current[near], reference[near]
    else:
        raise ValueError(f'bad pair spec {spec!r}: use "all" or "window:K"')
    return np.stack([current, reference], axis=1).astype(np.int64)
