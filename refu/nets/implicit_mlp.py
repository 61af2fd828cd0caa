"""Implicit function G: the MLP that maps a point's condition C(p) to (alpha, c, gamma), and the pure
functions that decode its raw outputs and composite the final colour c' (paper 3.2 eq. 1 and 3.3.2
eq. 13, supplementary A.1).

Condition (assembled by the caller, ``refu.fields``): ``[S(F_I, pi(p)), (S(F_I_trg, pi(p)) in the fusion
stage), S(F_V, p), gamma_PE(p)]``; :func:`condition_features` gives its width. The MLP has hidden widths
(1024, 512, 256, 128) in the ``paper`` preset, and the input is concatenated to the input of every hidden
layer after the first (layer k >= 1 sees ``[h_(k-1), x]``, so its weight is ``(prev + in) x width``), as in
PaMIR's MLP; the output layer sees only the last hidden layer (PIFu's SurfaceClassifier also feeds the
input to its output layer; the paper says "to each intermediate channel"). It is written
with ``nn.Linear`` on ``(B, N, C)``: measured against 1 x 1 ``Conv1d`` on ``(B, C, N)`` on this 2-core CPU,
the two are within run-to-run noise of each other, and Linear needs no transposes.

Raw output layout (last axis): initial stage ``[alpha, r, g, b, gamma]`` (5), fusion stage
``[alpha, r, g, b, gamma_1, gamma_2, gamma_3]`` (7). Decoding: sigmoid for alpha, colour and the initial
gamma; softmax over the three fusion gammas, ordered (source image, back image, predicted colour).
Decoded values come back as a frozen :class:`DecodedOutputs`; colours are sRGB in [0, 1].
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch
import torch.nn.functional as F
from torch import nn

from refu.nets.encoding import PositionalEncodingConfig

Activation = Literal["leaky_relu", "relu", "softplus"]
Stage = Literal["initial", "fusion"]


def num_outputs(stage: Stage) -> int:
    """Raw output width of G: 5 in the initial stage (alpha, RGB, gamma), 7 in the fusion stage."""
    if stage == "initial":
        return 5
    if stage == "fusion":
        return 7
    raise ValueError(f"stage must be 'initial' or 'fusion', got {stage!r}")


def condition_features(
    *, image_channels: int, volume_channels: int, encoding: PositionalEncodingConfig, num_images: int = 1
) -> int:
    """Width of C(p): ``num_images`` pixel-aligned features (1 initial, 2 fusion), the voxel-aligned
    feature and the positional encoding of the 3D point."""
    if min(image_channels, num_images) <= 0 or volume_channels < 0:
        raise ValueError("image_channels and num_images must be positive, volume_channels >= 0")
    return num_images * image_channels + volume_channels + encoding.output_dim(3)


@dataclass(frozen=True)
class ImplicitMLPConfig:
    """Architecture of :class:`ImplicitMLP`: ``(B, N, in_features) -> (B, N, out_features)``."""

    in_features: int
    """Width of the condition C(p) (see :func:`condition_features`)."""
    hidden: tuple[int, ...] = (1024, 512, 256, 128)
    """Hidden widths; the input is concatenated to the input of every hidden layer after the first."""
    out_features: int = 5
    """Raw outputs: 5 (initial stage) or 7 (fusion stage), see :func:`num_outputs`."""
    activation: Activation = "leaky_relu"
    """Hidden non-linearity."""
    negative_slope: float = 0.2
    """Leaky-ReLU slope for negative inputs (PaMIR's 0.2); ignored by the other activations."""

    def __post_init__(self) -> None:
        if self.in_features <= 0 or self.out_features <= 0:
            raise ValueError(
                f"in_features and out_features must be positive, got {self.in_features}, {self.out_features}"
            )
        if not self.hidden or min(self.hidden) <= 0:
            raise ValueError(f"hidden must be a non-empty tuple of positive widths, got {self.hidden}")
        if self.activation not in ("leaky_relu", "relu", "softplus"):
            raise ValueError(f"activation must be 'leaky_relu', 'relu' or 'softplus', got {self.activation!r}")

    def layer_fan_in(self, k: int) -> int:
        """Input width of hidden layer ``k``: ``in_features`` for k = 0, ``hidden[k-1] + in_features`` after."""
        return self.in_features if k == 0 else self.hidden[k - 1] + self.in_features

    def macs_per_point(self) -> int:
        """Multiply-accumulates per query point (2 FLOP each)."""
        macs = sum(self.layer_fan_in(k) * w for k, w in enumerate(self.hidden))
        return macs + self.hidden[-1] * self.out_features

    @classmethod
    def paper(cls, *, in_features: int, stage: Stage = "initial") -> ImplicitMLPConfig:
        """Hidden (1024, 512, 256, 128), leaky ReLU; 5 or 7 outputs."""
        return cls(in_features=in_features, out_features=num_outputs(stage))

    @classmethod
    def demo(cls, *, in_features: int, stage: Stage = "initial") -> ImplicitMLPConfig:
        """Hidden (256, 128, 64, 32): the paper's shape at a quarter of the width."""
        return cls(in_features=in_features, hidden=(256, 128, 64, 32), out_features=num_outputs(stage))

    @classmethod
    def test(cls, *, in_features: int, stage: Stage = "initial") -> ImplicitMLPConfig:
        """Hidden (16, 8): one skip-fed layer."""
        return cls(in_features=in_features, hidden=(16, 8), out_features=num_outputs(stage))


class ImplicitMLP(nn.Module):
    """G: ``(B, N, in_features)`` condition -> ``(B, N, out_features)`` raw outputs (any leading shape
    works; decode them with :func:`decode_initial` / :func:`decode_fusion`)."""

    def __init__(self, config: ImplicitMLPConfig) -> None:
        super().__init__()
        self.config = config
        self.hidden = nn.ModuleList(
            nn.Linear(config.layer_fan_in(k), width) for k, width in enumerate(config.hidden)
        )
        self.head = nn.Linear(config.hidden[-1], config.out_features)

    def _activate(self, x: torch.Tensor) -> torch.Tensor:
        cfg = self.config
        if cfg.activation == "leaky_relu":
            return F.leaky_relu(x, cfg.negative_slope)
        if cfg.activation == "relu":
            return F.relu(x)
        return F.softplus(x)

    def forward(self, condition: torch.Tensor) -> torch.Tensor:
        """``condition (..., in_features)`` -> raw ``(..., out_features)``."""
        if condition.ndim < 2 or condition.shape[-1] != self.config.in_features:
            raise ValueError(
                f"condition must be (B, N, {self.config.in_features}), got shape {tuple(condition.shape)}"
            )
        h = self._activate(self.hidden[0](condition))
        for layer in self.hidden[1:]:
            h = self._activate(layer(torch.cat([h, condition], dim=-1)))
        return self.head(h)


@dataclass(frozen=True)
class DecodedOutputs:
    """Decoded outputs of G at query points (leading shape ``...`` = that of the raw output, e.g. (B, N))."""

    alpha: torch.Tensor
    """``(...)`` occupancy probability in [0, 1], inside = 1 (also the volume-rendering alpha)."""
    rgb: torch.Tensor
    """``(..., 3)`` predicted colour c, sRGB in [0, 1]."""
    gamma: torch.Tensor
    """``(..., 1)`` initial stage: weight of the source-image colour; ``(..., 3)`` fusion stage: softmax
    weights of (source image, back image, predicted colour), summing to 1."""


def _check_raw(raw: torch.Tensor, width: int, name: str) -> None:
    if raw.ndim < 1 or raw.shape[-1] != width:
        raise ValueError(f"raw must be (..., {width}) for {name}, got shape {tuple(raw.shape)}")


def decode_initial(raw: torch.Tensor) -> DecodedOutputs:
    """Initial stage: raw ``(..., 5)`` = [alpha, r, g, b, gamma] logits -> sigmoids; gamma ``(..., 1)``."""
    _check_raw(raw, 5, "the initial stage")
    return DecodedOutputs(
        alpha=torch.sigmoid(raw[..., 0]), rgb=torch.sigmoid(raw[..., 1:4]), gamma=torch.sigmoid(raw[..., 4:5])
    )


def decode_fusion(raw: torch.Tensor) -> DecodedOutputs:
    """Fusion stage: raw ``(..., 7)`` = [alpha, r, g, b, gamma_1..3] -> sigmoids and a softmax over the
    gammas; gamma ``(..., 3)`` ordered (source, back, predicted)."""
    _check_raw(raw, 7, "the fusion stage")
    return DecodedOutputs(
        alpha=torch.sigmoid(raw[..., 0]),
        rgb=torch.sigmoid(raw[..., 1:4]),
        gamma=torch.softmax(raw[..., 4:7], dim=-1),
    )


def _check_rgb(name: str, t: torch.Tensor, lead: torch.Size) -> None:
    if t.shape[-1:] != (3,) or t.shape[:-1] != lead:
        raise ValueError(f"{name} must be (..., 3) with leading shape {tuple(lead)}, got {tuple(t.shape)}")


def composite_initial(gamma: torch.Tensor, source_rgb: torch.Tensor, rgb: torch.Tensor) -> torch.Tensor:
    """c' = gamma * S(I, pi(p)) + (1 - gamma) * c (eq. after 1).

    Args:
        gamma: ``(..., 1)`` blend weight of the source image.
        source_rgb: ``(..., 3)`` S(I, pi(p)), the source image sampled at the point's projection.
        rgb: ``(..., 3)`` predicted colour c.

    Returns ``(..., 3)``.
    """
    if gamma.shape[-1:] != (1,):
        raise ValueError(f"gamma must be (..., 1), got {tuple(gamma.shape)}")
    _check_rgb("source_rgb", source_rgb, gamma.shape[:-1])
    _check_rgb("rgb", rgb, gamma.shape[:-1])
    return gamma * source_rgb + (1.0 - gamma) * rgb


def composite_fusion(
    gamma: torch.Tensor, source_rgb: torch.Tensor, back_rgb: torch.Tensor, rgb: torch.Tensor
) -> torch.Tensor:
    """c' = gamma_1 * S(I, pi(p)) + gamma_2 * S(I_trg, pi_trg(p)) + gamma_3 * c (eq. 13).

    Args:
        gamma: ``(..., 3)`` softmax weights (source, back, predicted).
        source_rgb: ``(..., 3)`` source image sampled at the point's source-view projection.
        back_rgb: ``(..., 3)`` back-view image I_trg sampled at the point's back-view projection.
        rgb: ``(..., 3)`` predicted colour c.

    Returns ``(..., 3)``.
    """
    if gamma.shape[-1:] != (3,):
        raise ValueError(f"gamma must be (..., 3), got {tuple(gamma.shape)}")
    lead = gamma.shape[:-1]
    for name, t in (("source_rgb", source_rgb), ("back_rgb", back_rgb), ("rgb", rgb)):
        _check_rgb(name, t, lead)
    return gamma[..., 0:1] * source_rgb + gamma[..., 1:2] * back_rgb + gamma[..., 2:3] * rgb


def expand_initial_gamma(gamma: torch.Tensor) -> torch.Tensor:
    """The initial stage's ``(..., 1)`` gamma as the fusion stage's triple ``(gamma, 0, 1 - gamma)``
    ``(..., 3)`` (supplementary B.1: gamma_2 is 0 and gamma_3 is 1 - gamma_1), for side-by-side views."""
    if gamma.shape[-1:] != (1,):
        raise ValueError(f"gamma must be (..., 1), got {tuple(gamma.shape)}")
    return torch.cat([gamma, torch.zeros_like(gamma), 1.0 - gamma], dim=-1)
