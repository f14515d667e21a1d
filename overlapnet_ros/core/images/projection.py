"""
Spherical projection of a LiDAR scan to range, vertex, normal and intensity images (eq. 1).

Conventions follow the OverlapNet authors' preprocessing so that their released weights and
golden images apply unchanged: column ``u = 0.5 (1 - atan2(y, x) / pi) W``, row
``v = (1 - (asin(z / r) + |fov_down|) / fov) H``, both floored and clipped, the nearest
point wins a pixel, and empty pixels hold -1.
"""

from dataclasses import dataclass

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator


class ProjectionConfig(BaseModel):
    """Range-image geometry. Defaults are the authors' (KITTI HDL-64E, 64x900)."""

    model_config = ConfigDict(extra='forbid', frozen=True)

    height: int = Field(64, gt=0, description='rows of the range image')
    width: int = Field(900, gt=0, description='columns of the range image')
    fov_up_deg: float = Field(3.0, description='upper edge of the vertical field of view')
    fov_down_deg: float = Field(-25.0, description='lower edge of the vertical field of view')
    max_range_m: float = Field(50.0, gt=0, description='points at or beyond are dropped')
    min_range_m: float = Field(0.0, ge=0, description='points at or below are dropped')

    @model_validator(mode='after')
    def _check_fov(self):
        if self.fov_up_deg <= self.fov_down_deg:
            raise ValueError(
                f'fov_up_deg ({self.fov_up_deg}) must be above fov_down_deg '
                f'({self.fov_down_deg})')
        if self.min_range_m >= self.max_range_m:
            raise ValueError('min_range_m must be below max_range_m')
        return self


@dataclass
class RangeImages:
    """
    The images of one scan. Empty pixels are -1 in every image.

    range_m: (H, W) float32, metres. vertex: (H, W, 3) float32, metres, sensor frame.
    normal: (H, W, 3) float32, unit vectors. intensity: (H, W) float32.
    """

    range_m: np.ndarray
    vertex: np.ndarray
    normal: np.ndarray
    intensity: np.ndarray

    @property
    def valid(self) -> np.ndarray:
        """(H, W) bool: pixels that hold a point."""
        return self.range_m > 0

    @property
    def valid_normal(self) -> np.ndarray:
        """(H, W) bool: pixels with a normal (empty ones are (-1, -1, -1))."""
        return ~(self.normal == -1.0).all(axis=-1)


def squared_norms(xyz: np.ndarray) -> np.ndarray:
    """(N,) x^2 + y^2 + z^2 of (N, 3+) points, column by column."""
    # 0.2-0.3 ms for a 124k-point cloud, einsum over the rows 0.8 (the same values)
    x, y, z = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    return x * x + y * y + z * z


def finite_rows(values: np.ndarray) -> np.ndarray:
    """(N,) bool: rows of an (N, C) array whose values are all finite."""
    # per column: .all(axis=1) over a short axis is ~20x slower (3 ms for a 124k-point cloud)
    finite = np.isfinite(values[:, 0])
    for column in range(1, values.shape[1]):
        finite &= np.isfinite(values[:, column])
    return finite


def pixel_coordinates(points_xyz: np.ndarray, config: ProjectionConfig):
    """
    Image row, column and range of each point (eq. 1), without any range filter.

    points_xyz: (N, 3) finite points, metres. Returns rows (N,) int32, cols (N,) int32
    (clipped to the image) and range (N,) float32.
    """
    xyz = np.asarray(points_xyz, dtype=np.float32)
    rng = np.sqrt(squared_norms(xyz))
    with np.errstate(invalid='ignore', divide='ignore'):
        rows, cols = _pixels(xyz, rng, config)
    return rows, cols, rng


def _pixels(points_xyz: np.ndarray, range_m: np.ndarray, config: ProjectionConfig):
    """Rows and columns (int32) of finite points with positive range."""
    x, y, z = points_xyz[:, 0], points_xyz[:, 1], points_xyz[:, 2]
    fov_down = np.deg2rad(config.fov_down_deg)
    fov = np.deg2rad(config.fov_up_deg) - fov_down
    # Same operation order as the authors' code, so floors agree bit for bit.
    cols = np.arctan2(y, x)
    cols /= -np.pi
    cols += 1.0
    cols *= 0.5
    cols *= config.width
    rows = np.arcsin(np.clip(z / range_m, -1.0, 1.0))
    rows -= fov_down
    rows /= fov
    np.subtract(1.0, rows, out=rows)
    rows *= config.height
    cols = np.clip(np.floor(cols, out=cols), 0, config.width - 1, out=cols).astype(np.int32)
    rows = np.clip(np.floor(rows, out=rows), 0, config.height - 1, out=rows).astype(np.int32)
    return rows, cols


def project(points: np.ndarray, config: ProjectionConfig | None = None) -> RangeImages:
    """
    Project a scan to its range, vertex, normal and intensity images.

    points: (N, 3) or (N, 4) float array: x, y, z in metres and optionally intensity
    (zeros when absent). Points with non-finite coordinates are ignored.
    """
    config = config or ProjectionConfig()
    points = np.asarray(points, dtype=np.float32)
    if points.ndim != 2 or points.shape[1] not in (3, 4):
        raise ValueError(f'points must be (N, 3) or (N, 4), got shape {points.shape}')
    xyz = points[:, :3]
    rng = np.sqrt(squared_norms(xyz))
    # NaN/inf coordinates give a NaN/inf range, which fails both comparisons.
    keep = (rng > config.min_range_m) & (rng < config.max_range_m)
    h, w = config.height, config.width
    with np.errstate(invalid='ignore', divide='ignore'):
        rows, cols = _pixels(xyz, rng, config)
    # Every point gets a bin; the points filtered out share an extra one, h * w. Copying
    # only the winners at the end is cheaper than copying the kept points first.
    flat = rows * w + cols
    flat[~keep] = h * w

    # Nearest point wins: the minimum range per pixel, then the points that attain it.
    best = np.full(h * w + 1, np.inf, dtype=np.float32)
    np.minimum.at(best, flat, rng)
    winner = np.flatnonzero((rng == best[flat]) & keep)
    flat = flat[winner]

    range_image = np.full(h * w, -1.0, dtype=np.float32)
    range_image[flat] = rng[winner]
    chosen = points[winner]
    # Images are built as component planes (3, H, W): every operation on them is then a
    # contiguous vector op (the (H, W, 3) layout made the normals 10x slower), and the
    # network's (C, H, W) input takes them as they are. The (H, W, 3) fields are views.
    vertex = np.full((3, h * w), -1.0, dtype=np.float32)
    for axis in range(3):
        vertex[axis, flat] = chosen[:, axis]
    intensity = np.full(h * w, -1.0, dtype=np.float32)
    intensity[flat] = chosen[:, 3] if points.shape[1] == 4 else 0.0
    range_image = range_image.reshape(h, w)
    vertex = vertex.reshape(3, h, w)
    return RangeImages(range_m=range_image, vertex=np.moveaxis(vertex, 0, -1),
                       normal=np.moveaxis(_normal_planes(range_image, vertex), 0, -1),
                       intensity=intensity.reshape(h, w))


def _normal_planes(range_image: np.ndarray, planes: np.ndarray) -> np.ndarray:
    """
    Compute normals from the right neighbour (wrapping at the 360 degree seam) and below.

    n = normalise((v - p) x (u - p)) for pixel p, right neighbour u and lower neighbour v;
    -1 where p, u or v is empty or degenerate, and on the last row. range_image: (H, W)
    float32; planes: (3, H, W) float32 vertex planes. Returns (3, H, W) float32 planes.
    """
    h, w = range_image.shape
    p = planes[:, :-1]
    du = np.empty((3, h - 1, w), dtype=np.float32)  # right neighbour, column 0 after W-1
    np.subtract(planes[:, :-1, 1:], p[:, :, :-1], out=du[:, :, :-1])
    np.subtract(planes[:, :-1, :1], p[:, :, -1:], out=du[:, :, -1:])
    dv = planes[:, 1:] - p
    filled = range_image > 0
    valid = filled[:-1] & filled[1:]
    valid[:, :-1] &= filled[:-1, 1:]
    valid[:, -1] &= filled[:-1, 0]
    # The authors normalise u - p and v - p first; the direction of the cross product does
    # not depend on it (the normals differ by float rounding, < 2e-5).
    n = np.empty((3, h - 1, w), dtype=np.float32)
    for axis in range(3):
        a, b = (axis + 1) % 3, (axis + 2) % 3
        np.multiply(dv[a], du[b], out=n[axis])
        n[axis] -= dv[b] * du[a]
    norm = np.sqrt(np.einsum('chw,chw->hw', n, n))
    valid &= norm > 0  # a repeated point, or u - p parallel to v - p
    normal = np.full((3, h, w), -1.0, dtype=np.float32)
    np.divide(n, norm, out=normal[:, :-1], where=valid)
    return normal
