"""The TSM model: the shift, where it sits, its size, weight loading, frame sampling and crops."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import torchvision

from v2c_data.action.data import eval_crops, normalize, segment_indices, to_tensor, train_crop
from v2c_data.action.model import (
    TSM,
    TemporalShift,
    WeightsError,
    load_imagenet_backbone,
    load_model,
    load_tsm_state,
    load_weights_file,
    temporal_shift,
)


@pytest.fixture(scope="module")
def model() -> TSM:
    torch.manual_seed(0)
    return TSM(num_segments=3).eval()


def test_shift_matches_hand_built_tensor():
    # 2 clips x 3 frames x 16 channels: value = 100 * clip + 10 * frame + channel (+1 so that 0 means "filled").
    clips, frames, channels = 2, 3, 16
    x = torch.tensor(
        [[[100 * n + 10 * t + c + 1 for c in range(channels)] for t in range(frames)] for n in range(clips)],
        dtype=torch.float32,
    )
    out = temporal_shift(x.view(clips * frames, channels, 1, 1), num_segments=frames).view(clips, frames, channels)
    expected = x.clone()
    for n in range(clips):
        for t in range(frames):
            # fold = 16 // 8 = 2: channels 0-1 come from t+1, channels 2-3 from t-1, zero past the ends.
            expected[n, t, 0:2] = x[n, t + 1, 0:2] if t + 1 < frames else 0
            expected[n, t, 2:4] = x[n, t - 1, 2:4] if t >= 1 else 0
    torch.testing.assert_close(out, expected, rtol=0, atol=0)
    assert out[0, 2, 0] == 0 and out[1, 0, 2] == 0  # no wrap-around, and no leak between clips


def test_shift_rejects_frames_not_a_multiple_of_segments():
    with pytest.raises(ValueError, match="5 frames is not a multiple of 3 segments"):
        temporal_shift(torch.zeros(5, 8, 1, 1), num_segments=3)


def test_every_bottleneck_shifts_its_residual_branch_only(model):
    blocks = [
        b
        for layer in (
            model.base_model.layer1,
            model.base_model.layer2,
            model.base_model.layer3,
            model.base_model.layer4,
        )
        for b in layer
    ]
    assert len(blocks) == 16
    assert all(isinstance(b.conv1, TemporalShift) for b in blocks)
    assert not any(isinstance(m, TemporalShift) for b in blocks for m in (b.conv2, b.conv3))
    assert not any(isinstance(m, TemporalShift) for m in model.base_model.layer1[0].downsample.modules())


@pytest.mark.parametrize(
    "block_name", [pytest.param("layer1.1", id="identity"), pytest.param("layer2.0", id="downsample")]
)
def test_identity_path_gets_the_unshifted_input(model, block_name):
    block = model.base_model.get_submodule(block_name)
    x = torch.randn(3, block.conv1.net.in_channels, 8, 8)
    with torch.no_grad():
        shortcut = block.downsample(x) if block.downsample is not None else x
        residual = block.bn3(
            block.conv3(
                block.relu(block.bn2(block.conv2(block.relu(block.bn1(block.conv1.net(temporal_shift(x, 3)))))))
            )
        )
        torch.testing.assert_close(block(x), torch.relu(residual + shortcut))
        # With the residual branch silenced, the block passes its input through unshifted.
        saved = block.bn3.weight.clone(), block.bn3.bias.clone()
        block.bn3.weight.zero_()
        block.bn3.bias.zero_()
        try:
            torch.testing.assert_close(block(x), torch.relu(shortcut), rtol=0, atol=0)
        finally:
            block.bn3.weight.copy_(saved[0])
            block.bn3.bias.copy_(saved[1])


def test_parameter_count_is_resnet50_plus_the_head(model):
    plain = torchvision.models.resnet50(weights=None)
    backbone = sum(p.numel() for p in plain.parameters()) - sum(p.numel() for p in plain.fc.parameters())
    assert sum(p.numel() for p in model.parameters()) == backbone + 2048 * 10 + 10


def test_consensus_averages_frame_scores(model):
    clips = torch.randn(2, 3, 3, 32, 32)
    with torch.no_grad():
        frame_scores = model.new_fc(model.base_model(clips.flatten(0, 1))).view(2, 3, 10)
        torch.testing.assert_close(model(clips), frame_scores.mean(dim=1))
    with pytest.raises(ValueError, match="clips have 2 frames, the model was built for 3"):
        model(torch.zeros(1, 2, 3, 32, 32))


def test_channels_last_gives_the_same_scores(model):
    # On CUDA, training runs the model channels-last; the shift must see the same frames either way.
    clips = torch.randn(1, 3, 3, 32, 32)
    with torch.no_grad():
        expected = model(clips)
        model.to(memory_format=torch.channels_last)
        try:
            torch.testing.assert_close(model(clips), expected, rtol=1e-4, atol=1e-5)
            shifted = temporal_shift(clips[0].contiguous(memory_format=torch.channels_last), 3)
            torch.testing.assert_close(shifted, temporal_shift(clips[0], 3), rtol=0, atol=0)
        finally:
            model.to(memory_format=torch.contiguous_format)


def test_reference_checkpoint_loads(model, tmp_path):
    # The reference saves {'epoch', 'arch', 'state_dict', 'best_prec1'} from a DataParallel model.
    state = {f"module.{key}": value.clone() for key, value in model.state_dict().items()}
    assert "module.base_model.layer1.0.conv1.net.weight" in state
    assert "module.new_fc.weight" in state
    path = tmp_path / "TSM_something_RGB_resnet50_shift8_blockres_avg_segment3_e50.pth.tar"
    torch.save({"epoch": 50, "arch": "resnet50", "state_dict": state, "best_prec1": 86.79}, path)
    loaded, config = load_model(path, num_segments=3)
    assert config == {}
    for key, value in model.state_dict().items():
        torch.testing.assert_close(loaded.state_dict()[key], value, rtol=0, atol=0)


def test_checkpoint_with_another_head_is_refused(model, tmp_path):
    state = dict(model.state_dict())
    state["new_fc.weight"] = torch.zeros(174, 2048)
    with pytest.raises(WeightsError, match=r"ref.pth: new_fc.weight has shape \(174, 2048\)"):
        load_tsm_state(TSM(num_segments=3), state, "ref.pth")
    with pytest.raises(WeightsError, match="ref.pth: not a TSM ResNet-50 checkpoint: missing keys"):
        load_tsm_state(TSM(num_segments=3), {"new_fc.weight": state["new_fc.weight"]}, "ref.pth")


def test_imagenet_backbone_loads_into_the_wrapped_convolutions(tmp_path):
    plain = torchvision.models.resnet50(weights=None)
    path = tmp_path / "resnet50-11ad3fa6.pth"
    torch.save(plain.state_dict(), path)
    tsm = TSM(num_segments=2)
    assert load_imagenet_backbone(tsm, path) == len(plain.state_dict()) - 2  # all but fc.weight, fc.bias
    torch.testing.assert_close(tsm.base_model.layer3[4].conv1.net.weight, plain.layer3[4].conv1.weight)
    torch.testing.assert_close(tsm.base_model.conv1.weight, plain.conv1.weight)


def test_bad_weights_files_are_named(tmp_path):
    text = tmp_path / "notes.pth"
    text.write_text("not weights")
    with pytest.raises(WeightsError, match="notes.pth: cannot read as a PyTorch weights file"):
        load_weights_file(text)
    other = tmp_path / "resnet18.pth"
    torch.save(torchvision.models.resnet18(weights=None).state_dict(), other)
    with pytest.raises(WeightsError, match="resnet18.pth: not a torchvision resnet50 state dict"):
        load_imagenet_backbone(TSM(num_segments=2), other)


@pytest.mark.parametrize("num_frames", [5, 17, 48])
def test_random_segments_stay_inside_their_segment(num_frames):
    rng = np.random.default_rng(0)
    for _ in range(20):
        picked = segment_indices(num_frames, 4, "random", rng)
        bounds = np.arange(5) * num_frames / 4
        assert ((picked >= np.floor(bounds[:-1])) & (picked < bounds[1:])).all()


def test_eval_crops_are_left_centre_right_at_full_height():
    frames = np.zeros((2, 64, 128, 3), dtype=np.uint8)
    frames[:, :, :32] = 50  # left quarter
    frames[:, :, -32:] = 200  # right quarter
    crops = eval_crops(frames, crop_size=32, num_crops=3)
    assert crops.shape == (3, 2, 32, 32, 3)
    # Short side 64 -> 32, so the frame becomes 32 x 64: left crop holds the left half, right the right half.
    assert crops[0, :, :, :16].min() == 50 and crops[2, :, :, 16:].min() == 200
    assert eval_crops(frames, crop_size=32, num_crops=1).shape == (1, 2, 32, 32, 3)
    portrait = eval_crops(np.zeros((1, 90, 40, 3), dtype=np.uint8), crop_size=20)
    assert portrait.shape == (3, 1, 20, 20, 3)


def test_train_crop_and_tensor_layout():
    frames = np.zeros((3, 40, 56, 3), dtype=np.uint8)
    frames[..., 2] = 255  # red in BGR
    crop = train_crop(frames, crop_size=32, rng=np.random.default_rng(1))
    assert crop.shape == (3, 32, 32, 3)
    tensor = to_tensor(crop)
    assert tensor.shape == (3, 3, 32, 32) and tensor.dtype == torch.uint8
    assert (tensor[:, 0] == 255).all() and (tensor[:, 1:] == 0).all()  # R channel first
    normalized = normalize(tensor)
    torch.testing.assert_close(normalized[:, 0], torch.full((3, 32, 32), (1 - 0.485) / 0.229))
    torch.testing.assert_close(normalized[:, 2], torch.full((3, 32, 32), (0 - 0.406) / 0.225))
