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
    classes = {topic: message_class(msgtype) for topic, msgtype in types.items()}
    pacer = Pacer(rate, clock_hz)
    # argv of our own: the CLI's flags are not ROS arguments. Ctrl-C stays a Python
    # KeyboardInterrupt (rclpy's handler would shut the context down mid-publish).
    ros_args = ['--ros-args'] + [arg for rule in remap for arg in ('-r', rule)] if remap else []
    rclpy.init(args=['overlapnet_replay'] + ros_args,
               signal_handler_options=SignalHandlerOptions.NO)
    node = rclpy.create_node('overlapnet_replay')
    counts = dict.fromkeys(types, 0)
    summary = {'bag': str(bag_path), 'rate': rate, 'messages': counts, 'loops': 0,
               'wall_s': 0.0, 'bag_s': 0.0}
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

        while True:
            first = last = None
            for topic, msgtype, stamp_ns, raw in iter_replay_messages(bag_path, set(types)):
                if topic not in checked:  # a type mismatch is the bag's fault: say so once
                    _check_deserialises(bag_path, topic, msgtype, raw, classes[topic])
                    checked.add(topic)
                pacer.wait(stamp_ns, tick if clock else None)
                if clock:
                    pacer.tick_at_stamp(stamp_ns, tick)
                with held:  # the summary counts exactly what was published
                    publishers[topic].publish(raw)
                    counts[topic] += 1
                first = stamp_ns if first is None else first
                last = stamp_ns
            summary['loops'] += 1
            if first is not None:
                summary['bag_s'] = round((last - first) * 1e-9, 6)
            if not loop or first is None:
                break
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
