"""
Semantic classes: SemanticKITTI label ids, the 20 classes RangeNet++ predicts, and their packing.

A SemanticKITTI ``.label`` file holds one uint32 per point: the semantic id in the lower
16 bits, an instance id in the upper 16. The 34 semantic ids (``LABEL_NAMES``) fold into
the 20 classes of the learning map (``CLASS_NAMES``, class 0 ``unlabeled``), which is what
RangeNet++ outputs probabilities over and what the paper's semantic channel reduces by PCA
to 3 values (Sec. III-A). Class indices here always mean those 20 classes.
"""

import numpy as np

LABEL_NAMES = {
    0: 'unlabeled', 1: 'outlier', 10: 'car', 11: 'bicycle', 13: 'bus', 15: 'motorcycle',
    16: 'on-rails', 18: 'truck', 20: 'other-vehicle', 30: 'person', 31: 'bicyclist',
    32: 'motorcyclist', 40: 'road', 44: 'parking', 48: 'sidewalk', 49: 'other-ground',
    50: 'building', 51: 'fence', 52: 'other-structure', 60: 'lane-marking', 70: 'vegetation',
    71: 'trunk', 72: 'terrain', 80: 'pole', 81: 'traffic-sign', 99: 'other-object',
    252: 'moving-car', 253: 'moving-bicyclist', 254: 'moving-person',
    255: 'moving-motorcyclist', 256: 'moving-on-rails', 257: 'moving-bus',
    258: 'moving-truck', 259: 'moving-other-vehicle'}
LABEL_IDS = {name: label for label, name in LABEL_NAMES.items()}
CLASS_NAMES = ('unlabeled', 'car', 'bicycle', 'motorcycle', 'truck', 'other-vehicle', 'person',
               'bicyclist', 'motorcyclist', 'road', 'parking', 'sidewalk', 'other-ground',
               'building', 'fence', 'vegetation', 'trunk', 'terrain', 'pole', 'traffic-sign')
N_CLASSES = len(CLASS_NAMES)
# Semantic id -> class: moving objects fold into their static class, lane markings into
# road, outliers, other-structure and other-object into unlabeled.
_FOLDED = {'outlier': 'unlabeled', 'bus': 'other-vehicle', 'on-rails': 'other-vehicle',
           'other-structure': 'unlabeled', 'lane-marking': 'road', 'other-object': 'unlabeled',
           'moving-car': 'car', 'moving-bicyclist': 'bicyclist', 'moving-person': 'person',
           'moving-motorcyclist': 'motorcyclist', 'moving-on-rails': 'other-vehicle',
           'moving-bus': 'other-vehicle', 'moving-truck': 'truck',
           'moving-other-vehicle': 'other-vehicle'}
LEARNING_MAP = {label: CLASS_NAMES.index(_FOLDED.get(name, name))
                for label, name in LABEL_NAMES.items()}
_LOOKUP = np.zeros(1 << 16, np.uint8)  # any id not in LABEL_NAMES is unlabeled
_LOOKUP[list(LEARNING_MAP)] = list(LEARNING_MAP.values())
EMPTY_CLASS = 255  # a pixel without a point, in class images


def semantic_ids(labels: np.ndarray) -> np.ndarray:
    """Return the semantic ids (lower 16 bits) of SemanticKITTI-packed labels; (N,) uint16."""
    labels = np.asarray(labels)
    if labels.ndim != 1 or not np.issubdtype(labels.dtype, np.integer):
        raise ValueError(f'labels must be a 1-D integer array, got {labels.dtype} '
                         f'{labels.shape}')
    return (labels.astype(np.uint32) & 0xFFFF).astype(np.uint16)


def label_classes(labels: np.ndarray) -> np.ndarray:
    """Map SemanticKITTI labels (packed uint32 or ids) to classes 0-19; (N,) uint8."""
    return _LOOKUP[semantic_ids(labels)]


def one_hot(classes: np.ndarray, n_classes: int = N_CLASSES) -> np.ndarray:
    """Return (N, n_classes) float32 one-hot probabilities of (N,) class indices."""
    classes = np.asarray(classes)
    out = np.zeros((len(classes), n_classes), np.float32)
    out[np.arange(len(classes)), classes] = 1.0
    return out


def point_semantics(labels: np.ndarray | None, probabilities: np.ndarray | None,
                    encoding: str = 'semantic_kitti'):
    """
    Return the per-point semantics a model's ``semantic`` channel is built from, or None.

    Probabilities (N, K) win over labels; labels are SemanticKITTI-packed ids
    (``encoding='semantic_kitti'``) or class indices 0-19 (``'class'``). Returns (N, K)
    float32 probabilities or (N,) uint8 classes (one-hot probabilities).
    """
    if probabilities is not None:
        return np.asarray(probabilities, np.float32)
    if labels is None:
        return None
    if encoding == 'semantic_kitti':
        return label_classes(labels)
    if encoding != 'class':
        raise ValueError(f"label encoding must be 'semantic_kitti' or 'class', got {encoding!r}")
    labels = np.asarray(labels)
    if len(labels) and (labels.min() < 0 or labels.max() >= N_CLASSES):
        raise ValueError(f'class labels must lie in 0-{N_CLASSES - 1}, got '
                         f'{labels.min()}-{labels.max()}')
    return labels.astype(np.uint8)


def read_label_file(path, n_points: int | None = None) -> np.ndarray:
    """
    Read a SemanticKITTI ``.label`` file: (N,) uint32, semantic id in the lower 16 bits.

    n_points: the scan's point count; a file of another length is a ValueError naming it.
    """
    labels = np.fromfile(path, dtype='<u4')
    if n_points is not None and len(labels) != n_points:
        raise ValueError(f'{path}: {len(labels)} labels for a scan of {n_points} points')
    return labels


def labelled_scan(sequence, index: int):
    """
    Scan ``index`` and its (N,) uint32 SemanticKITTI labels, or None where it has none.

    A sequence with labels has ``labelled(index) -> (points, labels | None)``.
    """
    if hasattr(sequence, 'labelled'):
        return sequence.labelled(index)
    return sequence[index], None
