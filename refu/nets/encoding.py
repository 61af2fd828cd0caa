"""NeRF positional encoding of query coordinates, appended to the condition C(p) before the implicit MLP
(paper, supplementary A.1: "we concatenate the query coordinate to the input features after applying the
positional encoding").

gamma(x) = (x, sin(2^0 pi x), cos(2^0 pi x), ..., sin(2^(F-1) pi x), cos(2^(F-1) pi x)), applied to each
coordinate; for a world point in the box [-1, 1]^3 the lowest frequency has one period over the box.
The layout of the output's last axis is ``[x (if included), sin(f_0 x), cos(f_0 x), sin(f_1 x), ...]``
with each block ``D`` wide (D = 3 for points). The paper does not give F; the presets use NeRF's F = 10
for positions in ``paper`` and fewer in ``demo``/``test``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import nn


@dataclass(frozen=True)
class PositionalEncodingConfig:
    """Positional encoding of ``(..., D)`` coordinates into ``(..., D * (include_input + 2 F))``."""

    num_frequencies: int = 10
    """F: octaves 2^0 pi .. 2^(F-1) pi; 0 keeps only the raw input."""
    include_input: bool = True
    """Whether the raw coordinates lead the encoding."""

    def __post_init__(self) -> None:
        if self.num_frequencies < 0:
            raise ValueError(f"num_frequencies must be >= 0, got {self.num_frequencies}")
        if self.num_frequencies == 0 and not self.include_input:
            raise ValueError("an encoding with no frequencies must include the input")

    def output_dim(self, input_dim: int = 3) -> int:
        """Width of the encoding of an ``input_dim``-vector (3 + 6 F for points with the input)."""
        return input_dim * (int(self.include_input) + 2 * self.num_frequencies)

    @classmethod
    def paper(cls) -> PositionalEncodingConfig:
        """NeRF's choice for positions (F = 10): 63 features per point."""
        return cls(num_frequencies=10, include_input=True)

    @classmethod
    def demo(cls) -> PositionalEncodingConfig:
        """F = 6 (39 features): the demo's 64^2 feature map cannot use finer detail than this."""
        return cls(num_frequencies=6, include_input=True)

    @classmethod
    def test(cls) -> PositionalEncodingConfig:
        """F = 2 (15 features)."""
        return cls(num_frequencies=2, include_input=True)


def positional_encoding(x: torch.Tensor, *, num_frequencies: int, include_input: bool = True) -> torch.Tensor:
    """gamma(x): ``(..., D)`` -> ``(..., D * (include_input + 2 F))`` (layout in the module docstring).

    Units: the input is used as is (world units for points); frequency k is ``2^k * pi``.
    """
    if x.ndim < 1:
        raise ValueError(f"x must have a coordinate axis (..., D), got shape {tuple(x.shape)}")
    if num_frequencies < 0:
        raise ValueError(f"num_frequencies must be >= 0, got {num_frequencies}")
    parts = [x] if include_input else []
    if num_frequencies > 0:
        freqs = math.pi * torch.pow(2.0, torch.arange(num_frequencies, dtype=x.dtype, device=x.device))
        angles = x[..., None, :] * freqs[:, None]  # (..., F, D)
        # (..., F, 2, D) -> (..., F * 2 * D): per frequency, the sin block then the cos block.
        waves = torch.stack([torch.sin(angles), torch.cos(angles)], dim=-2)
        parts.append(waves.flatten(-3))
    if not parts:
        raise ValueError("an encoding with no frequencies must include the input")
    return torch.cat(parts, dim=-1)


class PositionalEncoding(nn.Module):
    """Module wrapper of :func:`positional_encoding` (no parameters), so it can sit in an ``nn.Sequential``
    or be reported with a network's structure."""

    def __init__(self, config: PositionalEncodingConfig) -> None:
        super().__init__()
        self.config = config

    def output_dim(self, input_dim: int = 3) -> int:
        """Width of the encoding of an ``input_dim``-vector."""
        return self.config.output_dim(input_dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``(..., D)`` -> ``(..., config.output_dim(D))``."""
        return positional_encoding(
            x, num_frequencies=self.config.num_frequencies, include_input=self.config.include_input
        )

    def extra_repr(self) -> str:
        return f"num_frequencies={self.config.num_frequencies}, include_input={self.config.include_input}"
