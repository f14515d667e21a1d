"""
Spinning 64-beam LiDAR model close to KITTI's Velodyne HDL-64E, ray cast with Embree.

Beams: by default the HDL-64E layout, an upper block of 32 lasers from +2 deg down to
-8.33 deg (1/3 deg apart) and a lower block of 32 from -8.83 deg to -24.8 deg; 2,000
columns a turn at 10 Hz with a random start azimuth per scan. The lasers sit a little above
the frame origin and the sensor is mounted 1.73 m up with a slight tilt, as KITTI's is
(the ground plane fitted to KITTI 00 is tilted ~1.5 deg in the sensor frame). Each ray
returns the first surface hit within ``max_range_m``, with Gaussian range noise, random
dropout (most returns from glass are lost), some penetration into foliage, and none where
the ego vehicle blocks the view. Intensity is the surface reflectivity times an incidence
term ``floor + (1 - floor) cos(theta)`` and a fall-off beyond 25 m, plus noise, in [0, 1].

Ray casting uses Embree through ``embreex`` (the backend of ``trimesh.ray.ray_pyembree``),
asking it for hit distances directly: the ``RayMeshIntersector`` wrapper only returns
triangle ids and costs ~40 ms per scan here against ~20 ms.
"""

from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
import os
from typing import Callable, Literal

from embreex import rtcore_scene
from embreex.mesh_construction import TriangleMesh
import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator


class OcclusionSector(BaseModel):
    """Rays below ``below_elevation_deg`` within ``half_width_deg`` of an azimuth are blocked."""

    model_config = ConfigDict(extra='forbid', frozen=True)

    azimuth_deg: float
    half_width_deg: float = Field(gt=0, le=180)
    below_elevation_deg: float


class LidarConfig(BaseModel):
    """Sensor model. Angles in degrees, lengths in metres; defaults mimic KITTI's HDL-64E."""

    model_config = ConfigDict(extra='forbid', frozen=True)

    n_beams: int = Field(64, ge=2)
    fov_up_deg: float = 2.0
    fov_down_deg: float = -24.8
    beam_layout: Literal['hdl64', 'uniform'] = Field(
        'hdl64', description='hdl64: two blocks of n/2 beams; uniform: evenly spaced')
    upper_block_bottom_deg: float = Field(-8.33, description='hdl64: lowest upper-block beam')
    lower_block_top_deg: float = Field(-8.83, description='hdl64: highest lower-block beam')
    n_columns: int = Field(2000, ge=8, description='firings per turn')
    rate_hz: float = Field(10.0, gt=0)
    mount_height_m: float = Field(1.73, gt=0, description='above the road')
    laser_height_m: float = Field(0.12, description='lasers sit above the frame origin')
    mount_roll_deg: float = Field(1.2, description='sensor tilt about the vehicle x axis')
    mount_pitch_deg: float = Field(0.4, description='sensor tilt about the vehicle y axis')
    min_range_m: float = Field(1.0, ge=0)
    max_range_m: float = Field(120.0, gt=0)
    range_noise_m: float = Field(0.02, ge=0, description='standard deviation')
    dropout: float = Field(0.02, ge=0, lt=1, description='chance a return is lost')
    foliage_depth_m: float = Field(0.3, ge=0, description='mean penetration into crowns')
    intensity_floor: float = Field(0.6, ge=0, le=1,
                                   description='intensity share at grazing incidence')
    intensity_falloff_start_m: float = Field(25.0, ge=0, description='weaker returns beyond')
    intensity_falloff_m: float = Field(20.0, gt=0, description='e-folding length beyond it')
    intensity_noise: float = Field(0.04, ge=0)
    self_occlusion: list[OcclusionSector] = Field(default_factory=lambda: [
        OcclusionSector(azimuth_deg=180.0, half_width_deg=30.0, below_elevation_deg=-18.5),
        OcclusionSector(azimuth_deg=0.0, half_width_deg=20.0, below_elevation_deg=-20.0),
        OcclusionSector(azimuth_deg=-67.5, half_width_deg=8.0, below_elevation_deg=-20.0)])

    @model_validator(mode='after')
    def _check(self):
        if self.fov_up_deg <= self.fov_down_deg:
            raise ValueError('fov_up_deg must be above fov_down_deg')
        if self.beam_layout == 'hdl64' and not (
                self.fov_up_deg > self.upper_block_bottom_deg > self.lower_block_top_deg
                > self.fov_down_deg):
            raise ValueError('hdl64 layout needs fov_up > upper_block_bottom > '
                             'lower_block_top > fov_down')
        if self.min_range_m >= self.max_range_m:
            raise ValueError('min_range_m must be below max_range_m')
        return self


def mount_transform(config: LidarConfig) -> np.ndarray:
    """T_base_lidar (4, 4): the sensor above the road contact point, slightly tilted."""
    roll, pitch = np.radians(config.mount_roll_deg), np.radians(config.mount_pitch_deg)
    cr, sr, cp, sp = np.cos(roll), np.sin(roll), np.cos(pitch), np.sin(pitch)
    transform = np.eye(4)
    transform[:3, :3] = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]]) @ np.array(
        [[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    transform[2, 3] = config.mount_height_m
    return transform


def beam_elevations_deg(config: LidarConfig) -> np.ndarray:
    """Elevation of each beam, top first; (n_beams,) float64 degrees."""
    if config.beam_layout == 'uniform':
        return np.linspace(config.fov_up_deg, config.fov_down_deg, config.n_beams)
    upper = config.n_beams // 2
    return np.concatenate([
        np.linspace(config.fov_up_deg, config.upper_block_bottom_deg, upper),
        np.linspace(config.lower_block_top_deg, config.fov_down_deg, config.n_beams - upper)])


class RaycastScene:
    """
    What the LiDAR sees: a triangle mesh with a reflectivity per face.

    vertices: (V, 3), faces: (F, 3) world frame, metres. face_reflectivity: (F,) in [0, 1],
    NaN where ``ground_reflectivity(xy (N, 2)) -> (N,)`` gives it. porous: (F,) bool, faces
    of foliage the beam partly penetrates. face_dropout: (F,) extra chance of losing a
    return (glass), or None. face_label: (F,) SemanticKITTI id of each face, or None (all
    0, unlabeled); ``ground_label(xy (N, 2)) -> (N,)`` gives it on the ground faces.
    threads: ray-casting threads (Embree releases the GIL).
    """

    def __init__(self, vertices, faces, face_reflectivity, porous,
                 ground_reflectivity: Callable[[np.ndarray], np.ndarray], face_dropout=None,
                 threads: int = 2, face_label=None,
                 ground_label: Callable[[np.ndarray], np.ndarray] | None = None):
        vertices = np.asarray(vertices, dtype=np.float64)
        faces = np.asarray(faces, dtype=np.int64)
        # Embree works in float32: cast about the centre to keep millimetre precision.
        self.offset = vertices.mean(axis=0)
        self._embree = rtcore_scene.EmbreeScene()
        TriangleMesh(scene=self._embree, vertices=(vertices - self.offset).astype(np.float32),
                     indices=faces.astype(np.int32))
        normals = np.cross(vertices[faces[:, 1]] - vertices[faces[:, 0]],
                           vertices[faces[:, 2]] - vertices[faces[:, 0]])
        length = np.linalg.norm(normals, axis=1, keepdims=True)
        self.face_normals = (normals / np.where(length > 0, length, 1.0)).astype(np.float32)
        self.face_reflectivity = np.asarray(face_reflectivity, dtype=np.float32)
        self.porous = np.asarray(porous, dtype=bool)
        self.face_dropout = np.zeros(len(faces), np.float32) if face_dropout is None else (
            np.asarray(face_dropout, dtype=np.float32))
        self.ground_reflectivity = ground_reflectivity
        self.face_label = np.zeros(len(faces), np.uint16) if face_label is None else (
            np.asarray(face_label, dtype=np.uint16))
        self.ground_label = ground_label
        self.threads = max(1, int(threads))
        self._pool, self._pool_pid = None, None

    def cast(self, origin: np.ndarray, directions: np.ndarray):
        """
        First hits of rays from one (3,) origin along (N, 3) unit directions.

        Returns distance (N,) float32 metres (inf on a miss) and face (N,) int32 (-1).
        """
        directions = np.ascontiguousarray(directions, dtype=np.float32)
        origins = np.empty_like(directions)
        origins[:] = (origin - self.offset).astype(np.float32)
        bounds = np.linspace(0, len(directions), self.threads + 1).astype(int)
        chunks = [(origins[a:b], directions[a:b]) for a, b in zip(bounds[:-1], bounds[1:])]
        if self.threads == 1:
            results = [self._run(*chunks[0])]
        else:
            # A pool per process: threads do not survive a fork (DataLoader workers).
            if self._pool_pid != os.getpid():
                self._pool, self._pool_pid = ThreadPoolExecutor(self.threads), os.getpid()
            results = list(self._pool.map(lambda chunk: self._run(*chunk), chunks))
        distance = np.concatenate([r[0] for r in results])
        face = np.concatenate([r[1] for r in results])
        return distance, face

    def _run(self, origins, directions):
        result = self._embree.run(origins, directions, output=1)
        face = result['primID']
        return np.where(face >= 0, result['tfar'], np.float32(np.inf)), face


@dataclass
class LidarScan:
    """
    One scan of the simulated sensor.

    points (N, 4) float32 x, y, z (m, sensor frame), intensity; beam, face (N,); label (N,)
    uint32 SemanticKITTI packing (semantic id in the lower 16 bits, instance 0).
    """

    points: np.ndarray
    beam: np.ndarray
    face: np.ndarray
    label: np.ndarray


class SpinningLidar:
    """The sensor: fixed beam geometry, scanned from a pose into a ``RaycastScene``."""

    def __init__(self, config: LidarConfig | None = None):
        self.config = config or LidarConfig()
        self.elevations_deg = beam_elevations_deg(self.config)
        elevation = np.radians(self.elevations_deg)
        self._cos_el = np.cos(elevation).astype(np.float32)[:, None]
        self._sin_el = np.sin(elevation).astype(np.float32)[:, None]
        self._beam = np.repeat(np.arange(self.config.n_beams, dtype=np.int16),
                               self.config.n_columns)

    def rays(self, azimuth_offset_rad: float = 0.0):
        """
        Sensor-frame ray directions of one turn, beam-major.

        Returns unit directions (B*C, 3) float32, beam index (B*C,) int16 and the column
        azimuths (C,) in degrees.
        """
        c = self.config
        azimuth = azimuth_offset_rad + 2.0 * np.pi * np.arange(c.n_columns) / c.n_columns
        directions = np.empty((c.n_beams, c.n_columns, 3), dtype=np.float32)
        directions[..., 0] = self._cos_el * np.cos(azimuth).astype(np.float32)
        directions[..., 1] = self._cos_el * np.sin(azimuth).astype(np.float32)
        directions[..., 2] = self._sin_el
        return directions.reshape(-1, 3), self._beam, np.degrees(azimuth)

    def _occluded(self, azimuth_deg: np.ndarray) -> np.ndarray:
        """(B, C) bool: rays the ego vehicle blocks."""
        blocked = np.zeros((self.config.n_beams, len(azimuth_deg)), dtype=bool)
        for sector in self.config.self_occlusion:
            off = np.abs((azimuth_deg - sector.azimuth_deg + 180.0) % 360.0 - 180.0)
            blocked |= ((off <= sector.half_width_deg)[None]
                        & (self.elevations_deg < sector.below_elevation_deg)[:, None])
        return blocked

    def scan(self, scene: RaycastScene, pose: np.ndarray, rng: np.random.Generator) -> LidarScan:
        """Scan ``scene`` from ``pose`` ((4, 4) T_world_lidar); noise drawn from ``rng``."""
        c = self.config
        directions, beam, azimuth_deg = self.rays(rng.uniform(0.0, 2.0 * np.pi / c.n_columns))
        rotation = pose[:3, :3].astype(np.float32)
        # Column-wise products: numpy's (N, 3) @ (3, 3) takes ~40 ms here, this ~3 ms.
        world = (directions[:, :1] * rotation[:, 0] + directions[:, 1:2] * rotation[:, 1]
                 + directions[:, 2:] * rotation[:, 2])
        # Cast every ray and select once: cheaper than compacting the arrays twice.
        origin = pose[:3, :3] @ [0.0, 0.0, c.laser_height_m] + pose[:3, 3]
        distance, face = scene.cast(origin, world)
        n_rays = len(distance)
        f32 = np.float32
        distance += c.range_noise_m * rng.standard_normal(n_rays, dtype=f32)
        porous = np.flatnonzero(scene.porous[face] & (face >= 0))
        distance[porous] += c.foliage_depth_m * rng.standard_exponential(len(porous), dtype=f32)
        keep = (distance >= c.min_range_m) & (distance <= c.max_range_m) & (face >= 0)
        lost = c.dropout + (1.0 - c.dropout) * scene.face_dropout[face]
        keep &= ~self._occluded(azimuth_deg).ravel() & (rng.random(n_rays, dtype=f32) >= lost)
        keep = np.flatnonzero(keep)
        # np.take on rows is ~10x faster than fancy indexing of (N, 3) arrays.
        distance, face, beam = distance[keep], face[keep], beam[keep]
        directions, world = np.take(directions, keep, axis=0), np.take(world, keep, axis=0)

        reflectivity = scene.face_reflectivity[face]
        ground = np.flatnonzero(np.isnan(reflectivity))
        hit_xy = origin[:2] + np.take(world, ground, axis=0)[:, :2] * distance[ground, None]
        reflectivity[ground] = scene.ground_reflectivity(hit_xy)
        label = scene.face_label[face].astype(np.uint32)
        if scene.ground_label is not None:
            label[ground] = scene.ground_label(hit_xy)
        normals = np.take(scene.face_normals, face, axis=0)
        cos_incidence = np.abs(normals[:, 0] * world[:, 0] + normals[:, 1] * world[:, 1]
                               + normals[:, 2] * world[:, 2])
        points = np.empty((len(distance), 4), dtype=f32)
        points[:, :3] = directions * distance[:, None]
        points[:, 2] += c.laser_height_m
        incidence = c.intensity_floor + (1.0 - c.intensity_floor) * cos_incidence
        falloff = np.exp(np.minimum(0.0, c.intensity_falloff_start_m - distance)
                         / c.intensity_falloff_m)
        intensity = reflectivity * incidence * falloff
        intensity += c.intensity_noise * rng.standard_normal(len(intensity), dtype=f32)
        np.clip(intensity, 0.0, 1.0, out=points[:, 3])
        return LidarScan(points=points, beam=beam, face=face, label=label)
