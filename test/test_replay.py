"""
``overlapnet replay``: playback schedule, streaming MCAP reads, and real DDS traffic.

The schedule is asserted on a fake clock; wall-clock timing is measured, not asserted, in
``test_benchmark_replay.py``.
"""

import json
import os
import shutil
import signal
import subprocess
import sys
import time

import numpy as np
from overlapnet_ros.cli import main
from overlapnet_ros.core.images.pointcloud import decode_pointcloud2
from overlapnet_ros.data.kitti import KittiSequence
from overlapnet_ros.data.mcap_stream import iter_mcap_messages, iter_replay_messages
from overlapnet_ros.data.playback import Pacer
from overlapnet_ros.data.rosbag import (iter_bag_messages, pose_of_odometry, TYPESTORE,
                                        write_sequence_bag)
import pytest
from rosbags.rosbag2 import CompressionFormat, CompressionMode, StoragePlugin, Writer
from scipy.spatial.transform import Rotation

T0 = 1_700_000_000.0  # epoch-like stamps: nanosecond arithmetic must stay exact


class FakeClock:
    """A wall clock that only moves when slept on."""

    def __init__(self):
        self.t = 100.0

    def now(self):
        return self.t

    def sleep(self, seconds):
        assert seconds >= 0
        self.t += seconds


class Sequence:
    """3 real KITTI scans, then 12 small clouds; 0.1 s apart, poses along a curve."""

    def __init__(self, kitti_dir):
        kitti = KittiSequence(kitti_dir)
        rng = np.random.default_rng(7)
        self.scans = [kitti[i] for i in range(3)] + [
            rng.normal(scale=20.0, size=(1000, 4)).astype(np.float32) for _ in range(12)]
        self.timestamps = T0 + 0.1 * np.arange(len(self.scans))
        self.poses = np.tile(np.eye(4), (len(self.scans), 1, 1))
        for i, pose in enumerate(self.poses):
            pose[:3, :3] = Rotation.from_euler('z', 3.0 * i, degrees=True).as_matrix()
            pose[:3, 3] = [0.7 * i, 0.05 * i * i, 0.01 * i]

    def __len__(self):
        return len(self.scans)

    def __getitem__(self, index):
        return self.scans[index]


@pytest.fixture(scope='module')
def sequence(kitti_dir):
    return Sequence(kitti_dir)


@pytest.fixture(scope='module')
def bags(sequence, tmp_path_factory):
    folder = tmp_path_factory.mktemp('bags')
    return {storage: write_sequence_bag(sequence, folder / storage, storage=storage,
                                        progress=False) for storage in ('mcap', 'sqlite3')}


def truncated_copy(bag, out, fraction):
    """Copy a bag folder and cut its storage file to ``fraction`` of its size."""
    out.mkdir()
    for path in bag.iterdir():
        data = path.read_bytes()
        cut = path.name != 'metadata.yaml'
        (out / path.name).write_bytes(data[:int(len(data) * fraction)] if cut else data)
    return out


def env_for(domain_id):
    return dict(os.environ, ROS_DOMAIN_ID=str(domain_id),
                ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST', AMENT_PREFIX_PATH=sys.prefix)


def replay_command(*args):
    return [sys.executable, '-m', 'overlapnet_ros.cli', 'replay', *map(str, args)]


def test_pacer_spaces_messages_by_stamp_over_rate():
    clock = FakeClock()
    pacer = Pacer(rate=2.0, now=clock.now, sleep=clock.sleep)
    stamps_s = [0.0, 0.1, 0.3, 0.25, 0.5]  # one stamp goes backwards: due at once
    returned = []
    for stamp in stamps_s:
        lateness = pacer.wait(int(round((T0 + stamp) * 1e9)))
        assert lateness >= -1e-9
        returned.append(clock.t - 100.0)
    assert np.allclose(returned, [0.0, 0.05, 0.15, 0.15, 0.25])
    pacer.reset()  # a new loop starts now, whatever the stamp
    pacer.wait(int(T0 * 1e9))
    assert clock.t - 100.0 == pytest.approx(0.25)
    with pytest.raises(ValueError, match='rate must be positive'):
        Pacer(rate=0.0)


def test_pacer_clock_ticks_forward_between_messages():
    clock = FakeClock()
    pacer = Pacer(rate=2.0, clock_hz=40.0, now=clock.now, sleep=clock.sleep)
    ticks = []
    stamps_ns = [int(T0 * 1e9) + k for k in (0, 500_000_000, 400_000_000, 1_000_000_000)]
    for stamp in stamps_ns:
        before = len(ticks)
        pacer.wait(stamp, ticks.append)
        assert all(tick <= stamp for tick in ticks[before:])  # never ahead of the message
        pacer.tick_at_stamp(stamp, ticks.append)
    steps = np.diff(ticks)
    assert (steps > 0).all()  # never backwards, never repeated
    # 40 Hz of wall time at rate 2 is one tick per 50 ms of bag time, stamps in between.
    assert len(ticks) == pytest.approx(1_000 / 50 + 1, abs=2)
    assert ticks[0] == stamps_ns[0] and ticks[-1] == stamps_ns[-1]
    assert np.median(steps) == pytest.approx(50_000_000, rel=0.01)


@pytest.mark.parametrize('compressed', [False, True])
def test_mcap_stream_matches_rosbags_and_stops_at_the_cut(bags, tmp_path, compressed):
    reference = list(iter_bag_messages(bags['mcap']))
    bag = bags['mcap']
    if compressed:  # zstd chunks, as ROS's MCAP storage writes by default
        bag = tmp_path / 'zstd'
        writer = Writer(bag, version=9, storage_plugin=StoragePlugin.MCAP)
        writer.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
        writer.open()
        connections = {}
        for topic, msgtype, stamp, raw in reference:
            if topic not in connections:
                connections[topic] = writer.add_connection(topic, msgtype, typestore=TYPESTORE)
            writer.write(connections[topic], stamp, raw)
        writer.close()
    assert list(iter_mcap_messages(next(bag.glob('*.mcap')))) == reference
    cut = truncated_copy(bag, tmp_path / 'cut', 0.98)
    read = []
    with pytest.raises(ValueError, match=r'cut/\w+\.mcap: MCAP file is truncated after'):
        for message in iter_replay_messages(cut):
            read.append(message)
    assert 0 < len(read) < len(reference) and read == reference[:len(read)]
    # Cut in the last chunk: whole chunks before it come out, and the whole records of an
    # uncompressed chunk up to the cut (zstd cannot be read partway).
    assert len(read) == 5 if compressed else len(read) > 5


def test_bad_files_are_clear_errors(bags, tmp_path):
    not_mcap = tmp_path / 'x.mcap'
    not_mcap.write_bytes(b'not an mcap file at all')
    with pytest.raises(ValueError, match='bad magic'):
        list(iter_mcap_messages(not_mcap))
    cut = truncated_copy(bags['sqlite3'], tmp_path / 'cut_sqlite', 0.5)
    with pytest.raises(ValueError, match='cut_sqlite: cannot read rosbag2'):
        list(iter_replay_messages(cut))


def test_cli_errors_name_the_file(bags, tmp_path, capsys, monkeypatch):
    env = env_for(63)
    cut = truncated_copy(bags['mcap'], tmp_path / 'cut', 0.5)
    result = subprocess.run(replay_command(cut, '--rate', 10), env=env, capture_output=True,
                            text=True, timeout=60)
    assert result.returncode == 2
    assert f'{cut}/mcap.mcap: MCAP file is truncated after' in result.stderr
    summary = json.loads(result.stdout)  # what could be read was sent, then the error
    assert 0 < summary['messages']['/points'] < 15
    result = subprocess.run(
        replay_command(bags['mcap'], '--wait-for-subscribers', 1, '--wait-timeout', 0.5),
        env=env, capture_output=True, text=True, timeout=60)
    assert result.returncode == 2
    assert 'timed out after 0.5 s waiting for 1 subscriber(s) on /points' in result.stderr
    # The CLI's own main in this process (on domain 63 too: the sqlite3 case starts ROS).
    for name in ('ROS_DOMAIN_ID', 'ROS_AUTOMATIC_DISCOVERY_RANGE'):
        monkeypatch.setenv(name, env[name])
    broken = truncated_copy(bags['sqlite3'], tmp_path / 'broken', 0.5)
    for args, text in (((broken,), f'{broken}: cannot read rosbag2'),
                       ((tmp_path / 'none',), 'rosbag2 not found'),
                       ((tmp_path,), 'not a rosbag2 folder (no metadata.yaml)'),
                       ((bags['mcap'], '--topics', '/nope'), 'no topic /nope'),
                       ((bags['mcap'], '--rate', 0), 'rate must be positive')):
        assert main(['replay', *map(str, args)]) == 2
        assert text in capsys.readouterr().err


class Listener:
    """An rclpy node in this process, on its own context and domain."""

    def __init__(self, domain_id, truth_topic='/ground_truth'):
        import rclpy
        from nav_msgs.msg import Odometry
        from rclpy.qos import QoSProfile, ReliabilityPolicy
        from rosgraph_msgs.msg import Clock
        from sensor_msgs.msg import PointCloud2
        self.context = rclpy.Context()
        rclpy.init(context=self.context, domain_id=domain_id)
        self.node = rclpy.create_node('replay_listener', context=self.context)
        self.executor = rclpy.executors.SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.clouds, self.truth, self.clock = [], [], []
        qos = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)
        self.node.create_subscription(
            PointCloud2, '/points', lambda m: self.clouds.append((time.monotonic(), m)), qos)
        self.node.create_subscription(Odometry, truth_topic, self.truth.append, qos)
        self.node.create_subscription(
            Clock, '/clock', lambda m: self.clock.append(m.clock.sec * 10**9 + m.clock.nanosec),
            qos)

    def spin_while(self, condition, timeout_s):
        deadline = time.monotonic() + timeout_s
        while condition() and time.monotonic() < deadline:
            self.executor.spin_once(timeout_sec=0.02)

    def close(self):
        self.executor.shutdown()
        self.node.destroy_node()
        self.context.try_shutdown()


def test_replay_sends_each_message_at_its_stamp_over_the_rate(bags, sequence, monkeypatch):
    """
    The real ``replay`` in this process on a fake clock: the schedule, not the machine's load.

    Each message must go out (bag order, both topics) exactly (stamp - first) / rate seconds
    of the clock after the first one, and the clock must be ticked between them.
    """
    from overlapnet_ros.ros import replay as replay_module
    for name, value in (('ROS_DOMAIN_ID', '64'), ('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')):
        monkeypatch.setenv(name, value)
    clock, sent, ticks = FakeClock(), [], []

    class RecordingPacer(Pacer):
        def __init__(self, rate, clock_hz):
            super().__init__(rate, clock_hz, now=clock.now, sleep=clock.sleep)

        def wait(self, stamp_ns, on_tick=None):
            def tick(bag_ns):
                ticks.append(bag_ns)
                on_tick(bag_ns)

            lateness = super().wait(stamp_ns, tick if on_tick else None)
            sent.append((clock.t - 100.0, stamp_ns))  # replay publishes right after
            return lateness

    monkeypatch.setattr(replay_module, 'Pacer', RecordingPacer)
    summary = replay_module.replay(bags['mcap'], rate=2.5, clock_hz=20.0, report=lambda s: None)
    assert summary['messages'] == {'/points': 15, '/ground_truth': 15}
    stamps_ns = np.round(sequence.timestamps * 1e9).astype(np.int64)
    assert [stamp for _, stamp in sent] == np.repeat(stamps_ns, 2).tolist()  # bag order
    wall = np.array([t for t, _ in sent])
    np.testing.assert_allclose(wall, np.repeat(stamps_ns - stamps_ns[0], 2) * 1e-9 / 2.5,
                               atol=1e-9)
    # 20 Hz of clock at rate 2.5: a tick per 0.125 s of bag time, never ahead of a message.
    assert len(ticks) == pytest.approx(1.4 / 0.125, abs=2) and np.all(np.diff(ticks) > 0)


@pytest.mark.parametrize('storage,domain_id', [('mcap', 60), ('sqlite3', 61)])
def test_replay_publishes_every_message_bit_exactly_in_order_and_paced(
        sequence, bags, storage, domain_id, monkeypatch):
    monkeypatch.setenv('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    remap = storage == 'sqlite3'  # also check --remap on one of the two
    listener = Listener(domain_id, '/truth' if remap else '/ground_truth')
    args = [bags[storage], '--rate', 2, '--clock', '--wait-for-subscribers', 1,
            '--wait-topics', '/points', '/ground_truth', '/clock']
    if remap:
        args += ['--remap', '/ground_truth:=/truth']
    process = subprocess.Popen(replay_command(*args),
                               env=env_for(domain_id), stdout=subprocess.PIPE,
                               stderr=subprocess.PIPE, text=True)
    try:
        listener.spin_while(lambda: process.poll() is None, 60)
        listener.spin_while(lambda: len(listener.clouds) < len(sequence), 2)
    finally:
        if process.poll() is None:
            process.kill()
        out, err = process.communicate(timeout=30)
        listener.close()
    assert process.returncode == 0, err
    summary = json.loads(out)
    assert summary['messages'] == {'/points': 15, '/ground_truth': 15}
    assert len(listener.clouds) == len(listener.truth) == len(sequence)
    for i, (_, msg) in enumerate(listener.clouds):
        assert decode_pointcloud2(msg).points.tobytes() == sequence[i].tobytes()
        assert msg.header.stamp.sec + 1e-9 * msg.header.stamp.nanosec == \
            pytest.approx(sequence.timestamps[i], abs=1e-6)
    for pose, msg in zip(sequence.poses, listener.truth):
        assert np.allclose(pose_of_odometry(msg), pose, atol=1e-12)
    stamps_ns = np.round(sequence.timestamps * 1e9).astype(np.int64)
    assert (np.diff(listener.clock) > 0).all() and len(listener.clock) > 20
    assert listener.clock[0] == stamps_ns[0] and listener.clock[-1] == stamps_ns[-1]
    # 1.4 s of bag at rate 2: the last message cannot go out before 0.7 s (a busy machine
    # only makes it later; the exact schedule is checked on a fake clock above, the real
    # timing in test_benchmark_replay.py).
    assert summary['bag_s'] == pytest.approx(1.4)
    assert summary['wall_s'] >= 0.699
    arrivals = [t for t, _ in listener.clouds]
    assert arrivals == sorted(arrivals)


def test_replay_loops_until_interrupted(sequence, bags, monkeypatch):
    monkeypatch.setenv('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    listener = Listener(62)
    process = subprocess.Popen(
        replay_command(bags['mcap'], '--rate', 5, '--loop', '--topics', '/points',
                       '--wait-for-subscribers', 1),
        env=env_for(62), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        listener.spin_while(lambda: len(listener.clouds) <= 2 * len(sequence) and
                            process.poll() is None, 60)
        process.send_signal(signal.SIGINT)
        out, err = process.communicate(timeout=30)
    finally:
        if process.poll() is None:
            process.kill()
        listener.close()
    assert process.returncode == 0, err
    summary = json.loads(out)
    assert summary['interrupted'] and summary['loops'] >= 2
    assert summary['messages'] == {'/points': summary['total']} and summary['total'] > 30
    assert not listener.truth  # --topics left /ground_truth out
    # The second pass repeats the first, bit for bit, but for the header stamps: moved on by
    # the bag's span + one period, so that the stamps keep increasing (a detector refuses
    # stamps that go back).
    first, second = listener.clouds[0][1], listener.clouds[len(sequence)][1]
    assert bytes(first.data) == bytes(second.data) == sequence[0].tobytes()
    stamps = [m.header.stamp.sec + 1e-9 * m.header.stamp.nanosec for _, m in listener.clouds]
    assert np.all(np.diff(stamps) > 0)
    period = (stamps[len(sequence) - 1] - stamps[0]) / (len(sequence) - 1)
    assert stamps[len(sequence)] - stamps[len(sequence) - 1] == pytest.approx(period, rel=1e-3)


def faulty_bag(out, sequence, unknown_type=False, wrong_schema=False):
    """Write a 3-scan MCAP bag with a topic of an unknown type, or clouds that are not."""
    from overlapnet_ros.data.rosbag import pointcloud2_message
    from rosbags.typesys import get_types_from_msg
    store = get_typestore_copy()
    if unknown_type:
        store.register(get_types_from_msg('int32 x', 'my_pkg/msg/Foo'))
    with Writer(out, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        clouds = writer.add_connection('/points', 'sensor_msgs/msg/PointCloud2', typestore=store)
        custom = (writer.add_connection('/custom', 'my_pkg/msg/Foo', typestore=store)
                  if unknown_type else None)
        for i in range(3):
            stamp_ns = 10**9 + i * 10**8
            if wrong_schema:  # an Odometry's bytes under the PointCloud2 type
                raw = store.serialize_cdr(pose_of_odometry_message(i), 'nav_msgs/msg/Odometry')
            else:
                raw = store.serialize_cdr(pointcloud2_message(sequence[i], stamp_ns * 1e-9,
                                                              'velodyne'),
                                          'sensor_msgs/msg/PointCloud2')
            writer.write(clouds, stamp_ns, raw)
            if custom is not None:
                foo = store.types['my_pkg/msg/Foo'](x=i)
                writer.write(custom, stamp_ns, store.serialize_cdr(foo, 'my_pkg/msg/Foo'))
    return out


def get_typestore_copy():
    from rosbags.typesys import get_typestore, Stores
    return get_typestore(Stores.ROS2_JAZZY)


def pose_of_odometry_message(i):
    from overlapnet_ros.data.rosbag import odometry_message
    return odometry_message(np.eye(4), 1.0 + 0.1 * i)


def test_zero_length_wrong_schema_and_unknown_types(sequence, bags, tmp_path):
    env = env_for(64)
    empty = tmp_path / 'empty'
    shutil.copytree(bags['mcap'], empty)
    storage = next(empty.glob('*.mcap'))
    storage.write_bytes(b'')  # zero-length storage file
    wrong = faulty_bag(tmp_path / 'wrong', sequence, wrong_schema=True)
    unknown = faulty_bag(tmp_path / 'unknown', sequence, unknown_type=True)
    results = {name: subprocess.run(replay_command(bag, '--rate', 20), env=env,
                                    capture_output=True, text=True, timeout=120)
               for name, bag in (('empty', empty), ('wrong', wrong), ('unknown', unknown))}
    for name in ('empty', 'wrong'):
        assert results[name].returncode == 2, results[name].stderr
    assert str(storage) in results['empty'].stderr or str(empty) in results['empty'].stderr
    assert str(wrong) in results['wrong'].stderr and '/points' in results['wrong'].stderr
    played = results['unknown']
    assert played.returncode == 0, played.stderr
    assert 'skipping topics of unknown message types: /custom (my_pkg/msg/Foo)' in played.stderr
    summary = json.loads(played.stdout.strip().splitlines()[-1])
    assert summary['messages'] == {'/points': 3}
    assert summary['skipped_topics'] == {'/custom': 'my_pkg/msg/Foo'}
    # Asked for by name, an unknown type is an error naming the bag and the topic.
    named = subprocess.run(replay_command(unknown, '--topics', '/custom'), env=env,
                           capture_output=True, text=True, timeout=60)
    assert named.returncode == 2 and f'{unknown}: /custom: no Python message type' in named.stderr
