"""Volume encoder E_V: a 3D CNN from the body occupancy volume V_O to the voxel-aligned feature volume
F_V (paper 3.2, supplementary A.1: "the same 3D volume encoder in PaMIR", 32 channels at 32^3).

Structure (PaMIR's layout, written afresh): two stride-2 convs, each followed by GroupNorm and ReLU,
divide the resolution by 4 (128^3 -> 32^3) while widening 1 -> ``mid_channels`` -> ``out_channels``;
then ``num_blocks`` residual blocks at the low resolution (a dilated 3^3 conv, norm, ReLU, a 3^3 conv,
norm, plus the identity), which widen the receptive field without further downsampling. PaMIR's
downsampling convs have an odd effective kernel (5^3, dilation 2), which shifts each output voxel by half
an input voxel from the centre of its receptive field under ``align_corners=False``; here they are 4^3
with padding 1, so output voxel ``i`` sits exactly at input position ``2 i + 0.5`` and F_V stays aligned
with V_O in world coordinates (the property pixel/voxel-aligned features rely on).

Index order: volumes are ``(B, C, D, H, W)`` with W along world +X, H along world +Y (up, not flipped)
and D along world +Z, covering the box [-1, 1]^3 with ``align_corners=False``; sample them with
``refu.nets.sampling.sample_volume``, whose grid passes world ``(x, y, z)`` straight through, so a world
point ``(x, y, z)`` reads ``F[..., d(z), h(y), w(x)]``. Convolutions are translation-equivariant and
nothing here flips an axis, so F_V keeps V_O's order.

Parameter counts: ``paper`` 183,480. PaMIR's encoder with one input channel has 199,584 on the path to
its final output (338,176 registered, with its two intermediate-output convs and per-block layers it
never calls); the 16,104 difference is the 4^3 instead of 5^3 downsampling kernels. ``demo`` 36,616;
``test`` 5,844.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import torch
import torch.nn.functional as F
from torch import nn

Norm = Literal["group", "batch"]


@dataclass(frozen=True)
class VolumeEncoderConfig:
    """Architecture of :class:`VolumeEncoder`: ``(B, in_channels, D, H, W)`` ->
    ``(B, out_channels, D / 4, H / 4, W / 4)``; D, H, W must be multiples of 4."""

    in_channels: int = 1
    """Input channels: 1 for the body occupancy V_O (PaMIR used a 3-channel semantic volume)."""
    mid_channels: int = 8
    """Channels after the first stride-2 conv (PaMIR: 8)."""
    out_channels: int = 32
    """Channels of F_V (paper: 32)."""
    num_blocks: int = 3
    """Residual blocks at the output resolution (PaMIR: 3)."""
    norm: Norm = "group"
    """Normalisation layer (PaMIR: GroupNorm with 4 groups)."""
    norm_groups: int = 4
    """GroupNorm groups; each layer uses gcd(norm_groups, its channels)."""
    input_size: int = 128
    """Intended cube side of V_O for this preset (any multiple of 4 is accepted)."""

    def __post_init__(self) -> None:
        if min(self.in_channels, self.mid_channels, self.out_channels) <= 0:
            raise ValueError("channel counts must be positive")
        if self.num_blocks < 0:
            raise ValueError(f"num_blocks must be >= 0, got {self.num_blocks}")
        if self.norm not in ("group", "batch"):
            raise ValueError(f"norm must be 'group' or 'batch', got {self.norm!r}")
        if self.norm_groups < 1:
            raise ValueError(f"norm_groups must be >= 1, got {self.norm_groups}")
        if self.input_size % 4:
            raise ValueError(f"input_size must be a multiple of 4, got {self.input_size}")

    @property
    def feature_size(self) -> int:
        """Cube side of F_V for an ``input_size`` input."""
        return self.input_size // 4

    @classmethod
    def paper(cls) -> VolumeEncoderConfig:
        """PaMIR's encoder on a 1-channel 128^3 V_O -> 32 x 32^3."""
        return cls()

    @classmethod
    def demo(cls) -> VolumeEncoderConfig:
        """64^3 V_O -> 16 x 16^3, two residual blocks."""
        return cls(mid_channels=8, out_channels=16, num_blocks=2, input_size=64)

    @classmethod
    def test(cls) -> VolumeEncoderConfig:
        """16^3 -> 8 x 4^3, one residual block."""
        return cls(mid_channels=4, out_channels=8, num_blocks=1, input_size=16)


def _norm(kind: Norm, channels: int, groups: int) -> nn.Module:
    if kind == "batch":
        return nn.BatchNorm3d(channels)
    return nn.GroupNorm(math.gcd(groups, channels), channels)


def downsample_conv(in_channels: int, out_channels: int) -> nn.Conv3d:
    """Stride-2 4^3 conv with padding 1: output voxel ``i`` covers inputs ``2i-1 .. 2i+2``, centred on
    ``2 i + 0.5``, which is exactly where voxel ``i`` of the half-resolution grid lies
    (``align_corners=False``)."""
    return nn.Conv3d(in_channels, out_channels, kernel_size=4, stride=2, padding=1)


class ResidualBlock3D(nn.Module):
    """``(B, C, D, H, W) -> (B, C, D, H, W)``: dilated 3^3 conv, norm, ReLU, 3^3 conv, norm, + input."""

    def __init__(self, channels: int, *, norm: Norm, groups: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv3d(channels, channels, kernel_size=3, padding=2, dilation=2)
        self.norm1 = _norm(norm, channels, groups)
        self.conv2 = nn.Conv3d(channels, channels, kernel_size=3, padding=1)
        self.norm2 = _norm(norm, channels, groups)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.norm2(self.conv2(F.relu(self.norm1(self.conv1(x)))))


class VolumeEncoder(nn.Module):
    """E_V: ``(B, in_channels, D, H, W)`` world-aligned volume (V_O, inside = 1) ->
    F_V ``(B, out_channels, D / 4, H / 4, W / 4)`` in the same index order (module docstring)."""

    def __init__(self, config: VolumeEncoderConfig) -> None:
        super().__init__()
        self.config = config
        norm, g = config.norm, config.norm_groups
        self.down = nn.Sequential(
            downsample_conv(config.in_channels, config.mid_channels),
            _norm(norm, config.mid_channels, g),
            nn.ReLU(),
            downsample_conv(config.mid_channels, config.out_channels),
            _norm(norm, config.out_channels, g),
            nn.ReLU(),
        )
        self.blocks = nn.Sequential(
            *(ResidualBlock3D(config.out_channels, norm=norm, groups=g) for _ in range(config.num_blocks))
        )

    def forward(self, volume: torch.Tensor) -> torch.Tensor:
        """``volume (B, in_channels, D, H, W)`` -> ``(B, out_channels, D / 4, H / 4, W / 4)``."""
        cfg = self.config
        if volume.ndim != 5 or volume.shape[1] != cfg.in_channels:
            raise ValueError(f"volume must be (B, {cfg.in_channels}, D, H, W), got shape {tuple(volume.shape)}")
        if any(s % 4 for s in volume.shape[2:]):
            raise ValueError(f"volume D, H, W must be multiples of 4, got {tuple(volume.shape[2:])}")
        return self.blocks(self.down(volume))
