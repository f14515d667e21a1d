"""
Conversions between rclpy messages and the core's numpy types, shared by the nodes.

Poses are (4, 4) float64 matrices, covariances (6, 6) in ROS order (x, y, z, roll, pitch,
yaw); stamps are float seconds. Every ``*_from_*`` / ``*_to_arrays`` function raises
ValueError on a malformed message so that a node can log, count and skip it.
"""

from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticStatus, KeyValue
from geometry_msgs.msg import Pose, PoseStamped, PoseWithCovarianceStamped, TransformStamped
from nav_msgs.msg import Path
import numpy as np
from overlapnet_ros.core.detection.loop_record import (LABEL, LoopClosure, quaternion_to_rotation,
                                                       RECORD_LENGTH)
from scipy.spatial.transform import Rotation
from std_msgs.msg import Float64MultiArray, MultiArrayDimension


def stamp_to_seconds(stamp) -> float:
    """builtin_interfaces/Time -> float seconds."""
    return stamp.sec + 1e-9 * stamp.nanosec


def seconds_to_stamp(seconds: float) -> Time:
    """Float seconds (>= 0) -> builtin_interfaces/Time, nanoseconds rounded."""
    nanoseconds = int(round(float(seconds) * 1e9))
    return Time(sec=nanoseconds // 1_000_000_000, nanosec=nanoseconds % 1_000_000_000)


def pose_to_matrix(pose: Pose) -> np.ndarray:
    """geometry_msgs/Pose -> (4, 4); ValueError for a non-finite or non-unit quaternion."""
    p, q = pose.position, pose.orientation
    matrix = np.eye(4)
    matrix[:3, :3] = quaternion_to_rotation([q.x, q.y, q.z, q.w])
    matrix[:3, 3] = [p.x, p.y, p.z]
    if not np.all(np.isfinite(matrix)):
        raise ValueError('pose position is not finite')
    return matrix


def matrix_to_pose(matrix: np.ndarray) -> Pose:
    """(4, 4) rigid transform -> geometry_msgs/Pose."""
    pose = Pose()
    quat = Rotation.from_matrix(matrix[:3, :3]).as_quat()
    pose.position.x, pose.position.y, pose.position.z = (float(v) for v in matrix[:3, 3])
    (pose.orientation.x, pose.orientation.y, pose.orientation.z,
     pose.orientation.w) = (float(v) for v in quat)
    return pose


def odometry_to_arrays(msg):
    """
    nav_msgs/Odometry -> (stamp s, pose (4, 4), pose covariance (6, 6), ROS order).

    The covariance is passed on as it is (NaN, zero, not positive semi-definite): judging it
    is the odometry source's job, which falls back to its drift model for that step. A bad
    pose is a ValueError.
    """
    cov = np.asarray(msg.pose.covariance, dtype=np.float64).reshape(6, 6)
    return stamp_to_seconds(msg.header.stamp), pose_to_matrix(msg.pose.pose), cov


def pose_with_covariance_message(stamp: float, frame_id: str, matrix: np.ndarray,
                                 cov: np.ndarray) -> PoseWithCovarianceStamped:
    """Build a geometry_msgs/PoseWithCovarianceStamped; cov (6, 6) in ROS order."""
    msg = PoseWithCovarianceStamped()
    msg.header.stamp = seconds_to_stamp(stamp)
    msg.header.frame_id = frame_id
    msg.pose.pose = matrix_to_pose(matrix)
    msg.pose.covariance = np.asarray(cov, dtype=np.float64).ravel().tolist()
    return msg


def transform_message(stamp: float, frame_id: str, child_frame_id: str,
                      matrix: np.ndarray) -> TransformStamped:
    """(4, 4) transform of ``child_frame_id`` in ``frame_id`` -> geometry_msgs/TransformStamped."""
    msg = TransformStamped()
    msg.header.stamp = seconds_to_stamp(stamp)
    msg.header.frame_id, msg.child_frame_id = frame_id, child_frame_id
    pose = matrix_to_pose(matrix)
    t, r = msg.transform.translation, msg.transform.rotation
    t.x, t.y, t.z = pose.position.x, pose.position.y, pose.position.z
    r.x, r.y, r.z, r.w = (pose.orientation.x, pose.orientation.y, pose.orientation.z,
                          pose.orientation.w)
    return msg


def path_message(stamps: np.ndarray, poses: np.ndarray, frame_id: str) -> Path:
    """(N,) stamps in seconds and (N, 4, 4) poses -> nav_msgs/Path in ``frame_id``."""
    msg = Path()
    msg.header.frame_id = frame_id
    if len(poses) == 0:
        return msg
    msg.header.stamp = seconds_to_stamp(stamps[-1])
    quats = Rotation.from_matrix(poses[:, :3, :3]).as_quat().tolist()
    positions = poses[:, :3, 3].tolist()
    for stamp, (x, y, z), (qx, qy, qz, qw) in zip(stamps.tolist(), positions, quats):
        entry = PoseStamped()
        entry.header.frame_id = frame_id
        entry.header.stamp = seconds_to_stamp(stamp)
        entry.pose.position.x, entry.pose.position.y, entry.pose.position.z = x, y, z
        o = entry.pose.orientation
        o.x, o.y, o.z, o.w = qx, qy, qz, qw
        msg.poses.append(entry)
    return msg


def thinned_path_indices(n: int, max_poses: int) -> np.ndarray:
    """Pick at most ~max_poses of n path poses: every k-th, and always the newest."""
    step = max(1, -(-n // max_poses))  # ceil(n / max_poses)
    return np.unique(np.r_[np.arange(0, n, step), n - 1]).astype(int) if n else np.zeros(0, int)


def path_to_arrays(msg: Path):
    """nav_msgs/Path -> ((N,) stamps in seconds, (N, 4, 4) poses)."""
    stamps = np.array([stamp_to_seconds(p.header.stamp) for p in msg.poses])
    poses = np.array([pose_to_matrix(p.pose) for p in msg.poses]).reshape(-1, 4, 4)
    return stamps, poses


def loop_closure_to_message(loop: LoopClosure) -> Float64MultiArray:
    """Encode a LoopClosure as a self-describing std_msgs/Float64MultiArray (the contract)."""
    msg = Float64MultiArray()
    msg.layout.dim = [MultiArrayDimension(label=LABEL, size=RECORD_LENGTH,
                                          stride=RECORD_LENGTH)]
    msg.data = loop.to_array().tolist()
    return msg


def loop_closure_from_message(msg: Float64MultiArray) -> LoopClosure:
    """
    Float64MultiArray -> LoopClosure; ValueError for a bad record.

    A message without layout (or with an empty label) is accepted, and so is a label with the
    record's field names up to whitespace; a label that names other fields, or a layout size
    other than 48, is not (``loop_record.check_label`` names the difference).
    """
    label = None
    if msg.layout.dim:
        dim = msg.layout.dim[0]
        if dim.size not in (0, RECORD_LENGTH):
            raise ValueError(f'loop record layout has size {dim.size}, a loop record has '
                             f'{RECORD_LENGTH} values')
        label = dim.label
    return LoopClosure.from_array(np.asarray(msg.data, dtype=np.float64), label)


def diagnostic_status(name: str, hardware_id: str, values: dict, message: str = 'ok',
                      level=DiagnosticStatus.OK) -> DiagnosticStatus:
    """Build a diagnostic_msgs/DiagnosticStatus with ``values`` as key/value strings."""
    return DiagnosticStatus(level=level, name=name, message=message, hardware_id=hardware_id,
                            values=[KeyValue(key=str(k), value=str(v))
                                    for k, v in values.items()])
