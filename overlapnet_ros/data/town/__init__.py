"""
Seeded synthetic town for the LiDAR simulator: streets, buildings, street furniture, ground.

A jittered grid of streets (``StreetNetwork``): residential streets with one lane each way,
an avenue with two, parking lanes, raised sidewalks and curbs, lane markings. Lots along
every street side hold buildings of varied footprints and heights set back from the
sidewalk (some with a recessed upper storey, an L wing or a gable roof), gardens behind
fences, walls and hedges, and open lots; then street trees, light poles, street furniture
and parked cars; trees scattered outside the town; a gently undulating ground
(``Terrain``). Everything is one ``trimesh.Trimesh`` with a surface class and a reflectivity
per face; the ground's reflectivity (asphalt, lane markings, grass) comes from a raster
(``GroundTexture``). The same seed always gives the same town.

Modules: ``config`` (TownConfig), ``surfaces`` (surface classes), ``streets``, ``terrain``
(height and ground texture), ``mesh`` (templates and the builder), ``props`` (trees, cars,
furniture, boundaries), ``buildings`` (the lots), ``generate`` (generate_town, Town).
"""

from overlapnet_ros.data.town.config import TownConfig
from overlapnet_ros.data.town.generate import generate_town, Town
from overlapnet_ros.data.town.streets import make_streets, StreetNetwork
from overlapnet_ros.data.town.surfaces import (POROUS_SURFACES, SURFACE_DROPOUT, SURFACE_LABELS,
                                               SURFACE_NAMES, SURFACES)
from overlapnet_ros.data.town.terrain import GroundTexture, make_terrain, Terrain

__all__ = ['generate_town', 'GroundTexture', 'make_streets', 'make_terrain', 'POROUS_SURFACES',
           'StreetNetwork', 'SURFACE_DROPOUT', 'SURFACE_LABELS', 'SURFACE_NAMES', 'SURFACES',
           'Terrain', 'Town', 'TownConfig']
