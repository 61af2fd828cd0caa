"""Image encoder E_I: a stacked hourglass network in the manner of PIFu's HG filter (paper 3.2 and
supplementary A.1: 256-channel feature map at 128 x 128 from a 512 x 512 image).

Structure (PIFu's layout, written afresh): a stem that divides the resolution by 4 (strided conv, a
residual block, average pooling, two more residual blocks up to ``channels``), then ``num_stacks``
hourglasses. Each hourglass recurses ``depth`` times (average-pool down, residual blocks, bilinear up,
plus a full-resolution skip branch). After each hourglass a residual block, a 1 x 1 conv + norm + ReLU and
a 1 x 1 conv give that stack's feature map; all stacks' maps are returned (PIFu supervises every stack,
inference uses the last) and each one is fed back into the next stack's input. The residual block is
PIFu's multi-scale one: three pre-activated 3 x 3 convs of widths C/2, C/4, C/4 whose outputs are
concatenated back to C.

Two deliberate departures, both for pixel alignment under ``align_corners=False`` (see
``refu.nets.sampling``): the stem's stride-2 conv has an even kernel (6, padding 2), so output pixel ``i``
is centred exactly where its receptive field is (PIFu's 7 x 7 kernel shifts it by half an input pixel);
and upsampling is bilinear with ``align_corners=False`` (PIFu: bicubic, ``align_corners=True``).
GroupNorm uses ``gcd(norm_groups, C)`` groups so narrow presets stay valid.

Parameter counts: ``paper`` 14,401,728. PIFu's HGFilter with its defaults (4 stacks, depth 2, 256
channels, GroupNorm, average-pool stem) has 14,420,864 by counting its layers; the 19,136 difference is
the 6 x 6 instead of 7 x 7 stem kernel (2,496) and the norms PIFu registers in every equal-width block
but never uses (16,640). ``demo`` 286,080; ``test`` 23,056.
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
class HourglassConfig:
    """Architecture of :class:`StackedHourglass`: ``(B, in_channels, H, W)`` -> ``num_stacks`` maps
    ``(B, out_channels, H / 4, W / 4)``; H and W must be multiples of :attr:`size_multiple`."""

    in_channels: int = 3
    """Input channels: 3 for RGB; more when a mask or a second image is stacked onto the input."""
    num_stacks: int = 4
    """Number of hourglasses; each returns a feature map (PIFu: 4)."""
    depth: int = 2
    """Halvings inside one hourglass (PIFu's ``num_hourglass``: 2, i.e. 128 -> 64 -> 32)."""
    channels: int = 256
    """Width of the hourglass trunk (a multiple of 4)."""
    out_channels: int = 256
    """Channels of each returned feature map (PIFu's ``hourglass_dim``)."""
    stem_channels: tuple[int, int] = (64, 128)
    """Widths after the stride-2 conv and after the first residual block of the stem (multiples of 4)."""
    norm: Norm = "group"
    """Normalisation layer: GroupNorm (PIFu's default, batch-size independent) or BatchNorm."""
    norm_groups: int = 32
    """GroupNorm groups; each layer uses gcd(norm_groups, its channels)."""
    input_size: int = 512
    """Intended square input size of this preset (the network accepts any multiple of size_multiple)."""

    def __post_init__(self) -> None:
        if self.in_channels <= 0 or self.out_channels <= 0:
            raise ValueError("in_channels and out_channels must be positive")
        if self.num_stacks < 1 or self.depth < 1:
            raise ValueError(f"num_stacks and depth must be >= 1, got {self.num_stacks}, {self.depth}")
        for name, c in (("channels", self.channels), *(("stem_channels", s) for s in self.stem_channels)):
            if c <= 0 or c % 4:
                raise ValueError(
                    f"{name} must be positive multiples of 4 (residual block widths C/2, C/4), got {c}"
                )
        if len(self.stem_channels) != 2:
            raise ValueError(f"stem_channels must have two entries, got {self.stem_channels}")
        if self.norm not in ("group", "batch"):
            raise ValueError(f"norm must be 'group' or 'batch', got {self.norm!r}")
        if self.norm_groups < 1:
            raise ValueError(f"norm_groups must be >= 1, got {self.norm_groups}")
        if self.input_size % self.size_multiple:
            raise ValueError(f"input_size {self.input_size} is not a multiple of {self.size_multiple}")

    @property
    def size_multiple(self) -> int:
        """H and W must be multiples of this: 4 for the stem times 2 per hourglass level."""
        return 4 * 2**self.depth

    @property
    def feature_size(self) -> int:
        """Side of the returned feature maps for an ``input_size`` input."""
        return self.input_size // 4

    @classmethod
    def paper(cls, *, in_channels: int = 3) -> HourglassConfig:
        """PIFu's HG filter: 4 stacks, depth 2, 256 channels, GroupNorm; 512^2 in, 256 x 128^2 out."""
        return cls(in_channels=in_channels)

    @classmethod
    def demo(cls, *, in_channels: int = 3) -> HourglassConfig:
        """One stack, depth 2, 64 channels: 256^2 in, 64 x 64^2 out (trainable on a 2-core CPU)."""
        return cls(
            in_channels=in_channels, num_stacks=1, depth=2, channels=64, out_channels=64,
            stem_channels=(32, 64), norm_groups=8, input_size=256,
        )

    @classmethod
    def test(cls, *, in_channels: int = 3) -> HourglassConfig:
        """Two stacks (to exercise the inter-stack path), depth 1, 16 channels: 32^2 in, 8 x 8^2 out."""
        return cls(
            in_channels=in_channels, num_stacks=2, depth=1, channels=16, out_channels=8,
            stem_channels=(8, 16), norm_groups=4, input_size=32,
        )


def _norm(kind: Norm, channels: int, groups: int) -> nn.Module:
    if kind == "batch":
        return nn.BatchNorm2d(channels)
    return nn.GroupNorm(math.gcd(groups, channels), channels)


def stem_conv(in_channels: int, out_channels: int) -> nn.Conv2d:
    """The stem's stride-2 conv: an even 6 x 6 kernel with padding 2, whose output pixel ``i`` is centred
    on input position ``2 i + 0.5`` (exactly the centre of its receptive field, ``align_corners=False``)."""
    return nn.Conv2d(in_channels, out_channels, kernel_size=6, stride=2, padding=2)


class ResidualBlock(nn.Module):
    """PIFu-style multi-scale residual block ``(B, c_in, H, W) -> (B, c_out, H, W)``: pre-activated
    3 x 3 convs of widths c_out/2, c_out/4, c_out/4, concatenated, plus a (projected) skip."""

    def __init__(self, c_in: int, c_out: int, *, norm: Norm, groups: int) -> None:
        super().__init__()
        widths = (c_out // 2, c_out // 4, c_out // 4)
        self.norms = nn.ModuleList()
        self.convs = nn.ModuleList()
        prev = c_in
        for w in widths:
            self.norms.append(_norm(norm, prev, groups))
            self.convs.append(nn.Conv2d(prev, w, kernel_size=3, padding=1, bias=False))
            prev = w
        self.skip = (
            None if c_in == c_out
            else nn.Sequential(_norm(norm, c_in, groups), nn.ReLU(), nn.Conv2d(c_in, c_out, 1, bias=False))
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        outs = []
        h = x
        for norm, conv in zip(self.norms, self.convs):
            h = conv(F.relu(norm(h)))
            outs.append(h)
        residual = x if self.skip is None else self.skip(x)
        return torch.cat(outs, dim=1) + residual


class Hourglass(nn.Module):
    """One hourglass of ``depth`` levels, ``(B, C, H, W) -> (B, C, H, W)``; H, W multiples of 2^depth."""

    def __init__(self, channels: int, depth: int, *, norm: Norm, groups: int) -> None:
        super().__init__()

        def block() -> ResidualBlock:
            return ResidualBlock(channels, channels, norm=norm, groups=groups)

        self.skip = block()
        self.down = block()
        self.inner = Hourglass(channels, depth - 1, norm=norm, groups=groups) if depth > 1 else block()
        self.up = block()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        low = self.up(self.inner(self.down(F.avg_pool2d(x, 2))))
        return self.skip(x) + F.interpolate(low, scale_factor=2.0, mode="bilinear", align_corners=False)


class StackedHourglass(nn.Module):
    """E_I: ``(B, in_channels, H, W)`` image (normalised as the trainer decides) -> list of
    ``num_stacks`` feature maps ``(B, out_channels, H / 4, W / 4)``, the last one for inference. Feature
    pixels follow the image's ``align_corners=False`` grid, so ``sample_image(features, pi(p))`` reads
    the feature aligned with ``sample_image(image, pi(p))``."""

    def __init__(self, config: HourglassConfig) -> None:
        super().__init__()
        self.config = config
        c, (s0, s1), norm, g = config.channels, config.stem_channels, config.norm, config.norm_groups
        self.stem_conv = stem_conv(config.in_channels, s0)
        self.stem_norm = _norm(norm, s0, g)
        self.stem_block = ResidualBlock(s0, s1, norm=norm, groups=g)
        self.stem_tail = nn.Sequential(
            ResidualBlock(s1, s1, norm=norm, groups=g), ResidualBlock(s1, c, norm=norm, groups=g)
        )
        self.hourglasses = nn.ModuleList()
        self.heads = nn.ModuleList()
        self.outputs = nn.ModuleList()
        self.merge_features = nn.ModuleList()
        self.merge_outputs = nn.ModuleList()
        for i in range(config.num_stacks):
            self.hourglasses.append(Hourglass(c, config.depth, norm=norm, groups=g))
            self.heads.append(nn.Sequential(
                ResidualBlock(c, c, norm=norm, groups=g), nn.Conv2d(c, c, 1), _norm(norm, c, g), nn.ReLU()
            ))
            self.outputs.append(nn.Conv2d(c, config.out_channels, 1))
            if i < config.num_stacks - 1:
                self.merge_features.append(nn.Conv2d(c, c, 1))
                self.merge_outputs.append(nn.Conv2d(config.out_channels, c, 1))

    def forward(self, image: torch.Tensor) -> list[torch.Tensor]:
        """``image (B, in_channels, H, W)`` -> ``[(B, out_channels, H / 4, W / 4)] * num_stacks``."""
        cfg = self.config
        if image.ndim != 4 or image.shape[1] != cfg.in_channels:
            raise ValueError(f"image must be (B, {cfg.in_channels}, H, W), got shape {tuple(image.shape)}")
        if image.shape[2] % cfg.size_multiple or image.shape[3] % cfg.size_multiple:
            raise ValueError(
                f"image height and width must be multiples of {cfg.size_multiple} (4 * 2^depth), "
                f"got {tuple(image.shape[2:])}"
            )
        x = F.relu(self.stem_norm(self.stem_conv(image)))
        x = F.avg_pool2d(self.stem_block(x), 2)
        x = self.stem_tail(x)
        features = []
        for i in range(cfg.num_stacks):
            h = self.heads[i](self.hourglasses[i](x))
            out = self.outputs[i](h)
            features.append(out)
            if i < cfg.num_stacks - 1:
                x = x + self.merge_features[i](h) + self.merge_outputs[i](out)
        return features
