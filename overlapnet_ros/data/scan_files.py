"""Read a single LiDAR scan file: KITTI ``.bin``, ``.npy`` or ASCII/binary ``.pcd``."""

from pathlib import Path

import numpy as np
from overlapnet_ros.core.images.projection import finite_rows


def read_scan(path) -> np.ndarray:
    """
    Read a scan as an (N, 4) float32 array of x, y, z (metres) and intensity.

    ``.bin``: KITTI float32 x, y, z, remission. ``.npy``: (N, 3) or (N, >=4) array.
    ``.pcd``: ASCII or binary PCD with x, y, z and optional intensity. Intensity is zero
    when the file has none.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f'scan file not found: {path}')
    suffix = path.suffix.lower()
    if suffix == '.bin':
        size = path.stat().st_size
        if size % 16:
            raise ValueError(f'{path}: KITTI .bin size {size} bytes is not a multiple of 16 '
                             '(float32 x, y, z, remission)')
        points = np.fromfile(path, dtype=np.float32).reshape(-1, 4)
    elif suffix == '.npy':
        array = np.load(path, allow_pickle=False)
        if array.ndim != 2 or array.shape[1] < 3:
            raise ValueError(f'{path}: expected an (N, 3) or (N, 4) array, got {array.shape}')
        points = _with_intensity(array[:, :4])
    elif suffix == '.pcd':
        points = _read_pcd(path)
    else:
        raise ValueError(f'{path}: unknown scan format {suffix!r} (use .bin, .npy or .pcd)')
    return np.ascontiguousarray(points, dtype=np.float32)


def _with_intensity(points: np.ndarray) -> np.ndarray:
    if points.shape[1] == 4:
        return points.astype(np.float32)
    return np.concatenate([points, np.zeros((len(points), 1))], axis=1).astype(np.float32)


_PCD_TYPES = {('F', 4): 'f4', ('F', 8): 'f8', ('U', 1): 'u1', ('U', 2): 'u2', ('U', 4): 'u4',
              ('I', 1): 'i1', ('I', 2): 'i2', ('I', 4): 'i4', ('U', 8): 'u8', ('I', 8): 'i8'}


def _read_pcd(path: Path) -> np.ndarray:
    blob = path.read_bytes()
    header = {}
    offset = 0
    while True:
        end = blob.index(b'\n', offset)
        line = blob[offset:end].decode('ascii', errors='replace').strip()
        offset = end + 1
        if not line or line.startswith('#'):
            continue
        key, *values = line.split()
        header[key.upper()] = values
        if key.upper() == 'DATA':
            break
    fields = header['FIELDS']
    sizes = [int(s) for s in header['SIZE']]
    types = header['TYPE']
    counts = [int(c) for c in header.get('COUNT', ['1'] * len(fields))]
    n_points = int(header['POINTS'][0])
    dtype = np.dtype([(name if count == 1 else f'{name}_{i}', _PCD_TYPES[(t, s)])
                      for name, t, s, count in zip(fields, types, sizes, counts)
                      for i in range(count)])
    mode = header['DATA'][0].lower()
    if mode == 'ascii':
        table = np.loadtxt(blob[offset:].decode('ascii').splitlines(), ndmin=2)
        cloud = np.zeros(len(table), dtype=dtype)
        for i, name in enumerate(dtype.names):
            cloud[name] = table[:, i]
    elif mode == 'binary':
        cloud = np.frombuffer(blob, dtype=dtype, count=n_points, offset=offset)
    else:
        raise ValueError(f'{path}: PCD DATA {mode!r} is not supported (ascii or binary)')
    if not {'x', 'y', 'z'} <= set(dtype.names):
        raise ValueError(f'{path}: PCD has no x, y, z fields (has {fields})')
    columns = [cloud['x'], cloud['y'], cloud['z']]
    columns.append(cloud['intensity'] if 'intensity' in dtype.names else np.zeros(len(cloud)))
    points = np.stack(columns, axis=1).astype(np.float32)
    return points[finite_rows(points)]
