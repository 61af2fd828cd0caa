"""Conditional discriminator D_phi of the refinement stage (supplementary A.2, Table A; StyleGAN2's residual
discriminator): it scores a target-view image (real back view, or the generator's refined one) together
with the coarse target-view image it was refined from, concatenated into 6 channels.

Layout for the ``paper`` preset (512^2): 1x1 conv 6 -> 64 + LeakyReLU(0.2); seven residual blocks
512 -> 256 -> ... -> 4 with widths 64 -> 128 -> 256 -> 512 -> 512 -> 512 -> 512 -> 512, each a 3x3 conv
(width kept) + LeakyReLU, a 3x3 stride-2 conv (to the next width) + LeakyReLU, and a residual connection
through a bias-free 1x1 stride-2 conv, the sum scaled by 1/sqrt(2); minibatch standard deviation
(512 -> 513 channels); a 3x3 conv 513 -> 512 + LeakyReLU; flatten to 8192; linear 8192 -> 512 + LeakyReLU;
linear 512 -> 1. All layers have an equalised learning rate and the activation is LeakyReLU(0.2) x sqrt(2)
(``refu.nets.stylegan``); inputs in [0, 1] are mapped to [-1, 1] first.

Deviations from Table A, deliberate: (1) Table A lists two 3x3 convs after the minibatch stddev, both with
input 513 x 4 x 4 -> 512 x 4 x 4, which cannot be chained (the second would need 512 inputs); StyleGAN2
has one, and so does this module. (2) Table A gives no skip layer for the "residual connection"; it is a
1x1 conv with stride 2, so that skip output pixel i reads input pixel 2i, where the 3x3 stride-2 conv of
the main path is centred too (an average-pooled skip would sit half an input pixel away). StyleGAN2
blurs before both strided layers; Table A has no blur, nor has this module.

Minibatch stddev (StyleGAN2): samples are split into groups of ``G`` (the largest divisor of the batch
that is <= ``mbstd_group``; sample n is in group ``n mod (B / G)``), the std over each group is taken per
feature and pixel, averaged over channels and pixels (within ``mbstd_features`` channel slices) and
appended as constant channels: with batch 1 the extra channel is sqrt(eps). A score therefore depends on
the other samples of its group.

:meth:`Discriminator.forward_with_features` also returns every residual block's output (the intermediate
features of pix2pixHD's feature-matching loss, ``refu.training.refine_losses.feature_matching_loss``);
it adds no parameter, so checkpoints are unchanged.

Parameter counts: ``paper`` 28,983,041; ``demo`` 1,192,417; ``test`` 74,433. Forward cost at batch 1:
``paper`` 123 GFLOP, ``demo`` 0.60 GFLOP.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import nn

from refu.nets.stylegan import EqualConv2d, EqualLinear, lrelu


@dataclass(frozen=True)
class DiscriminatorConfig:
    """Architecture of :class:`Discriminator`: ``image (B, image_channels, R, R)`` and
    ``condition (B, condition_channels, R, R)`` -> logits ``(B, 1)``, ``R = resolution``."""

    resolution: int = 512
    """Input side R; must be ``4 * 2^(len(widths) - 1)`` (the blocks end at 4x4)."""
    widths: tuple[int, ...] = (64, 128, 256, 512, 512, 512, 512, 512)
    """Channels after the 1x1 input conv (at R), then after each residual block (R/2, ..., 4); Table A."""
    image_channels: int = 3
    """Channels of the scored image (RGB)."""
    condition_channels: int = 3
    """Channels of the condition (the coarse target-view RGB image); 3 + 3 = Table A's 6."""
    fc_width: int = 512
    """Width of the hidden linear layer (Table A: 512)."""
    mbstd_group: int = 4
    """Largest minibatch-stddev group (StyleGAN2: 4)."""
    mbstd_features: int = 1
    """Minibatch-stddev channels appended (Table A: 1, 512 -> 513)."""

    def __post_init__(self) -> None:
        if not self.widths or min(self.widths) <= 0:
            raise ValueError(f"widths must be a non-empty tuple of positive ints, got {self.widths!r}")
        if self.resolution != 4 * 2 ** (len(self.widths) - 1):
            raise ValueError(f"resolution must be 4 * 2^(len(widths) - 1) = {4 * 2 ** (len(self.widths) - 1)} "
                             f"for {len(self.widths)} widths, got {self.resolution}")
        for name in ("image_channels", "condition_channels", "fc_width", "mbstd_group", "mbstd_features"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.widths[-1] % self.mbstd_features:
            raise ValueError(f"mbstd_features {self.mbstd_features} must divide the last width {self.widths[-1]}")

    @classmethod
    def paper(cls) -> DiscriminatorConfig:
        """Table A at 512^2: widths 64 -> 512, hidden 512."""
        return cls()

    @classmethod
    def demo(cls) -> DiscriminatorConfig:
        """256^2, widths 8 -> 128 (doubling per block up to 128), hidden 128."""
        return cls(resolution=256, widths=(8, 16, 32, 64, 128, 128, 128), fc_width=128)

    @classmethod
    def test(cls) -> DiscriminatorConfig:
        """64^2, widths 8 -> 32, hidden 32."""
        return cls(resolution=64, widths=(8, 16, 32, 32, 32), fc_width=32)


def minibatch_stddev(x: torch.Tensor, *, group_size: int, num_features: int = 1, eps: float = 1e-8) -> torch.Tensor:
    """``(B, C, H, W)`` -> ``(B, C + num_features, H, W)``: StyleGAN2's minibatch standard deviation
    (module docstring). The group is the largest divisor of B that is <= ``group_size``."""
    b, c, h, w = x.shape
    if c % num_features:
        raise ValueError(f"num_features {num_features} must divide the channels {c}")
    g = max(d for d in range(1, min(group_size, b) + 1) if b % d == 0)
    y = x.reshape(g, b // g, num_features, c // num_features, h, w)
    y = (y - y.mean(dim=0)).square().mean(dim=0)  # (B/G, F, C/F, H, W): variance over the group
    y = (y + eps).sqrt().mean(dim=(2, 3, 4))  # (B/G, F)
    y = y.reshape(1, b // g, num_features, 1, 1).expand(g, -1, -1, h, w).reshape(b, num_features, h, w)
    return torch.cat([x, y], dim=1)


class DiscriminatorBlock(nn.Module):
    """``(B, in_channels, H, W) -> (B, out_channels, H/2, W/2)``: 3x3 conv, 3x3 stride-2 conv, 1x1 stride-2
    skip, sum / sqrt(2)."""

    def __init__(self, in_channels: int, out_channels: int) -> None:
        super().__init__()
        self.conv = EqualConv2d(in_channels, in_channels, 3)
        self.down = EqualConv2d(in_channels, out_channels, 3, stride=2, padding=1)
        self.skip = EqualConv2d(in_channels, out_channels, 1, stride=2, padding=0, bias=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return (lrelu(self.down(lrelu(self.conv(x)))) + self.skip(x)) / math.sqrt(2.0)


class Discriminator(nn.Module):
    """D_phi: ``image (B, 3, R, R)`` and ``condition (B, 3, R, R)``, both in [0, 1] -> real/fake logits
    ``(B, 1)`` (no sigmoid; use softplus for the non-saturating loss)."""

    def __init__(self, config: DiscriminatorConfig) -> None:
        super().__init__()
        self.config = config
        w = config.widths
        self.from_input = EqualConv2d(config.image_channels + config.condition_channels, w[0], 1)
        self.blocks = nn.ModuleList(DiscriminatorBlock(w[k], w[k + 1]) for k in range(len(w) - 1))
        self.conv = EqualConv2d(w[-1] + config.mbstd_features, w[-1], 3)
        self.fc = EqualLinear(w[-1] * 4 * 4, config.fc_width)
        self.out = EqualLinear(config.fc_width, 1)

    def forward(self, image: torch.Tensor, condition: torch.Tensor) -> torch.Tensor:
        return self.forward_with_features(image, condition)[0]

    def forward_with_features(self, image: torch.Tensor,
                              condition: torch.Tensor) -> tuple[torch.Tensor, list[torch.Tensor]]:
        """The logits ``(B, 1)`` of :meth:`forward` and the output of every residual block, in order:
        ``len(widths) - 1`` maps ``(B, widths[k + 1], R / 2^(k + 1), R / 2^(k + 1))`` (the features
        pix2pixHD's feature matching compares; the layers after the last block, minibatch stddev onward,
        are not among them). One pass: the logits are the same as :meth:`forward`'s."""
        cfg = self.config
        r = cfg.resolution
        if image.ndim != 4 or tuple(image.shape[1:]) != (cfg.image_channels, r, r):
            raise ValueError(f"image must be (B, {cfg.image_channels}, {r}, {r}), got {tuple(image.shape)}")
        if condition.ndim != 4 or tuple(condition.shape) != (image.shape[0], cfg.condition_channels, r, r):
            raise ValueError(f"condition must be (B={image.shape[0]}, {cfg.condition_channels}, {r}, {r}), "
                             f"got {tuple(condition.shape)}")
        x = lrelu(self.from_input(torch.cat([image, condition], dim=1) * 2.0 - 1.0))
        features = []
        for block in self.blocks:
            x = block(x)
            features.append(x)
        x = minibatch_stddev(x, group_size=cfg.mbstd_group, num_features=cfg.mbstd_features)
        x = lrelu(self.conv(x))
        return self.out(lrelu(self.fc(x.flatten(1)))), features
