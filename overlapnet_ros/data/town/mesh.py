"""
Mesh assembly for the synthetic town: unit templates and ``MeshBuilder``.

Parts are queued as template instances (box, gable roof, prism, icosphere) or finished
meshes, each with a surface class and reflectivity, and built into one set of arrays in
bulk; box footprints and tree crowns are kept for the map.
"""

import numpy as np
from overlapnet_ros.data.town.surfaces import SURFACE_NAMES, SURFACES
from overlapnet_ros.data.town.terrain import Terrain
import trimesh

# Unit templates: box in [-.5, .5]^2 x [0, 1]; gable roof (ridge along x) on the same base;
# hexagonal prism of unit diameter; icosphere of unit radius.
_BOX_VERTICES = np.array([[-.5, -.5, 0], [.5, -.5, 0], [.5, .5, 0], [-.5, .5, 0],
                          [-.5, -.5, 1], [.5, -.5, 1], [.5, .5, 1], [-.5, .5, 1]], float)
_BOX_FACES = np.array([[0, 2, 1], [0, 3, 2], [4, 5, 6], [4, 6, 7], [0, 1, 5], [0, 5, 4],
                       [1, 2, 6], [1, 6, 5], [2, 3, 7], [2, 7, 6], [3, 0, 4], [3, 4, 7]])
_GABLE_VERTICES = np.array([[-.5, -.5, 0], [.5, -.5, 0], [.5, .5, 0], [-.5, .5, 0],
                            [-.5, 0, 1], [.5, 0, 1]], float)
_GABLE_FACES = np.array([[0, 2, 1], [0, 3, 2], [0, 1, 5], [0, 5, 4], [2, 3, 4], [2, 4, 5],
                         [0, 4, 3], [1, 2, 5]])
_ANGLES = np.arange(6) * np.pi / 3
_PRISM_VERTICES = np.concatenate([
    np.stack([0.5 * np.cos(_ANGLES), 0.5 * np.sin(_ANGLES), np.zeros(6)], axis=1),
    np.stack([0.5 * np.cos(_ANGLES), 0.5 * np.sin(_ANGLES), np.ones(6)], axis=1)])
_PRISM_FACES = np.array([f for k in range(6) for f in (
    [k, (k + 1) % 6, 6 + (k + 1) % 6], [k, 6 + (k + 1) % 6, 6 + k])]
    + [[0, k, k + 1] for k in range(1, 5)] + [[6, 6 + k + 1, 6 + k] for k in range(1, 5)])
_SPHERE = trimesh.creation.icosphere(subdivisions=1)
_TEMPLATES = {'box': (_BOX_VERTICES, _BOX_FACES), 'gable': (_GABLE_VERTICES, _GABLE_FACES),
              'prism': (_PRISM_VERTICES, _PRISM_FACES),
              'sphere': (np.asarray(_SPHERE.vertices), np.asarray(_SPHERE.faces))}
_FOOTPRINT_SURFACES = ('building', 'car', 'wall', 'fence', 'hedge')


class MeshBuilder:
    """Collect template instances and ground-draped strips, then build one mesh in bulk."""

    def __init__(self, terrain: Terrain, rng: np.random.Generator):
        self.terrain = terrain
        self.rng = rng
        self.instances = {}
        self.meshes = []

    def add(self, template, surface, center_xy, yaw, size, z_rel, reflectivity=None):
        """
        Queue instances of a template standing on the ground.

        center_xy: (M, 2); yaw: (M,) rad; size: (M, 3) metres; z_rel: (M,) base height above
        the ground at the centre; reflectivity: (M,) or None to draw from the class range.
        """
        center_xy = np.atleast_2d(center_xy)
        m = len(center_xy)
        if reflectivity is None:
            reflectivity = self.rng.uniform(*SURFACES[surface], m)
        fields = (center_xy, np.broadcast_to(yaw, (m,)), np.broadcast_to(size, (m, 3)),
                  np.broadcast_to(z_rel, (m,)), np.broadcast_to(reflectivity, (m,)))
        self.instances.setdefault((template, surface), []).append(fields)

    def add_strip(self, left_xy, right_xy, z_left, z_right, surface, reflectivity):
        """Queue a ribbon between two (K, 2) polylines at heights z above the ground."""
        left = np.column_stack([left_xy, self.terrain.height(left_xy) + z_left])
        right = np.column_stack([right_xy, self.terrain.height(right_xy) + z_right])
        k = len(left)
        i = np.arange(k - 1)
        faces = np.concatenate([np.stack([i, i + 1, k + i + 1], 1),
                                np.stack([i, k + i + 1, k + i], 1)])
        self.add_mesh(np.concatenate([left, right]), faces, surface, reflectivity)

    def add_mesh(self, vertices, faces, surface, reflectivity):
        """Queue a finished (V, 3) / (F, 3) mesh with one reflectivity (NaN: ground texture)."""
        self.meshes.append((vertices, faces, surface, reflectivity))

    def build(self):
        """Return vertices (V, 3), faces (F, 3), face surface (F,) uint8, reflectivity (F,)."""
        self.footprint_list = {name: [] for name in _FOOTPRINT_SURFACES}
        self.tree_list = []
        for (template, surface), chunks in sorted(self.instances.items()):
            center, yaw, size, z_rel, refl = (np.concatenate(c) for c in zip(*chunks))
            vertices = self._place(template, center, yaw, size, z_rel)
            faces = _TEMPLATES[template][1]
            n_v = vertices.shape[1]
            offsets = (np.arange(len(center)) * n_v)[:, None, None]
            self.meshes.append((vertices.reshape(-1, 3), (faces[None] + offsets).reshape(-1, 3),
                                surface, np.repeat(refl, len(faces))))
            if surface in _FOOTPRINT_SURFACES and template == 'box':
                self.footprint_list[surface].append(vertices[:, :4, :2])
            if surface == 'foliage' and template == 'sphere':
                self.tree_list.append(np.column_stack([center, size[:, :2].mean(axis=1)]))
        all_v, all_f, all_s, all_r = [], [], [], []
        count = 0
        for vertices, faces, surface, refl in self.meshes:
            all_v.append(vertices)
            all_f.append(faces + count)
            all_s.append(np.full(len(faces), SURFACE_NAMES.index(surface), np.uint8))
            all_r.append(np.broadcast_to(np.asarray(refl, np.float32), (len(faces),)))
            count += len(vertices)
        return (np.concatenate(all_v), np.concatenate(all_f).astype(np.int64),
                np.concatenate(all_s), np.concatenate(all_r).astype(np.float32))

    def _place(self, template, center, yaw, size, z_rel):
        local = _TEMPLATES[template][0][None] * size[:, None, :]
        if template == 'sphere':
            # Lumpy crowns: scale each vertex radially.
            local = local * self.rng.uniform(0.8, 1.2, local.shape[:2])[..., None]
        c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
        base = self.terrain.height(center) + z_rel
        return np.stack([center[:, :1] + c * local[..., 0] - s * local[..., 1],
                         center[:, 1:] + s * local[..., 0] + c * local[..., 1],
                         base[:, None] + local[..., 2]], axis=-1)

    def footprints(self):
        """Surface name -> (M, 4, 2) rectangles of the boxes built."""
        return {k: np.concatenate(v) if v else np.zeros((0, 4, 2))
                for k, v in self.footprint_list.items()}

    def trees(self):
        """(T, 3) tree positions and crown radii."""
        return np.concatenate(self.tree_list) if self.tree_list else np.zeros((0, 3))
