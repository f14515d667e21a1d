"""The circular network: exact roll equivariance around the circle, yaw-invariant overlap."""

import numpy as np
from overlapnet_ros.core.geometry.poses import wrap_deg
from overlapnet_ros.core.images.channels import scan_input
from overlapnet_ros.core.network import circular
from overlapnet_ros.core.network.model import ModelConfig, OverlapNet
from overlapnet_ros.core.network.yaw_bins import peak_bins, yaw_bin_to_deg
import pytest
import torch


@pytest.fixture(scope='module')
def model():
    torch.manual_seed(0)
    return OverlapNet().eval()


@pytest.fixture(scope='module')
def image(kitti_scan):
    """(1, 4, 64, 900) depth + normals input of KITTI 00 scan 0."""
    return torch.from_numpy(scan_input(kitti_scan, ModelConfig()))[None]


def test_shapes_and_bin_width(model, image):
    assert model.config.feature_width == 450 and model.config.yaw_bin_deg == 0.8
    with torch.no_grad():
        features = model.embed(image)
    assert features.shape == (1, 128, 450)
    assert circular.circular_leg_output_shape(64, 900) == (1, 450)


def test_rolling_the_input_by_k_strides_rolls_the_embedding_by_k_for_every_k(model, image):
    with torch.no_grad():
        features = model.embed(image)
        scale = features.abs().max()
        # every k around the circle, in batches: k = 0 .. 449 (input rolls of 0 .. 898)
        for ks in np.array_split(np.arange(450), 15):
            rolled = model.embed(torch.cat([torch.roll(image, 2 * int(k), -1) for k in ks]))
            expected = torch.stack([torch.roll(features[0], int(k), -1) for k in ks])
            assert (rolled - expected).abs().max() <= 1e-5 * scale, ks


def test_yaw_of_a_rolled_embedding_is_the_roll_and_overlap_does_not_move(model, image):
    with torch.no_grad():
        features = model.embed(image)
        ks = np.arange(0, 450, 7)
        right = torch.stack([torch.roll(features[0], int(k), -1) for k in ks])
        overlap, logits = model.heads(features, right)
        yaw = model.yaw_deg(logits)
        # rolling the left one instead: the overlap is the same too
        left = torch.stack([torch.roll(features[0], int(k), -1) for k in ks])
        overlap_left, _ = model.heads(left, features.expand(len(ks), -1, -1))
    np.testing.assert_allclose(wrap_deg(yaw - 0.8 * ks), 0.0, atol=1e-6)
    assert float(overlap.max() - overlap.min()) < 1e-5
    assert float((overlap_left - overlap).abs().max()) < 1e-5


def test_correlation_is_the_cosine_at_every_shift():
    rng = np.random.default_rng(1)
    left, right = rng.normal(size=(2, 6, 40)), rng.normal(size=(2, 6, 40))
    left = circular.unit_columns(torch.from_numpy(left)).double()
    right = circular.unit_columns(torch.from_numpy(right)).double()
    g = circular.circular_correlation(left, right).numpy()
    w = np.arange(40)
    for b in range(2):
        expected = [(left[b].numpy()[:, (w + m) % 40] * right[b].numpy()).sum() / 40
                    for m in range(40)]
        np.testing.assert_allclose(g[b], expected, atol=1e-10)
    same = circular.circular_correlation(left, left).numpy()
    assert same[:, 0] == pytest.approx(1.0)  # unit columns: a volume with itself is 1


def test_align_with_one_hot_weights_is_a_roll():
    right = torch.randn(3, 5, 30, dtype=torch.float64)
    weights = torch.zeros(3, 30, dtype=torch.float64)
    weights[0, 4] = weights[1, 0] = weights[2, 29] = 1.0
    aligned = circular.align(right, weights)
    for b, m in enumerate((4, 0, 29)):
        torch.testing.assert_close(aligned[b], torch.roll(right[b], m, -1))


def test_sub_bin_peak_refinement():
    bins = np.arange(450)
    for true in (10.0, 10.3, 449.6, 0.2):
        distance = np.minimum(np.abs(bins - true), 450 - np.abs(bins - true))
        scores = -distance ** 2  # a parabola around the true (fractional) peak
        assert peak_bins(scores[None], refine=True)[0] % 450 == pytest.approx(true, abs=1e-9)
        assert peak_bins(scores[None])[0] == int(np.round(true)) % 450
    assert yaw_bin_to_deg(225.5, 450) == pytest.approx(-0.4)


def test_an_odd_input_width_or_wrong_height_is_refused():
    with pytest.raises(ValueError, match='even width'):
        ModelConfig(width=899)
    with pytest.raises(ValueError, match='leg output'):
        ModelConfig(height=48)
