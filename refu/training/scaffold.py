"""Scaffolding every stage's trainer shares, so each trainer holds only what its stage does differently
(the learning-rate schedule is :mod:`refu.training.schedule`):

- **Data order.** :func:`epoch_order`, the global batches of an epoch (the same on every rank; each rank
  takes its share of every batch), and :class:`DataPosition`, where a run is in that order (epoch, batches
  of it consumed), which a training state saves so a resumed run continues with the next batch.
- **Save/resume.** :class:`RunParts` names what a trainer saves and restores (models, optimisers, torch
  generators); :func:`run_meta` is the checkpoint's metadata (the preset's architecture and the provenance;
  each stage's entry records its training recipe as ``info["recipe"]``), :func:`save_run` writes the
  checkpoint and the training state with the run's settings record, :func:`resume_run` reads the state back
  through :mod:`refu.training.state`'s checks and puts the data position back, and :func:`load_init_from`
  reads an ``--from`` checkpoint, refusing one of another preset.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Generic, TypeVar

import numpy as np
import torch
from torch import nn

from refu.checkpoint import (Checkpoint, CheckpointError, StageState, TrainingState, capture_rng, load_checkpoint,
                             load_training_state, provenance, save_checkpoint, save_training_state,
                             training_state_path)
from refu.training.state import SETTINGS_KEY, check_settings, extra_int, plain_settings, restore_state

T = TypeVar("T")


# ---------------------------------------------------------------------------------- data order
def epoch_order(n: int, per_step: int, seed: Sequence[int]) -> list[list[int]]:
    """Global batches of ``per_step`` indices into ``n`` items for one epoch: a permutation drawn from
    ``np.random.default_rng(seed)`` (``seed`` names the run, the epoch and the stage), repeated when one
    batch needs more items than there are; the last incomplete batch is dropped."""
    order = np.random.default_rng(list(seed)).permutation(n)
    reps = max(1, math.ceil(per_step / n))
    order = np.concatenate([order] * reps) if reps > 1 else order
    return [order[i:i + per_step].tolist() for i in range(0, len(order) - per_step + 1, per_step)]


class DataPosition(Generic[T]):
    """A run's place in its data: the epoch and the batches of it consumed. :meth:`next` hands out this
    rank's share of the next global batch of ``order(epoch)``, through ``make(epoch, batches)``, which turns
    this rank's remaining batches of an epoch into an iterator of items (a DataLoader, or the batches
    themselves)."""

    def __init__(self, order: Callable[[int], list[list[int]]], *, rank: int, world: int,
                 make: Callable[[int, list[list[int]]], Iterable[T]]) -> None:
        self.order, self.rank, self.world, self.make = order, rank, world, make
        self.epoch = 0
        self.offset = 0  # batches of the current epoch already consumed
        self._items: Iterator[T] | None = None

    def next(self) -> T:
        """The next batch's item (a new epoch starts when one runs out)."""
        while True:
            if self._items is None:
                mine = [b[self.rank::self.world] for b in self.order(self.epoch)[self.offset:]]
                self._items = iter(self.make(self.epoch, mine))
            try:
                item = next(self._items)
            except StopIteration:
                self._items, self.epoch, self.offset = None, self.epoch + 1, 0
                continue
            self.offset += 1
            return item

    def state(self) -> dict[str, int]:
        """What a training state saves (``extra``)."""
        return {"epoch": self.epoch, "offset": self.offset}

    def restore(self, state: TrainingState) -> None:
        """Continue from the position saved in ``state`` (a damaged one is a CheckpointError)."""
        self.epoch, self.offset, self._items = extra_int(state, "epoch"), extra_int(state, "offset"), None


# --------------------------------------------------------------------------------- save/resume
@dataclass(frozen=True)
class RunParts:
    """What a trainer's training state holds, by name."""

    models: Mapping[str, nn.Module]
    """Modules whose weights are saved and restored."""
    optimizers: Mapping[str, torch.optim.Optimizer]
    """Optimisers whose state is saved and restored."""
    generators: Mapping[str, torch.Generator] = field(default_factory=dict)
    """Torch generators whose states are saved (in ``extra``, under their names) and restored."""
    fallbacks: Mapping[str, str] = field(default_factory=dict)
    """A model missing from an older state -> the saved model that starts it."""


def load_init_from(path: Path, preset_name: str, *, option: str = "--from", stages: Iterable[str] | None = None
                   ) -> Checkpoint:
    """The checkpoint ``path`` given by ``option`` (its ``stages``, default all), refused when it was trained
    for another preset."""
    ckpt = load_checkpoint(path, stages=stages)
    if ckpt.meta.get("preset") != preset_name:
        raise CheckpointError(f"{option} {path} is a {ckpt.meta.get('preset')!r} checkpoint, this run trains the "
                              f"{preset_name!r} preset; pass a checkpoint of the same preset")
    return ckpt


def run_meta(preset: Any, *, data: Path, metrics: Mapping[str, float] | None, steps: int, seed: int) -> dict:
    """A trainer's checkpoint metadata: the preset (name and architecture, ``refu.configs.Preset``) and the
    provenance."""
    return {"preset": preset.name, "preset_config": dataclasses.asdict(preset),
            "provenance": provenance(data=str(data), metrics=metrics or {}, steps=steps, seed=seed)}


def save_run(path: Path, *, stages: Mapping[str, StageState], meta: Mapping[str, Any], step: int,
             parts: RunParts, settings: Any, extra: Mapping[str, Any] | None = None) -> None:
    """Write the checkpoint ``path`` (``stages``, ``meta``) and its training state: ``parts``, the RNG
    states, ``extra`` (e.g. the data position), the generators' states and the run's ``settings`` (its
    settings record, saved as a plain dict)."""
    save_checkpoint(path, stages=stages, meta=meta)
    extra = {**(extra or {}), **{name: g.get_state() for name, g in parts.generators.items()},
             SETTINGS_KEY: plain_settings(settings)}
    save_training_state(training_state_path(path), step=step, optimizers=parts.optimizers, models=parts.models,
                        rng=capture_rng(), extra=extra)


def resume_run(path: Path, *, parts: RunParts, settings: Any, force: bool, legacy_recipe: str,
               position: DataPosition | None = None, map_location: str | torch.device = "cpu") -> TrainingState:
    """Restore ``parts`` and the RNG states from checkpoint ``path``'s training state after checking that
    it was saved with the settings record ``settings`` (unless ``force``; ``legacy_recipe``: where settings
    saved before the architecture/recipe split held this stage's numbers, see
    :func:`~refu.training.state.upgrade_settings`), and continue ``position`` from the saved place; returns
    the state (``step``, ``extra``)."""
    state_path = training_state_path(path)
    if not state_path.is_file():
        raise FileNotFoundError(f"--resume: no training state at {state_path}; start without --resume")
    state = load_training_state(state_path, map_location=map_location)
    check_settings(state, settings, force=force, legacy_recipe=legacy_recipe)
    restore_state(state, models=parts.models, optimizers=parts.optimizers, generators=parts.generators,
                  fallbacks=parts.fallbacks)
    if position is not None:
        position.restore(state)
    return state
