"""
``overlapnet simulate``: ray cast a drive through the synthetic town to a KITTI folder or bag.

Writes the sequence (KITTI: ``velodyne/*.bin``, ``labels/*.label`` (SemanticKITTI ids),
``poses.txt`` with identity ``Tr``, ``calib.txt``, ``times.txt``; rosbag2: PointCloud2 with a
uint32 ``label`` field on ``/points`` and ground truth on ``/ground_truth``), plus
``map.png`` (town and route) and ``simulator.yaml`` (the config used; pass it back with
``--config`` to reproduce the data).
"""

import json
from pathlib import Path
import shutil
import time

_KITTI_FILES = ('poses.txt', 'times.txt', 'calib.txt', 'map.png', 'simulator.yaml')


def load_config(path, seed=None, n_scans=None):
    """Read a ``SimulatorConfig`` from YAML (or defaults) and apply command-line overrides."""
    import yaml
    from overlapnet_ros.data.simulator import SimulatorConfig
    data = {}
    if path is not None:
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f'simulator config not found: {path}')
        data = yaml.safe_load(path.read_text()) or {}
        if not isinstance(data, dict):
            raise ValueError(f'{path}: expected a mapping of simulator settings')
    if seed is not None:
        data['seed'] = seed
    if n_scans is not None:
        data['n_scans'] = n_scans
    return SimulatorConfig.model_validate(data)


def _prepare(out: Path, fmt: str, overwrite: bool) -> None:
    """Refuse to mix new output with old unless asked; then clear only what we write."""
    if not out.exists() or (out.is_dir() and not any(out.iterdir())):
        if fmt == 'rosbag2' and out.exists():
            out.rmdir()  # rosbag2 creates the bag folder itself
        return
    if not overwrite:
        raise ValueError(f'{out} exists and is not empty (use --overwrite to replace a '
                         'simulated sequence there)')
    if fmt == 'rosbag2':
        if not (out / 'metadata.yaml').is_file():
            raise ValueError(f'{out} is not a rosbag2 folder; refusing to delete it')
        shutil.rmtree(out)
        return
    if (out / 'velodyne').is_dir():
        for scan in (out / 'velodyne').glob('*.bin'):
            scan.unlink()
    if (out / 'labels').is_dir():
        for labels in (out / 'labels').glob('*.label'):
            labels.unlink()
    for name in _KITTI_FILES:
        (out / name).unlink(missing_ok=True)


def run(args) -> int:
    """Simulate the sequence and write it with its map and config."""
    import yaml
    from overlapnet_ros.data.simulator import SimulatedSequence

    config = load_config(args.config, seed=args.seed, n_scans=args.scans)
    out = Path(args.out)
    _prepare(out, args.format, args.overwrite)
    sequence = SimulatedSequence(config)
    start = time.perf_counter()
    if args.format == 'kitti':
        from overlapnet_ros.data.kitti import write_kitti_sequence
        write_kitti_sequence(sequence, out)
    else:
        from overlapnet_ros.data.rosbag import write_sequence_bag
        write_sequence_bag(sequence, out, storage=args.storage)
    elapsed = time.perf_counter() - start
    sequence.plot_map(out / 'map.png')
    (out / 'simulator.yaml').write_text(
        yaml.safe_dump(sequence.used_config.model_dump(mode='json'), sort_keys=False))
    print(json.dumps({'scans': len(sequence), 'seed': config.seed, 'format': args.format,
                      'out': str(out), 'seconds': round(elapsed, 1),
                      'ms_per_scan': round(1e3 * elapsed / len(sequence), 1)}))
    return 0


def register(subparsers):
    """Add the ``simulate`` verb."""
    parser = subparsers.add_parser(
        'simulate', help='simulate a 64-beam LiDAR drive through a synthetic town',
        description='Build a seeded synthetic town (streets, buildings, trees, cars, poles, '
                    'fences, uneven ground), drive a route that closes several loops (one '
                    'in the other lane, three in reverse) and ray cast an HDL-64E-like '
                    'sensor at 10 Hz. Writes a KITTI folder or a rosbag2 with ground-truth '
                    'poses, map.png and simulator.yaml.')
    parser.add_argument('--out', required=True, help='output folder (KITTI) or bag folder')
    parser.add_argument('--seed', type=int, help='town and noise seed (default 0)')
    parser.add_argument('--scans', type=int, help='keep the first N scans (default: the '
                        'whole route, ~1,100 scans)')
    parser.add_argument('--format', choices=('kitti', 'rosbag2'), default='kitti')
    parser.add_argument('--storage', choices=('mcap', 'sqlite3'), default='mcap',
                        help='rosbag2 storage plugin')
    parser.add_argument('--config', help='simulator.yaml to start from (flags override it)')
    parser.add_argument('--overwrite', action='store_true',
                        help='replace a simulated sequence already in --out')
    parser.set_defaults(run=run)
