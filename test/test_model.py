"""The paper network (Table I shapes, parameter count, heads), the yaw convention, the input."""

import numpy as np
from overlapnet_ros.core.geometry.poses import relative_yaw_deg, wrap_deg
from overlapnet_ros.core.images.channels import (pixel_owner, scan_input, semantic_image,
                                                 SemanticPCA)
from overlapnet_ros.core.images.projection import project, ProjectionConfig
from overlapnet_ros.core.network.model import ModelConfig, OverlapNet
from overlapnet_ros.core.network.paper import CorrelationHead, delta_layer, DeltaHead, Leg
from overlapnet_ros.core.network.yaw_bins import yaw_bin_to_deg, yaw_deg_to_bin
import pytest
import torch

# Table I of the paper: output (rows, columns, filters) after each leg layer
TABLE_I_LEG = [(30, 443, 16), (14, 429, 32), (6, 415, 64), (2, 404, 64), (1, 396, 128),
               (1, 388, 128), (1, 380, 128), (1, 372, 128), (1, 366, 128), (1, 362, 128),
               (1, 360, 128)]
PAPER = ModelConfig(architecture='paper')


@pytest.fixture(scope='module')
def kitti_input(kitti_scan):
    """(1, 4, 64, 900) depth + normals input of KITTI 00 scan 0."""
    return torch.from_numpy(scan_input(kitti_scan, ModelConfig()))[None]


@pytest.fixture(scope='module')
def leg():
    torch.manual_seed(0)
    return Leg(4).eval()


def test_leg_parameter_count_is_published_value():
    assert sum(p.numel() for p in Leg(4).parameters()) == 1_104_112
    # the first kernel is 5 x 15 x C x 16: one channel less is 1200 weights less
    assert sum(p.numel() for p in Leg(3).parameters()) == 1_104_112 - 1200


def test_leg_layer_shapes_match_table_i(leg, kitti_input):
    shapes = []
    hooks = [conv.register_forward_hook(lambda m, i, o: shapes.append(tuple(o.shape[1:])))
             for conv in leg.layers.values()]
    with torch.no_grad():
        out = leg(kitti_input)
    for hook in hooks:
        hook.remove()
    assert [(h, w, c) for c, h, w in shapes] == TABLE_I_LEG
    assert out.shape == (1, 128, 360)
    assert list(leg.layers) == ['conv1', 'conv2', 'conv3', 'conv3a', 'conv4', 'conv5', 'conv6',
                                'conv7', 'conv8', 'conv9', 'conv10']


def test_delta_head_shapes_and_range():
    torch.manual_seed(1)
    head = DeltaHead().eval()
    left, right = torch.rand(2, 128, 360), torch.rand(2, 128, 360)
    with torch.no_grad():
        x = head.conv1(delta_layer(left, right))
        assert x.shape == (2, 64, 360, 24)
        x = head.conv2(x)
        assert x.shape == (2, 128, 24, 24)
        assert head.conv3(x).shape == (2, 256, 22, 22)
        overlap = head(left, right)
    assert overlap.shape == (2,)
    assert ((overlap > 0) & (overlap < 1)).all()
    assert head.dense.in_features == 22 * 22 * 256


def test_delta_layer_rows_index_the_left_scan():
    left = torch.tensor([[[1.0, 2.0, 4.0]]])
    right = torch.tensor([[[0.0, 10.0, 3.0]]])
    expected = [[1, 9, 2], [2, 8, 1], [4, 6, 1]]
    assert delta_layer(left, right)[0, 0].tolist() == expected


def test_blocked_delta_head_is_the_same_function_with_the_same_gradients():
    torch.manual_seed(2)
    head = DeltaHead()
    left = torch.rand(2, 128, 360, requires_grad=True)
    right = torch.rand(2, 128, 360, requires_grad=True)
    reference = head(left, right)
    grads = torch.autograd.grad(reference.sum(), (left, right, head.conv1.weight))
    blocked = head.forward_blocked(left, right, rows_per_block=50)
    blocked_grads = torch.autograd.grad(blocked.sum(), (left, right, head.conv1.weight))
    torch.testing.assert_close(blocked, reference, rtol=1e-5, atol=1e-6)
    for got, want in zip(blocked_grads, grads):
        torch.testing.assert_close(got, want, rtol=1e-4, atol=1e-6)


def test_blocked_path_trains_under_bfloat16_autocast(kitti_input):
    torch.manual_seed(6)
    model = OverlapNet(PAPER)
    optimiser = torch.optim.SGD(model.parameters(), lr=1e-3)
    with torch.autocast('cpu', dtype=torch.bfloat16):
        overlap, logits = model(kitti_input, torch.roll(kitti_input, 50, dims=-1), blocked=True)
        loss = (overlap - 0.8).abs().mean() + torch.nn.functional.binary_cross_entropy_with_logits(
            logits.float(), torch.zeros_like(logits, dtype=torch.float32))
    loss.backward()
    # the descriptor head is not on the pair path (OverlapNet.describe)
    grads = {name: p.grad for name, p in model.named_parameters()
             if not name.startswith('descriptor_head.')}
    assert all(g is not None and torch.isfinite(g).all() for g in grads.values())
    assert grads['leg.layers.conv1.weight'].abs().sum() > 0
    assert grads['delta_head.conv1.weight'].abs().sum() > 0
    before = model.delta_head.dense.bias.item()
    optimiser.step()
    assert model.delta_head.dense.bias.item() != before


def test_correlation_head_is_cyclic_correlation_of_left_with_right():
    rng = np.random.default_rng(3)
    left, right = rng.random((2, 8, 360)), rng.random((2, 8, 360))
    scores = CorrelationHead()(torch.from_numpy(left), torch.from_numpy(right)).numpy()
    w = np.arange(360)
    for b in range(2):
        expected = [(left[b][:, (s + w + 180) % 360] * right[b]).sum() for s in range(360)]
        np.testing.assert_allclose(scores[b], expected, rtol=1e-10)


def test_full_forward_equals_legs_plus_heads(kitti_input):
    torch.manual_seed(4)
    model = OverlapNet(PAPER).eval()
    other = torch.roll(kitti_input, 100, dims=-1)
    with torch.no_grad():
        overlap, logits = model(kitti_input, other)
        left, right = model.leg(kitti_input), model.leg(other)
        torch.testing.assert_close(overlap, model.delta_head(left, right))
        torch.testing.assert_close(logits, model.correlation_head(left, right))
    assert overlap.shape == (1,) and logits.shape == (1, 360)


def test_correlation_argmax_of_rolled_features_is_the_roll_in_degrees(leg, kitti_input):
    with torch.no_grad():
        features = leg(kitti_input)
        for k in [-179, -37, -1, 0, 1, 5, 90, 179, 180]:
            scores = CorrelationHead()(features, torch.roll(features, k, dims=-1))
            assert yaw_bin_to_deg(int(scores.argmax())) == wrap_deg(k)


def test_leg_is_shift_equivariant_for_two_column_rolls(leg, kitti_input):
    # Only conv1 strides horizontally (by 2), valid padding, no cyclic padding: an input roll
    # of 2j columns rolls the features by exactly j columns away from the seam (j of them).
    # A roll of 2.5 k columns (k degrees) is therefore 1.25 k feature columns before training;
    # one bin per degree is what the yaw labels teach.
    with torch.no_grad():
        features = leg(kitti_input)
        for j in [1, 20, 45]:
            rolled = leg(torch.roll(kitti_input, 2 * j, dims=-1))
            torch.testing.assert_close(rolled[..., j:], features[..., :360 - j],
                                       rtol=1e-4, atol=1e-4)
            assert not torch.allclose(rolled[..., :j], features[..., -j:], atol=1e-2)
            scores = CorrelationHead()(features, rolled)
            assert yaw_bin_to_deg(int(scores.argmax())) == j


def _pooled_features(images: np.ndarray) -> torch.Tensor:
    """Pool images like an exactly cyclic-equivariant leg: 5-column means, each twice."""
    flat = images.reshape(-1, 180, 5).mean(axis=-1)
    return torch.from_numpy(np.repeat(flat, 2, axis=-1))[None]


@pytest.mark.parametrize('theta_deg', [-90.0, -38.0, 10.0, 72.0, 180.0])
def test_yaw_sign_convention_end_to_end_on_rotated_kitti_scan(kitti_scan, theta_deg):
    # The reference sensor sits where the current one is, turned by theta about z.
    t = np.radians(theta_deg)
    rot = np.array([[np.cos(t), -np.sin(t), 0], [np.sin(t), np.cos(t), 0], [0, 0, 1]])
    pose_current = np.eye(4)
    pose_current[:3, 3] = [12.0, -3.0, 0.5]
    pose_reference = pose_current.copy()
    pose_reference[:3, :3] = rot
    truth = float(relative_yaw_deg(pose_current, pose_reference))
    assert truth == pytest.approx(wrap_deg(theta_deg))

    reference_points = kitti_scan.copy()
    reference_points[:, :3] = kitti_scan[:, :3] @ rot  # same world points, reference frame
    current = scan_input(kitti_scan, ModelConfig())
    reference = scan_input(reference_points, ModelConfig())
    # the projection turns a +theta yaw into a roll right by 2.5 theta columns
    same = np.isclose(reference[0], np.roll(current[0], int(2.5 * theta_deg), axis=-1))
    assert same.mean() > 0.999

    scores = CorrelationHead()(_pooled_features(current), _pooled_features(reference))
    best = int(scores.argmax())
    assert yaw_bin_to_deg(best) == pytest.approx(truth)
    assert yaw_deg_to_bin(truth) == best


def test_yaw_bins_follow_the_authors_convention_and_round_trip():
    # the authors: label bin = 180 - yaw, yaw = 180 - argmax
    assert yaw_bin_to_deg(180) == 0.0
    assert yaw_bin_to_deg(170) == 10.0
    assert yaw_bin_to_deg(190) == -10.0
    assert yaw_bin_to_deg(0) == -180.0
    bins = np.arange(360)
    np.testing.assert_array_equal(yaw_deg_to_bin(yaw_bin_to_deg(bins)), bins)
    np.testing.assert_array_equal(yaw_deg_to_bin([0.4, -0.4, 359.6, 10.2]), [180, 180, 180, 170])


def test_model_config_channels_and_validation():
    assert ModelConfig().in_channels == 4
    assert ModelConfig().architecture == 'circular'
    assert ModelConfig().feature_width == 450 and ModelConfig().yaw_bin_deg == 0.8
    assert PAPER.feature_width == 360 and PAPER.yaw_bin_deg == 1.0
    full = ModelConfig(channels=('range', 'normal', 'semantic', 'intensity'))
    assert full.in_channels == 8
    with pytest.raises(ValueError, match='repeat'):
        ModelConfig(channels=('range', 'range'))
    with pytest.raises(ValueError):
        ModelConfig(channels=('depth',))
    for architecture in ('paper', 'circular'):
        with pytest.raises(ValueError, match='leg output'):
            ModelConfig(architecture=architecture, height=32)
    with pytest.raises(ValueError, match='even width'):
        ModelConfig(width=901)
    with pytest.raises(ValueError):
        ModelConfig(architecture='resnet')
    assert ModelConfig.model_validate(full.model_dump(mode='json')) == full


def test_scan_input_is_the_authors_geometric_input(kitti_dir, kitti_scan):
    x = scan_input(kitti_scan, ModelConfig())
    assert x.shape == (4, 64, 900) and x.dtype == np.float32
    golden_depth = np.load(kitti_dir / 'reference' / 'depth' / '000000.npy')
    golden_normal = np.load(kitti_dir / 'reference' / 'normal' / '000000.npy')
    np.testing.assert_array_equal(x[0], golden_depth)  # raw metres, -1 empty
    close = np.isclose(np.moveaxis(x[1:], 0, -1), golden_normal, atol=1e-5).all(axis=-1)
    assert close.mean() > 0.999
    assert (x[:, x[0] < 0] == -1).all()


def test_semantic_channel_projects_pca_reduced_point_probabilities(kitti_scan):
    rng = np.random.default_rng(5)
    classes = rng.integers(0, 20, len(kitti_scan))
    probabilities = np.full((len(kitti_scan), 20), 0.01, dtype=np.float32)
    probabilities[np.arange(len(kitti_scan)), classes] = 0.81
    pca = SemanticPCA.fit(probabilities[::10])
    assert pca == SemanticPCA.fit(probabilities[::10])
    config = ProjectionConfig()
    owner = pixel_owner(kitti_scan, config)
    images = project(kitti_scan, config)
    valid = owner >= 0
    np.testing.assert_array_equal(valid, images.valid)
    np.testing.assert_allclose(np.linalg.norm(kitti_scan[owner[valid], :3], axis=1),
                               images.range_m[valid], rtol=1e-6)
    semantic = semantic_image(kitti_scan, probabilities, pca, config)
    np.testing.assert_allclose(semantic[valid], pca.transform(probabilities[owner[valid]]))
    assert (semantic[~valid] == -1).all()

    model_config = ModelConfig(channels=('range', 'semantic'), semantic_pca=pca)
    x = scan_input(kitti_scan, model_config, probabilities)
    assert x.shape == (4, 64, 900)
    np.testing.assert_array_equal(x[1:], np.moveaxis(semantic, -1, 0))
    with pytest.raises(ValueError, match='probabilities'):
        scan_input(kitti_scan, model_config)
    with pytest.raises(ValueError, match='PCA'):
        semantic_image(kitti_scan, probabilities, None, config)
