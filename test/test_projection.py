"""Range, normal and intensity images against the authors' golden preprocessing output."""

import numpy as np
from overlapnet_ros.core.images.projection import project, ProjectionConfig
from pydantic import ValidationError
import pytest


@pytest.mark.parametrize('index', [0, 1])
def test_golden_images_match_reference(kitti_dir, index):
    points = np.fromfile(kitti_dir / 'velodyne' / f'{index:06d}.bin',
                         dtype=np.float32).reshape(-1, 4)
    images = project(points)
    reference = kitti_dir / 'reference'
    depth = np.load(reference / 'depth' / f'{index:06d}.npy')
    normal = np.load(reference / 'normal' / f'{index:06d}.npy')
    intensity = np.load(reference / 'intensity' / f'{index:06d}.npy')
    assert images.range_m.shape == (64, 900) and images.range_m.dtype == np.float32
    assert images.normal.shape == (64, 900, 3) and images.intensity.shape == (64, 900)
    assert np.isclose(images.range_m, depth, atol=1e-4).mean() >= 0.999
    assert np.isclose(images.normal, normal, atol=1e-4).all(axis=-1).mean() >= 0.999
    assert np.isclose(images.intensity, intensity, atol=1e-5).mean() >= 0.999


def test_nearest_point_wins_and_empty_is_minus_one():
    # Two points on one ray: the nearer one must own the pixel.
    points = np.array([[10.0, 0.0, 0.0, 0.2], [5.0, 0.0, 0.0, 0.9]], dtype=np.float32)
    images = project(points)
    assert (images.range_m > 0).sum() == 1
    assert images.range_m.max() == pytest.approx(5.0)
    assert images.intensity.max() == pytest.approx(0.9)
    assert (images.range_m[images.range_m <= 0] == -1).all()
    assert (images.normal == -1).all()  # a single point has no neighbours


def test_column_convention_and_range_cap():
    config = ProjectionConfig()
    # Straight ahead (+x) is the image centre column; +y (left) is at a quarter width.
    ahead = project(np.array([[10.0, 0.0, 0.0]], np.float32), config)
    left = project(np.array([[0.0, 10.0, 0.0]], np.float32), config)
    assert np.argwhere(ahead.range_m > 0)[0][1] == 450
    assert np.argwhere(left.range_m > 0)[0][1] == 225
    far = project(np.array([[60.0, 0.0, 0.0]], np.float32), config)
    assert (far.range_m > 0).sum() == 0


def test_normal_of_a_plane_is_its_normal():
    # A dense vertical wall 8 m ahead: normals point back to the sensor along -x.
    ys, zs = np.meshgrid(np.linspace(-6, 6, 400), np.linspace(-3, 0.3, 200))
    wall = np.stack([np.full(ys.size, 8.0), ys.ravel(), zs.ravel()], axis=1)
    images = project(wall.astype(np.float32))
    normals = images.normal[images.valid_normal]
    assert len(normals) > 100
    assert np.abs(normals[:, 0]).mean() > 0.99


def test_normals_wrap_around_the_seam():
    # A ring of points at constant range: the last column's right neighbour is column 0.
    azimuth = np.linspace(-np.pi, np.pi, 5000, endpoint=False)
    rings = [np.stack([10 * np.cos(azimuth), 10 * np.sin(azimuth), np.full_like(azimuth, z)], 1)
             for z in np.linspace(-1.0, -1.6, 16)]
    images = project(np.concatenate(rings).astype(np.float32))
    full = (images.range_m > 0).all(axis=1)
    rows = np.flatnonzero(full & full[np.r_[1:64, 63]])
    assert len(rows) >= 2
    assert images.valid_normal[rows[0], -1]
    assert images.normal[rows[0], -1, 0] == pytest.approx(1.0, abs=0.01)  # points inward


def test_custom_geometry_and_validation():
    config = ProjectionConfig(height=32, width=512, fov_up_deg=10.0, fov_down_deg=-30.0,
                              max_range_m=80.0)
    images = project(np.array([[70.0, 1.0, 0.0, 0.5]], np.float32), config)
    assert images.range_m.shape == (32, 512) and (images.range_m > 0).sum() == 1
    with pytest.raises(ValidationError, match='fov_up_deg'):
        ProjectionConfig(fov_up_deg=-30.0)
    with pytest.raises(ValueError, match='shape'):
        project(np.zeros((10, 2), np.float32))
