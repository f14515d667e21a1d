"""
rosbag2 files through ``rosbags`` (sqlite3 and MCAP): write sequences, read scans back.

Scans go on ``/points`` as ``sensor_msgs/msg/PointCloud2`` (frame ``velodyne``, float32
x, y, z, intensity) and ground-truth poses on ``/ground_truth`` as
``nav_msgs/msg/Odometry``, both stamped with the scan time.
"""

from pathlib import Path

import numpy as np
from overlapnet_ros.core.geometry.rigid import quaternion_rotations
from overlapnet_ros.core.images.pointcloud import decode_pointcloud2, encode_xyzi
from overlapnet_ros.core.images.semantics import labelled_scan
from rosbags.rosbag2 import Reader, StoragePlugin, Writer
from rosbags.typesys import get_typestore, Stores
from scipy.spatial.transform import Rotation
from tqdm import tqdm

TYPESTORE = get_typestore(Stores.ROS2_JAZZY)
POINTCLOUD2 = 'sensor_msgs/msg/PointCloud2'
ODOMETRY = 'nav_msgs/msg/Odometry'
STORAGES = {'mcap': StoragePlugin.MCAP, 'sqlite3': StoragePlugin.SQLITE3}


def _types(name):
    return TYPESTORE.types[name]


def _header(stamp_s: float, frame_id: str):
    sec = int(np.floor(stamp_s))
    nanosec = int(round((stamp_s - sec) * 1e9))
    if nanosec >= 1_000_000_000:
        sec, nanosec = sec + 1, nanosec - 1_000_000_000
    time = _types('builtin_interfaces/msg/Time')(sec=sec, nanosec=nanosec)
    return _types('std_msgs/msg/Header')(stamp=time, frame_id=frame_id)


def pointcloud2_message(points: np.ndarray, stamp_s: float, frame_id: str = 'velodyne',
                        labels: np.ndarray | None = None):
    """Build a rosbags PointCloud2 of (N, 4) float32 x, y, z, intensity (+ uint32 label)."""
    encoded = encode_xyzi(points, labels)
    field_type = _types('sensor_msgs/msg/PointField')
    fields = [field_type(name=f.name, offset=f.offset, datatype=f.datatype, count=f.count)
              for f in encoded['fields']]
    return _types(POINTCLOUD2)(
        header=_header(stamp_s, frame_id), height=encoded['height'], width=encoded['width'],
        fields=fields, is_bigendian=False, point_step=encoded['point_step'],
        row_step=encoded['row_step'], data=np.frombuffer(encoded['data'], dtype=np.uint8),
        is_dense=True)


def odometry_message(pose: np.ndarray, stamp_s: float, frame_id: str = 'map',
                     child_frame_id: str = 'velodyne', covariance=None):
    """Build a rosbags nav_msgs/Odometry of a (4, 4) pose, zero twist."""
    qx, qy, qz, qw = Rotation.from_matrix(pose[:3, :3]).as_quat()
    geometry = 'geometry_msgs/msg/'
    position = _types(geometry + 'Point')(x=pose[0, 3], y=pose[1, 3], z=pose[2, 3])
    orientation = _types(geometry + 'Quaternion')(x=qx, y=qy, z=qz, w=qw)
    cov = np.zeros(36) if covariance is None else np.asarray(covariance, np.float64).ravel()
    pose_msg = _types(geometry + 'PoseWithCovariance')(
        pose=_types(geometry + 'Pose')(position=position, orientation=orientation),
        covariance=cov)
    zero = _types(geometry + 'Vector3')(x=0.0, y=0.0, z=0.0)
    twist = _types(geometry + 'TwistWithCovariance')(
        twist=_types(geometry + 'Twist')(linear=zero, angular=zero), covariance=np.zeros(36))
    return _types(ODOMETRY)(header=_header(stamp_s, frame_id),
                            child_frame_id=child_frame_id, pose=pose_msg, twist=twist)


def pose_of_odometry(msg, where: str = 'odometry message') -> np.ndarray:
    """
    Return the (4, 4) pose of a nav_msgs/Odometry (rclpy or rosbags message).

    The quaternion is normalised (``geometry.rigid.quaternion_rotations``); a non-finite pose
    or a quaternion far from unit norm is a ValueError naming ``where``.
    """
    p, q = msg.pose.pose.position, msg.pose.pose.orientation
    pose = np.eye(4)
    pose[:3, 3] = [p.x, p.y, p.z]
    if not np.all(np.isfinite(pose)):
        raise ValueError(f'{where}: position is not finite')
    pose[:3, :3] = quaternion_rotations([q.x, q.y, q.z, q.w], lambda _: where)[0]
    return pose


def stamp_of(msg) -> float:
    """Return the header stamp of a message in seconds."""
    return msg.header.stamp.sec + 1e-9 * msg.header.stamp.nanosec


def write_sequence_bag(sequence, out_path, storage: str = 'mcap', points_topic='/points',
                       ground_truth_topic='/ground_truth', frame_id='velodyne',
                       progress: bool = True, labels: bool = True) -> Path:
    """
    Write a dataset-contract sequence (scans, ``poses``, ``timestamps``) as a rosbag2.

    A sequence with semantic labels (``labelled``) gets them as a uint32 ``label`` field,
    unless ``labels`` is False (clouds 20 % smaller, for a geometric model).
    storage: ``'mcap'`` or ``'sqlite3'``. The bag folder must not exist yet.
    """
    if storage not in STORAGES:
        raise ValueError(f'unknown bag storage {storage!r} (use mcap or sqlite3)')
    out_path = Path(out_path)
    if out_path.exists():
        raise ValueError(f'{out_path} exists already: rosbag2 writes a new folder')
    with Writer(out_path, version=9, storage_plugin=STORAGES[storage]) as writer:
        clouds = writer.add_connection(points_topic, POINTCLOUD2, typestore=TYPESTORE)
        truth = None
        if sequence.poses is not None:
            truth = writer.add_connection(ground_truth_topic, ODOMETRY, typestore=TYPESTORE)
        for i in tqdm(range(len(sequence)), desc='rosbag2', unit='scan', disable=not progress):
            stamp = float(sequence.timestamps[i])
            stamp_ns = int(round(stamp * 1e9))
            points, point_labels = labelled_scan(sequence, i) if labels else (sequence[i], None)
            cloud = pointcloud2_message(points, stamp, frame_id, point_labels)
            writer.write(clouds, stamp_ns, TYPESTORE.serialize_cdr(cloud, POINTCLOUD2))
            if truth is not None:
                odom = odometry_message(sequence.poses[i], stamp, child_frame_id=frame_id)
                writer.write(truth, stamp_ns, TYPESTORE.serialize_cdr(odom, ODOMETRY))
    return out_path


def iter_bag_messages(bag_path, topics=None):
    """
    Yield (topic, msgtype, bag timestamp ns, raw CDR bytes) in bag order.

    A truncated or corrupt bag raises ValueError naming the file after the messages that
    could be read have been yielded.
    """
    bag_path = Path(bag_path)
    if not bag_path.exists():
        raise FileNotFoundError(f'rosbag2 not found: {bag_path}')
    try:
        with Reader(bag_path) as reader:
            connections = [c for c in reader.connections if topics is None or c.topic in topics]
            for connection, timestamp, raw in reader.messages(connections=connections):
                yield connection.topic, connection.msgtype, timestamp, bytes(raw)
    except Exception as error:  # rosbags, sqlite3 and mcap raise their own types
        if isinstance(error, (GeneratorExit, KeyboardInterrupt)):
            raise
        raise ValueError(f'{bag_path}: cannot read rosbag2 ({type(error).__name__}: '
                         f'{error})') from error


class BagSequence:
    """
    Scans and ground-truth poses of a rosbag2, following the dataset contract.

    Decodes every cloud of ``points_topic`` once (kept in memory); poses come from the
    Odometry on ``ground_truth_topic`` with the same stamp (None if the bag has none).
    Clouds with a ``label`` field give ``labelled(i)`` their labels.
    """

    def __init__(self, bag_path, points_topic='/points', ground_truth_topic='/ground_truth'):
        self.path = Path(bag_path)
        scans, stamps, truth, self.labels = [], [], {}, []
        for topic, msgtype, timestamp, raw in iter_bag_messages(
                self.path, topics={points_topic, ground_truth_topic}):
            msg = TYPESTORE.deserialize_cdr(raw, msgtype)
            if topic == points_topic:
                cloud = decode_pointcloud2(msg)
                scans.append(cloud.points)
                self.labels.append(cloud.labels)
                stamps.append(stamp_of(msg))
            elif msgtype == ODOMETRY:
                truth[round(stamp_of(msg), 6)] = pose_of_odometry(
                    msg, f'{self.path}: {topic} at {stamp_of(msg):.6f} s (bag time {timestamp})')
        if not scans:
            raise ValueError(f'{self.path}: no PointCloud2 messages on {points_topic}')
        self.scans = scans
        self.timestamps = np.asarray(stamps)
        keys = [round(s, 6) for s in stamps]
        self.poses = np.stack([truth[k] for k in keys]) if all(k in truth for k in keys) \
            else None

    def __len__(self) -> int:
        return len(self.scans)

    def __getitem__(self, index: int) -> np.ndarray:
        return self.scans[index]

    def labelled(self, index: int):
        """Scan ``index`` and its (N,) labels, None if its cloud has no ``label`` field."""
        labels = self.labels[index]
        return self.scans[index], None if labels is None else labels.astype(np.uint32)
