"""``overlapnet preprocess``: one scan to range, normal and intensity images (eq. 1)."""

import json
from pathlib import Path

import numpy as np
from overlapnet_ros.core.images.projection import ProjectionConfig


def add_projection_options(parser):
    """Add one option per projection parameter, defaults from ProjectionConfig."""
    defaults = ProjectionConfig()
    group = parser.add_argument_group('projection')
    group.add_argument('--height', type=int, default=defaults.height, help='image rows')
    group.add_argument('--width', type=int, default=defaults.width, help='image columns')
    group.add_argument('--fov-up', type=float, default=defaults.fov_up_deg,
                       help='upper field-of-view edge, degrees')
    group.add_argument('--fov-down', type=float, default=defaults.fov_down_deg,
                       help='lower field-of-view edge, degrees')
    group.add_argument('--max-range', type=float, default=defaults.max_range_m,
                       help='drop points at or beyond this range, metres')


def projection_config(args) -> ProjectionConfig:
    """Build the ProjectionConfig of parsed projection options (validated)."""
    try:
        return ProjectionConfig(height=args.height, width=args.width, fov_up_deg=args.fov_up,
                                fov_down_deg=args.fov_down, max_range_m=args.max_range)
    except Exception as error:
        raise ValueError(f'bad projection parameters: {error}') from error


def save_preview(images, path: Path):
    """Write a PNG with the range, normal and intensity images stacked."""
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(3, 1, figsize=(12, 4.5))
    valid = images.range_m > 0
    axes[0].imshow(np.where(valid, images.range_m, np.nan), cmap='viridis')
    axes[1].imshow(np.where(valid[..., None], 0.5 * (images.normal + 1.0), 0.0))
    axes[2].imshow(np.where(valid, images.intensity, np.nan), cmap='gray')
    for axis, title in zip(axes, ('range [m]', 'normal', 'intensity')):
        axis.set_title(title, fontsize=9)
        axis.axis('off')
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def run(args) -> int:
    """Read the scan, project it, write the arrays and the preview."""
    from overlapnet_ros.core.images.projection import project
    from overlapnet_ros.data.scan_files import read_scan
    config = projection_config(args)
    points = read_scan(args.scan)
    images = project(points, config)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    np.save(out / 'range.npy', images.range_m)
    np.save(out / 'normal.npy', images.normal)
    np.save(out / 'intensity.npy', images.intensity)
    save_preview(images, out / 'images.png')
    valid = images.valid
    print(json.dumps({'points': len(points), 'valid_pixels': round(float(valid.mean()), 4),
                      'valid_normals': round(float(images.valid_normal.mean()), 4),
                      'out': str(out)}))
    return 0


def register(subparsers):
    """Add the ``preprocess`` verb."""
    parser = subparsers.add_parser(
        'preprocess', help='project a scan to range/normal/intensity images',
        description='Project a KITTI .bin, .pcd or .npy scan to the range, normal and '
                    'intensity images of OverlapNet (eq. 1); writes range.npy, normal.npy, '
                    'intensity.npy and images.png.')
    parser.add_argument('scan', help='scan file (.bin, .pcd, .npy)')
    parser.add_argument('--out', required=True, help='output folder')
    add_projection_options(parser)
    parser.set_defaults(run=run)
