"""``overlapnet ground-truth``: overlap and yaw of scan pairs of a sequence (eq. 3)."""

import json
from pathlib import Path
import time

import numpy as np
from tqdm import tqdm


def run(args) -> int:
    """Compute the pairs' ground truth and write pairs, overlap and yaw_deg to an npz."""
    from overlapnet_ros.core.geometry.poses import relative_yaw_deg
    from overlapnet_ros.core.images.ground_truth import (GroundTruthConfig, make_pairs,
                                                         sequence_pair_overlaps)
    from overlapnet_ros.data.datasets import open_sequence
    sequence = open_sequence(args.sequence, poses_file=args.poses)
    if sequence.poses is None:
        raise ValueError(f'{args.sequence}: no poses, ground truth needs them (--poses)')
    config = GroundTruthConfig(epsilon_m=args.epsilon, max_range_m=args.max_range,
                               normalization=args.normalization)
    pairs = make_pairs(len(sequence), args.pairs)
    start = time.perf_counter()
    with tqdm(total=len(pairs), desc='ground truth', unit='pair') as bar:
        overlap = sequence_pair_overlaps(sequence, sequence.poses, pairs, config,
                                         progress=bar.update, workers=args.workers)
    seconds = time.perf_counter() - start
    yaw = relative_yaw_deg(sequence.poses[pairs[:, 0]], sequence.poses[pairs[:, 1]])
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(out, pairs=pairs, overlap=overlap, yaw_deg=yaw.astype(np.float32))
    print(json.dumps({'pairs': len(pairs), 'loops_over_0.3': int((overlap > 0.3).sum()),
                      'seconds': round(seconds, 2),
                      'pairs_per_second': round(len(pairs) / max(seconds, 1e-9), 1),
                      'out': str(out)}))
    return 0


def register(subparsers):
    """Add the ``ground-truth`` verb."""
    parser = subparsers.add_parser(
        'ground-truth', help='ground-truth overlap and yaw of scan pairs',
        description='Compute the ground-truth overlap (eq. 3) and relative yaw of scan pairs '
                    'of a sequence with poses; writes pairs (M x 2: current, reference), '
                    'overlap (M) and yaw_deg (M) to an .npz file.')
    parser.add_argument('sequence', help='KITTI folder, Ford Campus folder or rosbag2')
    parser.add_argument('--out', required=True, help='output .npz file')
    parser.add_argument('--pairs', default='all', help='"all" (every i > j) or "window:K"')
    parser.add_argument('--poses', help='KITTI poses file if not SEQUENCE/poses.txt')
    parser.add_argument('--epsilon', type=float, default=1.0, help='range agreement, metres')
    parser.add_argument('--max-range', type=float, default=75.0, help='range cap, metres')
    parser.add_argument('--normalization', choices=('current', 'min'), default='current',
                        help="divide by the current scan's valid pixels or eq. 3's min")
    parser.add_argument('--workers', type=int, default=1, help='processes to use')
    parser.set_defaults(run=run)
