"""Occupancy-based alpha compositing along rays (paper eq. 5): pure torch functions, no state.

ReFu reads the occupancy probability alpha of a point directly as its NeRF alpha, so a ray's colour is
``c_r = sum_j alpha_j prod_{k<j} (1 - alpha_k) c_j`` over its samples sorted front to back. Unlike a
density field there is no step length: alpha is a per-point probability, and a ray stops at its
first confidently occupied sample. Every function works on ``(..., S)`` samples along rays (any
leading shape, ``S`` samples per ray sorted by depth) and on any per-point value ``(..., S, C)``:
colours, the gamma-blended colour, or the source-image coordinates pi(p) that the refinement stage's
warp composites (``C = 2``). Nothing here assumes ``C = 3``. The volume renderer
(:mod:`refu.rendering.volume`) and the cached-grid renderer both composite through these functions.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

TRANSMITTANCE_EPS = 1e-10
"""Added to every ``1 - alpha`` factor so the transmittance never becomes exactly 0 (as in NeRF)."""


def _check_last_dims_match(name_a: str, a: torch.Tensor, name_b: str, b: torch.Tensor, n: int) -> None:
    if b.ndim != a.ndim + n or b.shape[: a.ndim] != a.shape:
        raise ValueError(f"{name_b} must have shape {name_a}.shape + {n} more dim(s): "
                         f"got {name_a} {tuple(a.shape)} and {name_b} {tuple(b.shape)}")


def transmittance(alpha: torch.Tensor, *, eps: float = TRANSMITTANCE_EPS) -> torch.Tensor:
    """Transmittance ``T_j = prod_{k<j} (1 - alpha_k + eps)`` before each sample.

    ``alpha (..., S)`` in [0, 1] -> ``(..., S)``, ``T_0 = 1``. A cumulative product shifted by one
    (no logarithm, so alpha = 1 is fine); the ``eps`` keeps a product behind an opaque sample
    non-zero, so gradients with respect to that sample's alpha survive. It also lets ``T`` grow by
    up to a factor ``1 + eps`` per transparent sample (``T_j <= (1 + eps)^j``), which only float64
    resolves."""
    if alpha.ndim < 1:
        raise ValueError(f"alpha must have shape (..., S), got {tuple(alpha.shape)}")
    factors = 1.0 - alpha + eps
    ones = torch.ones_like(alpha[..., :1])
    return torch.cumprod(torch.cat([ones, factors[..., :-1]], dim=-1), dim=-1)


def weights_from_alpha(alpha: torch.Tensor, *, eps: float = TRANSMITTANCE_EPS) -> torch.Tensor:
    """Compositing weights ``w_j = alpha_j prod_{k<j} (1 - alpha_k)`` (eq. 5).

    ``alpha (..., S)``: occupancy of the samples along each ray, sorted front to back, in [0, 1].
    Returns ``(..., S)``, non-negative, summing to at most ``1`` (up to ``S * eps`` from the
    stabilising ``eps``, invisible in float32)."""
    return alpha * transmittance(alpha, eps=eps)


def composite(weights: torch.Tensor, values: torch.Tensor) -> torch.Tensor:
    """Weighted sum of per-sample values along each ray: ``sum_j w_j v_j``.

    ``weights (..., S)``, ``values (..., S, C)`` for any ``C`` -> ``(..., C)``. The result is
    premultiplied by the ray's accumulated alpha (empty rays give 0); see
    :func:`composite_background` and :func:`composite_normalised`."""
    _check_last_dims_match("weights", weights, "values", values, 1)
    return torch.einsum("...s,...sc->...c", weights, values)


def accumulated_alpha(weights: torch.Tensor) -> torch.Tensor:
    """The rendered mask: ``acc = sum_j w_j = 1 - prod_j (1 - alpha_j)``. ``(..., S) -> (...)``."""
    return weights.sum(dim=-1)


def expected_depth(weights: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """Premultiplied depth ``sum_j w_j t_j`` (ray-parameter units). ``weights, t (..., S) -> (...)``.

    Empty rays give 0; divide by the accumulated alpha (:func:`expected_depth_normalised`) for the
    depth of the visible surface."""
    if weights.shape != t.shape:
        raise ValueError(f"t must have the shape of weights {tuple(weights.shape)}, got {tuple(t.shape)}")
    return (weights * t).sum(dim=-1)


def expected_depth_normalised(weights: torch.Tensor, t: torch.Tensor, *, eps: float = 1e-10) -> torch.Tensor:
    """Depth of the visible surface: ``sum_j w_j t_j / sum_j w_j``. ``(..., S) -> (...)``.

    A weighted mean of the samples' ``t``, so it lies in ``[t_0, t_{S-1}]`` wherever the
    accumulated alpha reaches ``eps``; below it the depth fades linearly to 0 (empty rays give 0)
    instead of dividing by a vanishing mask."""
    return expected_depth(weights, t) / accumulated_alpha(weights).clamp_min(eps)


def composite_normalised(weights: torch.Tensor, values: torch.Tensor, *, eps: float = 1e-10) -> torch.Tensor:
    """``sum_j w_j v_j / sum_j w_j``: the value of the visible surface, not premultiplied by the mask
    (e.g. the warp's source coordinates). ``weights (..., S)``, ``values (..., S, C)`` -> ``(..., C)``."""
    return composite(weights, values) / accumulated_alpha(weights).clamp_min(eps)[..., None]


def composite_background(color: torch.Tensor, acc: torch.Tensor,
                         background: torch.Tensor | Sequence[float]) -> torch.Tensor:
    """Premultiplied ``color (..., C)`` over ``background`` (``(C,)`` or broadcastable to ``(..., C)``):
    ``color + (1 - acc) * background``, with ``acc (...)`` the accumulated alpha."""
    if acc.shape != color.shape[:-1]:
        raise ValueError(f"acc must have shape color.shape[:-1] = {tuple(color.shape[:-1])}, "
                         f"got {tuple(acc.shape)}")
    bg = torch.as_tensor(background, dtype=color.dtype, device=color.device)
    if bg.ndim == 0 or bg.shape[-1] != color.shape[-1]:
        raise ValueError(f"background must end with {color.shape[-1]} channels like color, got {tuple(bg.shape)}")
    return color + (1.0 - acc)[..., None] * bg
