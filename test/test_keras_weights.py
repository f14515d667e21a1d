"""The Keras weight converter, checked against an independent numpy forward of the weights."""

import h5py
import numpy as np
from numpy.lib.stride_tricks import sliding_window_view
from overlapnet_ros.cli import main as cli_main
from overlapnet_ros.core.images.channels import scan_input
from overlapnet_ros.core.network.checkpoint import load_checkpoint
from overlapnet_ros.core.network.keras_weights import convert_keras
from overlapnet_ros.core.network.model import ModelConfig
from overlapnet_ros.core.network.paper import LEG_LAYERS
from overlapnet_ros.data.scan_files import read_scan
import pytest
import torch

# Keras layer -> (kernel shape (kh, kw, in, out) or dense (in, out), stride), for C inputs
DELTA_LAYERS = {'c_conv1': ((1, 15, 128, 64), (1, 15)), 'c_conv2': ((15, 1, 64, 128), (15, 1)),
                'c_conv3': ((3, 3, 128, 256), (1, 1)),
                'overlap_output': ((22 * 22 * 256, 1), None)}


def keras_layers(in_channels: int) -> dict:
    layers = {}
    for name, filters, kernel, stride in LEG_LAYERS:
        layers[f's_{name}'] = ((*kernel, in_channels, filters), stride)
        in_channels = filters
    return {**layers, **DELTA_LAYERS}


def random_keras_weights(in_channels: int, seed: int = 0) -> dict:
    """He-scaled kernels and non-zero biases in Keras shapes; dense scaled to O(1) logits."""
    rng = np.random.default_rng(seed)
    weights = {}
    for name, (shape, _) in keras_layers(in_channels).items():
        fan_in = int(np.prod(shape[:-1]))
        kernel = rng.normal(0, np.sqrt(2.0 / fan_in), shape).astype(np.float32)
        weights[name] = (kernel, rng.normal(0, 0.05, shape[-1]).astype(np.float32))
    weights['overlap_output'] = (weights['overlap_output'][0] * 0.05,
                                 np.array([-1.0], dtype=np.float32))
    return weights


def write_keras_h5(path, weights: dict, full_model: bool = True):
    """Write weights as Keras 2 does: model.save (model_weights/...) or save_weights layout."""
    with h5py.File(path, 'w') as handle:
        handle.attrs['keras_version'] = b'2.2.4'
        handle.attrs['backend'] = b'tensorflow'
        root = handle.create_group('model_weights') if full_model else handle
        names = ['input_1', 'input_2', *weights, 'lambda_1', 'flatten_1', 'orientation_output']
        root.attrs['layer_names'] = [name.encode() for name in names]
        for name in names:
            group = root.create_group(name)
            if name not in weights:
                group.attrs['weight_names'] = np.array([], dtype='S1')
                continue
            kernel, bias = weights[name]
            group.attrs['weight_names'] = [f'{name}/kernel:0'.encode(), f'{name}/bias:0'.encode()]
            group.create_dataset(f'{name}/kernel:0', data=kernel)
            group.create_dataset(f'{name}/bias:0', data=bias)


def conv_nhwc(x, kernel, bias, stride):
    """Keras Conv2D, valid padding, channels last: x (H, W, Cin), kernel (kh, kw, Cin, Cout)."""
    kh, kw = kernel.shape[:2]
    windows = sliding_window_view(x, (kh, kw), axis=(0, 1))[::stride[0], ::stride[1]]
    return np.tensordot(windows, kernel.transpose(2, 0, 1, 3), axes=([2, 3, 4], [0, 1, 2])) + bias


def numpy_forward(weights: dict, left_image, right_image):
    """Independent float64 forward of the authors' network: overlap, correlation scores."""
    weights = {k: (w.astype(np.float64), b.astype(np.float64)) for k, (w, b) in weights.items()}
    strides = {name: stride for name, (_, stride) in keras_layers(left_image.shape[0]).items()}

    def leg(image):
        x = np.moveaxis(image.astype(np.float64), 0, -1)
        for name, *_ in LEG_LAYERS:
            x = np.maximum(conv_nhwc(x, *weights[f's_{name}'], strides[f's_{name}']), 0)
        return x[0]  # (360, 128)

    left, right = leg(left_image), leg(right_image)
    delta = np.abs(left[:, None, :] - right[None, :, :])  # rows: left columns
    x = conv_nhwc(delta, *weights['c_conv1'], strides['c_conv1'])
    x = np.maximum(conv_nhwc(x, *weights['c_conv2'], strides['c_conv2']), 0)
    x = np.maximum(conv_nhwc(x, *weights['c_conv3'], (1, 1)), 0)
    logit = x.reshape(-1) @ weights['overlap_output'][0][:, 0] + weights['overlap_output'][1][0]
    padded = np.concatenate([left[180:], left, left[:179]])  # the authors' RangePadding2D
    scores = np.array([(padded[s:s + 360] * right).sum() for s in range(360)])
    return 1 / (1 + np.exp(-logit)), scores, left


@pytest.fixture(scope='module')
def images(kitti_dir):
    scans = [read_scan(kitti_dir / 'velodyne' / f'{i:06d}.bin') for i in (0, 6)]
    return np.stack([scan_input(scan, ModelConfig()) for scan in scans])


@pytest.fixture(scope='module')
def weights():
    return random_keras_weights(4)


@pytest.fixture(scope='module')
def expected(weights, images):
    return numpy_forward(weights, images[0], images[1])


@pytest.mark.parametrize('full_model', [True, False], ids=['model.save', 'save_weights'])
def test_converted_model_matches_numpy_forward(tmp_path, weights, images, expected,
                                               full_model):
    path = tmp_path / 'model_geo.weight'
    write_keras_h5(path, weights, full_model)
    model = convert_keras(path)
    assert model.config.channels == ('range', 'normal')
    overlap_np, scores_np, left_np = expected
    assert 0.05 < overlap_np < 0.95  # not saturated, so a wrong weight order would show
    x = torch.from_numpy(images)
    with torch.no_grad():
        features = model.embed(x)
        overlap, scores = model(x[:1], x[1:])
    np.testing.assert_allclose(features[0].numpy().T, left_np, rtol=2e-4, atol=1e-3)
    assert overlap.item() == pytest.approx(overlap_np, abs=1e-4)
    np.testing.assert_allclose(scores[0].numpy(), scores_np, rtol=2e-4)
    assert int(scores.argmax()) == int(np.argmax(scores_np))


def test_cli_convert_keras_writes_a_loadable_checkpoint(tmp_path, capsys, weights, images,
                                                        expected):
    source = tmp_path / 'model_geo.weight'
    write_keras_h5(source, weights)
    out = tmp_path / 'model.pt'
    assert cli_main(['convert-keras', str(source), '--out', str(out)]) == 0
    assert 'channels range,normal' in capsys.readouterr().out
    model = load_checkpoint(out, channels=('range', 'normal'))
    with torch.no_grad():
        overlap, _ = model(torch.from_numpy(images[:1]), torch.from_numpy(images[1:]))
    assert overlap.item() == pytest.approx(expected[0], abs=1e-4)


def test_channel_count_is_read_from_the_first_kernel(tmp_path):
    path = tmp_path / 'five.weight'
    write_keras_h5(path, random_keras_weights(5, seed=1))
    assert convert_keras(path).config.channels == ('range', 'normal', 'intensity')
    with pytest.raises(ValueError, match=r'five.weight: s_conv1 takes 5 input channels, but '
                                         r"channels \['range', 'normal'\] make 4"):
        convert_keras(path, channels=('range', 'normal'))


def test_bad_keras_files_are_clear_errors(tmp_path, weights, capsys):
    without_3a = {k: v for k, v in weights.items() if k != 's_conv3a'}
    write_keras_h5(tmp_path / 'no3a.weight', without_3a)
    with pytest.raises(ValueError, match=r"no3a.weight: no Keras layers \['s_conv3a'\]"):
        convert_keras(tmp_path / 'no3a.weight')
    (tmp_path / 'text.weight').write_text('not hdf5')
    with pytest.raises(ValueError, match='text.weight: not an HDF5 file'):
        convert_keras(tmp_path / 'text.weight')
    wrong = dict(weights)
    wrong['c_conv2'] = (np.zeros((1, 15, 64, 128), np.float32), weights['c_conv2'][1])
    write_keras_h5(tmp_path / 'shape.weight', wrong)
    with pytest.raises(ValueError, match=r'shape.weight: .*delta_head.conv2.weight has shape '
                                         r'\(128, 64, 1, 15\).*needs \(128, 64, 15, 1\)'):
        convert_keras(tmp_path / 'shape.weight')
    assert cli_main(['convert-keras', str(tmp_path / 'missing.weight'), '--out',
                     str(tmp_path / 'x.pt')]) == 2
    assert 'missing.weight' in capsys.readouterr().err
