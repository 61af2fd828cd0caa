"""Presets ``paper``, ``demo`` and ``test``: the architecture of every stage as one plain typed value, the one a
checkpoint stores (``meta["preset_config"]``) and inference reads: the implicit field, the volume renderer,
input sizes, the camera template, the refinement generator and discriminator, and the body estimator. How each
stage is *trained* (batch, steps, learning rates, loss weights) is not here: those are the training recipes
beside the trainers, one table of them per preset name in ``refu.training.recipes``.

``paper`` is the paper's setting (section 4.1, supplementary A.1): 512^2 images, the PIFu hourglass
(256 x 128^2 features), PaMIR's volume encoder (128^3 -> 32 x 32^3), MLP (1024, 512, 256, 128), 48 samples
per ray. ``demo`` is sized to train on a 2-core CPU: 256^2 images, one 64-channel hourglass stack
(64 x 64^2), 64^3 -> 16 x 16^3, MLP (256, 128, 64, 32), 32 samples per ray. ``test`` is tiny (64^2 images,
32^3 volume) for the test suite. The camera template is the data side's default: perspective, 10 units
from the origin, half-extent 1 (the image spans the box on the plane through the origin).

Measured on this 2-core CPU (float32, one subject, model only: no data loading, which shares the cores):
``demo`` encodes in 0.07 s, answers ~200k points/s under ``no_grad`` and takes 0.79 s per training step
(encode, 5000 + 5000 points, 1000 rays x 32 samples, backward and Adam), so the demo recipe's 3000 initial
iterations take ~40 min plus data loading (1.0-1.5 s a step in practice). ``paper`` encodes in 3.2 s, answers ~24k points/s and takes ~30 s per
single-subject step (~90 s at batch 3): it is a GPU setting.

Presets round-trip through ``dataclasses.asdict`` (and JSON): :meth:`Preset.from_dict` rebuilds one,
so a checkpoint stores ``asdict(preset)`` and loads it without pickling. Checkpoints written before the
split (the bundled ``assets/demo.safetensors`` among them) store a flat preset that also held the training
numbers (``initial``, ``fusion``, ``refine_training``) and no body estimator: :meth:`Preset.from_dict` drops
those keys (:data:`LEGACY_TRAINING_KEYS`) and leaves ``body`` None (their body stage records its own).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Literal

from refu.cameras import Camera
from refu.fields import FieldConfig, Stage
from refu.inputs.body_estimator import BodyEstimatorConfig
from refu.refine.generator import RefineConfig
from refu.rendering.volume import VolumeRendererConfig
from refu.serialization import config_from_dict

PresetName = Literal["paper", "demo", "test"]
PRESET_NAMES: tuple[PresetName, ...] = ("paper", "demo", "test")
MAX_IMAGE_SIZE = 2048
"""Largest source-image side a preset may ask for (the paper's is 512)."""
MAX_BODY_RESOLUTION = 512
"""Largest body-volume side a preset may ask for (the paper's is 128)."""
MAX_RAY_SAMPLES = 1024
"""Most samples per ray (coarse + fine) a preset's renderer may take (the paper's 48)."""
LEGACY_TRAINING_KEYS = ("initial", "fusion", "refine_training")
"""Keys of the training numbers that presets held before the architecture/recipe split: checkpoints of
that time store them in ``preset_config``; :meth:`Preset.from_dict` drops them (the numbers that trained a
stage are its provenance, not its architecture)."""


@dataclass(frozen=True)
class Preset:
    """Every stage's architecture for one named setting."""

    name: PresetName
    """Which preset this is (recorded with checkpoints; it also names the training recipe)."""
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
    refine: RefineConfig = RefineConfig()
    """The refinement generator and discriminator (paper 3.3.1, Table A)."""
    body: BodyEstimatorConfig | None = None
    """The body estimator (``refu.inputs.body_estimator``); None in presets read from checkpoints written
    before presets held it, whose ``body`` stage records its own."""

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
        if self.body is not None and self.body.image_size != self.image_size:
            raise ValueError(f"body.image_size {self.body.image_size} must equal image_size {self.image_size} (the "
                             "estimator reads the framed source view)")

    def field_config(self, stage: Stage = "initial") -> FieldConfig:
        """The field of ``stage``: the initial one, or the same architecture as the fusion field."""
        return self.field.with_stage(stage)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> Preset:
        """Inverse of ``dataclasses.asdict`` (lists from JSON become tuples); unknown keys are errors, except
        the training numbers of a preset stored before the architecture/recipe split
        (:data:`LEGACY_TRAINING_KEYS`), which are dropped."""
        return config_from_dict(cls, {k: v for k, v in data.items() if k not in LEGACY_TRAINING_KEYS})


def paper() -> Preset:
    """The paper's setting (section 4.1, supplementary A.1)."""
    return Preset(name="paper", field=FieldConfig.paper(), renderer=VolumeRendererConfig.paper(),
                  image_size=512, body_resolution=128, camera=Camera(resolution=512),
                  refine=RefineConfig.paper(), body=BodyEstimatorConfig.paper())


def demo() -> Preset:
    """Trains on a 2-core CPU: the nets' demo sizes (256^2 images, 64^3 body volume)."""
    return Preset(name="demo", field=FieldConfig.demo(), renderer=VolumeRendererConfig.demo(),
                  image_size=256, body_resolution=64, camera=Camera(resolution=256),
                  refine=RefineConfig.demo(), body=BodyEstimatorConfig.demo())


def test() -> Preset:
    """Tiny sizes for the test suite: 64^2 images, 32^3 volume."""
    return Preset(name="test", field=FieldConfig.test(), renderer=VolumeRendererConfig.test(),
                  image_size=64, body_resolution=32, camera=Camera(resolution=64),
                  refine=RefineConfig.test(), body=BodyEstimatorConfig.test())


def preset(name: PresetName) -> Preset:
    """The preset called ``name``."""
    builders = {"paper": paper, "demo": demo, "test": test}
    if name not in builders:
        raise ValueError(f"preset name must be one of {PRESET_NAMES}, got {name!r}")
    return builders[name]()
