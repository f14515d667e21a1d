"""
Kinds of environment the simulator drives through: named presets of its town, route and sensor.

- ``town`` (the default): the jittered grid of mixed blocks, KITTI 00-like;
- ``dense``: short blocks of tall, tightly packed buildings, few gardens or trees, many
  parked cars (a city centre);
- ``suburb``: irregular streets (large intersection jitter) of low houses set back in
  gardens behind hedges, fences and walls, open lots, many trees (KITTI 05/06/07-like);
- ``open``: long blocks with sparse low buildings, mostly open lots and scattered trees,
  few parked cars, driven faster (country roads, KITTI 03/10-like).

The same default route runs through each (its waypoints are grid intersections), so every
preset closes same-direction, crossing and reverse revisits. ``environment_parts(name)``
gives the town, route and sensor settings of a ``SimulatorConfig``.
"""

from overlapnet_ros.data.lidar_sim import LidarConfig
from overlapnet_ros.data.route import RouteConfig
from overlapnet_ros.data.town import TownConfig

# Overrides of (TownConfig, RouteConfig, LidarConfig) per environment.
ENVIRONMENTS = {
    'town': ({}, {}, {}),
    'dense': ({'block_size_m': (70.0, 85.0), 'setback_m': (0.0, 1.0),
               'frontage_m': (8.0, 18.0), 'lot_gap_m': (0.0, 0.5),
               'building_height_m': (9.0, 30.0), 'garden_probability': 0.03,
               'open_lot_probability': 0.02, 'street_tree_probability': 0.35,
               'parked_car_probability': (0.6, 0.95)},
              {'cruise_speed_mps': 8.0}, {}),
    'suburb': ({'block_size_m': (90.0, 120.0), 'node_jitter_m': 9.0, 'setback_m': (4.0, 10.0),
                'frontage_m': (14.0, 30.0), 'lot_gap_m': (4.0, 12.0),
                'building_depth_m': (8.0, 14.0), 'building_height_m': (3.5, 8.0),
                'garden_probability': 0.45, 'open_lot_probability': 0.2,
                'street_tree_probability': 0.95, 'backyard_tree_probability': 0.9,
                'front_boundary_probability': 0.8, 'parked_car_probability': (0.1, 0.5),
                'outskirts_tree_density_per_km2': 6000.0},
               {'cruise_speed_mps': 12.0}, {}),
    'open': ({'block_size_m': (150.0, 200.0), 'node_jitter_m': 6.0, 'frontage_m': (10.0, 25.0),
              'lot_gap_m': (10.0, 40.0), 'building_height_m': (3.0, 7.0),
              'garden_probability': 0.1, 'open_lot_probability': 0.75,
              'street_tree_probability': 0.3, 'parked_car_probability': (0.0, 0.15),
              'pole_spacing_m': (30.0, 50.0), 'outskirts_tree_density_per_km2': 1500.0,
              'terrain_amplitude_m': 3.0},
             {'cruise_speed_mps': 20.0}, {}),
}


def environment_parts(name: str):
    """(TownConfig, RouteConfig, LidarConfig) of a preset; ValueError naming the choices."""
    if name not in ENVIRONMENTS:
        raise ValueError(f'unknown environment {name!r}; choose one of {sorted(ENVIRONMENTS)}')
    town, route, lidar = ENVIRONMENTS[name]
    return TownConfig(**town), RouteConfig(**route), LidarConfig(**lidar)
