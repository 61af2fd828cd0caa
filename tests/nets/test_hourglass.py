"""Stacked-hourglass image encoder: preset shapes (paper on the meta device), gradients, alignment of
the strided stem conv."""

import pytest
import torch

from refu.nets.hourglass import HourglassConfig, StackedHourglass, stem_conv

PAPER_PARAMETERS = 14_401_728  # PIFu's HGFilter (its defaults) has 14,420,864: see the module docstring


def _count(module):
    return sum(p.numel() for p in module.parameters())


def test_paper_preset_shapes_on_meta_device():
    # A real 512^2 forward takes ~17 s on 2 shared cores; the meta device propagates shapes only.
    cfg = HourglassConfig.paper()
    with torch.device("meta"):
        net = StackedHourglass(cfg)
    feats = net(torch.empty(1, 3, 512, 512, device="meta"))
    assert len(feats) == 4
    assert all(f.shape == (1, 256, 128, 128) for f in feats)
    assert cfg.feature_size == 128
    count = _count(net)
    print(f"paper hourglass parameters: {count:,}")
    assert count == PAPER_PARAMETERS


def test_demo_preset_forward_backward():
    cfg = HourglassConfig.demo()
    net = StackedHourglass(cfg)
    image = torch.randn(1, 3, cfg.input_size, cfg.input_size)
    feats = net(image)
    assert len(feats) == 1 and feats[0].shape == (1, 64, 64, 64)
    feats[-1].square().mean().backward()
    assert net.stem_conv.weight.grad.abs().sum() > 0
    assert _count(net) == 286_080


def test_every_stack_returns_a_map_and_feeds_the_next():
    cfg = HourglassConfig.test()
    net = StackedHourglass(cfg)
    image = torch.randn(2, 3, 32, 32)
    feats = net(image)
    assert len(feats) == cfg.num_stacks == 2
    assert all(f.shape == (2, 8, 8, 8) for f in feats)
    # the last map depends on the first stack's output head through the merge
    feats[-1].sum().backward()
    assert net.outputs[0].weight.grad.abs().sum() > 0
    assert net.merge_outputs[0].weight.grad.abs().sum() > 0
    assert _count(net) == 23_056


@pytest.mark.parametrize("norm", ["group", "batch"])
def test_extra_input_channels_and_norms(norm):
    cfg = HourglassConfig(in_channels=4, num_stacks=1, depth=2, channels=16, out_channels=8,
                          stem_channels=(8, 16), norm=norm, norm_groups=4, input_size=64)
    feats = StackedHourglass(cfg)(torch.randn(2, 4, 64, 48))
    assert feats[0].shape == (2, 8, 16, 12)


def test_shape_errors_name_the_argument():
    net = StackedHourglass(HourglassConfig.test())
    with pytest.raises(ValueError, match="image"):
        net(torch.randn(1, 4, 32, 32))
    with pytest.raises(ValueError, match="multiples of 8"):
        net(torch.randn(1, 3, 36, 32))
    with pytest.raises(ValueError):
        HourglassConfig(channels=18)


def test_stem_conv_keeps_pixel_centres_aligned():
    """A mean filter through the stride-2 stem conv maps the u-ramp of input pixel centres onto the
    u-ramp of output pixel centres exactly (align_corners=False); an odd kernel would be off by half a
    pixel."""
    W = 32
    conv = stem_conv(1, 1)
    with torch.no_grad():
        conv.weight.fill_(1.0 / conv.weight.numel())
        conv.bias.zero_()
        u_in = (2 * torch.arange(W) + 1) / W - 1
        out = conv(u_in.reshape(1, 1, 1, W).expand(1, 1, W, W).contiguous())
    u_out = (2 * torch.arange(W // 2) + 1) / (W // 2) - 1
    interior = slice(2, W // 2 - 2)  # away from the zero padding
    torch.testing.assert_close(out[0, 0, 8, interior], u_out[interior])
