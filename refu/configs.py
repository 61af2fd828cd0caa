"""Presets ``paper``, ``demo`` and ``test``: plain typed values bundling every component's configuration
(the implicit field, the volume renderer, input sizes, the camera template) with the initial stage's
training numbers, so a run, a checkpoint and a test name one preset and agree on all of it.

``paper`` is the paper's setting (section 4.1, supplementary A.1): 512^2 images, the PIFu hourglass
(256 x 128^2 features), PaMIR's volume encoder (128^3 -> 32 x 32^3), MLP (1024, 512, 256, 128), 48 samples
per ray, batch 3, 5000 + 5000 points, 1000 rays, Adam 2e-4 (0.9, 0.999), 200k iterations. The paper gives
no loss weights; every term of L_R and L_vol is weighted 1.0 here. ``demo`` is sized to train the
initial stage on a 2-core CPU in about an hour: 256^2 images, one 64-channel hourglass stack
(64 x 64^2), 64^3 -> 16 x 16^3, MLP (256, 128, 64, 32), 32 samples per ray, batch 1 and the paper's point
and ray counts, 3000 initial and 800 fusion iterations (the fusion encoders start from the initial
stage's; the whole demo recipe, ``refu-train all``, then fits in about two hours here); with 60x fewer steps than the paper it takes a 10x higher learning rate
(2e-3) annealed along a cosine to 1e-4 (the paper keeps 2e-4 constant): in 5-minute overfit trials a
constant 2e-4 to 1e-3 left the occupancy clearly short of a cosine-annealed 5e-3. ``test`` is tiny (64^2 images, 32^3 volume) for the test suite. The
camera template is the data side's default: perspective, 10 units from the origin, half-extent 1 (the
image spans the box on the plane through the origin).

Measured on this 2-core CPU (float32, one subject, model only: no data loading, which shares the cores):
``demo`` encodes in 0.07 s, answers ~200k points/s under ``no_grad`` and takes 0.79 s per training step
(encode, 5000 + 5000 points, 1000 rays x 32 samples, backward and Adam), so its 3000 iterations take
~40 min plus data loading (1.0-1.5 s a step in practice). ``paper`` encodes in 3.2 s, answers ~24k points/s and takes ~30 s per
single-subject step (~90 s at batch 3): it is a GPU setting.

Presets round-trip through ``dataclasses.asdict`` (and JSON): :meth:`Preset.from_dict` rebuilds one,
so a checkpoint stores ``asdict(preset)`` and loads it without pickling.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Literal

from refu.cameras import Camera
from refu.data.dataset import SampleConfig
from refu.data.dataset import Stage as DataStage
from refu.fields import FieldConfig, Stage
from refu.refine.generator import RefineConfig
from refu.rendering.volume import VolumeRendererConfig
from refu.serialization import config_from_dict
from refu.training.schedule import cosine_lr

PresetName = Literal["paper", "demo", "test"]
PRESET_NAMES: tuple[PresetName, ...] = ("paper", "demo", "test")
MAX_IMAGE_SIZE = 2048
"""Largest source-image side a preset may ask for (the paper's is 512)."""
MAX_BODY_RESOLUTION = 512
"""Largest body-volume side a preset may ask for (the paper's is 128)."""
MAX_RAY_SAMPLES = 1024
"""Most samples per ray (coarse + fine) a preset's renderer may take (the paper's 48)."""

@dataclass(frozen=True)
class FieldTrainingConfig:
    """Training numbers of an implicit-field stage (paper 4.1; the fusion stage differs in batch size)."""

    batch_size: int = 3
    """Subjects per step (paper: 3 in the initial stage)."""
    n_occupancy: int = 5000
    """Occupancy query points per subject (L_R's alpha term)."""
    n_color: int = 5000
    """Near-surface colour query points per subject (L_R's c and c' terms)."""
    n_rays: int = 1000
    """Rays from one random view per subject (L_vol)."""
    lr: float = 2e-4
    """Adam learning rate."""
    betas: tuple[float, float] = (0.9, 0.999)
    """Adam (beta_1, beta_2)."""
    iterations: int = 200_000
    """Optimiser steps."""
    lr_schedule: Literal["constant", "cosine"] = "constant"
    """``constant`` (the paper) or ``cosine``: anneal from ``lr`` to ``lr * lr_final`` over the run's steps."""
    lr_final: float = 1.0
    """Final learning rate as a fraction of ``lr`` under the cosine schedule."""
    weight_occupancy: float = 1.0
    """Weight of L_R's occupancy MSE (paper: none given, 1.0)."""
    weight_color: float = 1.0
    """Weight of L_R's L1 on the predicted colour c."""
    weight_color_composited: float = 1.0
    """Weight of L_R's L1 on the gamma-composited colour c'."""
    weight_volume: float = 1.0
    """Weight of L_vol's L1 on the volume-rendered c (0 gives the 3D-only, PaMIR-like baseline)."""
    weight_volume_composited: float = 1.0
    """Weight of L_vol's L1 on the volume-rendered c'."""

    def lr_at(self, step: int, total: int) -> float:
        """Learning rate of optimiser step ``step`` (0-based) in a run of ``total`` steps."""
        if self.lr_schedule == "constant" or total <= 1:
            return self.lr
        return cosine_lr(self.lr, self.lr_final, step, total)

    def __post_init__(self) -> None:
        for name in ("batch_size", "iterations"):
            if int(getattr(self, name)) != getattr(self, name) or getattr(self, name) < 1:
                raise ValueError(f"{name} must be a positive integer, got {getattr(self, name)!r}")
        for name in ("n_occupancy", "n_color", "n_rays"):
            if int(getattr(self, name)) != getattr(self, name) or getattr(self, name) < 0:
                raise ValueError(f"{name} must be a non-negative integer, got {getattr(self, name)!r}")
        if not self.lr > 0:
            raise ValueError(f"lr must be positive, got {self.lr}")
        if self.lr_schedule not in ("constant", "cosine"):
            raise ValueError(f"lr_schedule must be 'constant' or 'cosine', got {self.lr_schedule!r}")
        if not 0.0 < self.lr_final <= 1.0:
            raise ValueError(f"lr_final must be in (0, 1], got {self.lr_final}")
        if len(self.betas) != 2 or not all(0.0 <= b < 1.0 for b in self.betas):
            raise ValueError(f"betas must be two values in [0, 1), got {self.betas!r}")
        object.__setattr__(self, "betas", tuple(float(b) for b in self.betas))
        weights = [f.name for f in dataclasses.fields(self) if f.name.startswith("weight_")]
        if any(getattr(self, w) < 0 for w in weights):
            raise ValueError(f"loss weights must be non-negative, got {[getattr(self, w) for w in weights]}")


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

    def __post_init__(self) -> None:
        if not (isinstance(self.adv_warmup, int) and self.adv_warmup >= 0):
            raise ValueError(f"RefineLossWeights.adv_warmup must be an integer >= 0, got {self.adv_warmup!r}")
        for name in ("l1", "vgg", "adv", "r1_gamma"):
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


@dataclass(frozen=True)
class Preset:
    """Every component's configuration for one named setting."""

    name: PresetName
    """Which preset this is (recorded with checkpoints)."""
    field: FieldConfig
    """The implicit field of the initial stage (the fusion stage uses ``field_config("fusion")``)."""
    renderer: VolumeRendererConfig
    """Volume renderer for L_vol and the coarse back view (samples per ray, chunking, background)."""
    image_size: int
    """Side of the square source/back/ray-view images in pixels (= the hourglass's input size)."""
    body_resolution: int
    """Side of the body occupancy volume V_O (= the volume encoder's input size)."""
    camera: Camera
    """Camera template at yaw 0, pitch 0 and ``image_size`` resolution (model, distance, half-extent)."""
    initial: FieldTrainingConfig
    """Initial-stage training numbers."""
    fusion: FieldTrainingConfig = FieldTrainingConfig(batch_size=2)
    """Fusion-stage training numbers (paper: as the initial stage, batch 2)."""
    refine: RefineConfig = RefineConfig()
    """The refinement generator and discriminator (paper 3.3.1, Table A)."""
    refine_training: RefineTrainingConfig = RefineTrainingConfig()
    """Refinement-stage training numbers."""

    def __post_init__(self) -> None:
        # Sizes that allocate at inference (framing, voxelisation, per-ray samples) stay within what any
        # machine serves, so a damaged or edited checkpoint is refused here, not by the out-of-memory killer.
        for name, value, limit in (("image_size", self.image_size, MAX_IMAGE_SIZE),
                                   ("body_resolution", self.body_resolution, MAX_BODY_RESOLUTION),
                                   ("renderer samples per ray", self.renderer.n_coarse + self.renderer.n_fine,
                                    MAX_RAY_SAMPLES)):
            if not 1 <= value <= limit:
                raise ValueError(f"{name} must lie in [1, {limit}], got {value}")
        if self.refine.resolution != self.image_size:
            raise ValueError(f"refine.resolution {self.refine.resolution} must equal image_size {self.image_size}")
        if self.name not in PRESET_NAMES:
            raise ValueError(f"name must be one of {PRESET_NAMES}, got {self.name!r}")
        if self.field.stage != "initial":
            raise ValueError(f"field must be the initial-stage config, got stage {self.field.stage!r}")
        hg, vol = self.field.hourglass, self.field.volume
        if self.image_size != hg.input_size or self.image_size % hg.size_multiple:
            raise ValueError(f"image_size {self.image_size} must equal field.hourglass.input_size {hg.input_size} "
                             f"(a multiple of {hg.size_multiple})")
        if self.body_resolution != vol.input_size:
            raise ValueError(f"body_resolution {self.body_resolution} must equal field.volume.input_size "
                             f"{vol.input_size}")
        if self.camera.resolution != self.image_size or self.camera.yaw != 0.0 or self.camera.pitch != 0.0:
            raise ValueError(f"camera must be a yaw-0, pitch-0 template at resolution {self.image_size}, got "
                             f"{self.camera}")

    def field_config(self, stage: Stage = "initial") -> FieldConfig:
        """The field of ``stage``: the initial one, or the same architecture as the fusion field."""
        return self.field.with_stage(stage)

    def training(self, stage: Stage = "initial") -> FieldTrainingConfig:
        """Training numbers of the field stage ``stage``."""
        if stage not in ("initial", "fusion"):
            raise ValueError(f"stage must be 'initial' or 'fusion', got {stage!r}")
        return self.initial if stage == "initial" else self.fusion

    def sample_config(self, stage: DataStage = "initial") -> SampleConfig:
        """The data side's per-sample configuration matching this preset (sizes, camera, point/ray counts;
        the refine stage draws no points and takes the initial stage's numbers)."""
        train = self.fusion if stage == "fusion" else self.initial
        return SampleConfig(stage=stage, image_size=self.image_size, camera=self.camera,
                            n_occupancy=train.n_occupancy, n_color=train.n_color,
                            n_rays=train.n_rays, body_resolution=self.body_resolution)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> Preset:
        """Inverse of ``dataclasses.asdict`` (lists from JSON become tuples); unknown keys are errors."""
        return config_from_dict(cls, data)


def paper() -> Preset:
    """The paper's setting (section 4.1, supplementary A.1)."""
    return Preset(name="paper", field=FieldConfig.paper(), renderer=VolumeRendererConfig.paper(),
                  image_size=512, body_resolution=128, camera=Camera(resolution=512),
                  initial=FieldTrainingConfig(batch_size=3), fusion=FieldTrainingConfig(batch_size=2),
                  refine=RefineConfig.paper(), refine_training=RefineTrainingConfig())


def demo() -> Preset:
    """Trains on a 2-core CPU in about an hour: the nets' demo sizes, batch 1, paper point/ray counts."""
    train = FieldTrainingConfig(batch_size=1, iterations=3000, lr=2e-3, lr_schedule="cosine", lr_final=0.05)
    return Preset(name="demo", field=FieldConfig.demo(), renderer=VolumeRendererConfig.demo(),
                  image_size=256, body_resolution=64, camera=Camera(resolution=256), initial=train,
                  fusion=dataclasses.replace(train, iterations=800),
                  refine=RefineConfig.demo(), refine_training=demo_refine_training())


def demo_refine_training() -> RefineTrainingConfig:
    """The demo's refinement numbers. Deviations from the paper's recipe, for 1500 steps on ~120 subjects
    without VGG weights: the masked L1 weighs 10 (not 1) and the adversarial term 0.1 (not 1), ramped in
    over the first 500 generator steps, and half the views are mirrored. With the paper's weights the
    adversarial term (~0.7 with the discriminator at chance) outweighed L1 (~0.05) and the refined back
    view came out worse than the coarse one (issue 4); at weight 1 after the L1 change, sharp texture that
    did not line up with the ground truth still cost more L1 than it saved (24 held-out views: L1 0.0924
    against the coarse 0.0875); at 0.1 the refined view is better on both L1 and PSNR (0.0867 / 16.63 dB
    against 0.0875 / 16.41; README, *Measured*)."""
    return RefineTrainingConfig(iterations=1500, views_per_subject=4, mirror=True,
                                losses=RefineLossWeights(l1=10.0, adv=0.1, adv_warmup=500))


def test() -> Preset:
    """Tiny sizes for the test suite: 64^2 images, 32^3 volume, 512 + 256 points, 128 rays, batch 2."""
    return Preset(name="test", field=FieldConfig.test(), renderer=VolumeRendererConfig.test(),
                  image_size=64, body_resolution=32, camera=Camera(resolution=64),
                  initial=FieldTrainingConfig(batch_size=2, n_occupancy=512, n_color=256, n_rays=128,
                                              iterations=4),
                  fusion=FieldTrainingConfig(batch_size=2, n_occupancy=512, n_color=256, n_rays=128, iterations=4),
                  refine=RefineConfig.test(), refine_training=RefineTrainingConfig(iterations=4, views_per_subject=2))


def preset(name: PresetName) -> Preset:
    """The preset called ``name``."""
    builders = {"paper": paper, "demo": demo, "test": test}
    if name not in builders:
        raise ValueError(f"preset name must be one of {PRESET_NAMES}, got {name!r}")
    return builders[name]()
