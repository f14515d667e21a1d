"""KITTI odometry sequence folders: read (velodyne, calib, times, poses) and write."""

from pathlib import Path

import numpy as np
from overlapnet_ros.core.geometry.rigid import rigid_poses
from overlapnet_ros.core.images.semantics import labelled_scan, read_label_file
from overlapnet_ros.core.mapping.trajectory import read_kitti
from tqdm import tqdm


def read_calib_tr(path) -> np.ndarray:
    """
    Return the (4, 4) LiDAR-to-camera-0 transform ``Tr`` of a KITTI calib.txt, as printed.

    Kept exactly as read (its inverse is then exact with ``np.linalg.inv``); a ``Tr`` that is
    no rigid transform within printing precision is a ValueError naming the file and line.
    """
    for number, line in enumerate(Path(path).read_text().splitlines(), start=1):
        key, _, values = line.partition(':')
        if key.strip() in ('Tr', 'Tr_velo_to_cam'):
            where = f'{path}, line {number} ({key.strip()})'
            try:
                numbers = np.array(values.split(), dtype=np.float64)
            except ValueError as error:
                raise ValueError(f'{where}: {error}') from None
            if numbers.size != 12:
                raise ValueError(f'{where}: expected 12 values, got {numbers.size}')
            tr = np.eye(4)
            tr[:3] = numbers.reshape(3, 4)
            rigid_poses(tr[None], lambda _: where)  # validation only: Tr stays as printed
            return tr
    raise ValueError(f'{path}: no Tr line (LiDAR to camera 0 transform)')


def read_poses(path, tr: np.ndarray | None = None) -> np.ndarray:
    """
    Read KITTI poses (one 3x4 row-major matrix per line, camera-0 frame), made rigid.

    With ``tr`` given, returns LiDAR poses ``inv(Tr) @ P @ Tr``: the general inverse of the
    printed Tr, then each product replaced by its nearest rigid transform (a conjugation by
    a nearly rigid Tr is only nearly rigid). Returns (N, 4, 4) float64; ValueError naming the
    file and line (1-based) for a line that is no pose (``trajectory.read_kitti``).
    """
    poses = read_kitti(path)
    if tr is None:
        return poses
    poses = np.linalg.inv(tr) @ poses @ tr
    return rigid_poses(poses, lambda i: f'{path}, pose {i + 1} in the LiDAR frame')


class KittiSequence:
    """
    A KITTI odometry sequence folder, following the project's dataset contract.

    ``seq[i]`` -> (N, 4) float32 scan; ``poses`` (N, 4, 4) LiDAR poses in the world (None
    without a poses file); ``timestamps`` (N,) seconds; ``frames`` (N,) the frame number of
    each scan (its file name), which picks its rows of times.txt and poses.txt.
    ``labelled(i)`` gives the scan with its SemanticKITTI labels (``labels/NNNNNN.label``).
    """

    def __init__(self, folder, poses_file=None):
        self.folder = Path(folder)
        velodyne = self.folder / 'velodyne'
        if not velodyne.is_dir():
            raise FileNotFoundError(f'{self.folder}: no velodyne/ folder of .bin scans')
        self.scan_files = sorted(velodyne.glob('*.bin'))
        if not self.scan_files:
            raise ValueError(f'{velodyne}: no .bin scans')
        calib = self.folder / 'calib.txt'
        self.tr = read_calib_tr(calib) if calib.is_file() else np.eye(4)
        times = self.folder / 'times.txt'
        if times.is_file():
            self.timestamps = np.loadtxt(times, dtype=np.float64, ndmin=1)
        else:
            self.timestamps = 0.1 * np.arange(len(self.scan_files))
        poses_file = Path(poses_file) if poses_file else self.folder / 'poses.txt'
        self.poses = read_poses(poses_file, self.tr) if poses_file.is_file() else None
        # A folder may hold some of a sequence's scans (e.g. frames 0, 5 and 9) with all its
        # times and poses: each scan takes the rows of its frame number, NNNNNN.bin.
        try:
            self.frames = np.array([int(f.stem) for f in self.scan_files], dtype=np.int64)
        except ValueError:
            raise ValueError(f'{velodyne}: scan files must be named by frame, 000000.bin, '
                             '...') from None
        last = int(self.frames.max())
        if len(self.timestamps) <= last or (self.poses is not None and len(self.poses) <= last):
            raise ValueError(f'{self.folder}: times.txt / poses.txt have fewer rows than '
                             f'frame {last} needs')
        self.timestamps = self.timestamps[self.frames]
        if self.poses is not None:
            self.poses = self.poses[self.frames]

    def __len__(self) -> int:
        return len(self.scan_files)

    def __getitem__(self, index: int) -> np.ndarray:
        from overlapnet_ros.data.scan_files import read_scan
        return read_scan(self.scan_files[index])

    def label_file(self, index: int) -> Path:
        """Return the SemanticKITTI label file of scan ``index`` (it may not exist)."""
        return self.folder / 'labels' / f'{self.scan_files[index].stem}.label'

    def labelled(self, index: int):
        """Scan ``index`` and its (N,) uint32 labels, None without a label file."""
        points = self[index]
        path = self.label_file(index)
        return points, read_label_file(path, len(points)) if path.is_file() else None


def write_kitti_sequence(sequence, out_dir, progress: bool = True) -> Path:
    """
    Write any dataset-contract sequence as a KITTI folder with identity ``Tr``.

    Writes velodyne/NNNNNN.bin, poses.txt (LiDAR poses, as Tr is identity), times.txt and
    calib.txt, and labels/NNNNNN.label (SemanticKITTI uint32) for a labelled sequence.
    Returns the folder.
    """
    out = Path(out_dir)
    (out / 'velodyne').mkdir(parents=True, exist_ok=True)
    for i in tqdm(range(len(sequence)), desc='kitti', unit='scan', disable=not progress):
        points, labels = labelled_scan(sequence, i)
        np.ascontiguousarray(points, dtype=np.float32).tofile(out / 'velodyne' / f'{i:06d}.bin')
        if labels is not None:
            (out / 'labels').mkdir(exist_ok=True)
            np.asarray(labels, '<u4').tofile(out / 'labels' / f'{i:06d}.label')
    if sequence.poses is not None:
        np.savetxt(out / 'poses.txt', np.asarray(sequence.poses)[:, :3].reshape(-1, 12),
                   fmt='%.9e')
    np.savetxt(out / 'times.txt', np.asarray(sequence.timestamps), fmt='%.6f')
    identity = ' '.join(f'{v:.1f}' for v in np.eye(4)[:3].ravel())
    projection = '1.0 0.0 0.0 0.0 0.0 1.0 0.0 0.0 0.0 0.0 1.0 0.0'
    lines = [f'P{k}: {projection}' for k in range(4)] + [f'Tr: {identity}']
    (out / 'calib.txt').write_text('\n'.join(lines) + '\n')
    return out
