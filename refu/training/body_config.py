"""Training numbers of the body estimator, beside its trainer (``refu.training.body``), with their values per
preset name (:func:`body_training`; ``refu.training.recipes`` gathers every stage's). The estimator's
architecture is the preset's (``refu.configs.Preset.body``)."""

from __future__ import annotations

from dataclasses import dataclass

from refu.configs import PRESET_NAMES, PresetName
from refu.data.appearance import AppearanceConfig
from refu.training.schedule import cosine_lr


@dataclass(frozen=True)
class BodyTrainingConfig:
    """Training numbers of the body estimator per preset."""

    batch_size: int = 32
    """Images per step."""
    lr: float = 5e-4
    """Adam learning rate at the start of the cosine schedule."""
    lr_final: float = 0.05
    """Final learning rate as a fraction of ``lr``."""
    iterations: int = 100_000
    """Optimiser steps."""
    cache_views: int = 0
    """Views per subject rendered once and cached (0: fresh views every step)."""
    weight_yaw: float = 0.1
    """Cross-entropy of the yaw-sector scores."""
    weight_rotation: float = 0.1
    """Squared Frobenius distance of the global rotation (in the true sector) to the truth."""
    weight_joints: float = 0.1
    """Mean squared Frobenius distance of the joint rotations to the truth."""
    weight_shape: float = 0.01
    """L1 on the phenotypes."""
    weight_prior: float = 1e-3
    """Mean squared Frobenius distance of the joint rotations to rest."""
    colour_jitter: float = 0.15
    """Per-channel gain in [1 - j, 1 + j] on the subject's pixels (textures vary more than 39 subjects show)."""
    appearance: AppearanceConfig = AppearanceConfig()
    """Appearance of the training views (``refu.data.appearance``): flat albedo over white (the default), or
    photo-like (shaded, over viser's packaged HDRI photographs, jittered, blurred, JPEG'd), since the estimator
    meets photographs: over photo backgrounds its error was 33.8 cm against 21.7 cm over white (issue 15)."""

    def __post_init__(self) -> None:
        for name in ("batch_size", "iterations"):
            if int(getattr(self, name)) != getattr(self, name) or getattr(self, name) < 1:
                raise ValueError(f"{name} must be a positive integer, got {getattr(self, name)!r}")
        if int(self.cache_views) != self.cache_views or self.cache_views < 0:
            raise ValueError(f"cache_views must be a non-negative integer, got {self.cache_views!r}")
        if not self.lr > 0 or not 0 < self.lr_final <= 1:
            raise ValueError(f"lr must be positive and lr_final in (0, 1], got {self.lr}, {self.lr_final}")
        if min(self.weight_yaw, self.weight_rotation, self.weight_joints, self.weight_shape, self.weight_prior) < 0:
            raise ValueError("loss weights must be non-negative")
        if not 0 <= self.colour_jitter < 1:
            raise ValueError(f"colour_jitter must be in [0, 1), got {self.colour_jitter}")
        if not isinstance(self.appearance, AppearanceConfig):
            raise TypeError(f"appearance must be an AppearanceConfig, got {type(self.appearance).__name__}")

    def lr_at(self, step: int, total: int) -> float:
        """Cosine from ``lr`` to ``lr * lr_final`` over ``total`` steps."""
        return cosine_lr(self.lr, self.lr_final, step, total)


def body_training(name: PresetName) -> BodyTrainingConfig:
    """The body estimator's training numbers in preset ``name`` (its architecture is the preset's ``body``,
    ``refu.configs``). paper: GPU, fresh views, batch 32; demo: 2500 steps of 8 on 16 cached views per
    subject (measured on 39 subjects of a busy 2-core machine, one thread: ~10 min of rendering, 22 min of
    training, 19 cm mean / 16 cm median held-out error, on flat views), now on photo-like views
    (:meth:`AppearanceConfig.photo`, issue 15; half of them cut out over white through an imperfect mask, as
    ``refu-recon`` frames a photo, the other half with the photograph's backdrop in view, as a framed tensor or
    an evaluation render arrives); test: a few steps on flat views."""
    if name == "paper":
        return BodyTrainingConfig()
    if name == "demo":
        return BodyTrainingConfig(batch_size=8, lr=1e-3, iterations=2500, cache_views=16,
                                  appearance=AppearanceConfig.photo(recomposite=0.5))
    if name == "test":
        return BodyTrainingConfig(batch_size=2, lr=1e-3, iterations=4, cache_views=2)
    raise ValueError(f"preset name must be one of {PRESET_NAMES}, got {name!r}")
