"""Where to sample along rays: stratified coarse samples and NeRF-style hierarchical (importance) samples.

A ray is ``origin + t * direction`` with a unit direction, so ``t`` is a world distance; samples are
``t (..., S)`` sorted front to back between a ray's ``near`` and ``far`` (usually where it enters and
leaves the box, :meth:`refu.cameras.Camera.box_interval`). The coarse pass places one sample per
equal bin of ``[near, far]`` (jittered while training, the bin midpoint when rendering); the fine
pass inverts the CDF of the piecewise-constant pdf that the coarse compositing weights define on the
bins between coarse-sample midpoints, so fine samples gather where the ray meets the surface. All
randomness comes from an optional ``torch.Generator``, or from ``noise`` drawn by the caller up front
(the volume renderer does this so a result never depends on how the rays are chunked). Weights are
never differentiated through: sample positions are treated as constants, as in NeRF.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch


@dataclass(frozen=True, eq=False)
class RaySamples:
    """Samples ``origins + t * directions`` along a batch of rays (world frame)."""

    origins: torch.Tensor
    """(..., R, 3) ray origins, world units."""
    directions: torch.Tensor
    """(..., R, 3) unit ray directions."""
    t: torch.Tensor
    """(..., R, S) ray parameters (world distance along the ray), sorted along the last dim."""

    def __post_init__(self) -> None:
        if self.origins.shape[-1:] != (3,) or self.directions.shape != self.origins.shape:
            raise ValueError(f"origins and directions must both be (..., R, 3), got "
                             f"{tuple(self.origins.shape)} and {tuple(self.directions.shape)}")
        if self.t.shape[:-1] != self.origins.shape[:-1]:
            raise ValueError(f"t must be (..., R, S) with (..., R) = {tuple(self.origins.shape[:-1])}, "
                             f"got {tuple(self.t.shape)}")

    @property
    def points(self) -> torch.Tensor:
        """(..., R, S, 3) world points of the samples."""
        return self.origins[..., None, :] + self.t[..., None] * self.directions[..., None, :]


def _uniform(shape: tuple[int, ...], like: torch.Tensor, generator: torch.Generator | None,
             noise: torch.Tensor | None, name: str) -> torch.Tensor:
    """Uniform [0, 1) draws of ``shape``: the caller's ``noise`` if given, else from ``generator``."""
    if noise is not None:
        if tuple(noise.shape) != shape:
            raise ValueError(f"{name} must have shape {shape}, got {tuple(noise.shape)}")
        return noise.to(dtype=like.dtype, device=like.device)
    return torch.rand(shape, generator=generator, dtype=like.dtype, device=like.device)


def stratified_samples(near: torch.Tensor, far: torch.Tensor, n: int, *, perturb: bool,
                       generator: torch.Generator | None = None,
                       noise: torch.Tensor | None = None) -> torch.Tensor:
    """``n`` samples per ray, one in each of ``n`` equal bins of ``[near, far]``.

    ``near, far (...)`` -> ``t (..., n)``, sorted. With ``perturb`` each sample is uniform in its bin
    (``noise (..., n)`` in [0, 1) if given, else drawn from ``generator``); otherwise it is the bin
    midpoint."""
    if near.shape != far.shape:
        raise ValueError(f"near and far must have the same shape, got {tuple(near.shape)} and {tuple(far.shape)}")
    if n < 1:
        raise ValueError(f"n must be at least 1, got {n}")
    if perturb:
        offset = _uniform(tuple(near.shape) + (n,), near, generator, noise, "noise")
    else:
        if noise is not None:
            raise ValueError("noise was given but perturb is False")
        offset = torch.full((n,), 0.5, dtype=near.dtype, device=near.device)
    index = torch.arange(n, dtype=near.dtype, device=near.device)
    frac = (index + offset) / n
    return near[..., None] + (far - near)[..., None] * frac


def sample_bin_edges(t: torch.Tensor) -> torch.Tensor:
    """Edges of the bins that the importance sampler gives each sample: ``(..., S) -> (..., S + 1)``.

    Bin ``j`` runs between the midpoints around ``t_j``; the first and last bins stop at ``t_0`` and
    ``t_{S-1}``, so every sample owns one bin and fine samples stay within the coarse span."""
    mids = 0.5 * (t[..., 1:] + t[..., :-1])
    return torch.cat([t[..., :1], mids, t[..., -1:]], dim=-1)


def importance_samples(t_coarse: torch.Tensor, weights: torch.Tensor, n: int, *, deterministic: bool,
                       generator: torch.Generator | None = None,
                       noise: torch.Tensor | None = None) -> torch.Tensor:
    """``n`` fine samples per ray drawn from the coarse weights by inverse-CDF sampling.

    ``t_coarse (..., S)`` sorted, ``weights (..., S)`` non-negative (detached here) -> ``t (..., n)``
    sorted and within ``[t_coarse[..., 0], t_coarse[..., -1]]``. The pdf is constant on each bin of
    :func:`sample_bin_edges` with mass proportional to the sample's weight; a ray whose weights are all
    zero falls back to a pdf uniform in ``t``. The CDF is inverted at stratified levels
    ``u_i = (i + xi_i) / n``: ``xi_i = 1/2`` when ``deterministic``, else uniform in [0, 1)
    (``noise (..., n)`` if given, else from ``generator``)."""
    if t_coarse.shape != weights.shape:
        raise ValueError(f"weights must have the shape of t_coarse {tuple(t_coarse.shape)}, "
                         f"got {tuple(weights.shape)}")
    if t_coarse.ndim < 1 or t_coarse.shape[-1] < 1:
        raise ValueError(f"t_coarse must be (..., S) with S >= 1, got {tuple(t_coarse.shape)}")
    if n < 1:
        raise ValueError(f"n must be at least 1, got {n}")
    t = t_coarse.detach()
    w = weights.detach().clamp_min(0.0)
    edges = sample_bin_edges(t)
    widths = edges[..., 1:] - edges[..., :-1]

    tiny = torch.finfo(t.dtype).tiny
    total = w.sum(dim=-1, keepdim=True)
    # Empty rays: uniform in t (mass by bin width); zero-length rays: uniform over bins.
    zero_length = widths.sum(dim=-1, keepdim=True) <= 0
    fallback = torch.where(zero_length, torch.ones_like(widths), widths)
    w = torch.where(total > tiny, w, fallback)
    pdf = w / w.sum(dim=-1, keepdim=True)
    cdf = torch.cat([torch.zeros_like(pdf[..., :1]), torch.cumsum(pdf, dim=-1)[..., :-1],
                     torch.ones_like(pdf[..., :1])], dim=-1)

    batch = tuple(t.shape[:-1])
    if deterministic:
        if noise is not None:
            raise ValueError("noise was given but deterministic is True")
        xi = torch.full(batch + (n,), 0.5, dtype=t.dtype, device=t.device)
    else:
        xi = _uniform(batch + (n,), t, generator, noise, "noise")
    u = (torch.arange(n, dtype=t.dtype, device=t.device) + xi) / n

    # Bin b with cdf[b] <= u < cdf[b + 1]; bins of zero mass are never chosen.
    b = (torch.searchsorted(cdf.contiguous(), u.contiguous(), right=True) - 1).clamp(0, t.shape[-1] - 1)
    cdf_lo = torch.gather(cdf, -1, b)
    mass = torch.gather(pdf, -1, b)
    frac = ((u - cdf_lo) / mass.clamp_min(tiny)).clamp(0.0, 1.0)
    fine = torch.gather(edges, -1, b) + frac * torch.gather(widths, -1, b)
    fine = torch.minimum(torch.maximum(fine, edges[..., :1]), edges[..., -1:])
    # Monotone in u up to rounding at bin boundaries; sort to make "sorted" exact.
    return torch.sort(fine, dim=-1).values


def merge_order(t_a: torch.Tensor, t_b: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Merge two sample sets of the same rays: ``t_a (..., Sa)``, ``t_b (..., Sb)`` -> sorted
    ``t (..., Sa + Sb)`` and ``order (..., Sa + Sb)``, the indices into ``cat([t_a, t_b], -1)``
    (use :func:`gather_samples` to bring per-sample values along)."""
    if t_a.shape[:-1] != t_b.shape[:-1]:
        raise ValueError(f"t_a and t_b must share leading dims, got {tuple(t_a.shape)} and {tuple(t_b.shape)}")
    t, order = torch.sort(torch.cat([t_a, t_b], dim=-1), dim=-1, stable=True)
    return t, order


def merge_samples(t_a: torch.Tensor, t_b: torch.Tensor) -> torch.Tensor:
    """Sorted union of two sample sets of the same rays: ``(..., Sa), (..., Sb) -> (..., Sa + Sb)``."""
    return merge_order(t_a, t_b)[0]


def gather_samples(x: torch.Tensor, order: torch.Tensor) -> torch.Tensor:
    """Reorder per-sample values ``x (..., S)`` or ``(..., S, C)`` along the sample dim by
    ``order (..., S)`` (from :func:`merge_order`)."""
    if x.shape[: order.ndim] == order.shape and x.ndim == order.ndim:
        return torch.gather(x, -1, order)
    if x.ndim == order.ndim + 1 and x.shape[: order.ndim] == order.shape:
        return torch.gather(x, -2, order[..., None].expand(x.shape))
    raise ValueError(f"x must be (..., S) or (..., S, C) with (..., S) = {tuple(order.shape)}, "
                     f"got {tuple(x.shape)}")
