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

The stages' training numbers are defined beside their trainers (``refu.training.field_config``,
``refu.training.refine_config``, ``refu.training.body_config``); a preset picks their values.

Presets round-trip through ``dataclasses.asdict`` (and JSON): :meth:`Preset.from_dict` rebuilds one,
so a checkpoint stores ``asdict(preset)`` and loads it without pickling.
"""

from __future__ import annotations

import dataclasses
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
from refu.training.field_config import FieldTrainingConfig
from refu.training.refine_config import RefineLossWeights, RefineTrainingConfig

PresetName = Literal["paper", "demo", "test"]
PRESET_NAMES: tuple[PresetName, ...] = ("paper", "demo", "test")
MAX_IMAGE_SIZE = 2048
"""Largest source-image side a preset may ask for (the paper's is 512)."""
MAX_BODY_RESOLUTION = 512
"""Largest body-volume side a preset may ask for (the paper's is 128)."""
MAX_RAY_SAMPLES = 1024
"""Most samples per ray (coarse + fine) a preset's renderer may take (the paper's 48)."""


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
