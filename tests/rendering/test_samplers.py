"""Stratified and hierarchical (inverse-CDF) ray samples: placement, sorting, bounds, concentration."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from refu.rendering.samplers import (RaySamples, gather_samples, importance_samples, merge_order,
                                     merge_samples, sample_bin_edges, stratified_samples)

FAST = settings(max_examples=40, deadline=None, derandomize=True)


def _intervals(seed: int, rays: int) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    near = torch.rand(rays, generator=g, dtype=torch.float64) * 5
    far = near + torch.rand(rays, generator=g, dtype=torch.float64) * 3 + 1e-3
    return near, far


@FAST
@given(seed=st.integers(0, 2**16), rays=st.integers(1, 8), n=st.integers(1, 64), perturb=st.booleans())
def test_stratified_samples_lie_in_their_bins(seed, rays, n, perturb):
    near, far = _intervals(seed, rays)
    t = stratified_samples(near, far, n, perturb=perturb, generator=torch.Generator().manual_seed(seed))
    assert t.shape == (rays, n)
    i = torch.arange(n, dtype=t.dtype)
    lo = near[:, None] + (far - near)[:, None] * i / n
    hi = near[:, None] + (far - near)[:, None] * (i + 1) / n
    assert (t >= lo - 1e-12).all() and (t <= hi + 1e-12).all()
    assert (t[:, 1:] >= t[:, :-1]).all()
    if not perturb:
        assert torch.allclose(t, 0.5 * (lo + hi))


def test_stratified_samples_are_reproducible_and_jittered():
    near, far = torch.zeros(4), torch.ones(4)
    a = stratified_samples(near, far, 16, perturb=True, generator=torch.Generator().manual_seed(3))
    b = stratified_samples(near, far, 16, perturb=True, generator=torch.Generator().manual_seed(3))
    c = stratified_samples(near, far, 16, perturb=True, generator=torch.Generator().manual_seed(4))
    assert torch.equal(a, b) and not torch.equal(a, c)
    noise = torch.full((4, 16), 0.25)
    d = stratified_samples(near, far, 16, perturb=True, noise=noise)
    assert torch.allclose(d, (torch.arange(16) + 0.25).expand(4, 16) / 16)
    with pytest.raises(ValueError, match="noise"):
        stratified_samples(near, far, 16, perturb=True, noise=torch.zeros(4, 15))


def _coarse(seed: int, rays: int, s: int) -> torch.Tensor:
    near, far = _intervals(seed, rays)
    return stratified_samples(near, far, s, perturb=True, generator=torch.Generator().manual_seed(seed + 1))


@FAST
@given(seed=st.integers(0, 2**16), rays=st.integers(1, 6), s=st.integers(2, 48), n=st.integers(1, 48),
       deterministic=st.booleans())
def test_importance_samples_sorted_and_within_the_coarse_span(seed, rays, s, n, deterministic):
    t = _coarse(seed, rays, s)
    g = torch.Generator().manual_seed(seed)
    w = torch.rand(rays, s, generator=g, dtype=t.dtype) ** 4
    fine = importance_samples(t, w, n, deterministic=deterministic, generator=g)
    assert fine.shape == (rays, n)
    assert (fine[:, 1:] >= fine[:, :-1]).all()
    assert (fine >= t[:, :1]).all() and (fine <= t[:, -1:]).all()


@FAST
@given(seed=st.integers(0, 2**16), s=st.integers(8, 64), n=st.integers(8, 64), deterministic=st.booleans())
def test_importance_samples_concentrate_in_a_narrow_peak(seed, s, n, deterministic):
    rays = 4
    t = _coarse(seed, rays, s)
    g = torch.Generator().manual_seed(seed)
    start = int(torch.randint(0, s - 2, (1,), generator=g))
    w = torch.full((rays, s), 1e-4, dtype=t.dtype)
    w[:, start:start + 2] = 0.5  # a peak two bins wide holding > 98 % of the mass
    fine = importance_samples(t, w, n, deterministic=deterministic, generator=g)
    edges = sample_bin_edges(t)
    inside = (fine >= edges[:, start:start + 1]) & (fine <= edges[:, start + 2:start + 3])
    assert inside.double().mean() > 0.9
    # The peak's bins are a small part of the ray: uniform samples would mostly miss them.
    width = (edges[:, start + 2] - edges[:, start]) / (edges[:, -1] - edges[:, 0])
    assert (width < 0.5).all()


@FAST
@given(seed=st.integers(0, 2**16), s=st.integers(2, 32), n=st.integers(1, 64))
def test_deterministic_samples_follow_the_pdf_bin_by_bin(seed, s, n):
    """Midpoint levels u_i = (i + 1/2) / n put round(n * mass_j) samples (within one) in bin j."""
    t = _coarse(seed, 1, s)
    g = torch.Generator().manual_seed(seed)
    w = torch.rand(1, s, generator=g, dtype=t.dtype) * (torch.rand(1, s, generator=g, dtype=t.dtype) > 0.3)
    w[0, 0] += 1e-3
    fine = importance_samples(t, w, n, deterministic=True)
    edges = sample_bin_edges(t)[0].numpy()
    mass = (w / w.sum())[0].numpy()
    bins = np.clip(np.searchsorted(edges, fine[0].numpy(), side="right") - 1, 0, s - 1)
    counts = np.bincount(bins, minlength=s)
    assert np.all(np.abs(np.cumsum(counts) - np.cumsum(n * mass)) <= 1 + 1e-9)


def test_zero_weights_fall_back_to_uniform_in_t():
    near, far = torch.tensor([1.0, 2.0], dtype=torch.float64), torch.tensor([3.0, 2.5], dtype=torch.float64)
    t = stratified_samples(near, far, 10, perturb=False)
    fine = importance_samples(t, torch.zeros_like(t), 8, deterministic=True)
    lo, hi = t[:, :1], t[:, -1:]
    expected = lo + (hi - lo) * (torch.arange(8, dtype=t.dtype) + 0.5) / 8
    assert torch.allclose(fine, expected)
    # Zero-length rays (near == far) stay put.
    t0 = torch.full((1, 5), 2.0)
    assert torch.equal(importance_samples(t0, torch.zeros_like(t0), 3, deterministic=True), torch.full((1, 3), 2.0))


def test_weights_are_not_differentiated_through():
    t = stratified_samples(torch.zeros(2), torch.ones(2), 8, perturb=False)
    w = torch.rand(2, 8, requires_grad=True)
    assert not importance_samples(t, w, 4, deterministic=True).requires_grad


@FAST
@given(seed=st.integers(0, 2**16), sa=st.integers(1, 20), sb=st.integers(1, 20))
def test_merge_sorts_and_gathers_values_along(seed, sa, sb):
    g = torch.Generator().manual_seed(seed)
    a = torch.sort(torch.rand(3, sa, generator=g), dim=-1).values
    b = torch.sort(torch.rand(3, sb, generator=g), dim=-1).values
    t, order = merge_order(a, b)
    assert torch.equal(t, merge_samples(a, b))
    assert (t[:, 1:] >= t[:, :-1]).all()
    cat = torch.cat([a, b], dim=-1)
    assert torch.equal(gather_samples(cat, order), t)
    # Per-sample vectors (..., S, C) follow their t.
    vec = torch.stack([cat, -cat], dim=-1)
    assert torch.equal(gather_samples(vec, order), torch.stack([t, -t], dim=-1))
    assert torch.equal(torch.sort(order, dim=-1).values, torch.arange(sa + sb).expand(3, -1))


def test_ray_samples_points_and_shape_checks():
    o = torch.tensor([[0.0, 0.0, 3.0]])
    d = torch.tensor([[0.0, 0.0, -1.0]])
    samples = RaySamples(o, d, torch.tensor([[1.0, 2.0]]))
    assert torch.equal(samples.points, torch.tensor([[[0.0, 0.0, 2.0], [0.0, 0.0, 1.0]]]))
    with pytest.raises(ValueError, match="t must"):
        RaySamples(o, d, torch.zeros(2, 2))
    with pytest.raises(ValueError, match="weights"):
        importance_samples(torch.zeros(2, 4), torch.zeros(2, 3), 4, deterministic=True)
