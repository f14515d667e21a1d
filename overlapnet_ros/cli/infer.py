"""``overlapnet infer``: overlap and relative yaw of one pair of scans, printed as JSON."""

import argparse
import json
from pathlib import Path

import numpy as np


def register(subparsers):
    """Add the ``infer`` subcommand."""
    parser = subparsers.add_parser(
        'infer', help='predict overlap and relative yaw of two scans',
        description='Print {"overlap": ..., "yaw_deg": ...} for SCAN_A (current) and SCAN_B '
                    '(reference); yaw_deg is the yaw of B seen from A, counter-clockwise '
                    'positive. Scans: KITTI .bin, .pcd or .npy.',
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    parser.add_argument('scan_a', type=Path, metavar='SCAN_A')
    parser.add_argument('scan_b', type=Path, metavar='SCAN_B')
    parser.add_argument('--weights', default=None,
                        help='checkpoint (.pt) from training or convert-keras, or a shipped '
                             'model: all_cues (default: the geometric default)')
    semantics = parser.add_mutually_exclusive_group()
    semantics.add_argument('--probabilities', type=Path, nargs=2, metavar=('PROBS_A', 'PROBS_B'),
                           help='per-point class probabilities (.npy, N x K) for a model with '
                                "the 'semantic' channel")
    semantics.add_argument('--labels', type=Path, nargs=2, metavar=('LABELS_A', 'LABELS_B'),
                           help='SemanticKITTI .label files of the two scans, for a model '
                                "with the 'semantic' channel")
    parser.add_argument('--reference', action='store_true',
                        help='use the float32 reference path instead of the fast path')
    parser.add_argument('--threads', type=int, default=None, help='torch CPU threads')
    parser.set_defaults(run=run)


def run(args) -> int:
    """Load the model, preprocess both scans, run both heads, print JSON."""
    # torch is imported here, not at module level, so `overlapnet --help` stays fast.
    import torch
    from overlapnet_ros.core.network.checkpoint import load_checkpoint, weights_path
    from overlapnet_ros.core.network.inference import FastOverlapNet
    from overlapnet_ros.core.images.channels import scan_input
    from overlapnet_ros.data.scan_files import read_scan
    args.weights = weights_path(args.weights)
    if args.threads:
        torch.set_num_threads(args.threads)
    model = load_checkpoint(args.weights)
    probabilities = [None, None]
    if args.probabilities:
        probabilities = [np.load(path, allow_pickle=False) for path in args.probabilities]
    elif args.labels:
        from overlapnet_ros.core.images.semantics import label_classes, read_label_file
        probabilities = [label_classes(read_label_file(path, len(read_scan(scan))))
                         for path, scan in zip(args.labels, (args.scan_a, args.scan_b))]
    inputs = np.stack([scan_input(read_scan(path), model.config, probs)
                       for path, probs in zip((args.scan_a, args.scan_b), probabilities)])
    if args.reference:
        with torch.no_grad():
            overlap, logits = model(torch.from_numpy(inputs[:1]), torch.from_numpy(inputs[1:]))
        overlap = float(overlap[0])
        yaw = float(model.yaw_deg(logits)[0])
    else:
        fast = FastOverlapNet(model)
        features = fast.embed(inputs)
        overlaps, yaws = fast.overlap_and_yaw(features[0], features[1:])
        overlap, yaw = float(overlaps[0]), float(yaws[0])
    print(json.dumps({'overlap': round(overlap, 6), 'yaw_deg': round(yaw, 3)}))
    return 0
