"""
Replay a rosbag2 over DDS with its recorded timing, like ``ros2 bag play``.

One RELIABLE publisher per topic (the message class resolved from the bag's type string)
sends the recorded CDR bytes as they are; ``overlapnet_ros.data.playback.Pacer`` spaces them
by their bag timestamps divided by the rate and, with a clock, publishes
``rosgraph_msgs/Clock`` on ``/clock`` so that nodes can run with ``use_sim_time``.
Run through ``overlapnet replay BAG`` (``overlapnet_ros.cli.replay``).
"""

import importlib
from pathlib import Path
import signal
import struct
import sys
import threading
import time

from builtin_interfaces.msg import Time
from overlapnet_ros.data.mcap_stream import bag_topics, iter_replay_messages
from overlapnet_ros.data.playback import Pacer
import rclpy
from rclpy.duration import Duration
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from rclpy.serialization import deserialize_message
from rclpy.signals import SignalHandlerOptions
from rosgraph_msgs.msg import Clock


def message_class(msgtype: str):
    """Return the rclpy class of a type string such as ``sensor_msgs/msg/PointCloud2``."""
    package, kind, name = (msgtype.split('/') + ['', '', ''])[:3]
    try:
        return getattr(importlib.import_module(f'{package}.{kind}'), name)
    except (ImportError, AttributeError, ValueError):
        raise ValueError(f'no Python message type {msgtype!r}: is its interface package '
                         'installed and sourced? (--topics can leave its topic out)') from None


class _HeldInterrupt:
    """A Ctrl-C that arrives between a publish and its count waits until both are done."""

    def __init__(self):
        self.held = self.pending = False

    def handler(self, signum, frame):
        """SIGINT: KeyboardInterrupt now, or once the held section ends."""
        if not self.held:
            raise KeyboardInterrupt
        self.pending = True

    def __enter__(self):
        self.held = True

    def __exit__(self, *exc):
        self.held = False
        if self.pending:
            self.pending = False
            raise KeyboardInterrupt


def _header_first(cls) -> bool:
    """Whether a message class starts with a std_msgs/Header (its stamp can be shifted)."""
    return next(iter(cls.get_fields_and_field_types().values()), None) == 'std_msgs/Header'


def shift_header_stamp(raw: bytes, offset_ns: int) -> bytes:
    """
    Move the header stamp of a serialised message by offset_ns; other bytes untouched.

    raw: little-endian CDR (the 4-byte encapsulation, then std_msgs/Header's stamp sec int32
    and nanosec uint32). Big-endian or short messages are returned as they are.
    """
    if not offset_ns or len(raw) < 12 or raw[:2] != b'\x00\x01':
        return raw
    sec, nanosec = struct.unpack_from('<iI', raw, 4)
    total = sec * 10**9 + nanosec + offset_ns
    out = bytearray(raw)
    struct.pack_into('<iI', out, 4, total // 10**9, total % 10**9)
    return bytes(out)


def _wait_for_subscribers(publishers: dict, count: int, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while True:
        missing = [t for t, p in publishers.items() if p.get_subscription_count() < count]
        if not missing:
            return
        if time.monotonic() > deadline:
            raise ValueError(f'timed out after {timeout_s:g} s waiting for {count} '
                             f'subscriber(s) on {", ".join(missing)}')
        time.sleep(0.02)


def replay(bag_path, rate: float = 1.0, topics=None, clock_hz: float = 0.0,
           loop: bool = False, wait_for_subscribers: int = 0, wait_topics=None,
           wait_timeout_s: float = 30.0, qos_depth: int = 10, remap=(),
           ack_timeout_s: float = 1.0, report=print) -> dict:
    """
    Publish a bag's messages with their timing scaled by ``rate``; returns the summary.

    topics: only these bag topics (default all). clock_hz: publish /clock at this wall
    frequency and before every message (0: no clock). wait_for_subscribers: before the
    first message, wait up to ``wait_timeout_s`` until every topic of ``wait_topics``
    (default: the PointCloud2 topics, or all) has that many subscriptions. remap: ROS
    remapping rules ``FROM:=TO``. ack_timeout_s: at the end, wait up to this long for the
    subscribers to acknowledge every message (Fast DDS acknowledges small messages only on
    its heartbeat, every few seconds; the data itself arrives at once). ``report``
    receives the summary (also on Ctrl-C and on errors); a bag that breaks off raises
    ValueError after what could be read was sent.
    """
    bag_path = Path(bag_path)
    if bag_path.is_file():  # the storage file inside a bag folder
        bag_path = bag_path.parent
    if not bag_path.exists():
        raise FileNotFoundError(f'rosbag2 not found: {bag_path}')
    types = bag_topics(bag_path)
    unknown = sorted(set(topics or ()) - set(types))
    if unknown:
        raise ValueError(f'{bag_path}: no topic {", ".join(unknown)} (bag topics: '
                         f'{", ".join(sorted(types))})')
    types = {t: m for t, m in types.items() if not topics or t in topics}
    classes, unknown_types = {}, {}
    for topic, msgtype in types.items():
        try:
            classes[topic] = message_class(msgtype)
        except ValueError as error:
            if topics:  # asked for by name: that is an error
                raise ValueError(f'{bag_path}: {topic}: {error}') from None
            unknown_types[topic] = msgtype
    if unknown_types:
        print(f'{bag_path}: skipping topics of unknown message types: '
              + ', '.join(f'{t} ({m})' for t, m in unknown_types.items()), file=sys.stderr)
        if not classes:
            raise ValueError(f'{bag_path}: no topic of a known message type to play')
        types = {t: m for t, m in types.items() if t in classes}
    pacer = Pacer(rate, clock_hz)
    # argv of our own: the CLI's flags are not ROS arguments. Ctrl-C stays a Python
    # KeyboardInterrupt (rclpy's handler would shut the context down mid-publish).
    ros_args = ['--ros-args'] + [arg for rule in remap for arg in ('-r', rule)] if remap else []
    rclpy.init(args=['overlapnet_replay'] + ros_args,
               signal_handler_options=SignalHandlerOptions.NO)
    node = rclpy.create_node('overlapnet_replay')
    counts = dict.fromkeys(types, 0)
    summary = {'bag': str(bag_path), 'rate': rate, 'messages': counts, 'loops': 0,
               'wall_s': 0.0, 'bag_s': 0.0, 'skipped_topics': unknown_types}
    start = time.monotonic()
    held = _HeldInterrupt()
    main_thread = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGINT, held.handler) if main_thread else None
    try:
        qos = QoSProfile(depth=qos_depth, reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.VOLATILE)
        publishers = {topic: node.create_publisher(cls, topic, qos)
                      for topic, cls in classes.items()}
        clock = node.create_publisher(Clock, '/clock', qos) if clock_hz > 0 else None
        if wait_for_subscribers > 0:
            clouds = [t for t, m in types.items() if m == 'sensor_msgs/msg/PointCloud2']
            waited = dict(publishers, **({'/clock': clock} if clock else {}))
            names = wait_topics or clouds or list(publishers)
            absent = sorted(set(names) - set(waited))
            if absent:
                raise ValueError(f'--wait-topics {", ".join(absent)}: not published')
            _wait_for_subscribers({t: waited[t] for t in names}, wait_for_subscribers,
                                  wait_timeout_s)
        start = time.monotonic()
        checked = set()

        def tick(bag_ns):
            clock.publish(Clock(clock=Time(sec=bag_ns // 10**9, nanosec=bag_ns % 10**9)))

        headed = {t for t, cls in classes.items() if _header_first(cls)}
        offset = 0  # ns added to every stamp on this lap: stamps keep increasing
        while True:
            first = last = None
            n = 0
            for topic, msgtype, stamp_ns, raw in iter_replay_messages(bag_path, set(types)):
                if topic not in checked:  # a type mismatch is the bag's fault: say so once
                    _check_deserialises(bag_path, topic, msgtype, raw, classes[topic])
                    checked.add(topic)
                if offset and topic in headed:
                    raw = shift_header_stamp(raw, offset)
                pacer.wait(stamp_ns, tick if clock else None)
                if clock:
                    pacer.tick_at_stamp(stamp_ns + offset, tick)
                with held:  # the summary counts exactly what was published
                    publishers[topic].publish(raw)
                    counts[topic] += 1
                first = stamp_ns if first is None else first
                last, n = stamp_ns, n + 1
            summary['loops'] += 1
            if first is not None:
                summary['bag_s'] = round((last - first) * 1e-9, 6)
            if not loop or first is None:
                break
            offset += (last - first) + max((last - first) // max(n - 1, 1), 10**6)
            pacer.reset()
        summary['wall_s'] = round(time.monotonic() - start, 3)
        deadline = time.monotonic() + ack_timeout_s
        for publisher in publishers.values():
            publisher.wait_for_all_acked(Duration(seconds=max(deadline - time.monotonic(), 0)))
    except KeyboardInterrupt:
        summary['interrupted'] = True
    finally:
        if main_thread:
            signal.signal(signal.SIGINT, previous)
        summary['wall_s'] = summary['wall_s'] or round(time.monotonic() - start, 3)
        summary['total'] = sum(counts.values())
        report(summary)
        node.destroy_node()
        rclpy.try_shutdown()
    return summary


def _check_deserialises(bag_path, topic, msgtype, raw, cls) -> None:
    try:
        deserialize_message(raw, cls)
    except Exception as error:  # rclpy raises its own error types for bad CDR
        raise ValueError(f'{bag_path}: a message on {topic} is not a valid {msgtype} '
                         f'({type(error).__name__}: {error})') from error
