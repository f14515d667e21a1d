"""
PointCloud2 decoding and encoding with numpy structured views, no per-point Python.

Works on rclpy messages, rosbags messages and raw fields alike (duck-typed: ``fields`` with
``name, offset, datatype, count``; ``height, width, point_step, row_step, is_bigendian,
data``). Fields are found by name, so any order, padding and mix of types decodes.
"""

from dataclasses import dataclass

import numpy as np
from overlapnet_ros.core.images.projection import finite_rows

# sensor_msgs/PointField datatype codes.
DATATYPES = {1: 'i1', 2: 'u1', 3: 'i2', 4: 'u2', 5: 'i4', 6: 'u4', 7: 'f4', 8: 'f8'}
FLOAT32 = 7
UINT32 = 6
INTENSITY_NAMES = ('intensity', 'i', 'reflectivity', 'remission')
TIME_NAMES = ('t', 'time', 'timestamp', 'time_offset')
LABEL_NAME = 'label'                # integer: SemanticKITTI-packed id, or a class index
PROBABILITIES_NAME = 'probabilities'  # float, count K: class probabilities per point
PROBABILITY_PREFIX = 'prob_'        # or one float field per class: prob_0 ... prob_{K-1}


@dataclass
class Field:
    """One PointField: name, byte offset in the point, datatype code, element count."""

    name: str
    offset: int
    datatype: int
    count: int = 1


@dataclass
class DecodedCloud:
    """
    A decoded scan.

    points: (N, 4) float32 x, y, z (metres) and intensity, finite points only.
    times: (N,) float64 per-point time field if the cloud has one, else None.
    has_intensity: False when the cloud had no intensity field (column filled with 0).
    n_dropped: points removed for NaN/inf coordinates.
    labels: (N,) int64 of a ``label`` field, else None.
    probabilities: (N, K) float32 of a ``probabilities`` field (count K) or of the fields
    ``prob_0`` ... ``prob_{K-1}``, else None.
    field_names: every field the cloud has, for messages about missing ones.
    """

    points: np.ndarray
    times: np.ndarray | None
    has_intensity: bool
    n_dropped: int
    labels: np.ndarray | None = None
    probabilities: np.ndarray | None = None
    field_names: tuple = ()


def _fields_of(msg) -> list:
    return [Field(str(f.name), int(f.offset), int(f.datatype), int(f.count) or 1)
            for f in msg.fields]


def _structured_dtype(fields: list, point_step: int, big_endian: bool) -> np.dtype:
    order = '>' if big_endian else '<'
    names, formats, offsets = [], [], []
    for field in fields:
        if field.datatype not in DATATYPES:
            raise ValueError(f'PointCloud2 field {field.name!r} has unknown datatype code '
                             f'{field.datatype} (valid: 1-8)')
        base = np.dtype(order + DATATYPES[field.datatype])
        end = field.offset + base.itemsize * field.count
        if end > point_step:
            raise ValueError(f'PointCloud2 point_step {point_step} is smaller than field '
                             f'{field.name!r} (ends at byte {end})')
        if field.name in names:
            continue
        names.append(field.name)
        formats.append(base if field.count == 1 else (base, (field.count,)))
        offsets.append(field.offset)
    return np.dtype({'names': names, 'formats': formats, 'offsets': offsets,
                     'itemsize': point_step})


def decode_pointcloud2(msg, semantics: bool = True) -> DecodedCloud:
    """
    Decode a PointCloud2 (rclpy or rosbags message, or any object with its fields).

    semantics: also decode label / probability fields (off: a model without semantics).
    """
    return decode_fields(_fields_of(msg), msg.data, int(msg.height), int(msg.width),
                         int(msg.point_step), int(msg.row_step), bool(msg.is_bigendian),
                         semantics)


def decode_fields(fields: list, data, height: int, width: int, point_step: int,
                  row_step: int, is_bigendian: bool = False,
                  semantics: bool = True) -> DecodedCloud:
    """Decode raw PointCloud2 fields; raises ValueError naming what is wrong."""
    names = {f.name for f in fields}
    missing = [axis for axis in 'xyz' if axis not in names]
    if missing:
        raise ValueError(f'PointCloud2 has no {"/".join(missing)} field '
                         f'(fields: {sorted(names)})')
    if point_step <= 0:
        raise ValueError(f'PointCloud2 point_step must be positive, got {point_step}')
    if row_step < width * point_step:
        raise ValueError(f'PointCloud2 row_step {row_step} is smaller than '
                         f'width x point_step = {width * point_step}')
    dtype = _structured_dtype(fields, point_step, is_bigendian)
    buffer = np.frombuffer(data, dtype=np.uint8)
    if buffer.size < row_step * height:
        raise ValueError(f'PointCloud2 data has {buffer.size} bytes, fewer than '
                         f'row_step x height = {row_step * height}')
    if height == 0 or width == 0:
        cloud = np.zeros(0, dtype=dtype)
    elif row_step == width * point_step:
        cloud = buffer[:row_step * height].view(dtype)
    else:  # padded rows: drop the tail of each row before viewing as points
        rows = buffer[:row_step * height].reshape(height, row_step)[:, :width * point_step]
        cloud = np.ascontiguousarray(rows).reshape(-1).view(dtype)

    intensity_name = next((n for n in INTENSITY_NAMES if n in names), None)
    time_name = next((n for n in TIME_NAMES if n in names), None)
    points = np.empty((len(cloud), 4), dtype=np.float32)
    for column, name in enumerate(('x', 'y', 'z', intensity_name)):
        if name is None:
            points[:, column] = 0.0
        else:
            points[:, column] = _first(cloud[name])
    finite = finite_rows(points[:, :3])
    n_dropped = int(len(cloud) - np.count_nonzero(finite))
    times = None if time_name is None else _first(cloud[time_name]).astype(np.float64)
    labels, probabilities = _semantics(cloud, fields) if semantics else (None, None)
    if n_dropped:
        points = points[finite]
        times = None if times is None else times[finite]
        labels = None if labels is None else labels[finite]
        probabilities = None if probabilities is None else probabilities[finite]
    return DecodedCloud(points=points, times=times, has_intensity=intensity_name is not None,
                        n_dropped=n_dropped, labels=labels, probabilities=probabilities,
                        field_names=tuple(sorted(names)))


def _semantics(cloud: np.ndarray, fields: list):
    """Per-point labels (N,) int64 and class probabilities (N, K) float32, or None each."""
    kinds = {f.name: f for f in fields}
    labels = probabilities = None
    if LABEL_NAME in kinds:
        if np.dtype(DATATYPES[kinds[LABEL_NAME].datatype]).kind not in 'iu':
            raise ValueError(f'PointCloud2 field {LABEL_NAME!r} must be an integer type, got '
                             f'{DATATYPES[kinds[LABEL_NAME].datatype]}')
        labels = _first(cloud[LABEL_NAME]).astype(np.int64)
    if PROBABILITIES_NAME in kinds:
        column = cloud[PROBABILITIES_NAME]
        probabilities = (column if column.ndim > 1 else column[:, None]).astype(np.float32)
    else:
        count = 0
        while f'{PROBABILITY_PREFIX}{count}' in kinds:
            count += 1
        if count:
            probabilities = np.stack([cloud[f'{PROBABILITY_PREFIX}{k}'] for k in range(count)],
                                     axis=1).astype(np.float32)
    return labels, probabilities


def _first(column: np.ndarray) -> np.ndarray:
    """First element of a multi-count field, the field itself otherwise."""
    return column[:, 0] if column.ndim > 1 else column


def encode_xyzi(points: np.ndarray, labels: np.ndarray | None = None) -> dict:
    """
    Encode (N, 4) float32 x, y, z, intensity as the fields of an unorganised PointCloud2.

    labels: (N,) SemanticKITTI uint32 labels, written as a fifth field ``label`` (uint32).
    Returns a dict with height, width, fields (list of Field), point_step, row_step,
    is_bigendian, is_dense and data (bytes), ready to copy into either message type.
    """
    points = np.ascontiguousarray(points, dtype=np.float32)
    if points.ndim != 2 or points.shape[1] != 4:
        raise ValueError(f'points must be (N, 4) float32, got shape {points.shape}')
    fields = [Field(name, 4 * i, FLOAT32, 1) for i, name in enumerate('x y z intensity'.split())]
    data = points
    if labels is not None:
        labels = np.asarray(labels)
        if labels.shape != (len(points),):
            raise ValueError(f'labels must be ({len(points)},), got shape {labels.shape}')
        fields.append(Field(LABEL_NAME, 16, UINT32, 1))
        data = np.empty(len(points), [('xyzi', '<f4', 4), ('label', '<u4')])
        data['xyzi'], data['label'] = points, labels
    step = 4 * len(fields)
    return {'height': 1, 'width': len(points), 'fields': fields, 'point_step': step,
            'row_step': step * len(points), 'is_bigendian': False, 'is_dense': True,
            'data': data.tobytes()}
