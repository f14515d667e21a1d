"""
Small objects of the synthetic town: trees, shrubs, parked cars, street furniture, boundaries.

Each ``add_*`` queues instances on a ``MeshBuilder``, drawing sizes from the given RNG.
"""

import numpy as np
from overlapnet_ros.data.town.config import TownConfig
from overlapnet_ros.data.town.surfaces import SURFACES


def add_tree(builder, rng, xy, scale=1.0):
    """Queue trees at (M, 2): a trunk and a lumpy ellipsoid crown."""
    m = len(xy)
    if m == 0:
        return
    radius = rng.uniform(1.4, 3.2, m) * scale
    trunk_h = rng.uniform(1.5, 2.8, m) * scale
    builder.add('prism', 'trunk', xy, rng.uniform(0, np.pi, m),
                np.column_stack([np.repeat(rng.uniform(0.2, 0.45, m), 2).reshape(m, 2),
                                 trunk_h + radius]), -0.2)
    vertical = rng.uniform(0.8, 1.4, m)
    builder.add('sphere', 'foliage', xy, rng.uniform(0, np.pi, m),
                np.column_stack([radius, radius * rng.uniform(0.85, 1.15, m), radius * vertical]),
                trunk_h + radius * vertical * 0.9)


def add_bushes(builder, rng, xy):
    """Queue shrubs at (M, 2): small lumpy ellipsoids on the ground."""
    m = len(xy)
    if m:
        radius = rng.uniform(0.4, 1.0, m)
        builder.add('sphere', 'hedge', xy, rng.uniform(0, np.pi, m),
                    np.column_stack([radius, radius, radius * rng.uniform(0.7, 1.2, m)]),
                    radius * 0.6)


def add_car(builder, rng, xy, yaw):
    """Queue parked cars at (M, 2) with headings (M,): body, glass cabin; some vans."""
    m = len(xy)
    if m == 0:
        return
    length, width = rng.uniform(3.8, 4.9, m), rng.uniform(1.70, 1.95, m)
    van = rng.random(m) < 0.15
    body_h = np.where(van, rng.uniform(1.6, 2.1, m), rng.uniform(0.55, 0.75, m))
    paint = rng.uniform(*SURFACES['car'], m)
    builder.add('box', 'car', xy, yaw, np.column_stack([length, width, body_h]), 0.3, paint)
    car = ~van
    forward = np.column_stack([np.cos(yaw), np.sin(yaw)])[car]
    shift = rng.uniform(-0.4, 0.0, car.sum())[:, None] * forward
    builder.add('box', 'glass', xy[car] + shift, yaw[car],
                np.column_stack([length[car] * rng.uniform(0.45, 0.6, car.sum()),
                                 width[car] * 0.9, rng.uniform(0.4, 0.55, car.sum())]),
                0.3 + body_h[car])


def add_furniture(builder, config: TownConfig, at, yaw, curb, start, end, rng):
    """Queue small street furniture on the sidewalk: bins, bollards, benches, signs."""
    n = rng.poisson((end - start) / config.furniture_spacing_m)
    t = rng.uniform(start + 1.0, end - 1.0, n)
    offset = curb + rng.choice([0.4, 0.6, config.sidewalk_width_m - 0.4], n)
    kind = rng.integers(0, 4, n)
    sizes = np.array([[0.6, 0.6, 1.1], [0.25, 0.25, 0.9], [1.8, 0.6, 0.9], [0.08, 0.08, 2.6]])
    builder.add('box', 'furniture', at(t, offset), np.full(n, yaw), sizes[kind], -0.1)
    signs = kind == 3
    builder.add('box', 'sign', at(t[signs], offset[signs]), np.full(signs.sum(), yaw + np.pi / 2),
                (0.7, 0.04, 0.7), 2.0)


def boundary_kind(rng):
    """Draw a fence, wall or hedge: surface name, thickness and height in metres."""
    kind = str(rng.choice(['fence', 'wall', 'hedge']))
    thickness, height = {'fence': (0.05, rng.uniform(1.0, 1.8)),
                         'wall': (0.3, rng.uniform(0.8, 2.2)),
                         'hedge': (0.8, rng.uniform(1.0, 2.0))}[kind]
    return kind, thickness, height


def add_boundary(builder, at, yaw, front, t, width, rng):
    """Queue a fence, wall or hedge along a lot's front, with a gate gap."""
    kind, thickness, height = boundary_kind(rng)
    gate = min(2.0, width / 4)
    builder.add('box', kind, at(t + (width - gate) / 2, front + 0.2 + thickness / 2), yaw,
                (width - gate, thickness, height + 0.2), -0.2)
