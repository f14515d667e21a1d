"""
Trajectory metrics and files: Umeyama alignment, ATE, RPE, KITTI and TUM formats.

Poses are (N, 4, 4) float64 ``T_world_sensor`` in metres. KITTI files hold one pose per
line as the 12 values of the top 3x4 block, row-major; TUM files hold ``t x y z qx qy qz qw``.
Our own implementation (evo is GPL).
"""

from pathlib import Path

import numpy as np
from overlapnet_ros.core.geometry import lie
from overlapnet_ros.core.geometry.rigid import quaternion_rotations, rigid_poses
from scipy.spatial.transform import Rotation


def umeyama(source: np.ndarray, target: np.ndarray, with_scale: bool = False):
    """
    Least-squares similarity ``target ~ s R source + t`` (Umeyama 1991).

    source, target: (N, 3) corresponding points, N >= 3 (not all collinear for a unique R).
    Returns (R (3, 3), t (3,), s); s is 1.0 unless with_scale (SE(3) vs Sim(3)).
    """
    source = np.asarray(source, dtype=np.float64)
    target = np.asarray(target, dtype=np.float64)
    if source.shape != target.shape or source.ndim != 2 or source.shape[1] != 3:
        raise ValueError(f'need two (N, 3) arrays, got {source.shape} and {target.shape}')
    if len(source) < 3:
        raise ValueError('Umeyama alignment needs at least 3 points')
    mu_s, mu_t = source.mean(0), target.mean(0)
    src, tgt = source - mu_s, target - mu_t
    cross = tgt.T @ src / len(source)
    u, sing, vt = np.linalg.svd(cross)
    # The reflection fix keeps R a proper rotation when the best orthogonal map is improper.
    fix = np.diag([1.0, 1.0, np.sign(np.linalg.det(u) * np.linalg.det(vt)) or 1.0])
    rot = u @ fix @ vt
    scale = 1.0
    if with_scale:
        var_s = (src ** 2).sum() / len(source)
        scale = float((sing * np.diag(fix)).sum() / var_s)
    return rot, mu_t - scale * rot @ mu_s, scale


def align(poses: np.ndarray, reference: np.ndarray, with_scale: bool = False) -> np.ndarray:
    """Return (N, 4, 4) ``poses`` moved onto ``reference`` by the Umeyama fit of positions."""
    rot, trans, scale = umeyama(poses[:, :3, 3], reference[:, :3, 3], with_scale)
    out = np.array(poses, dtype=np.float64)
    out[:, :3, :3] = rot @ poses[:, :3, :3]
    out[:, :3, 3] = scale * poses[:, :3, 3] @ rot.T + trans
    return out


def ate_rmse(poses: np.ndarray, reference: np.ndarray, with_scale: bool = False) -> float:
    """Absolute trajectory error, metres: RMSE of positions after SE(3) (or Sim(3)) alignment."""
    aligned = align(poses, reference, with_scale)
    err = aligned[:, :3, 3] - reference[:, :3, 3]
    return float(np.sqrt((err ** 2).sum(1).mean()))


def rpe(poses: np.ndarray, reference: np.ndarray, delta: int = 1):
    """
    Relative pose error over pose pairs ``delta`` apart.

    Returns (translation RMSE in metres, rotation RMSE in degrees). Alignment-free.
    """
    if not 0 < delta < len(poses):
        raise ValueError(f'delta must be in [1, {len(poses) - 1}], got {delta}')
    rel_est = lie.inverse(poses[:-delta]) @ poses[delta:]
    rel_ref = lie.inverse(reference[:-delta]) @ reference[delta:]
    err = lie.inverse(rel_ref) @ rel_est
    trans = np.sqrt((err[:, :3, 3] ** 2).sum(1).mean())
    angles = Rotation.from_matrix(err[:, :3, :3]).magnitude()
    return float(trans), float(np.degrees(np.sqrt((angles ** 2).mean())))


def write_kitti(path, poses: np.ndarray) -> None:
    """Write (N, 4, 4) poses as KITTI lines (3x4 row-major)."""
    np.savetxt(path, np.asarray(poses)[:, :3, :].reshape(-1, 12), fmt='%.9e')


def read_rows(path, n_values: int, kind: str):
    """
    Read a text file of ``n_values`` numbers per line; blank and ``#`` lines are skipped.

    Returns ((N, n_values) float64 rows, (N,) their 1-based line numbers). ValueError naming
    the file and line for a line with another count or a value that is not a number.
    """
    rows, lines = [], []
    for number, line in enumerate(Path(path).read_text().splitlines(), start=1):
        fields = line.split('#', 1)[0].split()
        if not fields:
            continue
        if len(fields) != n_values:
            raise ValueError(f'{path}, line {number}: a {kind} line has {n_values} values, '
                             f'got {len(fields)}')
        try:
            rows.append([float(v) for v in fields])
        except ValueError as error:
            raise ValueError(f'{path}, line {number}: {error}') from None
        lines.append(number)
    return np.array(rows, dtype=np.float64).reshape(-1, n_values), np.array(lines, np.int64)


def read_kitti(path) -> np.ndarray:
    """
    Read a KITTI poses file -> (N, 4, 4) float64, each the nearest rigid transform.

    Rotations printed with 6-7 digits are re-orthonormalised (``geometry.rigid``); a line
    that is no pose (non-finite, a reflection, far from orthonormal) is a ValueError naming
    the file and its line.
    """
    rows, lines = read_rows(path, 12, 'KITTI pose')
    poses = np.tile(np.eye(4), (len(rows), 1, 1))
    poses[:, :3, :] = rows.reshape(-1, 3, 4)
    return rigid_poses(poses, lambda i: f'{path}, line {lines[i]}')


def write_tum(path, stamps: np.ndarray, poses: np.ndarray) -> None:
    """Write (N,) stamps in seconds and (N, 4, 4) poses as TUM lines."""
    poses = np.asarray(poses)
    quat = Rotation.from_matrix(poses[:, :3, :3]).as_quat() if len(poses) else np.zeros((0, 4))
    rows = np.column_stack([np.asarray(stamps, dtype=np.float64), poses[:, :3, 3], quat])
    np.savetxt(path, rows, fmt=['%.9f'] + ['%.9e'] * 7)


def read_tum(path):
    """
    Read a TUM trajectory file -> ((N,) stamps in seconds, (N, 4, 4) poses).

    Quaternions are normalised (``geometry.rigid.quaternion_rotations``); a non-finite value
    or a quaternion far from unit norm is a ValueError naming the file and its line.
    """
    rows, lines = read_rows(path, 8, 'TUM')

    def where(i):
        return f'{path}, line {lines[i]}'

    bad = np.flatnonzero(~np.isfinite(rows).all(axis=1))
    if len(bad):
        raise ValueError(f'{where(bad[0])}: non-finite values')
    poses = np.tile(np.eye(4), (len(rows), 1, 1))
    poses[:, :3, :3] = quaternion_rotations(rows[:, 4:8], where)
    poses[:, :3, 3] = rows[:, 1:4]
    return rows[:, 0], poses


def write_trajectory(directory, stamps: np.ndarray, poses: np.ndarray):
    """Write ``trajectory_kitti.txt`` and ``trajectory_tum.txt`` in directory; return paths."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    kitti, tum = directory / 'trajectory_kitti.txt', directory / 'trajectory_tum.txt'
    write_kitti(kitti, poses)
    write_tum(tum, stamps, poses)
    return kitti, tum
