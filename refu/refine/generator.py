"""Refinement generator (paper 3.3.1 eq. 7, supplementary A.2): a StyleGAN2-style generator that takes the
coarse target-view image I'_trg as its input and whose style blocks are spatially modulated by source
image features warped to the target view, giving the refined target view I^_trg; plus
:class:`RefineConfig`, the architecture of the whole refinement stage (generator and discriminator).

Data flow (levels ``k = 0 .. L-1`` from the base resolution ``r_0 = R / 2^(L-1)`` up to ``R``):
I'_trg -> a 1x1 fromRGB conv at R, then one 4x4 stride-2 conv + LeakyReLU per level (aligned under
``align_corners=False``), down to ``(B, widths[0], r_0, r_0)``; the synthesis path then runs
``base_blocks`` style blocks at r_0 and two per higher level (the first of each upsamples), each level
ending in a toRGB whose image is added to the upsampled sum of the coarser ones (StyleGAN2's skip
generator, ``refu.nets.stylegan``). The modulation condition of level k comes from the source encoder and
FPN (``refu.nets.source_encoder``) according to ``modulation``:

- ``"warped"`` (the paper): F_src_k = E(I), F_trg_k = warp(F_src_k, f), condition = FPN([F_trg_k, mask_k]).
  The warp is resampled here (not with ``refu.refine.warp``): f is brought to level k by a mask-weighted
  area average (off-mask pixels, whatever f holds there, never blend in), the features are read with
  ``grid_sample`` (bilinear, zero padding, ``align_corners=False``) and multiplied by the resized mask.
- ``"coarse_target"`` (Table 3 (a)): the same encoder and FPN on I'_trg itself (already in the target
  view, so no warp); the source image is ignored.
- ``"adain"`` (Table 3 (b)): FPN over the unwarped E(I), without the mask (it belongs to the other view),
  and every style block and toRGB pools its condition over space: AdaIN with a per-level style vector.

Output: with ``residual`` (the default), ``I'_trg + g * rgb_sum / 2`` with a learned scalar gain g that
starts at 0.1, so an untrained generator returns nearly the coarse view and training adds what the warped source
features explain (our choice: the paper says only that the generator takes I'_trg as its input; a
GAN learning the whole image from a 16^2 bottleneck stayed far from the coarse view for hundreds of
steps in our demo runs). Without it, ``(rgb_sum + 1) / 2``. Nominally in [0, 1] but not clamped (the
losses compare it with [0, 1] images; clamp for display).

Parameter counts (``warped``; ``adain`` has up to ~1,000 fewer: its FPN laterals take no mask):
``paper`` generator 35,713,971, discriminator 28,983,041; ``demo`` 626,376 and 1,192,417; ``test``
86,837 and 74,433. Forward cost at batch 1: ``paper`` generator 388 GFLOP (67 of them in the source
encoder and FPN), discriminator 123 GFLOP: a GPU setting. ``demo`` 2.0 and 0.60 GFLOP. ``demo`` at batch 1, float32,
one torch thread, in CPU time (process time, so what one free core would take): generator forward +
backward 0.39 s, discriminator forward + backward 0.08 s, a whole GAN step (D on real and fake with
backward, then G through D with backward) 0.63 s; wall time on the 2-core machine shared with other jobs
(load ~5): 0.58, 0.12 and 0.92 s. Two threads on those contended cores made the step ~4x slower (3.8 s),
so on a busy machine ``torch.set_num_threads(1)`` pays.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Literal

import torch
import torch.nn.functional as F
from torch import nn

from refu.nets.discriminator import DiscriminatorConfig
from refu.nets.source_encoder import FeaturePyramid, SourceEncoder
from refu.nets.stylegan import EqualConv2d, NoiseMode, StyleBlock, ToRGB, lrelu, upsample2x
from refu.refine.warp import OUTSIDE_FLOW, resize_flow

ModulationSource = Literal["warped", "coarse_target", "adain"]


@dataclass(frozen=True)
class RefineConfig:
    """Architecture of the refinement stage: :class:`RefineGenerator` and its discriminator, at a square
    resolution R. Per-level tuples run from the base resolution ``R / 2^(L-1)`` up to R."""

    resolution: int = 512
    """Side R of the coarse, source and refined images (paper: 512)."""
    widths: tuple[int, ...] = (512, 512, 512, 256, 128, 64)
    """Generator channels per level (StyleGAN2's widths: 512 up to 64^2, then halving to 64 at 512^2)."""
    base_blocks: int = 2
    """Style blocks at the base resolution (no upsampling); every higher level has two."""
    source_widths: tuple[int, ...] = (256, 256, 256, 128, 64, 32)
    """Source encoder channels per level (F_src_k)."""
    fpn_widths: tuple[int, ...] = (256, 256, 256, 128, 64, 32)
    """FPN output channels per level, i.e. the width of each level's modulation condition."""
    modulation: ModulationSource = "warped"
    """Where the modulation condition comes from: the paper's warped source features, or the Table 3
    ablations (a) ``"coarse_target"`` and (b) ``"adain"``."""
    discriminator: DiscriminatorConfig = dataclasses.field(default_factory=DiscriminatorConfig)
    """The conditional discriminator D_phi (Table A); its resolution must equal ``resolution``."""
    residual: bool = True
    """Output the coarse view plus a learned-gain correction (module docstring), else the image alone."""

    def __post_init__(self) -> None:
        levels = len(self.widths)
        if levels < 1 or min(self.widths) <= 0:
            raise ValueError(f"widths must be a non-empty tuple of positive ints, got {self.widths!r}")
        for name in ("source_widths", "fpn_widths"):
            value = getattr(self, name)
            if len(value) != levels or min(value) <= 0:
                raise ValueError(f"{name} must hold {levels} positive ints (one per level, like widths), got {value!r}")
        if self.resolution % 2 ** (levels - 1) or self.resolution // 2 ** (levels - 1) < 4:
            raise ValueError(f"resolution {self.resolution} must be a multiple of 2^(L-1) = {2 ** (levels - 1)} "
                             f"with a base resolution of at least 4")
        if self.base_blocks < 1:
            raise ValueError(f"base_blocks must be >= 1, got {self.base_blocks}")
        if self.modulation not in ("warped", "coarse_target", "adain"):
            raise ValueError(f"modulation must be 'warped', 'coarse_target' or 'adain', got {self.modulation!r}")
        if self.discriminator.resolution != self.resolution:
            raise ValueError(f"discriminator.resolution {self.discriminator.resolution} != "
                             f"resolution {self.resolution}")

    def widened(self, factor: float) -> RefineConfig:
        """This architecture with every channel count (``widths``, ``source_widths``, ``fpn_widths``) times
        ``factor``, rounded, at least 1; the resolutions, blocks and discriminator unchanged. For measuring
        whether the demo generator's narrow levels limit it (``refu-train refine --width-multiplier``)."""
        if not factor > 0:
            raise ValueError(f"the width factor must be positive, got {factor!r}")

        def scale(ws: tuple[int, ...]) -> tuple[int, ...]:
            return tuple(max(1, round(w * factor)) for w in ws)

        return dataclasses.replace(self, widths=scale(self.widths), source_widths=scale(self.source_widths),
                                   fpn_widths=scale(self.fpn_widths))

    @property
    def levels(self) -> int:
        """Number of resolution levels L."""
        return len(self.widths)

    @property
    def base_resolution(self) -> int:
        """Side of the lowest style level, ``R / 2^(L-1)``."""
        return self.resolution // 2 ** (self.levels - 1)

    @property
    def level_resolutions(self) -> tuple[int, ...]:
        """Side of each level, base first."""
        return tuple(self.base_resolution * 2**k for k in range(self.levels))

    @property
    def num_style_blocks(self) -> int:
        """``base_blocks + 2 (L - 1)``."""
        return self.base_blocks + 2 * (self.levels - 1)

    @classmethod
    def paper(cls, *, modulation: ModulationSource = "warped") -> RefineConfig:
        """512^2, levels 16 .. 512 (6), 12 style blocks (two at every level); Table A discriminator."""
        return cls(modulation=modulation)

    @classmethod
    def demo(cls, *, modulation: ModulationSource = "warped") -> RefineConfig:
        """256^2, levels 16 .. 256 (5), 9 style blocks, widths 128 -> 8 (halving per level, so every level
        costs about the same); the demo discriminator. See the module docstring for its speed."""
        return cls(resolution=256, widths=(128, 64, 32, 16, 8), base_blocks=1,
                   source_widths=(64, 32, 16, 8, 8), fpn_widths=(64, 32, 16, 8, 8),
                   modulation=modulation, discriminator=DiscriminatorConfig.demo())

    @classmethod
    def test(cls, *, modulation: ModulationSource = "warped") -> RefineConfig:
        """64^2, levels 8 .. 64 (4), 7 style blocks, tiny widths."""
        return cls(resolution=64, widths=(32, 32, 16, 8), base_blocks=1, source_widths=(16, 16, 8, 8),
                   fpn_widths=(16, 16, 8, 8), modulation=modulation, discriminator=DiscriminatorConfig.test())


def _warp_features(features: torch.Tensor, warp: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Source features ``(B, C, h_s, w_s)`` read into the target view at their own size ``(h, w)`` along the
    warp ``(B, 2, H, W)`` (source coordinates per target pixel), multiplied by the target mask
    ``(B, 1, H, W)``; the warp is brought to ``(h, w)`` by :func:`refu.refine.warp.resize_flow`, which
    averages only pixels that are both in the mask and on the warp (not :data:`OUTSIDE_FLOW`).

    The mask and the warp's own support differ in training, where the mask is the ground truth's and the
    warp is rendered (issue 16): averaging ``warp * mask`` there let the warp's -2 "off the mask" values
    leak into the coarse levels' sampling coordinates along the silhouettes' disagreement. At inference the
    mask is the rendered one, where the two rules agree exactly."""
    size = tuple(features.shape[-2:])
    flow, coverage = resize_flow(warp.to(features.dtype), size, mask=mask.to(features.dtype))
    grid = torch.where(coverage > 0, flow, torch.zeros_like(flow)).permute(0, 2, 3, 1)
    return F.grid_sample(features, grid, mode="bilinear", padding_mode="zeros", align_corners=False) * coverage


class RefineGenerator(nn.Module):
    """G of the refinement stage (module docstring): ``source_image``, ``coarse_target`` ``(B, 3, R, R)`` in
    [0, 1], ``warp (B, 2, R, R)`` (source coordinates in [-1, 1] per target pixel, x then y) and
    ``mask (B, 1, R, R)`` in [0, 1] -> refined target view ``(B, 3, R, R)``, nominally [0, 1], unclamped."""

    def __init__(self, config: RefineConfig) -> None:
        super().__init__()
        self.config = config
        w, levels, res = config.widths, config.levels, config.level_resolutions
        style = "adain" if config.modulation == "adain" else "spatial"
        self.from_rgb = EqualConv2d(3, w[-1], 1)
        self.down = nn.ModuleList(EqualConv2d(w[k], w[k - 1], 4, stride=2, padding=1) for k in range(levels - 1, 0, -1))
        self.source_encoder = SourceEncoder(config.source_widths)
        self.pyramid = FeaturePyramid(config.source_widths, config.fpn_widths, use_mask=config.modulation != "adain")
        blocks, block_levels = [], []
        for k in range(levels):
            count = config.base_blocks if k == 0 else 2
            for j in range(count):
                upsample = k > 0 and j == 0
                c_in = w[k - 1] if upsample else w[k]
                blocks.append(StyleBlock(c_in, w[k], config.fpn_widths[k], resolution=res[k], upsample=upsample,
                                         modulation=style))
                block_levels.append(k)
        self.blocks = nn.ModuleList(blocks)
        self.block_levels = tuple(block_levels)
        self.to_rgb = nn.ModuleList(ToRGB(w[k], config.fpn_widths[k], modulation=style) for k in range(levels))
        self.residual_gain = nn.Parameter(torch.tensor(0.1)) if config.residual else None

    def _check_inputs(self, source_image: torch.Tensor, coarse_target: torch.Tensor, warp: torch.Tensor,
                      mask: torch.Tensor) -> None:
        r = self.config.resolution
        b = coarse_target.shape[0] if isinstance(coarse_target, torch.Tensor) and coarse_target.ndim == 4 else None
        for name, value, channels in (("coarse_target", coarse_target, 3), ("source_image", source_image, 3),
                                      ("warp", warp, 2), ("mask", mask, 1)):
            if not isinstance(value, torch.Tensor) or tuple(value.shape) != (b, channels, r, r):
                shape = tuple(value.shape) if isinstance(value, torch.Tensor) else type(value).__name__
                raise ValueError(f"{name} must be (B, {channels}, {r}, {r}) with the batch of coarse_target, "
                                 f"got {shape}")

    def modulation_conditions(self, source_image: torch.Tensor, coarse_target: torch.Tensor, warp: torch.Tensor,
                              mask: torch.Tensor) -> list[torch.Tensor]:
        """The per-level modulation conditions ``[(B, fpn_widths[k], r_k, r_k)]``, base first, for the
        configured ``modulation`` (inputs as :meth:`forward`)."""
        self._check_inputs(source_image, coarse_target, warp, mask)
        mode = self.config.modulation
        if mode == "coarse_target":
            return self.pyramid(self.source_encoder(coarse_target), mask)
        features = self.source_encoder(source_image)
        if mode == "adain":
            return self.pyramid(features, None)
        return self.pyramid([_warp_features(f, warp, mask) for f in features], mask)

    def forward(self, source_image: torch.Tensor, coarse_target: torch.Tensor, warp: torch.Tensor,
                mask: torch.Tensor, *, noise_mode: NoiseMode = "random",
                generator: torch.Generator | None = None) -> torch.Tensor:
        """Refined target view ``(B, 3, R, R)`` (class docstring). ``noise_mode`` and ``generator`` as in
        :class:`~refu.nets.stylegan.StyleBlock` (``"const"`` or ``"none"`` make the output a deterministic
        function of the inputs; ``"random"`` with a seeded ``generator`` reproduces one draw)."""
        conditions = self.modulation_conditions(source_image, coarse_target, warp, mask)
        x = lrelu(self.from_rgb(coarse_target * 2.0 - 1.0))
        for conv in self.down:
            x = lrelu(conv(x))
        rgb = None
        for i, (block, k) in enumerate(zip(self.blocks, self.block_levels)):
            x = block(x, conditions[k], noise_mode=noise_mode, generator=generator)
            if i + 1 == len(self.blocks) or self.block_levels[i + 1] != k:  # last block of level k
                y = self.to_rgb[k](x, conditions[k])
                rgb = y if rgb is None else upsample2x(rgb) + y
        if self.residual_gain is not None:
            return coarse_target + self.residual_gain * rgb * 0.5
        return (rgb + 1.0) * 0.5


def composite_refined(refined: torch.Tensor, coarse: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """The refined target view shown and scored at inference: the generator's output ``refined`` where the
    rendered mask ``mask`` is on, the coarse view ``coarse`` (the volume renderer's own soft composite over
    the background) elsewhere; all ``(..., C, H, W)`` with ``mask``'s C = 1.

    The paper uses the rendered mask at inference. Compositing over the plain background there instead
    turns every pixel the thresholded mask leaves out (edges the field renders half-transparent) into
    background: the bundled demo refiner on 24 held-out views scored L1 0.0878 / PSNR 16.39 dB that way and
    0.0867 / 16.63 dB this way, against the coarse view's 0.0875 / 16.41 (README, *Deviations*)."""
    if refined.shape != coarse.shape or mask.shape[-2:] != refined.shape[-2:] or mask.shape[-3] != 1:
        raise ValueError(f"refined {tuple(refined.shape)} and coarse {tuple(coarse.shape)} must match and mask "
                         f"{tuple(mask.shape)} be their one-channel mask")
    return refined * mask + coarse * (1 - mask)


def mirror_target_inputs(source_image: torch.Tensor, coarse_target: torch.Tensor, warp: torch.Tensor,
                         mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """The generator's inputs for the subject mirrored through the plane x = 0: every image and mask flipped
    left-right, the warp flipped with its x coordinate negated (so each target pixel still points at the same,
    mirrored, source pixel) and :data:`~refu.refine.warp.OUTSIDE_FLOW` kept off the mask, as the renderer
    would have written it for the mirrored subject. The source and back cameras lie in the plane x = 0
    (``refu.cameras``: yaw 0 and 180), which the mirror maps onto itself; a side camera (yaw 90 or 270, the 4-view
    variant's) maps onto the opposite side's, a view that variant also refines, and the generator is not told
    which target it refines. Either way the mirrored inputs are those of a real subject seen by a target camera,
    and the mirrored target view is the right answer for them."""
    flipped = warp.flip(-1)
    outside = (flipped == OUTSIDE_FLOW).all(dim=1, keepdim=True)
    mirrored = torch.where(outside, flipped, torch.cat([-flipped[:, :1], flipped[:, 1:]], dim=1))
    return source_image.flip(-1), coarse_target.flip(-1), mirrored, mask.flip(-1)


def refine_and_mirror(model: RefineGenerator, source_image: torch.Tensor, coarse_target: torch.Tensor,
                      warp: torch.Tensor, mask: torch.Tensor, /, **kwargs) -> tuple[torch.Tensor, torch.Tensor]:
    """``model``'s output for the inputs and its output for the mirrored subject (:func:`mirror_target_inputs`)
    mirrored back: the two terms of :func:`refine_mirror_averaged`, for callers that also want the single pass."""
    direct = model(source_image, coarse_target, warp, mask, **kwargs)
    mirrored = model(*mirror_target_inputs(source_image, coarse_target, warp, mask), **kwargs)
    return direct, mirrored.flip(-1)


def refine_mirror_averaged(model: RefineGenerator, source_image: torch.Tensor, coarse_target: torch.Tensor,
                           warp: torch.Tensor, mask: torch.Tensor, /, **kwargs) -> torch.Tensor:
    """The generator's output averaged with its output for the mirrored subject, mirrored back: a test-time
    self-ensemble over the one symmetry the task has (:func:`mirror_target_inputs`; training already mirrors
    half its views, ``TrainSettings.mirror``). Twice ``model``'s cost; ``kwargs`` go to both calls (with a
    seeded ``generator`` under ``noise_mode="random"`` the two calls draw different noise)."""
    direct, mirrored = refine_and_mirror(model, source_image, coarse_target, warp, mask, **kwargs)
    return 0.5 * (direct + mirrored)
