"""Checkpoint files: round trip, and a clear error for every kind of bad weights file."""

import pickle

from overlapnet_ros.core.network.checkpoint import (CHECKPOINT_VERSION, default_weights_path,
                                                    load_checkpoint, read_checkpoint,
                                                    save_checkpoint)
from overlapnet_ros.core.network.model import ModelConfig, OverlapNet
import pytest
import torch


@pytest.fixture(scope='module')
def model():
    torch.manual_seed(0)
    return OverlapNet(ModelConfig(channels=('range', 'normal', 'intensity'))).eval()


@pytest.fixture()
def checkpoint(tmp_path, model):
    return save_checkpoint(tmp_path / 'sub' / 'model.pt', model, meta={'source': 'test'})


def test_round_trip_keeps_weights_config_and_outputs(checkpoint, model):
    payload = read_checkpoint(checkpoint)
    assert set(payload) == {'state_dict', 'config', 'version', 'meta'}
    assert payload['version'] == CHECKPOINT_VERSION
    assert payload['config']['channels'] == ['range', 'normal', 'intensity']
    loaded = load_checkpoint(checkpoint)
    assert not loaded.training
    assert loaded.config == model.config
    for key, value in model.state_dict().items():
        assert torch.equal(loaded.state_dict()[key], value)
    x = torch.rand(2, 5, 64, 900) * 30
    with torch.no_grad():
        torch.testing.assert_close(loaded(x[:1], x[1:]), model(x[:1], x[1:]))


def test_missing_file_names_the_file(tmp_path):
    with pytest.raises(FileNotFoundError, match='nothing.pt'):
        load_checkpoint(tmp_path / 'nothing.pt')


def test_missing_default_model_says_how_to_get_one(tmp_path, monkeypatch):
    from overlapnet_ros.core.network import checkpoint as module
    monkeypatch.setattr(module, 'default_weights_path', lambda: tmp_path / 'default.pt')
    with pytest.raises(FileNotFoundError, match='default.pt.*training'):
        load_checkpoint(tmp_path / 'default.pt')


def test_shipped_default_model_loads_and_is_fp16():
    payload = read_checkpoint(default_weights_path())
    assert {v.dtype for v in payload['state_dict'].values()} == {torch.float16}
    assert payload['config']['channels'] == ['range', 'normal']
    model = load_checkpoint(default_weights_path())
    assert {p.dtype for p in model.parameters()} == {torch.float32}
    assert default_weights_path().stat().st_size < 5e6


def test_export_halves_the_file_and_keeps_outputs(tmp_path, checkpoint, model):
    import subprocess
    import sys
    out = tmp_path / 'small.pt'
    result = subprocess.run([sys.executable, '-m', 'overlapnet_ros.cli', 'export',
                             str(checkpoint), '--out', str(out)],
                            capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    assert out.stat().st_size < 0.6 * checkpoint.stat().st_size
    assert read_checkpoint(out)['meta']['source'] == 'model.pt'
    x = torch.rand(2, 5, 64, 900) * 30
    with torch.no_grad():
        overlap, yaw_scores = load_checkpoint(out)(x[:1], x[1:])
        overlap_ref, yaw_ref = model(x[:1], x[1:])
    torch.testing.assert_close(overlap, overlap_ref, atol=0.01, rtol=0)
    torch.testing.assert_close(yaw_scores, yaw_ref, atol=0, rtol=0.01)


def test_corrupt_file_is_a_clear_error(tmp_path, checkpoint):
    bad = tmp_path / 'corrupt.pt'
    bad.write_bytes(checkpoint.read_bytes()[:5000])
    with pytest.raises(ValueError, match='corrupt.pt: not a readable OverlapNet checkpoint'):
        load_checkpoint(bad)
    noise = tmp_path / 'noise.pt'
    noise.write_bytes(b'\x00garbage' * 100)
    with pytest.raises(ValueError, match='noise.pt: not a readable'):
        load_checkpoint(noise)


def test_arbitrary_pickles_are_refused_by_weights_only(tmp_path):
    path = tmp_path / 'evil.pt'
    with open(path, 'wb') as handle:
        pickle.dump(pickle.Pickler, handle, protocol=2)  # a global weights_only must refuse
    with pytest.raises(ValueError, match='evil.pt: .*refused.*pickle.Pickler'):
        load_checkpoint(path)


def test_not_a_checkpoint(tmp_path, model):
    plain = tmp_path / 'plain_state_dict.pt'
    torch.save(model.state_dict(), plain)
    with pytest.raises(ValueError, match='plain_state_dict.pt: not an OverlapNet checkpoint'):
        load_checkpoint(plain)
    listing = tmp_path / 'list.pt'
    torch.save([1, 2, 3], listing)
    with pytest.raises(ValueError, match='list.pt: not an OverlapNet checkpoint.*list'):
        load_checkpoint(listing)


def test_wrong_version_and_invalid_config(tmp_path, checkpoint):
    payload = read_checkpoint(checkpoint)
    torch.save({**payload, 'version': 99}, tmp_path / 'v99.pt')
    with pytest.raises(ValueError, match='v99.pt: checkpoint version 99'):
        load_checkpoint(tmp_path / 'v99.pt')
    torch.save({**payload, 'config': {'channels': ['sonar']}}, tmp_path / 'cfg.pt')
    with pytest.raises(ValueError, match='cfg.pt: invalid model config'):
        load_checkpoint(tmp_path / 'cfg.pt')


def test_channels_the_caller_feeds_must_match(checkpoint):
    load_checkpoint(checkpoint, channels=('range', 'normal', 'intensity'))
    with pytest.raises(ValueError, match=r'model.pt: weights were trained on channels '
                                         r"\['range', 'normal', 'intensity'\].*\['range', "
                                         r"'normal'\]"):
        load_checkpoint(checkpoint, channels=('range', 'normal'))


def test_shapes_that_do_not_match_the_config(tmp_path, checkpoint):
    payload = read_checkpoint(checkpoint)
    payload['config'] = ModelConfig().model_dump(mode='json')  # says 4 channels, weights have 5
    torch.save(payload, tmp_path / 'mismatch.pt')
    with pytest.raises(ValueError, match=r'mismatch.pt: .*leg.layers.conv1.weight has shape '
                                         r'\(16, 5, 5, 15\).*needs \(16, 4, 5, 15\)'):
        load_checkpoint(tmp_path / 'mismatch.pt')


def test_missing_and_unexpected_keys(tmp_path, checkpoint):
    payload = read_checkpoint(checkpoint)
    state = dict(payload['state_dict'])
    state.pop('circular_heads.overlap_head.out.bias')
    state['delta_head.extra.weight'] = torch.zeros(3)
    torch.save({**payload, 'state_dict': state}, tmp_path / 'keys.pt')
    with pytest.raises(ValueError, match=r'keys.pt: .*missing keys '
                                         r"\['circular_heads.overlap_head.out.bias'\]"
                                         r".*unexpected keys \['delta_head.extra.weight'\]"):
        load_checkpoint(tmp_path / 'keys.pt')


def test_architecture_is_recorded_and_a_mismatch_is_named(tmp_path, model):
    paper = OverlapNet(ModelConfig(architecture='paper'))
    path = save_checkpoint(tmp_path / 'paper.pt', paper)
    assert read_checkpoint(path)['config']['architecture'] == 'paper'
    assert load_checkpoint(path).config.architecture == 'paper'
    # paper weights under a circular config: the error names both architectures' keys
    payload = read_checkpoint(path)
    payload['config'] = ModelConfig().model_dump(mode='json')
    torch.save(payload, tmp_path / 'swapped.pt')
    with pytest.raises(ValueError, match=r'swapped.pt: weights do not match the circular '
                                         r'model.*missing keys \[.circular_heads'):
        load_checkpoint(tmp_path / 'swapped.pt')


def test_version_1_files_hold_the_paper_network(tmp_path):
    """Checkpoints written before the architecture field (version 1) load as the paper's."""
    paper = OverlapNet(ModelConfig(architecture='paper'))
    config = paper.config.model_dump(mode='json')
    del config['architecture']
    torch.save({'state_dict': paper.state_dict(), 'config': config, 'version': 1},
               tmp_path / 'v1.pt')
    assert load_checkpoint(tmp_path / 'v1.pt').config.architecture == 'paper'
