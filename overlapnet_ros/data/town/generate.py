"""
``generate_town``: the seeded synthetic town and the order in which its parts are drawn.

Streets and terrain first, then both sides of every street (sidewalks, curbs, parked cars,
trees, poles, furniture, lots), the outskirts' trees, the ground texture; the draws happen
in this order from two RNGs seeded by ``seed``, so the same seed always gives the same town.
"""

from dataclasses import dataclass

import numpy as np
from overlapnet_ros.data.town.buildings import add_lots
from overlapnet_ros.data.town.config import TownConfig
from overlapnet_ros.data.town.mesh import MeshBuilder
from overlapnet_ros.data.town.props import add_car, add_furniture, add_tree
from overlapnet_ros.data.town.streets import make_streets, StreetNetwork
from overlapnet_ros.data.town.surfaces import SURFACES
from overlapnet_ros.data.town.terrain import (add_ground, GroundTexture, make_terrain,
                                              rasterise_ground, Terrain)
import trimesh


@dataclass
class Town:
    """
    A generated town.

    mesh: one ``trimesh.Trimesh`` (metres, world frame). face_surface: (F,) uint8 index into
    ``SURFACE_NAMES``. face_reflectivity: (F,) float32 in [0, 1], NaN on ground faces, whose
    reflectivity is ``ground_texture.lookup``. footprints: surface name -> (M, 4, 2) corner
    rectangles, for maps. trees: (T, 3) x, y, crown radius in metres.
    """

    mesh: trimesh.Trimesh
    face_surface: np.ndarray
    face_reflectivity: np.ndarray
    streets: StreetNetwork
    terrain: Terrain
    ground_texture: GroundTexture
    footprints: dict
    trees: np.ndarray


def _add_street_side(builder, streets: StreetNetwork, config: TownConfig, edge: int, side, rng):
    """Queue one side of one street: sidewalk, curb, parked cars, trees, poles and lots."""
    a, b = streets.segments()[edge]
    length = float(np.linalg.norm(b - a))
    u = (b - a) / length
    out = side * np.array([-u[1], u[0]])
    yaw = float(np.arctan2(u[1], u[0]))
    curb, walk = float(streets.curb_offset_m[edge]), config.sidewalk_width_m
    # Sidewalks and lots stop where the widest crossing street's curb begins.
    start = streets.clearance_m(streets.edges[edge, 0])
    end = length - streets.clearance_m(streets.edges[edge, 1])

    def at(t, offset):
        t, offset = np.broadcast_arrays(np.atleast_1d(t), np.atleast_1d(offset))
        return a + u * t[:, None] + out * offset[:, None]

    t = np.linspace(start, end, max(2, int((end - start) / 2.0) + 1))
    h_curb = config.curb_height_m
    builder.add_strip(at(t, curb), at(t, curb + walk), h_curb, h_curb, 'sidewalk',
                      rng.uniform(*SURFACES['sidewalk']))
    builder.add_strip(at(t, curb), at(t, curb), -0.05, h_curb, 'curb',
                      rng.uniform(*SURFACES['curb']))
    builder.add_strip(at(t, curb + walk), at(t, curb + walk), -0.05, h_curb, 'curb',
                      rng.uniform(*SURFACES['curb']))

    # Parked cars face the traffic direction of their side (right-hand traffic).
    slots = start + 8.0 + np.cumsum(rng.uniform(5.5, 7.0, int(length / 5.5)))
    slots = slots[slots < end - 8.0]
    slots = slots[rng.random(len(slots)) < rng.uniform(*config.parked_car_probability)]
    car_yaw = yaw + (np.pi if side > 0 else 0.0) + rng.normal(0, np.radians(2), len(slots))
    add_car(builder, rng, at(slots, curb - config.parking_width_m / 2
                             + rng.uniform(-0.2, 0.2, len(slots))), car_yaw)

    if rng.random() < config.street_tree_probability:
        spacing = rng.uniform(*config.street_tree_spacing_m)
        trees = np.arange(start + walk + rng.uniform(0, spacing), end - walk, spacing)
        add_tree(builder, rng, at(trees, curb + 1.0), scale=rng.uniform(0.8, 1.1))
    poles = np.arange(start + rng.uniform(2, 15), end, rng.uniform(*config.pole_spacing_m))
    pole_h = rng.uniform(6.0, 9.0)
    builder.add('prism', 'pole', at(poles, curb + 0.5), 0.0, (0.18, 0.18, pole_h + 0.2), -0.2)
    builder.add('box', 'pole', at(poles, curb - 0.4), yaw + np.pi / 2, (1.8, 0.15, 0.15),
                pole_h - 0.15)
    add_furniture(builder, config, at, yaw, curb, start, end, rng)
    add_lots(builder, config, at, yaw, curb + walk, start + walk, end - walk - 1.0, rng)


def _add_outskirts(builder, rng, lo, hi, inner_lo, inner_hi, density_per_km2):
    """Queue scattered trees between the town's lots and the edge of the ground."""
    area_km2 = np.prod(hi - lo) / 1e6
    xy = rng.uniform(lo, hi, (rng.poisson(density_per_km2 * area_km2), 2))
    outside = ((xy < inner_lo) | (xy > inner_hi)).any(axis=1)
    add_tree(builder, rng, xy[outside], scale=1.2)


def generate_town(config: TownConfig | None = None, seed: int = 0) -> Town:
    """Generate the town of ``seed``: streets, terrain, ground texture and the combined mesh."""
    config = config or TownConfig()
    rng = np.random.default_rng([seed, 0])
    streets = make_streets(config, rng)
    terrain = make_terrain(config, rng)
    builder = MeshBuilder(terrain, np.random.default_rng([seed, 1]))
    corners = streets.nodes.reshape(-1, 2)
    lo, hi = corners.min(axis=0) - config.margin_m, corners.max(axis=0) + config.margin_m
    add_ground(builder, lo, hi, config.ground_resolution_m)
    for edge in range(len(streets.edges)):
        for side in (1.0, -1.0):
            _add_street_side(builder, streets, config, edge, side, rng)
    lots_extent = (streets.curb_offset_m.max() + config.sidewalk_width_m + config.setback_m[1]
                   + config.building_depth_m[1] + 10.0)
    _add_outskirts(builder, rng, lo, hi, corners.min(axis=0) - lots_extent,
                   corners.max(axis=0) + lots_extent, config.outskirts_tree_density_per_km2)
    texture, ground_labels = rasterise_ground(streets, lo, hi, config.texture_resolution_m, rng)
    vertices, faces, surface, reflectivity = builder.build()
    mesh = trimesh.Trimesh(vertices=vertices, faces=faces, process=False)
    return Town(mesh=mesh, face_surface=surface, face_reflectivity=reflectivity,
                streets=streets, terrain=terrain,
                ground_texture=GroundTexture(values=texture, origin=lo, labels=ground_labels,
                                             resolution_m=config.texture_resolution_m),
                footprints=builder.footprints(), trees=builder.trees())
