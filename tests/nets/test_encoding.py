"""NeRF positional encoding: width, layout and the module wrapper."""

import math

import pytest
import torch

from refu.nets.encoding import PositionalEncoding, PositionalEncodingConfig, positional_encoding


def test_width_is_3_plus_6F_and_layout_is_input_then_sin_cos_per_octave():
    x = torch.tensor([[0.1, -0.4, 0.7]])
    F = 4
    out = positional_encoding(x, num_frequencies=F)
    assert out.shape == (1, 3 + 6 * F)
    torch.testing.assert_close(out[0, :3], x[0])
    for k in range(F):
        block = out[0, 3 + 6 * k: 3 + 6 * (k + 1)]
        torch.testing.assert_close(block[:3], torch.sin(2**k * math.pi * x[0]))
        torch.testing.assert_close(block[3:], torch.cos(2**k * math.pi * x[0]))


def test_without_input_and_any_leading_shape_and_dtype():
    x = torch.rand(2, 5, 7, 3, dtype=torch.float64)
    out = positional_encoding(x, num_frequencies=3, include_input=False)
    assert out.shape == (2, 5, 7, 18) and out.dtype == torch.float64
    assert out.abs().max() <= 1.0


def test_module_matches_function_and_presets():
    for cfg, width in ((PositionalEncodingConfig.paper(), 63), (PositionalEncodingConfig.demo(), 39),
                       (PositionalEncodingConfig.test(), 15)):
        enc = PositionalEncoding(cfg)
        x = torch.rand(1, 10, 3)
        out = enc(x)
        assert out.shape == (1, 10, width) == (1, 10, enc.output_dim())
        torch.testing.assert_close(out, positional_encoding(x, num_frequencies=cfg.num_frequencies))
        assert not list(enc.parameters())


def test_config_validation():
    with pytest.raises(ValueError):
        PositionalEncodingConfig(num_frequencies=-1)
    with pytest.raises(ValueError):
        PositionalEncodingConfig(num_frequencies=0, include_input=False)
    assert PositionalEncodingConfig(num_frequencies=0).output_dim() == 3
