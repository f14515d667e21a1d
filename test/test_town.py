"""
The synthetic town of seed 0 is the one recorded before data/town.py became a package.

The golden numbers were taken from the single-file ``town.py``; any change in the order of
the random draws changes the counts, so a refactor that alters the data fails here.
"""

import numpy as np
from overlapnet_ros.data.simulator import SimulatedSequence, SimulatorConfig
from overlapnet_ros.data.town import (generate_town, POROUS_SURFACES, SURFACE_DROPOUT,
                                      SURFACE_NAMES, TownConfig)

# Faces per surface class, in SURFACE_NAMES order.
GOLDEN_FACES = [174220, 4548, 9096, 3228, 272, 4200, 3648, 5216, 25860, 103440, 696, 756,
                11744, 4584, 1164]
GOLDEN_FOOTPRINTS = {'building': 269, 'car': 350, 'wall': 63, 'fence': 58, 'hedge': 52}


def test_public_names_stay_importable_from_the_package():
    assert SURFACE_NAMES[0] == 'ground' and len(SURFACE_NAMES) == len(GOLDEN_FACES)
    assert set(POROUS_SURFACES) <= set(SURFACE_NAMES) and 'glass' in SURFACE_DROPOUT
    assert TownConfig().blocks_x == 4


def test_seed_0_town_matches_the_recorded_one():
    town = generate_town(TownConfig(), seed=0)
    assert len(town.mesh.vertices) == 193442
    assert np.bincount(town.face_surface, minlength=len(SURFACE_NAMES)).tolist() == GOLDEN_FACES
    assert {k: len(v) for k, v in town.footprints.items()} == GOLDEN_FOOTPRINTS
    assert town.trees.shape == (1293, 3)
    assert town.ground_texture.values.shape == (2246, 2480)
    assert int(town.ground_texture.values.sum(dtype=np.int64)) == 597746679
    np.testing.assert_allclose(town.streets.nodes[0, 0],
                               [-169.87198116157435, -139.68467890609915], rtol=1e-12)
    np.testing.assert_allclose(town.terrain.height(np.array([10.0, 20.0])), -0.10162863578784434,
                               rtol=1e-9)
    np.testing.assert_allclose(np.asarray(town.mesh.vertices)[:, 0].sum(), -823702.2711515594,
                               rtol=1e-9)
    np.testing.assert_allclose(np.nansum(town.face_reflectivity), 76310.765625, rtol=1e-6)


def test_seed_0_scan_630_matches_the_recorded_one():
    sequence = SimulatedSequence(SimulatorConfig(seed=0))
    assert len(sequence) == 1088
    np.testing.assert_allclose(sequence.poses[630, :3, 3],
                               [-37.59688472690439, -51.34649466104392, 1.5444637086511648],
                               rtol=1e-12)
    scan = sequence[630]
    assert scan.shape == (110373, 4) and scan.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(scan[:, :3], axis=1).mean(), 13.59232234954834,
                               rtol=1e-5)
    np.testing.assert_allclose(scan[:, 3].mean(), 0.2953490912914276, rtol=1e-5)
