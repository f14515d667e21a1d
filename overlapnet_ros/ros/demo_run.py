"""
The end-to-end demo over real DDS: a bag replayed into the detector and the pose graph.

Each node runs in its own process; this module collects what they publish.

``run_nodes_on_bag`` starts both nodes, waits for them, replays the bag with
``overlapnet replay``, waits for the detector's worker to drain, stops the nodes with
SIGINT (the pose graph writes its trajectory then) and returns the loop records, the
detector's odometry and its last diagnostics. ``run_nodes_on_bags`` does the same for
several bags, one detector run each (a restart in between) and one pose graph.
"""

from contextlib import contextmanager
import os
from pathlib import Path
import signal
import subprocess
import sys
import threading
import time

from diagnostic_msgs.msg import DiagnosticArray
from nav_msgs.msg import Odometry
import numpy as np
from overlapnet_ros.core.detection.loop_record import LoopClosure
from overlapnet_ros.ros.detector_node import REFUSED
from overlapnet_ros.ros.messages import pose_to_matrix
import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy
from std_msgs.msg import Float64MultiArray

# Where a received cloud ends up (with the kinds refused at intake, scans_<kind>).
DONE = ('scans_searched', 'scans_dropped_load', 'scans_dropped_odometry',
        'scans_odometry_rejected')


class Collector(Node):
    """Records /loop_closures, /overlapnet/odometry and the detector's /diagnostics."""

    def __init__(self, context=None):
        super().__init__('overlapnet_demo_collector', context=context)
        reliable = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)
        self.loops, self.odometry, self.diagnostics, self.graph_diagnostics = [], {}, {}, {}
        self.create_subscription(Float64MultiArray, '/loop_closures', self._loop, reliable)
        self.create_subscription(Odometry, '/overlapnet/odometry', self._odometry, reliable)
        self.create_subscription(DiagnosticArray, '/diagnostics', self._diagnostics, 10)

    def _loop(self, msg):
        self.loops.append(LoopClosure.from_array(np.asarray(msg.data)))

    def _odometry(self, msg):
        stamp = msg.header.stamp.sec + 1e-9 * msg.header.stamp.nanosec
        self.odometry[round(stamp, 6)] = pose_to_matrix(msg.pose.pose)

    def _diagnostics(self, msg):
        for status in msg.status:
            values = {v.key: v.value for v in status.values}
            if 'detector' in status.name:
                self.diagnostics = values
            elif 'pose graph' in status.name:
                self.graph_diagnostics = values


def start_node(module: str, params: dict, log: Path, env: dict) -> subprocess.Popen:
    """Start a node module in its own process with ``-p key:=value`` overrides."""
    args = [sys.executable, '-m', module, '--ros-args']
    for key, value in params.items():
        args += ['-p', f'{key}:={value}']
    return subprocess.Popen(args, stdout=log.open('w'), stderr=subprocess.STDOUT, env=env)


def stop_node(process: subprocess.Popen, timeout: float = 30.0) -> int:
    """SIGINT, then SIGKILL after ``timeout``; returns the exit code."""
    if process.poll() is None:
        process.send_signal(signal.SIGINT)
        try:
            return process.wait(timeout)
        except subprocess.TimeoutExpired:
            process.kill()
    return process.wait()


def wait_for_pose_graph(collector: Collector, processes: dict, timeout_s: float):
    """
    Wait until the detector's odometry and loop publishers have matched the pose graph.

    Their topics are volatile: a subscriber matched late misses the first scans' odometry.
    The detector reports its publishers' match counts on /diagnostics (the collector is one
    subscriber of each, the pose graph the other).
    """
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        for name, process in processes.items():
            if process.poll() is not None:
                raise RuntimeError(f'the {name} node exited with code {process.returncode}')
        d = collector.diagnostics
        if min(int(d.get('odometry_subscribers', 0)), int(d.get('loop_subscribers', 0))) >= 2:
            return
        time.sleep(0.2)
    raise RuntimeError(f'the detector did not match the pose graph within {timeout_s:.0f} s')


@contextmanager
def collecting():
    """Yield a Collector spinning on a context and thread of its own until the block ends."""
    context = rclpy.Context()  # its own context: callers may hold another one
    rclpy.init(context=context)
    collector = Collector(context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(collector)
    spinner = threading.Thread(target=executor.spin, daemon=True)
    spinner.start()
    try:
        yield collector
    finally:
        executor.shutdown()
        spinner.join(10.0)  # a spin thread left running aborts the interpreter at exit
        collector.destroy_node()
        rclpy.try_shutdown(context=context)


def node_environment() -> dict:
    """Loopback DDS on a domain of this process's own (also set in os.environ)."""
    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST',
               AMENT_PREFIX_PATH=os.environ.get('AMENT_PREFIX_PATH', sys.prefix))
    env.setdefault('ROS_DOMAIN_ID', str(100 + os.getpid() % 100))
    os.environ.update({k: env[k] for k in ('ROS_AUTOMATIC_DISCOVERY_RANGE', 'ROS_DOMAIN_ID')})
    return env


def run_nodes_on_bag(bag: Path, out: Path, detector_params: dict, rate: float,
                     n_scans: int, drain_timeout_s: float = 120.0) -> dict:
    """Replay ``bag`` into the two nodes; returns loops, odometry, diagnostics, exit codes."""
    return run_nodes_on_bags([(bag, n_scans)], out, detector_params, rate, drain_timeout_s)


def run_nodes_on_bags(bags: list, out: Path, detector_params: dict, rate: float,
                      drain_timeout_s: float = 120.0) -> dict:
    """
    Replay each (bag, n_scans) into a detector of its own, one after the other, and one pose graph.

    The detector is stopped and started again between bags (with ``persistence_dir`` the
    next run resumes from the last one's cache: a second session); the pose graph runs
    throughout. Returns every run's loops and odometry, the last run's diagnostics, exit codes
    (the worst detector run's) and, per bag, ``runs``: its diagnostics, exit code and
    replay line.
    """
    env = node_environment()
    with collecting() as collector:
        pose_graph = start_node('overlapnet_ros.ros.pose_graph_node',
                                {'trajectory_out': str(out / 'pose_graph'),
                                 'path_period_s': 2.0}, out / 'pose_graph.log', env)
        runs = []
        try:
            for i, (bag, n_scans) in enumerate(bags):
                log = out / ('detector.log' if len(bags) == 1 else f'detector_{i + 1}.log')
                collector.diagnostics = {}  # the last run's say nothing about this one
                runs.append(_replay_into_detector(bag, log, detector_params, rate, n_scans,
                                                  drain_timeout_s, env, collector,
                                                  pose_graph))
        finally:
            graph_code = stop_node(pose_graph)
    codes = [run['exit_code'] for run in runs]
    return {'loops': collector.loops, 'odometry': collector.odometry,
            'diagnostics': runs[-1]['diagnostics'] if runs else {},
            'exit_codes': {'detector': next((c for c in codes if c), 0),
                           'pose_graph': graph_code},
            'replay': runs[-1]['replay'] if runs else '', 'runs': runs,
            'graph_diagnostics': collector.graph_diagnostics}


def _replay_into_detector(bag, log, detector_params, rate, n_scans, drain_timeout_s, env,
                          collector, pose_graph) -> dict:
    detector = start_node('overlapnet_ros.ros.detector_node', detector_params, log, env)
    replay = None
    try:
        wait_for_pose_graph(collector, {'pose_graph': pose_graph, 'detector': detector},
                            timeout_s=120.0)
        replay = subprocess.run(
            [sys.executable, '-m', 'overlapnet_ros.cli', 'replay', str(bag), '--rate',
             str(rate), '--topics', '/points', '--wait-for-subscribers', '1',
             '--wait-timeout', '120'],
            env=env, capture_output=True, text=True)
        if replay.returncode != 0:
            raise RuntimeError(f'replay failed: {replay.stderr.strip()[-500:]}')
        deadline = time.monotonic() + drain_timeout_s
        while time.monotonic() < deadline and detector.poll() is None:
            d = collector.diagnostics
            done = sum(float(v) for k, v in d.items() if k in DONE or k.startswith('scans_')
                       and k[6:] in REFUSED)
            # A cloud lost on the way (a full reader history) shows as a stamp gap.
            arrived = float(d.get('scans_received', 0)) + float(d.get('scans_missed_upstream', 0))
            if d and done >= float(d.get('scans_received', n_scans)) and arrived >= n_scans:
                break
            time.sleep(0.5)
        time.sleep(2.0)  # the last loop records and diagnostics
    finally:
        code = stop_node(detector)
    return {'diagnostics': dict(collector.diagnostics), 'exit_code': code,
            'replay': replay.stdout.strip().splitlines()[-1] if replay and replay.stdout
            else ''}
