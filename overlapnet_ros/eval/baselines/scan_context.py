"""
Scan Context (Kim & Kim, IROS 2018): a polar max-height image compared column-shift-wise.

The scan is cut into ``num_rings`` rings (up to ``max_range_m``, horizontal range) and
``num_sectors`` azimuth sectors; a bin holds the largest height of its points, where height
is ``z + sensor_height_m`` clipped at 0 so that the ground is above zero and an empty bin is
0. Two descriptors are compared by the mean cosine distance of their columns (sectors),
minimised over all circular column shifts; as in the authors' release, only columns that
are non-empty in both enter the mean. The best shift gives the relative yaw.

Yaw convention: ``distance(desc_current, desc_reference)`` returns the yaw of the reference
sensor seen from the current one, ``overlapnet_ros.core.geometry.poses.relative_yaw_deg(
pose_current, pose_reference)``, positive when the reference is turned counter-clockwise.
A point at azimuth a in the current scan is at a - yaw in the reference scan, so the current
descriptor matches the reference one rolled by ``yaw / sector width`` columns.
"""

from typing import Literal

import numpy as np
from overlapnet_ros.core.geometry.poses import wrap_deg
from overlapnet_ros.eval.baselines.base import Baseline, xyz_of
from pydantic import BaseModel, ConfigDict, Field


class ScanContextConfig(BaseModel):
    """Scan Context geometry; defaults are the paper's (20 x 60 bins, 80 m)."""

    model_config = ConfigDict(extra='forbid', frozen=True)

    num_rings: int = Field(20, gt=0, description='radial bins')
    num_sectors: int = Field(60, gt=0, description='azimuth bins (6 deg each by default)')
    max_range_m: float = Field(80.0, gt=0, description='horizontal range of the last ring')
    sensor_height_m: float = Field(
        2.0, description='added to z so that ground heights are positive (KITTI: 1.73 m)')
    ring_key: Literal['occupancy', 'mean'] = Field(
        'occupancy', description="per-ring retrieval key: the paper's occupied fraction, "
                                 "or the mean bin height of the authors' release")


class ScanContext(Baseline):
    """Scan Context descriptor, (num_rings, num_sectors) float32, metres."""

    name = 'scan_context'
    config_class = ScanContextConfig

    @property
    def sector_deg(self) -> float:
        """Width of one sector, degrees."""
        return 360.0 / self.config.num_sectors

    def describe(self, points: np.ndarray) -> np.ndarray:
        """Return the (num_rings, num_sectors) max-height image of (N, 3+) points."""
        cfg = self.config
        xyz = xyz_of(points)
        radius = np.hypot(xyz[:, 0], xyz[:, 1])
        keep = radius < cfg.max_range_m
        xyz, radius = xyz[keep], radius[keep]
        ring = np.minimum((radius * (cfg.num_rings / cfg.max_range_m)).astype(np.int64),
                          cfg.num_rings - 1)
        azimuth = np.mod(np.arctan2(xyz[:, 1], xyz[:, 0]), 2.0 * np.pi)
        sector = np.minimum((azimuth * (cfg.num_sectors / (2.0 * np.pi))).astype(np.int64),
                            cfg.num_sectors - 1)
        height = np.maximum(xyz[:, 2] + cfg.sensor_height_m, 0.0)
        image = np.zeros(cfg.num_rings * cfg.num_sectors)
        np.maximum.at(image, ring * cfg.num_sectors + sector, height)
        return image.reshape(cfg.num_rings, cfg.num_sectors).astype(np.float32)

    def ring_keys(self, descriptors: np.ndarray) -> np.ndarray:
        """Return the rotation-invariant ring keys (..., num_rings) of (..., R, S) images."""
        descriptors = np.asarray(descriptors)
        if self.config.ring_key == 'mean':
            return descriptors.mean(axis=-1)
        return (descriptors > 0).mean(axis=-1)

    def distances_and_yaws(self, query: np.ndarray, candidates: np.ndarray):
        """
        Compare one descriptor with K candidates over every column shift.

        Returns (K,) distances in [0, 1] and (K,) yaws in degrees (the candidate's yaw seen
        from the query, see the module docstring); a pair without a commonly occupied sector
        has distance 1 and yaw 0.
        """
        cfg = self.config
        query, candidates = self._stack(query, candidates, (cfg.num_rings, cfg.num_sectors))
        q_unit, q_valid = _unit_columns(query.astype(np.float64))
        c_unit, c_valid = _unit_columns(candidates.astype(np.float64))
        shifts = np.arange(cfg.num_sectors)
        # rolled[s][:, j] = query[:, j + s]: the query seen with every shift at once.
        columns = (np.arange(cfg.num_sectors)[None, :] + shifts[:, None]) % cfg.num_sectors
        rolled = q_unit[:, columns].transpose(1, 0, 2).reshape(cfg.num_sectors, -1)
        cosine_sum = c_unit.reshape(len(candidates), -1) @ rolled.T
        common = c_valid.astype(np.float64) @ q_valid[columns].T.astype(np.float64)
        distance = np.where(common > 0, 1.0 - cosine_sum / np.maximum(common, 1.0), 1.0)
        best = np.argmin(distance, axis=1)
        yaw = wrap_deg(best * self.sector_deg)
        yaw = np.where(common.max(axis=1) > 0, yaw, 0.0)
        return distance[np.arange(len(candidates)), best], yaw

    def distances(self, query: np.ndarray, candidates: np.ndarray) -> np.ndarray:
        """Return (K,) Scan Context distances of one descriptor to K candidates."""
        return self.distances_and_yaws(query, candidates)[0]

    def distance(self, desc_a: np.ndarray, desc_b: np.ndarray):
        """Return (distance, yaw_deg) of a pair: yaw of ``b``'s sensor seen from ``a``'s."""
        distance, yaw = self.distances_and_yaws(desc_a, np.asarray(desc_b)[None])
        return float(distance[0]), float(yaw[0])

    def search(self, query: np.ndarray, candidates: np.ndarray, num_candidates: int = 10):
        """
        Two-stage retrieval of the paper: nearest ring keys, then the shift distance.

        Returns (indices, distances, yaws_deg) of the ``num_candidates`` candidates nearest
        in ring-key L2 distance (brute force), sorted by Scan Context distance.
        """
        candidates = np.asarray(candidates)
        key_distance = np.linalg.norm(self.ring_keys(candidates) - self.ring_keys(query),
                                      axis=-1)
        nearest = np.argsort(key_distance, kind='stable')[:num_candidates]
        distance, yaw = self.distances_and_yaws(query, candidates[nearest])
        order = np.argsort(distance, kind='stable')
        return nearest[order], distance[order], yaw[order]


def _unit_columns(images: np.ndarray):
    """Scale every column of (..., R, S) images to unit norm; returns (unit, valid (..., S))."""
    norm = np.linalg.norm(images, axis=-2, keepdims=True)
    valid = norm[..., 0, :] > 0
    return images / np.where(norm > 0, norm, 1.0), valid
