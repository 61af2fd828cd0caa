"""Volume encoder: preset shapes (paper with a real 128^3 forward), gradients, axis order and the
alignment of its strided convs."""

import pytest
import torch

from refu.nets.volume_encoder import VolumeEncoder, VolumeEncoderConfig, downsample_conv

PAPER_PARAMETERS = 183_480  # PaMIR's encoder (1 input channel) has 199,584 on its output path


def _count(module):
    return sum(p.numel() for p in module.parameters())


def test_paper_preset_shape():
    cfg = VolumeEncoderConfig.paper()
    net = VolumeEncoder(cfg).eval()
    with torch.no_grad():  # ~0.6 s on 2 cores
        out = net(torch.rand(1, 1, 128, 128, 128).round())
    assert out.shape == (1, 32, 32, 32, 32) and cfg.feature_size == 32
    count = _count(net)
    print(f"paper volume encoder parameters: {count:,}")
    assert count == PAPER_PARAMETERS


@pytest.mark.parametrize("preset,side,out_shape,params", [
    ("demo", 64, (1, 16, 16, 16, 16), 36_616),
    ("test", 16, (1, 8, 4, 4, 4), 5_844),
])
def test_demo_and_test_presets_forward_backward(preset, side, out_shape, params):
    cfg = getattr(VolumeEncoderConfig, preset)()
    net = VolumeEncoder(cfg)
    out = net(torch.rand(1, 1, side, side, side))
    assert out.shape == out_shape
    out.square().mean().backward()
    assert net.down[0].weight.grad.abs().sum() > 0
    assert _count(net) == params


def test_axes_are_kept_in_order():
    net = VolumeEncoder(VolumeEncoderConfig.test())
    assert net(torch.rand(2, 1, 16, 32, 48)).shape == (2, 8, 4, 8, 12)


@pytest.mark.parametrize("axis", [2, 3, 4])
def test_downsample_conv_keeps_voxel_centres_aligned(axis):
    """A mean filter through the stride-2 conv maps the ramp of input voxel centres along any axis onto
    the ramp of output voxel centres exactly (align_corners=False)."""
    n = 16
    conv = downsample_conv(1, 1)
    shape = [1, 1, n, n, n]
    ramp_shape = [1, 1, 1, 1, 1]
    ramp_shape[axis] = n
    with torch.no_grad():
        conv.weight.fill_(1.0 / conv.weight.numel())
        conv.bias.zero_()
        ramp = ((2 * torch.arange(n) + 1) / n - 1).reshape(ramp_shape).expand(shape).contiguous()
        out = conv(ramp)
    expected = (2 * torch.arange(n // 2) + 1) / (n // 2) - 1
    got = out[0, 0].movedim(axis - 2, 0)[:, 4, 4]
    torch.testing.assert_close(got[1:-1], expected[1:-1])


def test_shape_errors_name_the_argument():
    net = VolumeEncoder(VolumeEncoderConfig.test())
    with pytest.raises(ValueError, match="volume"):
        net(torch.rand(1, 2, 16, 16, 16))
    with pytest.raises(ValueError, match="multiples of 4"):
        net(torch.rand(1, 1, 16, 18, 16))
