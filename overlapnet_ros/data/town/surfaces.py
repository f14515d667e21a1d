"""
Surface classes of the synthetic town: names, reflectivity ranges and how beams treat them.

A face's class is an index into ``SURFACE_NAMES``; the ray caster reads ``POROUS_SURFACES``
and ``SURFACE_DROPOUT``, the mesh builder draws reflectivities from ``SURFACES``.
"""

# Surface classes and the reflectivity range an object of that class draws from.
SURFACES = {
    'ground': (0.0, 0.0), 'sidewalk': (0.32, 0.42), 'curb': (0.35, 0.50),
    'building': (0.25, 0.60), 'roof': (0.20, 0.40), 'car': (0.05, 0.80),
    'glass': (0.03, 0.12), 'pole': (0.35, 0.60), 'trunk': (0.30, 0.45),
    'foliage': (0.35, 0.55), 'fence': (0.25, 0.55), 'wall': (0.30, 0.60),
    'hedge': (0.35, 0.50), 'furniture': (0.20, 0.55), 'sign': (0.75, 0.95),
}
SURFACE_NAMES = tuple(SURFACES)
# The SemanticKITTI class of each surface; the ground's comes from its label raster (road,
# parking, lane-marking, terrain). Curbs are sidewalk and garden walls building, as
# SemanticKITTI annotates them; benches, bins and bollards are other-object.
SURFACE_LABELS = {
    'ground': 'terrain', 'sidewalk': 'sidewalk', 'curb': 'sidewalk', 'building': 'building',
    'roof': 'building', 'car': 'car', 'glass': 'building', 'pole': 'pole', 'trunk': 'trunk',
    'foliage': 'vegetation', 'fence': 'fence', 'wall': 'building', 'hedge': 'vegetation',
    'furniture': 'other-object', 'sign': 'traffic-sign',
}
# Foliage is porous: returns come from inside the crown, not its hull.
POROUS_SURFACES = ('foliage', 'hedge')
# Extra chance that a return is lost on a surface: most of the beam passes through glass.
SURFACE_DROPOUT = {'glass': 0.6}
