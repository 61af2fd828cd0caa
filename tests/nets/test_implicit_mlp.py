"""Implicit MLP G: skip concatenation into every hidden layer, preset sizes, decoding and compositing."""

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from refu.nets.encoding import PositionalEncodingConfig
from refu.nets.implicit_mlp import (
    ImplicitMLP,
    ImplicitMLPConfig,
    composite_fusion,
    composite_initial,
    condition_features,
    decode_fusion,
    decode_initial,
    expand_initial_gamma,
    num_outputs,
)

PAPER_IN = 256 + 32 + 63  # S(F_I), S(F_V), PE(p) with F = 10


def test_condition_width_of_the_paper_stages():
    pe = PositionalEncodingConfig.paper()
    assert condition_features(image_channels=256, volume_channels=32, encoding=pe) == PAPER_IN
    assert condition_features(image_channels=256, volume_channels=32, encoding=pe, num_images=2) == PAPER_IN + 256
    assert (num_outputs("initial"), num_outputs("fusion")) == (5, 7)


@pytest.mark.parametrize("stage", ["initial", "fusion"])
def test_paper_layer_sizes_show_the_skip_into_every_hidden_layer(stage):
    c_in = PAPER_IN if stage == "initial" else PAPER_IN + 256  # the fusion stage adds S(F_I_trg)
    cfg = ImplicitMLPConfig.paper(in_features=c_in, stage=stage)
    net = ImplicitMLP(cfg)
    widths = (1024, 512, 256, 128)
    assert cfg.hidden == widths
    prev = None
    for k, (layer, width) in enumerate(zip(net.hidden, widths)):
        fan_in = c_in if k == 0 else prev + c_in
        assert sum(p.numel() for p in layer.parameters()) == (fan_in + 1) * width
        prev = width
    out = num_outputs(stage)
    assert sum(p.numel() for p in net.head.parameters()) == (128 + 1) * out
    total = sum(p.numel() for p in net.parameters())
    print(f"paper MLP ({stage}) parameters: {total:,}, {cfg.macs_per_point():,} MAC/point")
    assert total == {"initial": 1_364_613, "fusion": 1_856_391}[stage]
    raw = net(torch.randn(1, 100, c_in))
    assert raw.shape == (1, 100, out)


def test_every_hidden_layer_after_the_first_receives_the_input():
    net = ImplicitMLP(ImplicitMLPConfig(in_features=6, hidden=(8, 7, 5, 3)))
    seen = {}
    for k, layer in enumerate(net.hidden):
        layer.register_forward_hook(lambda mod, args, out, k=k: seen.__setitem__(k, args[0]))
    x = torch.randn(2, 9, 6)
    net(x)
    torch.testing.assert_close(seen[0], x)
    for k in (1, 2, 3):
        assert seen[k].shape == (2, 9, net.config.hidden[k - 1] + 6)
        torch.testing.assert_close(seen[k][..., -6:], x)


@pytest.mark.parametrize("preset", ["demo", "test"])
def test_demo_and_test_forward_backward(preset):
    cfg = getattr(ImplicitMLPConfig, preset)(in_features=40, stage="fusion")
    net = ImplicitMLP(cfg)
    x = torch.randn(2, 50, 40, requires_grad=True)
    raw = net(x)
    assert raw.shape == (2, 50, 7)
    decode_fusion(raw).alpha.sum().backward()
    assert all(p.grad is not None for p in net.parameters())
    assert x.grad.abs().sum() > 0


@pytest.mark.parametrize("activation", ["leaky_relu", "relu", "softplus"])
def test_activations(activation):
    net = ImplicitMLP(ImplicitMLPConfig(in_features=4, hidden=(8, 8), activation=activation))
    assert torch.isfinite(net(torch.randn(3, 4))).all()


def test_decode_initial_ranges_and_shapes():
    raw = torch.randn(2, 30, 5) * 10
    out = decode_initial(raw)
    assert out.alpha.shape == (2, 30) and out.rgb.shape == (2, 30, 3) and out.gamma.shape == (2, 30, 1)
    for t in (out.alpha, out.rgb, out.gamma):
        assert t.min() >= 0 and t.max() <= 1
    torch.testing.assert_close(out.alpha, torch.sigmoid(raw[..., 0]))


@settings(max_examples=40, deadline=None)
@given(st.lists(st.floats(-50, 50), min_size=7, max_size=7))
def test_fusion_gammas_are_a_partition_of_unity(values):
    raw = torch.tensor(values, dtype=torch.float64).reshape(1, 1, 7)
    out = decode_fusion(raw)
    assert out.gamma.shape == (1, 1, 3)
    assert out.gamma.min() >= 0
    assert out.gamma.sum(-1).item() == pytest.approx(1.0, abs=1e-12)


def test_composite_initial_blends_source_and_prediction():
    src, rgb = torch.rand(4, 3), torch.rand(4, 3)
    torch.testing.assert_close(composite_initial(torch.ones(4, 1), src, rgb), src)
    torch.testing.assert_close(composite_initial(torch.zeros(4, 1), src, rgb), rgb)
    g = torch.full((4, 1), 0.25)
    torch.testing.assert_close(composite_initial(g, src, rgb), 0.25 * src + 0.75 * rgb)


def test_composite_fusion_picks_each_source_and_matches_the_initial_stage():
    src, back, rgb = torch.rand(5, 3), torch.rand(5, 3), torch.rand(5, 3)
    eye = torch.eye(3)
    for k, expected in enumerate((src, back, rgb)):
        torch.testing.assert_close(composite_fusion(eye[k].expand(5, 3), src, back, rgb), expected)
    g = torch.rand(5, 1)
    triple = expand_initial_gamma(g)
    torch.testing.assert_close(triple.sum(-1), torch.ones(5))
    torch.testing.assert_close(composite_fusion(triple, src, back, rgb), composite_initial(g, src, rgb))


def test_shape_errors_name_the_argument():
    net = ImplicitMLP(ImplicitMLPConfig.test(in_features=5))
    with pytest.raises(ValueError, match="condition"):
        net(torch.randn(2, 3, 6))
    with pytest.raises(ValueError, match="raw"):
        decode_initial(torch.randn(2, 7))
    with pytest.raises(ValueError, match="raw"):
        decode_fusion(torch.randn(2, 5))
    with pytest.raises(ValueError, match="source_rgb"):
        composite_initial(torch.rand(4, 1), torch.rand(3, 3), torch.rand(4, 3))
    with pytest.raises(ValueError, match="gamma"):
        composite_fusion(torch.rand(4, 1), torch.rand(4, 3), torch.rand(4, 3), torch.rand(4, 3))
    with pytest.raises(ValueError, match="back_rgb"):
        composite_fusion(torch.rand(4, 3), torch.rand(4, 3), torch.rand(4, 2), torch.rand(4, 3))
