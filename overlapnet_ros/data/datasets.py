"""Open any supported sequence by looking at what the path holds (a lazy factory)."""

from pathlib import Path


def open_sequence(path, poses_file=None):
    """
    Open a KITTI folder, a Ford Campus folder or a rosbag2 as a dataset-contract sequence.

    KITTI: a folder with ``velodyne/``; Ford: a folder with ``SCANS/Scan*.mat``; rosbag2: a
    folder with ``metadata.yaml`` or a ``.mcap`` / ``.db3`` file.
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f'sequence not found: {path}')
    if (path / 'velodyne').is_dir():
        from overlapnet_ros.data.kitti import KittiSequence
        return KittiSequence(path, poses_file=poses_file)
    if (path / 'SCANS').is_dir() or any(path.glob('Scan*.mat')):
        from overlapnet_ros.data.ford import FordCampusSequence
        return FordCampusSequence(path)
    if (path / 'metadata.yaml').is_file() or path.suffix in ('.mcap', '.db3'):
        from overlapnet_ros.data.rosbag import BagSequence
        return BagSequence(path)
    raise ValueError(f'{path}: not a KITTI folder (velodyne/), a Ford Campus folder '
                     '(SCANS/Scan*.mat) or a rosbag2')


class SequenceHead:
    """The first ``n`` scans of a dataset-contract sequence (the same contract)."""

    def __init__(self, sequence, n: int):
        import numpy as np
        self.sequence, self.n = sequence, min(int(n), len(sequence))
        self.timestamps = np.asarray(sequence.timestamps)[:self.n]
        self.poses = None if sequence.poses is None else np.asarray(sequence.poses)[:self.n]

    def __len__(self) -> int:
        """Return the number of scans kept."""
        return self.n

    def __getitem__(self, index: int):
        """Scan ``index`` of the underlying sequence (IndexError past ``n``)."""
        if not -self.n <= int(index) < self.n:
            raise IndexError(f'scan {index} out of range for {self.n} scans')
        return self.sequence[int(index) % self.n]
