"""The /loop_closures Float64MultiArray decoder: layout label, sizes and the LIO-SAM pair."""

import numpy as np
from overlapnet_ros.core.detection.loop_record import FIELD_NAMES, LABEL, LoopClosure
from overlapnet_ros.ros.messages import loop_closure_from_message, loop_closure_to_message
import pytest
from scipy.spatial.transform import Rotation
from std_msgs.msg import Float64MultiArray, MultiArrayDimension


def record() -> LoopClosure:
    pose = np.eye(4)
    pose[:3, :3] = Rotation.from_euler('z', 30, degrees=True).as_matrix()
    pose[:3, 3] = [4.0, -1.5, 0.1]
    return LoopClosure(t_query=120.5, t_match=3.25, overlap=0.7, yaw_deg=30.0, fitness=0.8,
                       pose=pose, cov=np.diag([1e-2] * 3 + [1e-4] * 3))


def message(values, label=None, size=48) -> Float64MultiArray:
    msg = Float64MultiArray()
    if label is not None:
        msg.layout.dim = [MultiArrayDimension(label=label, size=size, stride=size)]
    msg.data = [float(v) for v in values]
    return msg


def test_the_encoder_writes_the_contract_and_the_decoder_reads_it_back():
    msg = loop_closure_to_message(record())
    dim = msg.layout.dim[0]
    assert (dim.label, dim.size, dim.stride, len(msg.data)) == (LABEL, 48, 48, 48)
    back = loop_closure_from_message(msg)
    assert (back.t_query, back.t_match, back.yaw_deg) == (120.5, 3.25, 30.0)
    np.testing.assert_allclose(back.pose, record().pose, atol=1e-12)


@pytest.mark.parametrize('label', [None, '', ' , '.join(FIELD_NAMES),
                                   LABEL.replace(',', ',\n  ')])
def test_no_layout_an_empty_label_or_the_names_with_other_whitespace_are_accepted(label):
    back = loop_closure_from_message(message(record().to_array(), label))
    assert back.yaw_deg == 30.0 and back.overlap == 0.7


def test_a_label_naming_other_fields_is_an_error_naming_the_difference():
    label = LABEL.replace('overlap', 'score')
    with pytest.raises(ValueError, match="field 2 is 'score', expected 'overlap'.*"
                                         'missing: overlap; unknown: score'):
        loop_closure_from_message(message(record().to_array(), label))


@pytest.mark.parametrize('values, label, size, text', [
    (np.zeros(47), None, 48, 'a loop record has 48 values, got 47'),
    (np.zeros(2), '', 48, 'a loop record has 48 values, got 2'),  # the LIO-SAM pair
    (np.zeros(49), LABEL, 48, 'a loop record has 48 values, got 49'),
    (record().to_array(), LABEL, 47, 'layout has size 47, a loop record has 48 values'),
])
def test_wrong_sizes_are_errors_that_say_how_many(values, label, size, text):
    with pytest.raises(ValueError, match=text):
        loop_closure_from_message(message(values, label, size))
