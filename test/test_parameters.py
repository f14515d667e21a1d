"""
``ros.parameters``: ROS parameters declared from pydantic models, read back, validated.

A small nested model pins the rules (dotted names, aliases, optional settings, node
defaults, exclusions, one error naming every bad value); a real rclpy node in this process
declares them; the two nodes' schemas are checked against their models.
"""

import array
from typing import Literal

from overlapnet_ros.core.detection.detector import DetectorConfig
from overlapnet_ros.core.geometry.drift import DriftRates
from overlapnet_ros.core.mapping.pose_graph import PoseGraphConfig
from overlapnet_ros.ros import detector_parameters, pose_graph_node
from overlapnet_ros.ros.parameters import ParameterSchema
from pydantic import BaseModel, ConfigDict, Field
import pytest
import rclpy
from rclpy.parameter import Parameter
from rclpy.signals import SignalHandlerOptions


class Inner(BaseModel):
    model_config = ConfigDict(extra='forbid')

    sigma: float = Field(3.0, gt=0, description='gate radius')
    mode: Literal['a', 'b'] = 'a'
    limit: int | None = Field(None, ge=1, description='at most this many; None: all')


class Outer(BaseModel):
    model_config = ConfigDict(extra='forbid')

    weights: str | None = Field(None, description='checkpoint')
    threads: int = Field(0, ge=0)
    sigmas: tuple[float, float] = (0.1, 0.2)
    evaluation_only: bool = False
    inner: Inner = Inner()


class Node(BaseModel):
    model_config = ConfigDict(extra='forbid')

    topic: str = Field('/points', min_length=1, description='input')


SCHEMA = ParameterSchema((Node, Outer), aliases={'sigma': 'inner.sigma'},
                         defaults={'threads': 1}, descriptions={'inner.mode': 'a | b'},
                         exclude=('evaluation_only',))


def test_every_leaf_is_a_parameter_with_its_ros_name_default_and_description():
    table = {spec.name: spec for spec in SCHEMA}
    assert list(table) == ['topic', 'weights', 'threads', 'sigmas', 'sigma', 'inner.mode',
                           'inner.limit']
    assert {name: spec.default for name, spec in table.items()} == {
        'topic': '/points', 'weights': '', 'threads': 1, 'sigmas': [0.1, 0.2], 'sigma': 3.0,
        'inner.mode': 'a', 'inner.limit': 0}  # None: '' for text, 0 for numbers
    assert table['sigma'].path == 'inner.sigma' and table['sigma'].model is Outer
    assert table['sigma'].description == 'gate radius'
    assert table['inner.mode'].description == 'a | b'  # the node's text over the field's
    assert table['threads'].description == 'threads'  # no description: its path
    assert [n for n, s in table.items() if s.optional] == ['weights', 'inner.limit']


def test_values_are_validated_into_one_config_per_model():
    node, outer = SCHEMA.validate({})
    assert node == Node() and outer == Outer(threads=1)  # the node's default for threads
    node, outer = SCHEMA.validate({'topic': '/velodyne', 'weights': 'm.pt', 'sigma': 2.0,
                                   'inner.limit': 5, 'sigmas': array.array('d', [1.0, 2.0])})
    assert node.topic == '/velodyne'
    assert outer == Outer(weights='m.pt', threads=1, sigmas=(1.0, 2.0),
                          inner=Inner(sigma=2.0, limit=5))
    assert SCHEMA.validate({'weights': '', 'inner.limit': 0})[1].inner.limit is None


def test_one_error_names_every_bad_parameter_by_its_ros_name():
    with pytest.raises(ValueError) as error:
        SCHEMA.validate({'topic': '', 'sigma': -1.0, 'inner.mode': 'c', 'threads': -2,
                         'sigmas': [1.0]})
    text = str(error.value)
    assert text.startswith('invalid parameters: ')
    for problem in ('topic: String should have at least 1 character',
                    'sigma: Input should be greater than 0 (got -1.0)',
                    "inner.mode: Input should be 'a' or 'b' (got 'c')",
                    'threads: Input should be greater than or equal to 0 (got -2)',
                    'sigmas: Field required'):
        assert problem in text
    assert 'inner.sigma' not in text  # the alias, not the path


def test_an_alias_for_no_setting_is_a_programming_error():
    with pytest.raises(ValueError, match=r'aliases for no setting: nothing \(inner.nothing\)'):
        ParameterSchema((Outer,), aliases={'nothing': 'inner.nothing'})


@pytest.fixture
def context():
    context = rclpy.Context()
    rclpy.init(context=context, domain_id=58, signal_handler_options=SignalHandlerOptions.NO)
    yield context
    rclpy.shutdown(context=context)


def test_a_node_declares_them_read_only_described_and_reads_overrides(context):
    overrides = [Parameter('sigma', value=1.5), Parameter('inner.limit', value=7),
                 Parameter('use_sim_time', value=False)]
    node = rclpy.create_node('parameters_test', context=context, parameter_overrides=overrides)
    try:
        settings, outer = SCHEMA.declare(node)
        assert settings == Node() and outer.inner == Inner(sigma=1.5, limit=7)
        descriptor = node.describe_parameter('sigma')
        assert descriptor.read_only and descriptor.description == 'gate radius'
        assert node.get_parameter('inner.limit').value == 7
        assert node.get_parameter('weights').value == ''
    finally:
        node.destroy_node()


def test_a_node_refuses_overrides_that_name_no_parameter(context):
    overrides = [Parameter('sigmaa', value=1.5), Parameter('evaluation_only', value=True)]
    node = rclpy.create_node('parameters_test', context=context, parameter_overrides=overrides)
    try:
        with pytest.raises(ValueError, match=r'unknown parameter\(s\): evaluation_only, sigmaa'):
            SCHEMA.declare(node)
    finally:
        node.destroy_node()


def test_the_nodes_schemas_mirror_their_models():
    detector = {spec.name: spec for spec in detector_parameters.PARAMETERS}
    assert detector['top_k'].path == 'selector.top_k'
    assert detector['verification.min_fitness'].model is DetectorConfig
    assert detector['threads'].default == 1 and 'keep_scores' not in detector
    assert set(detector_parameters.ALIASES) <= set(detector)
    graph = {spec.name: spec for spec in pose_graph_node.PARAMETERS}
    # the pose graph's names are its config's, the drift section dotted like the detector's
    flat = set(PoseGraphConfig.model_fields) - {'drift'}
    drift = {f'drift.{name}' for name in DriftRates.model_fields}
    assert set(graph) == flat | drift | set(pose_graph_node.NodeConfig.model_fields)
    assert all(spec.name == spec.path for spec in graph.values())  # no aliases
    assert graph['drift.translation_m_per_sqrt_m'].default == 0.05
