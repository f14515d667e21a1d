"""
The ground of the synthetic town: its height (``Terrain``) and reflectivity (``GroundTexture``).

``make_terrain`` draws long swells and short ripples, ``add_ground`` queues the draped ground
mesh, and ``rasterise_ground`` paints grass, asphalt and lane markings into the texture.
"""

from dataclasses import dataclass

import numpy as np
from overlapnet_ros.core.images.semantics import LABEL_IDS
from overlapnet_ros.data.town.config import TownConfig
from overlapnet_ros.data.town.streets import StreetNetwork
from scipy import ndimage


@dataclass
class Terrain:
    """Smooth ground height ``h(x, y) = sum_k a_k sin(w_k . xy + phi_k)`` (metres)."""

    amplitudes: np.ndarray
    wavevectors: np.ndarray
    phases: np.ndarray

    def height(self, xy: np.ndarray) -> np.ndarray:
        """Ground height at (..., 2) positions; returns (...) float64 metres."""
        arg = np.asarray(xy, dtype=np.float64) @ self.wavevectors.T + self.phases
        return np.sin(arg) @ self.amplitudes

    def normal(self, xy: np.ndarray) -> np.ndarray:
        """Upward unit ground normal at (..., 2) positions; returns (..., 3)."""
        arg = np.asarray(xy, dtype=np.float64) @ self.wavevectors.T + self.phases
        gradient = (np.cos(arg) * self.amplitudes) @ self.wavevectors
        normal = np.concatenate([-gradient, np.ones(gradient.shape[:-1] + (1,))], axis=-1)
        return normal / np.linalg.norm(normal, axis=-1, keepdims=True)


@dataclass
class GroundTexture:
    """
    Ground rasters of cell ``resolution_m`` metres.

    ``values[row, col]`` reflectivity (uint8, 255 = 1), ``labels[row, col]`` SemanticKITTI
    id (road, parking, lane-marking, terrain).
    """

    values: np.ndarray
    origin: np.ndarray
    resolution_m: float
    labels: np.ndarray

    def _cells(self, xy: np.ndarray) -> np.ndarray:
        cells = ((xy - self.origin) / self.resolution_m).astype(np.int64)
        np.clip(cells, 0, np.array(self.values.shape[::-1]) - 1, out=cells)
        return cells[:, 1] * self.values.shape[1] + cells[:, 0]

    def lookup(self, xy: np.ndarray) -> np.ndarray:
        """Reflectivity (0-1) at (N, 2) world positions; (N,) float32."""
        return np.take(self.values, self._cells(xy)) * np.float32(1.0 / 255.0)

    def label(self, xy: np.ndarray) -> np.ndarray:
        """Return the SemanticKITTI id of the ground at (N, 2) world positions; (N,) uint16."""
        return np.take(self.labels, self._cells(xy))


def make_terrain(config: TownConfig, rng: np.random.Generator, n_waves: int = 3) -> Terrain:
    """Draw long, low swells and short ripples; each set's amplitudes sum to half its range."""
    amplitudes, wavevectors = [], []
    for peak_to_peak, wavelength_range in ((config.terrain_amplitude_m,
                                            config.terrain_wavelength_m),
                                           (config.ripple_amplitude_m,
                                            config.ripple_wavelength_m)):
        weights = rng.uniform(0.5, 1.0, n_waves)
        amplitudes.append(0.5 * peak_to_peak * weights / weights.sum())
        wavelengths = rng.uniform(*wavelength_range, n_waves)
        angles = rng.uniform(0.0, 2.0 * np.pi, n_waves)
        wavevectors.append((2.0 * np.pi / wavelengths)[:, None] * np.stack(
            [np.cos(angles), np.sin(angles)], axis=1))
    return Terrain(amplitudes=np.concatenate(amplitudes), wavevectors=np.concatenate(wavevectors),
                   phases=rng.uniform(0.0, 2.0 * np.pi, 2 * n_waves))


def add_ground(builder, lo, hi, resolution_m: float):
    """Queue the ground over [lo, hi] (2,) metres as a draped grid on a ``MeshBuilder``."""
    xs = np.arange(lo[0], hi[0] + resolution_m, resolution_m)
    ys = np.arange(lo[1], hi[1] + resolution_m, resolution_m)
    grid = np.stack(np.meshgrid(xs, ys, indexing='ij'), axis=-1).reshape(-1, 2)
    vertices = np.column_stack([grid, builder.terrain.height(grid)])
    idx = np.arange(len(grid)).reshape(len(xs), len(ys))
    a, b = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel()
    c, d = idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
    faces = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    builder.add_mesh(vertices, faces, 'ground', np.nan)


def rasterise_ground(streets: StreetNetwork, lo, hi, resolution_m: float, rng):
    """
    Rasterise the ground: grass with patches, asphalt with parking lanes, lane markings.

    Returns the reflectivity raster (uint8) and the SemanticKITTI id raster (uint16).
    """
    cols = int(np.ceil((hi[0] - lo[0]) / resolution_m))
    rows = int(np.ceil((hi[1] - lo[1]) / resolution_m))
    coarse = rng.uniform(-1.0, 1.0, (rows // 32 + 2, cols // 32 + 2))
    patches = ndimage.zoom(coarse, (rows / coarse.shape[0], cols / coarse.shape[1]), order=1)
    values = 0.42 + 0.07 * patches[:rows, :cols] + rng.normal(0, 0.03, (rows, cols))
    labels = np.full((rows, cols), LABEL_IDS['terrain'], np.uint16)
    lane = streets.lane_width_m
    for edge, (a, b) in enumerate(streets.segments()):
        curb, lanes = streets.curb_offset_m[edge], streets.lanes[edge]
        start = streets.clearance_m(streets.edges[edge, 0])
        end = length = float(np.linalg.norm(b - a))
        end -= streets.clearance_m(streets.edges[edge, 1])
        u = (b - a) / length
        box_lo = np.floor((np.minimum(a, b) - curb - lo) / resolution_m).astype(int)
        box_hi = np.ceil((np.maximum(a, b) + curb - lo) / resolution_m).astype(int)
        box_lo, box_hi = np.maximum(box_lo, 0), np.minimum(box_hi, [cols, rows])
        gx, gy = np.meshgrid(np.arange(box_lo[0], box_hi[0]), np.arange(box_lo[1], box_hi[1]))
        rel = lo + (np.stack([gx, gy], -1) + 0.5) * resolution_m - a
        along = rel @ u
        across = np.abs(rel @ np.array([-u[1], u[0]]))
        road = (across < curb) & (along > -curb) & (along < length + curb)
        asphalt = rng.uniform(0.36, 0.44) + rng.normal(0, 0.05, road.shape)
        inside = (along > start) & (along < end)
        # Solid centre and edge lines; dashed lines between lanes of one direction.
        marks = inside & ((across < 0.1) | (np.abs(across - lanes * lane) < 0.1))
        for k in range(1, lanes):
            marks |= inside & (np.abs(across - k * lane) < 0.1) & ((along % 9.0) < 3.0)
        paint = rng.uniform(0.75, 0.95)
        window = values[gy, gx]
        values[gy, gx] = np.where(road, np.where(marks, paint, asphalt), window)
        kind = np.where(across > lanes * lane + 0.1, LABEL_IDS['parking'], LABEL_IDS['road'])
        kind = np.where(marks, LABEL_IDS['lane-marking'], kind)
        labels[gy, gx] = np.where(road, kind, labels[gy, gx])
    return np.clip(np.round(values * 255), 0, 255).astype(np.uint8), labels
