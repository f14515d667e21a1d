"""
The synthetic-town LiDAR sequence: the project's embedded default data set.

``SimulatedSequence(SimulatorConfig(seed=...))`` builds a town, drives the default route
through it and ray casts each scan lazily when indexed. It follows the dataset contract of
every reader here: ``len(seq)``, ``seq[i] -> (N, 4) float32`` x, y, z, intensity in the
LiDAR frame, ``seq.poses`` ((N, 4, 4) float64 T_world_lidar) and ``seq.timestamps``
((N,) float64 seconds). Scan ``i`` draws its noise from an RNG seeded by (seed, i), so
random access gives exactly what sequential reading gives, in any process.
"""

import numpy as np
from overlapnet_ros.core.images.semantics import LABEL_IDS
from overlapnet_ros.data.lidar_sim import (LidarConfig, LidarScan, mount_transform, RaycastScene,
                                           SpinningLidar)
from overlapnet_ros.data.route import build_route, RouteConfig
from overlapnet_ros.data.town import (generate_town, POROUS_SURFACES, SURFACE_DROPOUT,
                                      SURFACE_LABELS, SURFACE_NAMES, TownConfig)
from pydantic import BaseModel, ConfigDict, Field


class SimulatorConfig(BaseModel):
    """Everything that defines a simulated sequence; the same config gives the same data."""

    model_config = ConfigDict(extra='forbid', frozen=True)

    seed: int = Field(0, ge=0, description='town layout and sensor noise')
    n_scans: int | None = Field(None, ge=1, description='scans to keep; None: the whole route')
    town: TownConfig = Field(default_factory=TownConfig)
    route: RouteConfig = Field(default_factory=RouteConfig)
    lidar: LidarConfig = Field(default_factory=LidarConfig)
    raycast_threads: int = Field(2, ge=1, description='threads per scan (not the data)')


SIM_PREFIX = 'sim:'  # a sequence argument sim:[ENV:]SEED[:SCANS] names a simulated drive


def parse_simulator_spec(spec: str, n_scans: int | None = None) -> SimulatorConfig:
    """
    Parse ``sim:[ENV:]SEED[:SCANS]`` into a SimulatorConfig; raise ValueError if malformed.

    ENV: an environment of ``data.environments`` (default ``town``), e.g. ``sim:suburb:12``.
    n_scans, when given, overrides SCANS (a command line's ``--scans``).
    """
    from overlapnet_ros.data.environments import environment_parts, ENVIRONMENTS
    parts = spec[len(SIM_PREFIX):].split(':') if spec.startswith(SIM_PREFIX) else []
    environment = parts.pop(0) if parts and parts[0] in ENVIRONMENTS else 'town'
    if not 1 <= len(parts) <= 2 or not all(p.isdigit() for p in parts):
        raise ValueError(f'{spec!r}: a simulated sequence is sim:[ENV:]SEED[:SCANS], ENV one '
                         f'of {sorted(ENVIRONMENTS)}')
    scans = n_scans or (int(parts[1]) if len(parts) == 2 else None)
    town, route, lidar = environment_parts(environment)
    return SimulatorConfig(seed=int(parts[0]), n_scans=scans, town=town, route=route,
                           lidar=lidar)


class SimulatedSequence:
    """A lazily ray-cast drive through a seeded synthetic town (dataset contract)."""

    def __init__(self, config: SimulatorConfig | None = None):
        self.config = config or SimulatorConfig()
        self.town = generate_town(self.config.town, self.config.seed)
        lidar = self.config.lidar
        self.route = build_route(self.town.streets, self.town.terrain, self.config.route,
                                 rate_hz=lidar.rate_hz)
        available = len(self.route.poses)
        n_scans = self.config.n_scans or available
        if n_scans > available:
            raise ValueError(f'n_scans={n_scans} exceeds the route, which has {available} '
                             'scans: lower n_scans or lengthen route.waypoints')
        self.poses = self.route.poses[:n_scans] @ mount_transform(lidar)
        self.timestamps = np.arange(n_scans, dtype=np.float64) / lidar.rate_hz
        self.lidar = SpinningLidar(lidar)
        self._scene = None

    @property
    def used_config(self) -> SimulatorConfig:
        """Return the config with ``n_scans`` resolved to the number of scans produced."""
        return self.config.model_copy(update={'n_scans': len(self)})

    @property
    def scene(self) -> RaycastScene:
        """Return the Embree scene, built on first use (not pickled: rebuilt per process)."""
        if self._scene is None:
            porous = np.isin(self.town.face_surface,
                             [SURFACE_NAMES.index(name) for name in POROUS_SURFACES])
            dropout = np.zeros(len(SURFACE_NAMES), np.float32)
            for name, chance in SURFACE_DROPOUT.items():
                dropout[SURFACE_NAMES.index(name)] = chance
            labels = np.array([LABEL_IDS[SURFACE_LABELS[name]] for name in SURFACE_NAMES],
                              np.uint16)
            self._scene = RaycastScene(self.town.mesh.vertices, self.town.mesh.faces,
                                       self.town.face_reflectivity, porous,
                                       self.town.ground_texture.lookup,
                                       face_dropout=dropout[self.town.face_surface],
                                       threads=self.config.raycast_threads,
                                       face_label=labels[self.town.face_surface],
                                       ground_label=self.town.ground_texture.label)
        return self._scene

    def __len__(self) -> int:
        """Return the number of scans."""
        return len(self.poses)

    def __getitem__(self, index: int) -> np.ndarray:
        """Scan ``index`` as (N, 4) float32 x, y, z (m, LiDAR frame) and intensity (0-1)."""
        return self.scan(index).points

    def labelled(self, index: int):
        """Scan ``index`` and its (N,) uint32 SemanticKITTI labels (one ray cast)."""
        scan = self.scan(index)
        return scan.points, scan.label

    def scan(self, index: int) -> LidarScan:
        """Scan ``index`` with the beam, mesh face and semantic label of every point."""
        index = int(index)
        if index < 0:
            index += len(self)
        if not 0 <= index < len(self):
            raise IndexError(f'scan {index} out of range for {len(self)} scans')
        rng = np.random.default_rng([self.config.seed, 2, index])
        return self.lidar.scan(self.scene, self.poses[index], rng)

    def __getstate__(self):
        """Pickle without the Embree scene, which cannot be pickled."""
        state = self.__dict__.copy()
        state['_scene'] = None
        return state

    def plot_map(self, path) -> None:
        """Write a PNG of the town's footprint and the route coloured by scan index."""
        import matplotlib
        matplotlib.use('Agg')
        from matplotlib.collections import LineCollection, PolyCollection
        import matplotlib.pyplot as plt

        streets = self.town.streets
        fig, ax = plt.subplots(figsize=(11, 8.5))
        # Streets as filled rectangles, curb to curb.
        a, b = streets.segments()[:, 0], streets.segments()[:, 1]
        u = (b - a) / np.linalg.norm(b - a, axis=1, keepdims=True)
        side = np.stack([-u[:, 1], u[:, 0]], axis=1) * streets.curb_offset_m[:, None]
        ax.add_collection(PolyCollection(np.stack([a - side, b - side, b + side, a + side], 1),
                                         facecolors='0.85', edgecolors='none', zorder=0))
        colours = {'building': '0.45', 'car': 'tab:red', 'wall': 'tab:brown',
                   'fence': 'tab:orange', 'hedge': 'tab:olive'}
        for name, colour in colours.items():
            ax.add_collection(PolyCollection(self.town.footprints[name], facecolors=colour,
                                             edgecolors='none', zorder=1))
        trees = self.town.trees
        ax.scatter(trees[:, 0], trees[:, 1], s=(trees[:, 2] * 1.6) ** 2, color='tab:green',
                   alpha=0.5, linewidths=0, zorder=1)
        xy = self.poses[:, :2, 3]
        segments = np.stack([xy[:-1], xy[1:]], axis=1)
        line = LineCollection(segments, cmap='viridis', linewidths=2.5, zorder=3)
        line.set_array(np.arange(len(segments)))
        ax.add_collection(line)
        fig.colorbar(line, ax=ax, label='scan index', shrink=0.8)
        ax.plot(*xy[0], marker='o', color='k', zorder=4, label='start')
        ax.plot(*xy[-1], marker='s', color='k', zorder=4, label='end')
        corners = streets.nodes.reshape(-1, 2)
        pad = 55.0
        ax.set_xlim(corners[:, 0].min() - pad, corners[:, 0].max() + pad)
        ax.set_ylim(corners[:, 1].min() - pad, corners[:, 1].max() + pad)
        ax.set_aspect('equal')
        ax.set_xlabel('x (m)')
        ax.set_ylabel('y (m)')
        ax.set_title(f'synthetic town, seed {self.config.seed}: {len(self)} scans, '
                     f'{np.linalg.norm(np.diff(xy, axis=0), axis=1).sum():.0f} m')
        ax.legend(loc='upper right')
        fig.savefig(path, dpi=110, bbox_inches='tight')
        plt.close(fig)
