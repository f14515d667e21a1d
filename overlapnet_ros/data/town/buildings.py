"""
The lots along a street side of the synthetic town: buildings, gardens and open lots.

Buildings of varied footprint and height set back from the sidewalk (some with a recessed
upper storey, an L wing or a gable roof), front yards with boundaries and shrubs, backyard
trees, boundaries between lots.
"""

import numpy as np
from overlapnet_ros.data.town.config import TownConfig
from overlapnet_ros.data.town.props import (add_boundary, add_bushes, add_car, add_tree,
                                            boundary_kind)


def add_lots(builder, config: TownConfig, at, yaw, front, t_start, t_end, rng):
    """Queue the lots along one street side, from the sidewalk's back edge outwards."""
    height_scale = rng.uniform(0.7, 1.2)
    t = t_start + 1.0 + rng.uniform(*config.lot_gap_m)
    while t + config.frontage_m[0] <= t_end:
        width = min(rng.uniform(*config.frontage_m), t_end - t)
        kind = rng.random()
        mid = t + width / 2
        if kind < config.garden_probability:
            add_garden(builder, config, at, yaw, front, t, width, rng)
        elif kind > 1.0 - config.open_lot_probability:
            cars = t + 1.5 + np.arange(0, width - 3.0, 2.8)
            keep = rng.random(len(cars)) < 0.6
            add_car(builder, rng, at(cars[keep], front + rng.uniform(3, 6)),
                    np.full(keep.sum(), yaw + np.pi / 2))
        else:
            setback = rng.uniform(*config.setback_m)
            depth = rng.uniform(*config.building_depth_m)
            height = min(rng.uniform(*config.building_height_m) * height_scale,
                         config.building_height_m[1])
            style = rng.random()
            if height > 10.0 and style < 0.35:
                lower = height * rng.uniform(0.45, 0.65)
                inset = rng.uniform(2.0, 4.0)
                builder.add('box', 'building', at(mid, front + setback + depth / 2), yaw,
                            (width, depth, lower + 0.5), -0.5)
                builder.add('box', 'building',
                            at(mid, front + setback + (depth + inset) / 2), yaw,
                            (width - rng.uniform(0, 3), depth - inset, height - lower), lower)
            else:
                builder.add('box', 'building', at(mid, front + setback + depth / 2), yaw,
                            (width, depth, height + 0.5), -0.5)
                if style < 0.6:
                    wing = width * rng.uniform(0.3, 0.5)
                    wing_depth = rng.uniform(6.0, 14.0)
                    end = t + wing / 2 if rng.random() < 0.5 else t + width - wing / 2
                    builder.add('box', 'building',
                                at(end, front + setback + depth + wing_depth / 2), yaw,
                                (wing, wing_depth, height * rng.uniform(0.6, 1.0) + 0.5), -0.5)
                if height < 12.0 and rng.random() < 0.4:
                    builder.add('gable', 'roof', at(mid, front + setback + depth / 2), yaw,
                                (width, depth, rng.uniform(1.5, 3.5)), height)
            if setback > 2.0 and rng.random() < config.front_boundary_probability:
                add_boundary(builder, at, yaw, front, t, width, rng)
            n_bushes = rng.poisson(setback / 2.0)
            add_bushes(builder, rng, at(t + rng.uniform(0.5, width - 0.5, n_bushes),
                                        front + rng.uniform(0.8, max(1.0, setback - 0.5),
                                                            n_bushes)))
            if rng.random() < config.backyard_tree_probability:
                add_tree(builder, rng, at(t + rng.uniform(1.0, width - 1.0),
                                          front + setback + depth + rng.uniform(2.0, 10.0)))
        gap = rng.uniform(*config.lot_gap_m)
        if gap > 1.0 and rng.random() < config.side_boundary_probability:
            # Boundaries between lots stop rays that would run through to the block interior.
            kind, thickness, height = boundary_kind(rng)
            run = rng.uniform(8.0, 20.0)
            builder.add('box', kind, at(t + width + gap / 2, front + 0.5 + run / 2),
                        yaw + np.pi / 2, (run, thickness, height + 0.2), -0.2)
        t += width + gap


def add_garden(builder, config, at, yaw, front, t, width, rng):
    """Queue a garden lot: boundary, one to three trees, sometimes a small house at the back."""
    add_boundary(builder, at, yaw, front, t, width, rng)
    n = rng.integers(1, 4)
    add_tree(builder, rng, at(t + rng.uniform(1.5, width - 1.5, n),
                              front + rng.uniform(3, 14, n)))
    if rng.random() < 0.5 and width > 9.0:
        house = rng.uniform(7.0, min(11.0, width - 2.0))
        depth = rng.uniform(7.0, 10.0)
        builder.add('box', 'building', at(t + width / 2, front + rng.uniform(9, 14) + depth / 2),
                    yaw, (house, depth, rng.uniform(3.5, 6.5)), -0.5)
