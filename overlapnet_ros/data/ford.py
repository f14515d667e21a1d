"""
Ford Campus Vision and LiDAR data set (Pandey et al., IJRR 2011) reader.

The release stores one MATLAB file per scan, ``SCANS/Scan%04d.mat``, holding a struct
``SCAN`` with ``XYZ`` (3, N) points in the vehicle frame, ``X_wv`` the vehicle pose
[x, y, z, roll, pitch, yaw] (metres, radians) in the local world frame, and
``timestamp_laser`` in microseconds. Ford's frames are x forward, y right, z down; this
reader turns them into the x forward, y left, z up convention of KITTI and of the range
projection, so poses and points are ready for the rest of the pipeline.
"""

from pathlib import Path

import numpy as np
from overlapnet_ros.core.geometry.rigid import rigid_poses
from overlapnet_ros.core.images.projection import finite_rows
from scipy.io import loadmat
from scipy.spatial.transform import Rotation

# Rotation by 180 degrees about x: Ford's (forward, right, down) to (forward, left, up).
_FLIP = np.diag([1.0, -1.0, -1.0, 1.0])


def _scan_struct(path: Path):
    try:
        mat = loadmat(path, squeeze_me=True, struct_as_record=False)
    except Exception as error:  # scipy raises several types for a corrupt file
        raise ValueError(f'{path}: not a readable MATLAB file ({error})') from error
    if 'SCAN' not in mat:
        raise ValueError(f'{path}: no SCAN struct (keys: {sorted(k for k in mat if k[0] != "_")})')
    return mat['SCAN']


def pose_from_x_wv(x_wv) -> np.ndarray:
    """Return the (4, 4) pose of an [x, y, z, roll, pitch, yaw] vector (Rz Ry Rx order)."""
    x_wv = np.asarray(x_wv, dtype=np.float64).ravel()
    if x_wv.size != 6:
        raise ValueError(f'X_wv must have 6 values, got {x_wv.size}')
    pose = np.eye(4)
    pose[:3, :3] = Rotation.from_euler('ZYX', x_wv[[5, 4, 3]]).as_matrix()
    pose[:3, 3] = x_wv[:3]
    return pose


class FordCampusSequence:
    """
    A Ford Campus sequence folder (``SCANS/Scan*.mat``), following the dataset contract.

    ``seq[i]`` -> (N, 4) float32 points (x, y, z up, intensity 0 unless the struct carries
    ``reflectivity`` or ``intensity``); ``poses`` (N, 4, 4); ``timestamps`` (N,) seconds.
    """

    def __init__(self, folder):
        folder = Path(folder)
        scans = folder / 'SCANS' if (folder / 'SCANS').is_dir() else folder
        self.scan_files = sorted(scans.glob('Scan*.mat'))
        if not self.scan_files:
            raise FileNotFoundError(f'{folder}: no SCANS/Scan*.mat files')
        poses, stamps = [], []
        for path in self.scan_files:
            scan = _scan_struct(path)
            try:
                poses.append(_FLIP @ pose_from_x_wv(scan.X_wv) @ _FLIP)
            except ValueError as error:
                raise ValueError(f'{path}: {error}') from None
            stamps.append(float(np.asarray(scan.timestamp_laser).ravel()[0]) * 1e-6)
        # Euler angles give exact rotations; the check names the file of a non-finite X_wv.
        self.poses = rigid_poses(np.stack(poses),
                                 lambda i: f'{self.scan_files[i]} (SCAN.X_wv)')
        self.timestamps = np.asarray(stamps)

    def __len__(self) -> int:
        return len(self.scan_files)

    def __getitem__(self, index: int) -> np.ndarray:
        path = self.scan_files[index]
        scan = _scan_struct(path)
        xyz = np.asarray(scan.XYZ, dtype=np.float64)
        if xyz.ndim != 2 or 3 not in xyz.shape:
            raise ValueError(f'{path}: SCAN.XYZ must be (3, N), got {xyz.shape}')
        xyz = xyz if xyz.shape[0] == 3 else xyz.T
        points = np.zeros((xyz.shape[1], 4), dtype=np.float32)
        points[:, :3] = (xyz.T @ _FLIP[:3, :3].T)
        for name in ('reflectivity', 'intensity'):
            if hasattr(scan, name):
                value = np.asarray(getattr(scan, name), dtype=np.float32).ravel()
                points[:, 3] = value / 255.0 if value.max(initial=0) > 1 else value
                break
        return points[finite_rows(points)]
