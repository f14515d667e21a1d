"""
``overlapnet soak``: both nodes fed a looped replay for a long time, sampled every 10 s.

Without a bag it simulates the demo's town (seed 0), drives it there and back (so that a
looped replay never jumps: the end of a lap is its start) and replays that. The detector gets the
demo's parameters and a bounded cache (``--max-entries``), so memory must level off once
the bound is reached. Writes samples.jsonl, summary.json and the node logs to ``--out``.
Not part of ``make test``: a 30-minute run is ``overlapnet soak --minutes 30``.
"""

import json
from pathlib import Path
import shutil

import numpy as np


class ThereAndBack:
    """A drive and the same drive backwards, 0.1 s apart: a loop with no jump at its ends."""

    def __init__(self, sequence):
        n = len(sequence)
        self.sequence = sequence
        self.order = np.concatenate([np.arange(n), np.arange(n - 2, 0, -1)])
        self.timestamps = 0.1 * np.arange(len(self.order))
        self.poses = None if sequence.poses is None else np.asarray(sequence.poses)[self.order]

    def __len__(self):
        return len(self.order)

    def __getitem__(self, index):
        return self.sequence[int(self.order[index])]


def run(args) -> int:
    """Prepare the bag, run the soak, print the summary."""
    from overlapnet_ros.core.network.checkpoint import weights_path
    from overlapnet_ros.ros.soak_run import soak
    out = Path(args.out)
    if out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True)
    bag = Path(args.bag) if args.bag else None
    if bag is None:
        from overlapnet_ros.data.rosbag import write_sequence_bag
        from overlapnet_ros.data.simulator import SimulatedSequence, SimulatorConfig
        bag = out / 'bag'
        write_sequence_bag(ThereAndBack(SimulatedSequence(SimulatorConfig(seed=0))), bag,
                           storage='mcap')
    weights = weights_path(args.weights)
    params = {'weights': str(weights), 'cloud_reliability': 'reliable', 'threads': 1,
              'exclude_recent': 100, 'max_candidates': 10, 'verify_top': 1,
              'cache.max_entries': args.max_entries, 'diagnostics_period_s': 1.0}
    state = out / 'state'
    if args.persistence:
        params['persistence_dir'] = str(state)
    summary = soak(bag, out, args.minutes, args.rate, args.every, params)
    if args.persistence:  # what the checkpoints hold on disk at the end
        summary['persistence_mb'] = round(sum(
            p.stat().st_size for p in state.rglob('*') if p.is_file()) / 1e6, 1)
    print(json.dumps({k: v for k, v in summary.items() if k != 'final'}, indent=1))
    return 0 if all(code == 0 for code in summary['exit_codes'].values()) else 1


def register(subparsers):
    """Add the ``soak`` verb."""
    parser = subparsers.add_parser(
        'soak', help='long looped replay into both nodes, sampling memory and latency',
        description='Replay a bag (default: the simulated demo town) in a loop into the '
                    'detector and pose_graph nodes, sampling their memory, latency and '
                    'counters every few seconds.')
    parser.add_argument('bag', nargs='?', help='rosbag2 with /points (default: simulate)')
    parser.add_argument('--minutes', type=float, default=30.0)
    parser.add_argument('--rate', type=float, default=1.0, help='replay rate')
    parser.add_argument('--every', type=float, default=10.0, help='seconds between samples')
    parser.add_argument('--max-entries', type=int, default=2000,
                        help="the detector's cache.max_entries (its memory bound)")
    parser.add_argument('--persistence', action='store_true',
                        help="checkpoint the detector's cache into OUT/state as it runs "
                             '(persistence_dir, with its default periods)')
    parser.add_argument('--weights', help='checkpoint or shipped model name, e.g. all_cues '
                                          '(default: the shipped geometric model)')
    parser.add_argument('--out', default='out/soak', help='output folder (replaced)')
    parser.set_defaults(run=run)
