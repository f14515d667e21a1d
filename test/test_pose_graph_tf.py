"""
The ``pose_graph`` node's map -> odom broadcast through tf2_ros, with a stand-in tf2_ros.

The PyPI wheels have no tf2_ros, so a module with its ``TransformBroadcaster`` interface is
put in ``sys.modules``; the node runs in this process and its callbacks are called directly
with messages. What it sends to /tf must be the very message it publishes on
``/pose_graph/map_to_odom`` (whose DDS path test_pose_graph_covariance_node.py tests).
"""

import sys
import types

import numpy as np
from overlapnet_ros.core.geometry import lie
from overlapnet_ros.ros.pose_graph_node import PoseGraphNode
import pytest
import rclpy
from rclpy.parameter import Parameter
from rclpy.signals import SignalHandlerOptions
from test_pose_graph_covariance_node import (loop_message, odometry_message, PER_LAP,
                                             three_laps, transform_to_matrix)

DOMAIN = 43


class FakeBroadcaster:
    """tf2_ros.TransformBroadcaster's interface: remembers what it was sent."""

    def __init__(self, node):
        self.node, self.sent = node, []

    def sendTransform(self, transform):  # noqa: N802 (tf2_ros's name)
        self.sent.append(transform)


@pytest.fixture
def make_node(monkeypatch):
    monkeypatch.setenv('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    context = rclpy.Context()
    rclpy.init(context=context, domain_id=DOMAIN, signal_handler_options=SignalHandlerOptions.NO)
    nodes = []

    def make(**params):
        overrides = [Parameter(k, value=v) for k, v in {'trajectory_out': '', **params}.items()]
        nodes.append(PoseGraphNode(context=context, parameter_overrides=overrides))
        return nodes[-1]

    yield make
    for node in nodes:
        node.destroy_node()
    rclpy.shutdown(context=context)


def test_tf2_ros_gets_the_correction_that_the_topic_gets(make_node, monkeypatch):
    monkeypatch.setitem(sys.modules, 'tf2_ros',
                        types.SimpleNamespace(TransformBroadcaster=FakeBroadcaster))
    node = make_node()
    assert isinstance(node.tf_broadcaster, FakeBroadcaster) and node.tf_broadcaster.node is node
    published = []
    monkeypatch.setattr(node.map_to_odom_pub, 'publish', published.append)
    gt, odometry = three_laps()
    n = PER_LAP + 41
    for k in range(n):
        msg = odometry_message(k, odometry[k], np.zeros((6, 6)))
        msg.header.frame_id = 'odom_kiss'
        node._on_odometry(msg)
        if k >= PER_LAP and k % 10 == 0:
            node._on_loop(loop_message(gt, k))
    sent = node.tf_broadcaster.sent
    assert len(sent) == len(published) == n + 5  # one per odometry message and per loop
    assert all(a is b for a, b in zip(sent, published))
    last = sent[-1]
    assert (last.header.frame_id, last.child_frame_id) == ('map', 'odom_kiss')
    correction = node.graph.poses()[-1] @ lie.inverse(odometry[n - 1])
    np.testing.assert_allclose(transform_to_matrix(last), correction, atol=1e-9)
    assert np.linalg.norm(correction[:3, 3]) > 0.1  # the loops moved the map off odometry


def test_no_tf2_ros_or_publish_tf_off_means_the_topic_only(make_node, monkeypatch):
    monkeypatch.setitem(sys.modules, 'tf2_ros', None)  # import tf2_ros -> ImportError
    assert make_node().tf_broadcaster is None
    monkeypatch.setitem(sys.modules, 'tf2_ros',
                        types.SimpleNamespace(TransformBroadcaster=FakeBroadcaster))
    node = make_node(publish_tf=False, odom_frame='odom_fixed')
    assert node.tf_broadcaster is None
    published = []
    monkeypatch.setattr(node.map_to_odom_pub, 'publish', published.append)
    node._on_odometry(odometry_message(0, np.eye(4), np.zeros((6, 6))))
    assert [(m.header.frame_id, m.child_frame_id) for m in published] == [('map', 'odom_fixed')]
    np.testing.assert_allclose(transform_to_matrix(published[0]), np.eye(4), atol=1e-9)
