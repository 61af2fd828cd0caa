"""Training recipes: how each stage of a preset is trained, one table per preset name (:func:`recipe`).

A preset (``refu.configs``) is the architecture, which a checkpoint stores and inference reads; a
:class:`Recipe` is the training numbers of every stage (batch, steps, learning rates, loss weights), which
only the trainers read. Each stage's numbers are defined, with the reasons for their values, beside its
trainer: :func:`~refu.training.field_config.field_training` (initial and fusion),
:func:`~refu.training.refine_config.refine_training` and :func:`~refu.training.body_config.body_training`.
A trained stage records its recipe in its checkpoint entry (``info["recipe"]``, provenance) and in its
training state's settings (compared on resume). (``refu.training.recipe`` is another thing: the
``refu-train all`` pipeline that runs every stage of a recipe in order.)
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from refu.configs import PresetName
from refu.serialization import config_from_dict
from refu.training.body_config import BodyTrainingConfig, body_training
from refu.training.field_config import FieldStage, FieldTrainingConfig, field_training
from refu.training.refine_config import RefineTrainingConfig, refine_training


@dataclass(frozen=True)
class Recipe:
    """The training numbers of every stage of one preset."""

    name: PresetName
    """The preset these numbers train."""
    initial: FieldTrainingConfig
    """Initial stage (paper 3.2, 4.1)."""
    fusion: FieldTrainingConfig
    """Fusion stage (paper 3.3.2: as the initial stage, batch 2)."""
    refine: RefineTrainingConfig
    """Refinement stage (paper 3.3.1, 4.1)."""
    body: BodyTrainingConfig
    """Body estimator (ours)."""

    def field(self, stage: FieldStage) -> FieldTrainingConfig:
        """The numbers of field stage ``stage`` (``initial`` or ``fusion``)."""
        if stage not in ("initial", "fusion"):
            raise ValueError(f"stage must be 'initial' or 'fusion', got {stage!r}")
        return self.initial if stage == "initial" else self.fusion

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> Recipe:
        """Inverse of ``dataclasses.asdict`` (lists from JSON become tuples); unknown keys are errors."""
        return config_from_dict(cls, data)


def recipe(name: PresetName) -> Recipe:
    """The training recipe of preset ``name``."""
    return Recipe(name=name, initial=field_training(name, "initial"), fusion=field_training(name, "fusion"),
                  refine=refine_training(name), body=body_training(name))
