"""Training numbers of the refinement stage (paper 4.1, last paragraph; eq. 11's weights and the R1 schedule),
beside its trainer (``refu.training.refine``), with their values per preset name (:func:`refine_training`;
``refu.training.recipes`` gathers every stage's)."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Literal


@dataclass(frozen=True)
class RefineLossWeights:
    """Weights of eq. 11 and the R1 schedule (our choice; the paper gives none, see
    ``refu.training.refine_losses``)."""

    l1: float = 1.0
    """lambda_l1: weight of the masked L1 loss (eq. 8) in the generator's objective."""
    vgg: float = 1.0
    """lambda_vgg: weight of the perceptual loss (eq. 9); treated as 0 when no VGG weights are given."""
    adv: float = 1.0
    """Weight of the non-saturating adversarial term (1 in eq. 11)."""
    r1_gamma: float = 10.0
    """R1 gamma: the discriminator adds (gamma / 2) * R1; 0 turns R1 off."""
    r1_every: int = 16
    """Lazy regularisation interval in discriminator steps (1 = every step; StyleGAN2 uses 16)."""
    adv_warmup: int = 0
    """Generator steps over which the adversarial weight ramps linearly from 0 to ``adv`` (0: from the
    first step, as the paper). The discriminator trains from the first step either way."""
    feature_match: float = 0.0
    """Weight of pix2pixHD's discriminator feature matching (``refine_losses.feature_matching_loss``, our
    addition: a perceptual term without downloaded weights); 0, the paper's recipe, leaves it out of the
    objective (it is still logged). Runs saved before the field existed trained with 0."""
    l2: float = 0.0
    """Weight of the masked mean squared error (``refine_losses.masked_l2``, our addition; always logged as
    ``l2``). L1 regresses each pixel to the median of what it could be, a squared error to the mean, which is
    what PSNR rewards where the back is not predictable from the front; 0, the paper's recipe, leaves it out.
    Runs saved before the field existed trained with 0."""

    def __post_init__(self) -> None:
        if not (isinstance(self.adv_warmup, int) and self.adv_warmup >= 0):
            raise ValueError(f"RefineLossWeights.adv_warmup must be an integer >= 0, got {self.adv_warmup!r}")
        for name in ("l1", "vgg", "adv", "r1_gamma", "feature_match", "l2"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
                raise ValueError(f"RefineLossWeights.{name} must be a finite number >= 0, got {value!r}")
        if not (isinstance(self.r1_every, int) and self.r1_every >= 1):
            raise ValueError(f"RefineLossWeights.r1_every must be an integer >= 1, got {self.r1_every!r}")

    def adv_at(self, step: int) -> float:
        """Adversarial weight of generator step ``step`` (counted from 0) under the warm-up ramp."""
        if self.adv_warmup == 0:
            return self.adv
        return self.adv * min(1.0, (step + 1) / self.adv_warmup)

    def r1_due(self, step: int) -> bool:
        """Whether discriminator step ``step`` (counted from 0) adds the R1 term."""
        return self.r1_gamma > 0 and step % self.r1_every == 0

    @property
    def r1_scale(self) -> float:
        """Factor of :func:`r1_penalty` on the steps where it is due: (gamma / 2) * r1_every, the interval
        compensating for the skipped steps (StyleGAN2's lazy regularisation)."""
        return self.r1_gamma / 2 * self.r1_every

    def without_perceptual(self) -> RefineLossWeights:
        """These weights with ``vgg`` = 0 (what a run without VGG weights trains with)."""
        return dataclasses.replace(self, vgg=0.0)


@dataclass(frozen=True)
class RefineTrainingConfig:
    """Training numbers of the refinement stage (paper 4.1, last paragraph)."""

    batch_size: int = 1
    """Subjects per step (paper: 1)."""
    lr: float = 2e-3
    """Base learning rate; each network takes ``lr * ratio`` (paper: 2e-3)."""
    generator_ratio: float = 4 / 5
    """The generator's ratio (paper 4/5): lr * ratio, Adam betas (0, 0.99 ** ratio)."""
    discriminator_ratio: float = 16 / 17
    """The discriminator's ratio (paper 16/17, i.e. StyleGAN2's lazy-R1 interval 16)."""
    iterations: int = 100_000
    """Optimiser steps of each network (the paper does not give the count; ours)."""
    losses: RefineLossWeights = RefineLossWeights()
    """Weights of eq. 11 and the R1 schedule."""
    views_per_subject: int = 8
    """Source views per training subject whose coarse back views are rendered once and cached (the
    initial field is frozen while the refiner trains)."""
    mirror: bool = False
    """Mirror half the training views left-right (images, masks and warp together; our addition for small
    data sets, the paper does not augment)."""
    ema_half_life: float = 10_000.0
    """Images over which the exported generator's running average of the trained weights halves its
    memory (StyleGAN2's G_ema, 10 kimg; 0 exports the trained weights themselves)."""
    ema_rampup: float | None = 0.05
    """Cap the half-life at this fraction of the images seen so far (StyleGAN2-ADA's ramp-up, so a short
    run's average does not hold on to its untrained start); None: no cap."""

    def __post_init__(self) -> None:
        if not self.ema_half_life >= 0 or (self.ema_rampup is not None and not self.ema_rampup > 0):
            raise ValueError(f"ema_half_life must be >= 0 and ema_rampup positive or None, got "
                             f"{self.ema_half_life!r}, {self.ema_rampup!r}")
        for name in ("batch_size", "iterations", "views_per_subject"):
            if int(getattr(self, name)) != getattr(self, name) or getattr(self, name) < 1:
                raise ValueError(f"{name} must be a positive integer, got {getattr(self, name)!r}")
        if not self.lr > 0 or not 0 < self.generator_ratio <= 1 or not 0 < self.discriminator_ratio <= 1:
            raise ValueError("lr must be positive and the ratios in (0, 1]")

    def adam(self, network: Literal["generator", "discriminator"]) -> tuple[float, tuple[float, float]]:
        """(learning rate, betas) of ``network``: lr * ratio, (0, 0.99 ** ratio)."""
        ratio = self.generator_ratio if network == "generator" else self.discriminator_ratio
        return self.lr * ratio, (0.0, 0.99 ** ratio)

    def ema_beta(self, images_seen: int, batch_images: int) -> float:
        """Weight kept by the running average after a step of ``batch_images`` images that brings the count to
        ``images_seen``: ``0.5 ** (batch_images / half_life)`` with the half-life capped by the ramp-up."""
        half_life = self.ema_half_life
        if self.ema_rampup is not None:
            half_life = min(half_life, images_seen * self.ema_rampup)
        return 0.5 ** (batch_images / half_life) if half_life > 0 else 0.0


def refine_training(name: str) -> RefineTrainingConfig:
    """The refinement numbers of preset ``name``: the paper's recipe (``paper``), :func:`demo_refine_training`,
    or 4 steps on 2 views per subject (``test``)."""
    if name == "paper":
        return RefineTrainingConfig()
    if name == "demo":
        return demo_refine_training()
    if name == "test":
        return RefineTrainingConfig(iterations=4, views_per_subject=2)
    raise ValueError(f"preset name must be one of ('paper', 'demo', 'test'), got {name!r}")


def demo_refine_training() -> RefineTrainingConfig:
    """The demo's refinement numbers (issue 16): the masked L1 alone (weight 10; adversarial term and feature
    matching 0) for 30000 steps on 4 cached views per subject, half of them mirrored. Deviations from the
    paper's recipe (eq. 11 with adversarial weight 1 and the VGG term, 100k iterations), measured on 24 held-out
    views (``benchmarks/bench_back_view.py``; README, *The back view*):

    - **No adversarial term, no feature matching.** With the paper's weights the adversarial term (~0.7 with the
      discriminator at chance) outweighed L1 (~0.05) and the refined view came out worse than the coarse one
      (issue 4: L1 0.0924 against 0.0875). At adversarial weight 0.1 (the recipe until issue 16, 1500 steps)
      it was better by 1% (0.0867 / 16.63 dB against 0.0875 / 16.41). With feature matching (weight 40) the
      refiner copied less of the front but was 4.5% worse than the coarse view at 10800 steps. The L1 term alone
      is the variant that optimises the measure, and it kept improving with length: -1.8% at 3000 steps, -3.1%
      at 7000, -5.2% at 17000. The discriminator, which could no longer reach the generator, is skipped
      (``RefineTrainer.discriminator_used``), so a step costs half.
    - **30000 steps** (the paper's 100k at batch 1 on a GPU): about 63 passes over the 476 cached views,
      2.5-3.8 h on one core of this CPU (2.2-3.3 steps/s beside another job).
    - **Mirrored views** (our addition for small data sets).
    - **L1 weight 10** (not 1), left from the adversarial recipe; alone, it only scales the step.

    ``adv_warmup`` stays 500, so a run that turns the adversarial term back on (``--adv-weight 0.1``) ramps it
    in as the earlier recipe did. The recipe's refiner-only subjects carry accessories
    (``refu.training.recipe.RecipeConfig.refine_accessories``)."""
    return RefineTrainingConfig(iterations=30000, views_per_subject=4, mirror=True,
                                losses=RefineLossWeights(l1=10.0, adv=0.0, adv_warmup=500, feature_match=0.0))
