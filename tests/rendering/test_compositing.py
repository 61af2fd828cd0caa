"""Properties of the occupancy-based compositing functions (eq. 5): weights, mask, depth, any-channel values."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from refu.rendering.compositing import (accumulated_alpha, composite, composite_background,
                                        composite_normalised, expected_depth, expected_depth_normalised,
                                        transmittance, weights_from_alpha)

FAST = settings(max_examples=60, deadline=None, derandomize=True)

# alpha in [0, 1] with plenty of exact 0s and 1s
unit = st.one_of(st.just(0.0), st.just(1.0), st.floats(0.0, 1.0))


def alpha_arrays(max_rays: int = 4, max_samples: int = 64):
    shapes = st.tuples(st.integers(1, max_rays), st.integers(1, max_samples))
    return shapes.flatmap(lambda s: arrays(np.float64, s, elements=unit))


@FAST
@given(alpha=alpha_arrays(), dtype=st.sampled_from([torch.float32, torch.float64]))
def test_weights_non_negative_and_sum_at_most_one(alpha, dtype):
    a = torch.as_tensor(alpha, dtype=dtype)
    w = weights_from_alpha(a)
    assert w.shape == a.shape
    assert (w >= 0).all()
    acc = accumulated_alpha(w)
    assert (acc <= 1 + 1e-6).all()
    # The telescoping identity sum_j w_j = 1 - prod_j (1 - alpha_j).
    expected = 1 - torch.prod(1 - a, dim=-1)
    assert torch.allclose(acc, expected, atol=1e-6)


@FAST
@given(alpha=alpha_arrays())
def test_transmittance_starts_at_one_and_never_increases(alpha):
    T = transmittance(torch.as_tensor(alpha))
    assert (T[..., 0] == 1).all()
    # Each factor is 1 - alpha + eps: at most eps of growth per sample (float64 resolves it).
    assert (T[..., 1:] <= T[..., :-1] * (1 + 1e-10) + 1e-15).all()
    assert (T >= 0).all()


def test_first_opaque_sample_takes_all_weight():
    alpha = torch.tensor([0.0, 0.0, 1.0, 1.0, 0.3])
    w = weights_from_alpha(alpha)
    assert torch.allclose(w, torch.tensor([0.0, 0.0, 1.0, 0.0, 0.0]), atol=1e-9)


def test_gradient_reaches_samples_behind_an_opaque_one():
    # d w_3 / d alpha_1 is -alpha_3 * prod_{k<3, k!=1}(1 - alpha_k): non-zero although alpha_1 = 1.
    alpha = torch.tensor([0.2, 1.0, 0.0, 0.5], requires_grad=True)
    weights_from_alpha(alpha)[3].backward()
    assert alpha.grad[1].item() == pytest.approx(-0.5 * 0.8, rel=1e-6)


@FAST
@given(alpha=alpha_arrays(max_samples=16), channels=st.integers(1, 5), seed=st.integers(0, 2**16))
def test_composite_any_channel_count_matches_explicit_sum(alpha, channels, seed):
    a = torch.as_tensor(alpha)
    g = torch.Generator().manual_seed(seed)
    values = torch.rand(a.shape + (channels,), generator=g, dtype=a.dtype)
    w = weights_from_alpha(a)
    c = composite(w, values)
    assert c.shape == a.shape[:-1] + (channels,)
    explicit = (w[..., None] * values).sum(dim=-2)
    assert torch.allclose(c, explicit, atol=1e-12)
    # A constant value composites to acc * value, and normalised back to the value where not empty.
    const = torch.full_like(values, 0.7)
    acc = accumulated_alpha(w)
    assert torch.allclose(composite(w, const), 0.7 * acc[..., None].expand_as(c), atol=1e-12)
    hit = acc > 1e-6
    assert torch.allclose(composite_normalised(w, const)[hit], torch.full_like(c[hit], 0.7), atol=1e-9)


@FAST
@given(alpha=alpha_arrays(max_samples=32), seed=st.integers(0, 2**16))
def test_normalised_depth_lies_among_the_samples(alpha, seed):
    a = torch.as_tensor(alpha)
    g = torch.Generator().manual_seed(seed)
    t = torch.sort(torch.rand(a.shape, generator=g, dtype=a.dtype) * 4 + 1, dim=-1).values
    w = weights_from_alpha(a)
    depth = expected_depth_normalised(w, t)
    acc = accumulated_alpha(w)
    hit = acc >= 1e-10  # below the eps the normalised depth fades to 0 (no division blow-up)
    assert (depth[hit] >= t[hit][..., 0] - 1e-9).all() and (depth[hit] <= t[hit][..., -1] + 1e-9).all()
    assert (depth[acc == 0] == 0).all()
    assert torch.allclose(expected_depth(w, t), depth * acc, atol=1e-9)


def test_empty_rays_composite_to_zero_and_show_the_background():
    w = weights_from_alpha(torch.zeros(3, 10))
    acc = accumulated_alpha(w)
    assert (acc == 0).all()
    rgb = composite(w, torch.rand(3, 10, 3))
    out = composite_background(rgb, acc, (1.0, 0.5, 0.0))
    assert torch.equal(out, torch.tensor([[1.0, 0.5, 0.0]]).expand(3, 3))
    assert (expected_depth_normalised(w, torch.linspace(1, 2, 10).expand(3, 10)) == 0).all()


def test_background_leaves_opaque_rays_alone():
    rgb, acc = torch.tensor([[0.2, 0.3, 0.4]]), torch.ones(1)
    assert torch.equal(composite_background(rgb, acc, torch.ones(3)), rgb)


def test_shape_errors_name_the_argument():
    with pytest.raises(ValueError, match="values"):
        composite(torch.rand(2, 5), torch.rand(2, 4, 3))
    with pytest.raises(ValueError, match="t must"):
        expected_depth(torch.rand(2, 5), torch.rand(2, 4))
    with pytest.raises(ValueError, match="background"):
        composite_background(torch.rand(2, 3), torch.rand(2), (1.0, 1.0))
    with pytest.raises(ValueError, match="acc"):
        composite_background(torch.rand(2, 3), torch.rand(3), (1.0, 1.0, 1.0))
