"""``overlapnet convert``: a KITTI, Ford Campus or simulated sequence to a rosbag2."""

import json


def run(args) -> int:
    """Open the sequence and write it as a bag."""
    from overlapnet_ros.data.datasets import open_sequence, SequenceHead
    from overlapnet_ros.data.rosbag import write_sequence_bag
    sequence = open_sequence(args.sequence, poses_file=getattr(args, 'poses', None))
    if args.scans:
        sequence = SequenceHead(sequence, args.scans)
    out = write_sequence_bag(sequence, args.out, storage=args.storage)
    print(json.dumps({'scans': len(sequence), 'ground_truth': sequence.poses is not None,
                      'storage': args.storage, 'out': str(out)}))
    return 0


def register(subparsers):
    """Add the ``convert`` verb with one sub-verb per source format."""
    parser = subparsers.add_parser(
        'convert', help='write a KITTI / Ford Campus sequence as a rosbag2',
        description='Write a sequence as a rosbag2: PointCloud2 on /points (frame velodyne, '
                    'float32 x/y/z/intensity) and ground-truth nav_msgs/Odometry on '
                    '/ground_truth, stamped from the sequence times.')
    kinds = parser.add_subparsers(dest='source', metavar='SOURCE', required=True)
    for source, text in (('kitti', 'KITTI odometry folder (velodyne/, calib.txt, times.txt, '
                                   'poses.txt)'),
                         ('ford', 'Ford Campus folder (SCANS/Scan*.mat)'),
                         ('sim', 'a simulated sequence written by overlapnet simulate')):
        sub = kinds.add_parser(source, help=text, description=f'Convert a {text}.')
        sub.add_argument('sequence', help='sequence folder')
        sub.add_argument('--out', required=True, help='bag folder to create')
        sub.add_argument('--storage', choices=('mcap', 'sqlite3'), default='mcap')
        sub.add_argument('--scans', type=int, help='convert only the first N scans')
        if source == 'kitti':
            sub.add_argument('--poses', help='KITTI poses file if not SEQUENCE/poses.txt')
        sub.set_defaults(run=run)
