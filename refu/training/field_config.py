"""Training numbers of the implicit-field stages (paper 4.1), beside their trainer (``refu.training.field``),
with their values per preset name (:func:`field_training`; ``refu.training.recipes`` gathers every stage's).

``paper``: batch 3 (initial) and 2 (fusion), 5000 + 5000 points, 1000 rays, Adam 2e-4 (0.9, 0.999), 200k
iterations. The paper gives no loss weights; every term of L_R and L_vol is weighted 1.0 here. ``demo``
trains the initial stage on a 2-core CPU in about an hour: batch 1 and the paper's point and ray counts,
3000 initial and 3000 fusion iterations (the fusion encoders start from the initial stage's; the whole demo
recipe, ``refu-train all``, then takes about four hours here). The fusion stage had 800 until issue 16: its
fused mesh was worse than the initial one (6 held-out subjects x 4 views, 256^3: Chamfer 0.97 vs 0.87 cm);
trained as long as the initial stage it is better (0.84 cm; README, *Measured*). With 60x fewer steps than the
paper the demo takes a 10x higher learning rate (2e-3) annealed along a cosine to 1e-4 (the paper keeps 2e-4
constant): in 5-minute overfit trials a constant 2e-4 to 1e-3 left the occupancy clearly short of a cosine-annealed 5e-3.
``test``: batch 2, 512 + 256 points, 128 rays, 4 iterations, for the test suite.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Literal

from refu.training.schedule import cosine_lr

FieldStage = Literal["initial", "fusion"]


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


def field_training(name: str, stage: FieldStage) -> FieldTrainingConfig:
    """The training numbers of field stage ``stage`` in preset ``name`` (module docstring)."""
    if stage not in ("initial", "fusion"):
        raise ValueError(f"stage must be 'initial' or 'fusion', got {stage!r}")
    if name == "paper":
        return FieldTrainingConfig(batch_size=3 if stage == "initial" else 2)
    if name == "demo":
        return FieldTrainingConfig(batch_size=1, iterations=3000, lr=2e-3,
                                   lr_schedule="cosine", lr_final=0.05)
    if name == "test":
        return FieldTrainingConfig(batch_size=2, n_occupancy=512, n_color=256, n_rays=128, iterations=4)
    raise ValueError(f"preset name must be one of ('paper', 'demo', 'test'), got {name!r}")
