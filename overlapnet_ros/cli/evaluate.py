"""
``overlapnet evaluate``: the paper's loop-closure protocol on a sequence with ground truth.

SEQUENCE is a KITTI odometry folder (``--poses`` if the poses are not in it), a Ford Campus
folder, a rosbag2 with ``/ground_truth`` (``overlapnet convert``), or ``sim:SEED[:SCANS]``
for a drive of the built-in simulator. Writes metrics.json, config.yaml, details.npz, the
plots and report.md to ``--out``.
"""

import json
import os
from pathlib import Path
import tempfile

import numpy as np


class _DiskCached:
    """
    A simulated sequence whose scans and labels are kept as .npy files once made.

    Ray casting is the slow part; ``[i]`` and ``labelled(i)`` read the files back.
    """

    def __init__(self, sequence, folder):
        self.sequence, self.folder = sequence, Path(folder)
        self.poses, self.timestamps = sequence.poses, sequence.timestamps

    def __len__(self):
        return len(self.sequence)

    def __getitem__(self, index):
        return self.labelled(index)[0]

    def labelled(self, index):
        """Return scan ``index`` and its SemanticKITTI labels, ray cast on first use."""
        path = self.folder / f'{int(index):06d}.npz'
        if path.is_file():
            with np.load(path) as stored:
                return stored['points'], stored['labels']
        points, labels = self.sequence.labelled(index)
        # Written under a per-process name, then renamed: the forked ground-truth workers
        # may make the same scan at once, and a reader never sees half a file.
        partial = path.with_suffix(f'.{os.getpid()}.tmp')
        with open(partial, 'wb') as stream:
            np.savez(stream, points=points, labels=labels)
        partial.replace(path)
        return points, labels


def open_sequence_for_evaluation(spec: str, poses=None, n_scans=None, scratch=None):
    """Open SEQUENCE (see the module docstring); ``scratch``: folder for simulated scans."""
    from overlapnet_ros.data.simulator import (parse_simulator_spec, SIM_PREFIX,
                                               SimulatedSequence)
    if spec.startswith(SIM_PREFIX):  # --scans wins over sim:SEED:SCANS
        return _DiskCached(SimulatedSequence(parse_simulator_spec(spec, n_scans)), scratch)
    from overlapnet_ros.data.datasets import open_sequence, SequenceHead
    sequence = open_sequence(spec, poses_file=poses)
    if sequence.poses is None:
        raise ValueError(f'{spec}: no ground-truth poses (KITTI: poses.txt in the folder or '
                         '--poses; rosbag2: nav_msgs/Odometry on /ground_truth)')
    return SequenceHead(sequence, n_scans) if n_scans else sequence


def load_configs(path):
    """
    Read ``--config`` into its detector and evaluation sections.

    The file is a YAML with ``detector:`` and/or ``evaluation:`` mappings (the config.yaml
    an evaluation writes) or a bare DetectorConfig mapping. Returns (detector section dict,
    evaluation section dict).
    """
    import yaml
    if path is None:
        return {}, {}
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f'config not found: {path}')
    data = yaml.safe_load(path.read_text()) or {}
    if not isinstance(data, dict):
        raise ValueError(f'{path}: expected a mapping')
    if set(data) <= {'detector', 'evaluation'}:
        return data.get('detector') or {}, data.get('evaluation') or {}
    return data, {}


def build_configs(args):
    """Build the DetectorConfig and EvaluationConfig from --config, then the flags."""
    import pydantic
    from overlapnet_ros.core.detection.detector import DetectorConfig
    from overlapnet_ros.eval.config import EvaluationConfig
    detector, evaluation = load_configs(args.config)
    if args.weights:
        detector['weights'] = args.weights
    if args.device:
        detector['device'] = args.device
    flags = {'exclude_recent': args.exclude_recent, 'query_stride': args.query_stride,
             'max_icp': args.max_icp, 'loop_radius_m': args.loop_radius,
             'odometry': args.odometry, 'workers': args.workers}
    evaluation.update({k: v for k, v in flags.items() if v is not None})
    if args.max_candidates is not None:
        evaluation['max_candidates'] = args.max_candidates or None
    if args.baselines is not None:
        evaluation['baselines'] = [b for b in args.baselines.split(',') if b]
    for item in args.compare or ():
        name, _, path = item.partition('=')
        if not name or not path:
            raise ValueError(f'--compare takes NAME=CHECKPOINT, got {item!r}')
        from overlapnet_ros.core.network.checkpoint import weights_path
        if not weights_path(path).is_file():
            raise FileNotFoundError(f'--compare {name}: checkpoint not found: {path}')
        evaluation.setdefault('compare', {})[name] = path
    evaluation['progress'] = not args.quiet
    try:
        return (DetectorConfig.model_validate(detector),
                EvaluationConfig.model_validate(evaluation))
    except pydantic.ValidationError as error:
        first = error.errors()[0]
        raise ValueError(f"bad setting {'.'.join(map(str, first['loc']))}: {first['msg']}")


def run(args) -> int:
    """Evaluate and print a one-line JSON summary."""
    from overlapnet_ros.eval.baselines import BASELINES
    from overlapnet_ros.eval.pipeline import evaluate_sequence
    detector_config, config = build_configs(args)
    unknown = [b for b in config.baselines if b not in BASELINES]
    if unknown:
        raise ValueError(f'unknown baseline(s) {", ".join(unknown)} (choose from '
                         f'{", ".join(BASELINES)})')
    with tempfile.TemporaryDirectory(prefix='overlapnet-eval-') as scratch:
        sequence = open_sequence_for_evaluation(args.sequence, args.poses, args.scans, scratch)
        metrics = evaluate_sequence(sequence, detector_config, config, out_dir=args.out)
    summary = {name: {k: m[k] for k in ('auc', 'f1max', 'recall_at_1')}
               for name, m in metrics['methods'].items()}
    models = {name: {'yaw_error_deg': [m['yaw_error_deg'].get('mean'),
                                       m['yaw_error_deg'].get('std')],
                     'overlap_mae': m['overlap_error']['mae']}
              for name, m in metrics['models'].items()}
    print(json.dumps({'methods': summary, 'models': models,
                      'yaw_error_deg': metrics['yaw_error_deg']['mean'],
                      'ate_m': {k: metrics['ate_m'][k] for k in ('odometry', 'pose_graph')},
                      'wall_time_s': metrics['wall_time_s'],
                      'report': str(Path(args.out) / 'report.md')}))
    return 0


def register(subparsers):
    """Add the ``evaluate`` verb."""
    parser = subparsers.add_parser(
        'evaluate', help="loop-closure evaluation by the paper's protocol",
        description='Run the detector pipeline over a sequence with ground truth and report '
                    'PR curves, AUC, F1max (no prior; Mahalanobis gate + CovNearestOfTop10), '
                    'recall@N, yaw error, ICP error from the identity vs the predicted yaw, '
                    'ATE of odometry vs the pose graph and runtime per stage, next to Scan '
                    'Context, M2DP and the range histogram on the same queries. Defaults '
                    'are demo-sized; the full protocol is --query-stride 1 '
                    '--max-candidates 0.')
    parser.add_argument('sequence', help='KITTI folder, Ford Campus folder, rosbag2, or '
                                         'sim:SEED[:SCANS]')
    parser.add_argument('--out', required=True, help='report folder (created)')
    parser.add_argument('--weights', help='checkpoint (default: the shipped model)')
    parser.add_argument('--compare', action='append', metavar='NAME=PT',
                        help='another checkpoint scored in the same run (repeatable), e.g. '
                             'allcues=overlapnet_ros/models/allcues.pt; its methods are '
                             'reported as <method>@NAME')
    parser.add_argument('--poses', help='KITTI poses file if not SEQUENCE/poses.txt')
    parser.add_argument('--config', help='YAML with detector: / evaluation: sections (the '
                                         'config.yaml of an earlier run) or a detector config')
    parser.add_argument('--scans', type=int, help='use the first N scans')
    parser.add_argument('--query-stride', type=int, help='every k-th scan is a query '
                                                         '(default 10; protocol: 1)')
    parser.add_argument('--exclude-recent', type=int,
                        help='latest scans never candidates (default 100)')
    parser.add_argument('--max-candidates', type=int,
                        help='thin each query database to at most M candidates, evenly by '
                             'scan index (default 200; 0: all, the protocol)')
    parser.add_argument('--baselines', help='comma-separated, from scan_context,m2dp,histogram '
                                            '(default all; "" for none)')
    parser.add_argument('--max-icp', type=int, help='true loops for the ICP seed comparison '
                                                    '(default 50)')
    parser.add_argument('--loop-radius', type=float,
                        help='GT for all candidates within this distance, metres (default 20)')
    parser.add_argument('--odometry', choices=('internal', 'drift'),
                        help='internal: KISS-ICP (default); drift: GT with injected drift')
    parser.add_argument('--device', choices=('cpu', 'cuda'), help='where the network runs')
    parser.add_argument('--workers', type=int, help='ground-truth processes (default 2)')
    parser.add_argument('--quiet', action='store_true', help='no progress bars')
    parser.set_defaults(run=run)
