"""PointCloud2 decoding: property-based valid and invalid clouds, rclpy and rosbags messages."""

from hypothesis import given, settings, strategies as st
import hypothesis.extra.numpy as hnp
import numpy as np
from overlapnet_ros.core.images.pointcloud import (DATATYPES, decode_fields, decode_pointcloud2,
                                                   encode_xyzi, Field)
import pytest

CODES = {v: k for k, v in DATATYPES.items()}


def build_cloud(points, extra, order, pad, big_endian, height, row_pad, coord='f4',
                intensity_type='f4'):
    """Pack points into PointCloud2 bytes with the given field layout."""
    endian = '>' if big_endian else '<'
    columns = {'x': coord, 'y': coord, 'z': coord}
    if intensity_type is not None:
        columns['intensity'] = intensity_type
    columns.update(extra)
    names = [n for n in order if n in columns] + [n for n in columns if n not in order]
    offsets, cursor = [], 0
    for name in names:
        cursor += pad
        offsets.append(cursor)
        cursor += np.dtype(columns[name]).itemsize
    point_step = cursor + pad
    dtype = np.dtype({'names': names, 'formats': [endian + columns[n] for n in names],
                      'offsets': offsets, 'itemsize': point_step})
    n = len(points)
    width = n // height
    cloud = np.zeros(height * width, dtype=dtype)
    for i, axis in enumerate('xyz'):
        cloud[axis] = points[:height * width, i]
    if intensity_type is not None:
        cloud['intensity'] = points[:height * width, 3]
    row_step = width * point_step + row_pad
    rows = np.zeros((height, row_step), np.uint8)
    rows[:, :width * point_step] = cloud.view(np.uint8).reshape(height, width * point_step)
    fields = [Field(name, off, CODES[columns[name]], 1) for name, off in zip(names, offsets)]
    return fields, rows.tobytes(), height, width, point_step, row_step


finite = st.floats(-100, 100, width=32, allow_nan=False)
layouts = st.fixed_dictionaries({
    'order': st.permutations(['x', 'y', 'z', 'intensity', 'ring', 't']),
    'pad': st.integers(0, 3),
    'big_endian': st.booleans(),
    'height': st.sampled_from([1, 2, 4]),
    'row_pad': st.integers(0, 5),
    'extra': st.sampled_from([{}, {'ring': 'u2'}, {'ring': 'u2', 't': 'f8'}, {'t': 'u4'}]),
    'intensity_type': st.sampled_from(['f4', 'f8', 'u1', 'u2', None]),
})


@settings(max_examples=150, deadline=None)
@given(points=hnp.arrays(np.float32, st.tuples(st.integers(0, 40).map(lambda k: 4 * k),
                                               st.just(4)), elements=finite),
       layout=layouts)
def test_random_valid_clouds_decode_exactly(points, layout):
    points = np.abs(points) if layout['intensity_type'] in ('u1', 'u2') else points
    points[:, 3] = np.round(points[:, 3])
    fields, data, height, width, point_step, row_step = build_cloud(points, **layout)
    decoded = decode_fields(fields, data, height, width, point_step, row_step,
                            layout['big_endian'])
    expected = points[:height * width].copy()
    if layout['intensity_type'] is None:
        expected[:, 3] = 0.0
    np.testing.assert_array_equal(decoded.points, expected)
    assert decoded.has_intensity == (layout['intensity_type'] is not None)
    assert (decoded.times is not None) == ('t' in layout['extra'])


@settings(max_examples=60, deadline=None)
@given(n=st.integers(1, 50), bad=st.sampled_from(['nan', 'inf']), where=st.integers(0, 2))
def test_non_finite_points_are_dropped(n, bad, where):
    points = np.arange(4 * n, dtype=np.float32).reshape(n, 4)
    points[0, where] = np.nan if bad == 'nan' else np.inf
    encoded = encode_xyzi(points)
    decoded = decode_fields(encoded['fields'], encoded['data'], 1, n, 16, 16 * n)
    assert decoded.n_dropped == 1
    np.testing.assert_array_equal(decoded.points, points[1:])


@settings(max_examples=60, deadline=None)
@given(defect=st.sampled_from(['no_z', 'short_step', 'short_data', 'bad_code', 'row_step']),
       n=st.integers(1, 30))
def test_random_invalid_clouds_raise_clear_errors(defect, n):
    encoded = encode_xyzi(np.ones((n, 4), np.float32))
    fields, data = list(encoded['fields']), encoded['data']
    point_step, row_step = 16, 16 * n
    message = {'no_z': 'no z field', 'short_step': 'point_step 12 is smaller',
               'short_data': 'fewer than row_step', 'bad_code': 'unknown datatype code 9',
               'row_step': 'row_step .* smaller than width'}[defect]
    if defect == 'no_z':
        fields = [f for f in fields if f.name != 'z']
    elif defect == 'short_step':
        point_step, row_step = 12, 12 * n
    elif defect == 'short_data':
        data = data[:-1]
    elif defect == 'bad_code':
        fields[3] = Field('intensity', 12, 9, 1)
    else:
        row_step = 16 * n - 1
    with pytest.raises(ValueError, match=message):
        decode_fields(fields, data, 1, n, point_step, row_step)


def test_rclpy_and_rosbags_messages_decode_a_real_scan(kitti_scan):
    from rosbags.typesys import get_typestore, Stores
    from overlapnet_ros.data.rosbag import pointcloud2_message
    from rclpy.serialization import deserialize_message
    from sensor_msgs.msg import PointCloud2
    bag_msg = pointcloud2_message(kitti_scan, 12.5)
    np.testing.assert_array_equal(decode_pointcloud2(bag_msg).points, kitti_scan)
    typestore = get_typestore(Stores.ROS2_JAZZY)
    raw = typestore.serialize_cdr(bag_msg, 'sensor_msgs/msg/PointCloud2')
    rclpy_msg = deserialize_message(bytes(raw), PointCloud2)
    np.testing.assert_array_equal(decode_pointcloud2(rclpy_msg).points, kitti_scan)


def test_organised_cloud_with_nan_holes():
    # An organised 4 x 5 cloud as many drivers send it: NaN where no return came back.
    points = np.random.default_rng(0).normal(size=(20, 4)).astype(np.float32)
    points[[3, 7, 11], :3] = np.nan
    fields, data, height, width, step, row_step = build_cloud(
        points, {}, ['x', 'y', 'z', 'intensity'], 0, False, 4, 8)
    decoded = decode_fields(fields, data, height, width, step, row_step)
    assert decoded.points.shape == (17, 4) and decoded.n_dropped == 3
