"""A stage checkpoint from a run's training state alone (``refu-ckpt export``).

A training run writes two files at every checkpoint: ``<stage>.safetensors`` (the weights it exports, the
stages carried from ``--from``, meta) and ``<stage>.training.safetensors`` (what ``--resume`` needs). A run
committed part-way through (``checkpoints/*/``) keeps only the second, since the first can be remade from it:
the training state holds the weights, the step and the run's settings record with its preset. This module
remakes the stage: the same tensors as the run's checkpoint at that step (for the refiner its running
average, the weights it exports), the stage's architecture from the recorded preset, checked by building the
module and loading the tensors strictly. The file holds that one stage; ``refu-ckpt merge --take
STAGE=FILE`` puts it into a whole pipeline. Nothing here needs the run's data, cache or ``--from`` file."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from pathlib import Path
from typing import Any

from torch import nn

from refu.checkpoint import (CheckpointError, StageState, build_checked, config_to_dict, load_training_state,
                             provenance, save_checkpoint)
from refu.configs import Preset
from refu.training.state import SETTINGS_KEY

STATE_SUFFIX = ".training.safetensors"

#: Per stage: the models of its training state whose weights the run's checkpoint holds (the first present
#: one; a refine run saved before the running average existed exported its generator), and the module that
#: the preset describes.
STAGES: dict[str, tuple[tuple[str, ...], Callable[[Preset], tuple[Any, Callable[[], nn.Module]]]]] = {}


def _field(stage: str) -> Callable[[Preset], tuple[Any, Callable[[], nn.Module]]]:
    def make(preset: Preset) -> tuple[Any, Callable[[], nn.Module]]:
        from refu.fields import ImplicitField

        config = preset.field_config(stage)
        return config, lambda: ImplicitField(config)
    return make


def _refine(preset: Preset) -> tuple[Any, Callable[[], nn.Module]]:
    from refu.refine.generator import RefineGenerator

    return preset.refine, lambda: RefineGenerator(preset.refine)


def _body(preset: Preset) -> tuple[Any, Callable[[], nn.Module]]:
    from refu.inputs.body_estimator import BodyEstimator

    return preset.body, lambda: BodyEstimator(preset.body)


STAGES.update({"initial": (("initial",), _field("initial")), "fusion": (("fusion",), _field("fusion")),
               "refine": (("generator_ema", "generator"), _refine), "body": (("body",), _body)})


def stage_of(path: Path) -> str:
    """``run/refine.training.safetensors`` -> ``"refine"``; CheckpointError for another name."""
    name = Path(path).name
    stage = name[:-len(STATE_SUFFIX)] if name.endswith(STATE_SUFFIX) else ""
    if stage not in STAGES:
        raise CheckpointError(f"{path}: expected a run's training state, named <stage>{STATE_SUFFIX} with stage "
                              f"one of {', '.join(STAGES)}")
    return stage


def export_training_state(path: str | Path, out: str | Path) -> Path:
    """Write the one-stage checkpoint ``out`` that the run whose training state is ``path`` exported at that
    state's step (see the module docstring); returns ``out``. CheckpointError (one line) for a file that is not
    a training state, a state without a settings record or the stage's weights, or weights that do not fit the
    recorded preset."""
    path = Path(path)
    stage = stage_of(path)
    state = load_training_state(path)
    settings = state.extra.get(SETTINGS_KEY)
    if not isinstance(settings, dict) or not isinstance(settings.get("preset_config"), dict):
        raise CheckpointError(f"{path}: the state holds no settings record with the preset (saved by an older "
                              "version); resume the run for a step to write its checkpoint instead")
    try:
        preset = Preset.from_dict(settings["preset_config"])
    except (TypeError, ValueError, KeyError) as e:
        raise CheckpointError(f"{path}: its recorded preset cannot be read ({e})") from None
    keys, make = STAGES[stage]
    key = next((k for k in keys if k in state.models), None)
    if key is None:
        raise CheckpointError(f"{path}: the state holds no {' or '.join(keys)} weights (it holds "
                              f"{', '.join(state.models) or 'none'})")
    config, factory = make(preset)
    info = {"steps": state.step, "metrics": {}, "exported_from": {"state": str(path), "model": key},
            "recipe": settings.get("recipe"), "warm_start": settings.get("warm_start")}
    weights = StageState(state_dict=dict(state.models[key]), config=config_to_dict(config), info=info)
    build_checked(factory, weights, name=f"{path} ({key})")  # the recorded architecture holds these tensors
    meta = {"preset": preset.name, "preset_config": dataclasses.asdict(preset),
            "provenance": provenance(data=None, steps=state.step, seed=settings.get("seed"),
                                     exported_from=str(path))}
    return save_checkpoint(out, stages={stage: weights}, meta=meta)
