"""
The street grid of the synthetic town: ``StreetNetwork`` and the seeded ``make_streets``.

Intersections on a jittered grid, a straight street between grid neighbours, avenues with
more lanes; the cross-section (lanes, parking lane, curb, sidewalk) is measured from each
street's centre line.
"""

from dataclasses import dataclass

import numpy as np
from overlapnet_ros.data.town.config import TownConfig


@dataclass
class StreetNetwork:
    """
    Street grid: intersection ``(i, j)`` lies at ``nodes[i, j]`` ((nx, ny, 2) float64, m).

    Every pair of grid neighbours is joined by a straight street; ``edges`` lists them as
    (E, 2, 2) int grid indices, ``lanes`` (E,) their lanes per direction. Cross-section from
    the centre line: the lanes, a parking lane, the curb at ``curb_offset_m``, the sidewalk.
    """

    nodes: np.ndarray
    edges: np.ndarray
    lanes: np.ndarray
    lane_width_m: float
    parking_width_m: float
    sidewalk_width_m: float

    @property
    def curb_offset_m(self) -> np.ndarray:
        """(E,) distance from each street's centre line to its curbs, metres."""
        return self.lanes * self.lane_width_m + self.parking_width_m

    def clearance_m(self, node) -> float:
        """Half width of the widest street meeting at grid node ``(i, j)``, metres."""
        at_node = (self.edges == np.asarray(node)).all(axis=-1).any(axis=-1)
        return float(self.curb_offset_m[at_node].max())

    def edge_index(self, a, b) -> int:
        """Index of the street joining grid nodes ``a`` and ``b`` (either order)."""
        match = np.flatnonzero(((self.edges == [a, b]).all(axis=(1, 2)))
                               | ((self.edges == [b, a]).all(axis=(1, 2))))
        if len(match) == 0:
            raise ValueError(f'no street joins {tuple(a)} and {tuple(b)}')
        return int(match[0])

    def lane_offset_m(self, edge: int, lane: int) -> float:
        """Distance from street ``edge``'s centre line to the middle of ``lane`` (0 = inner)."""
        if not 0 <= lane < self.lanes[edge]:
            raise ValueError(f'lane {lane} does not exist on street {self.edges[edge].tolist()} '
                             f'({self.lanes[edge]} lane(s) per direction)')
        return (lane + 0.5) * self.lane_width_m

    def segments(self) -> np.ndarray:
        """Street end points, (E, 2, 2) float64 metres."""
        return self.nodes[self.edges[..., 0], self.edges[..., 1]]


def make_streets(config: TownConfig, rng: np.random.Generator) -> StreetNetwork:
    """Lay out the jittered street grid, centred on the origin."""
    xs = np.concatenate([[0.0], np.cumsum(rng.uniform(*config.block_size_m, config.blocks_x))])
    ys = np.concatenate([[0.0], np.cumsum(rng.uniform(*config.block_size_m, config.blocks_y))])
    nodes = np.stack(np.meshgrid(xs, ys, indexing='ij'), axis=-1)
    nodes = nodes + rng.uniform(-config.node_jitter_m, config.node_jitter_m, nodes.shape)
    nodes -= nodes.reshape(-1, 2).mean(axis=0)
    nx, ny = nodes.shape[:2]
    edges = [((i, j), (i + 1, j)) for i in range(nx - 1) for j in range(ny)]
    edges += [((i, j), (i, j + 1)) for i in range(nx) for j in range(ny - 1)]
    edges = np.array(edges, dtype=np.int64)
    west_east = edges[:, 0, 1] == edges[:, 1, 1]
    avenue = (west_east & np.isin(edges[:, 0, 1], config.avenue_rows)) | (
        ~west_east & np.isin(edges[:, 0, 0], config.avenue_columns))
    lanes = np.where(avenue, config.avenue_lanes_per_direction, config.lanes_per_direction)
    return StreetNetwork(nodes=nodes, edges=edges, lanes=lanes,
                         lane_width_m=config.lane_width_m,
                         parking_width_m=config.parking_width_m,
                         sidewalk_width_m=config.sidewalk_width_m)
