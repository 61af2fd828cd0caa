"""Trainer of the implicit-field stages: the initial field (paper 3.2) and the fusion field (3.3.2), both
with 3D supervision and the volume-rendering loss.

One step (paper 3.2, 4.1): encode each subject's source image and body volume (and, in the fusion stage,
the ground-truth back view: the paper trains fusion on it and feeds the refined view at inference), query
the occupancy and colour points, volume-render the rays of a random view with alpha as the occupancy,
and take Adam on L_R + L_vol. PIFu-style intermediate supervision: L_R is applied to every hourglass
stack's features, L_vol (which needs a full hierarchical render) to the last stack only. The fusion
stage may start from a checkpoint holding the initial stage (``init_from``): every tensor whose name and
shape agree is copied (the image and volume encoders), the back-view encoder starts as a copy of the
image encoder, and the MLP, whose input and output widths differ, starts fresh.

The 4-view variant (supplementary C.2; ``refu-train fusion --views 4``, a preset whose ``field.target_views``
is 3, :func:`refu.training.target_views.preset_with_views`): the fusion field is conditioned on ground-truth
back, left and right views, rendered as the back view is (:class:`refu.training.target_views.TargetViewDataset`),
with the same losses; the initial stage is the same as the 2-view one. Started ``--from`` a checkpoint that
holds a trained 2-view fusion stage, a 4-view run starts from that field's answers
(:func:`refu.training.target_views.expand_fusion_state`) instead of the initial stage's encoders.

The training numbers are the stage's recipe (``refu.training.recipes``: the preset's, or the run's own
``training``); the checkpoint's entry records them (``info["recipe"]``) and the settings compared on resume
(:class:`FieldSettings`) hold them.

A run folder holds ``<stage>.safetensors`` (the checkpoint: weights, preset architecture, provenance, and the
stages carried over from ``init_from``, so the last stage's file holds the whole model),
``<stage>.training.safetensors`` (weights, optimiser, RNG and data position: what ``--resume`` reads),
``log.csv`` (one row of losses per logged step) and ``previews/`` (source | volume-rendered back view
c' | ground-truth back view). Both safetensors files are written atomically and together, so a
killed run resumes from its last save exactly. Under ``torchrun`` each rank takes its share of every
batch's subjects and gradients are averaged across ranks after each backward, so the weights stay in
sync (gloo on CPU, NCCL on GPUs).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar

import numpy as np
import torch

from refu.checkpoint import StageState
from refu.configs import Preset, PresetName
from refu.data.dataset import RefuDataset, TrainingBatch, collate, sample_config
from refu.data.thuman import ScanOptions
from refu.fields import ImplicitField, Stage
from refu.refine.warp import target_names
from refu.rendering.volume import render_image, render_rays
from refu.training import distributed as dist_utils
from refu.training import loader
from refu.training.precision import MixedPrecision, PrecisionConfig
from refu.training.loop import Intervals, run_training
from refu.training.scaffold import DataPosition, RunParts, epoch_order, load_init_from, resume_run, run_meta, save_run
from refu.training.field_config import FieldTrainingConfig
from refu.training.recipes import recipe
from refu.training.state import require_finite_weights
from refu.training.losses import TERMS, initial_losses
from refu.training.target_views import TargetViewDataset, make_target_loader

VIEWS_PER_SUBJECT = 360
LOG_FIELDS = ("step", "seconds", "total", "occupancy", "color", "color_composited", "volume", "volume_composited")


def checkpoint_name(stage: str) -> str:
    """File name of a stage's checkpoint in its run folder."""
    return f"{stage}.safetensors"


@dataclass(frozen=True)
class FieldRunConfig:
    """What one ``refu-train initial`` or ``refu-train fusion`` run does (the preset holds the model, the
    recipe the training numbers)."""

    data: Path
    """refu-layout data folder (``refu-synth`` output) or scan folder."""
    out: Path
    """Run folder."""
    preset: Preset
    """Architecture and sizes."""
    training: FieldTrainingConfig | None = None
    """Training numbers (None: the stage's in the preset's recipe, ``refu.training.recipes.recipe``)."""
    steps: int | None = None
    """Optimiser steps in all (None: the training numbers' iterations)."""
    volume_loss: bool = True
    """False trains with 3D supervision only (the paper's PaMIR-like baseline)."""
    seed: int = 0
    """Seeds the weights, the data order and every sample."""
    workers: int | None = 0
    """DataLoader worker processes per rank (None: sized to the cores, ``refu.training.loader.default_workers``)."""
    checkpoint_every: int = 200
    """Steps between checkpoints (and at the end)."""
    preview_every: int = 500
    """Steps between preview images (0 = never)."""
    preview_size: int = 96
    """Side of the volume-rendered preview in pixels."""
    log_every: int = 10
    """Steps between rows of log.csv."""
    device: str = "cpu"
    """torch device ("cpu", "cuda", "cuda:1"...); under torchrun each rank takes its local GPU."""
    source_yaws: tuple[int, ...] | None = None
    """Restrict the source views to these yaws (None: any of 360, as the paper); for overfit checks."""
    stage: Stage = "initial"
    """Which field to train."""
    cache_subjects: int | None = 64
    """Subjects (mesh, Embree scene, posed body) each data process keeps loaded; below the number of
    training subjects, random order reloads one almost every step (seconds each). None: as many as half the
    available memory holds (``refu.training.loader.cache_subjects``)."""
    init_from: Path | None = None
    """A checkpoint of the same preset: its stages are carried into this run's checkpoint, and a fusion
    run starts from its initial stage's encoders (see the module docstring)."""
    force_resume: bool = False
    """Resume even when the saved run's settings (:meth:`FieldTrainer.settings`) differ from these."""
    scans: ScanOptions = ScanOptions()
    """How ``data`` is read: layout, split file, SMPL-X fits and model files (THUman2.0)."""
    precision: PrecisionConfig = PrecisionConfig()
    """Mixed precision / TF32 on CUDA (``refu.training.precision``; ignored with a note on the CPU)."""


@dataclass(frozen=True)
class FieldSettings:
    """What decides a field run's results beyond its step count: saved with its training state, compared
    field by field on resume (``refu.training.state.check_settings``)."""

    stage: Stage
    """Which field."""
    preset: PresetName
    """The preset's name (a differing name hides the differences of ``preset_config`` and ``recipe``)."""
    seed: int
    """The run's seed."""
    volume_loss: bool
    """Whether L_vol is on."""
    source_yaws: tuple[int, ...] | None
    """The restricted source yaws, if any."""
    preset_config: Preset
    """The architecture."""
    recipe: FieldTrainingConfig
    """The training numbers."""

    ADDED_SINCE: ClassVar[tuple[tuple[str, object], ...]] = (("preset_config.field.target_views", 1),)
    """Settings gained after runs were saved, with the value those runs trained with (filled into their saved
    settings on resume, ``refu.training.state.fill_added_settings``)."""


class FieldTrainer:
    """Holds the field, the optimiser and the data position; ``step()`` runs one optimiser step."""

    def __init__(self, run: FieldRunConfig, *, resume: bool = False) -> None:
        self.run = run
        self.stage = run.stage
        self.rank, self.world = dist_utils.rank_and_world()
        self.device = dist_utils.device_for_rank(run.device)
        preset = run.preset
        self.train = run.training if run.training is not None else recipe(preset.name).field(run.stage)
        # Loss weights from the recipe (FieldTrainingConfig.weight_<term>); L_vol off for the 3D-only baseline.
        self.weights = {name: 0.0 if name.startswith("volume") and not run.volume_loss
                        else float(getattr(self.train, f"weight_{name}")) for name in TERMS}
        self.total_steps = int(run.steps or self.train.iterations)
        torch.manual_seed(run.seed)  # same initial weights on every rank
        self.field = ImplicitField(preset.field_config(run.stage)).to(self.device)
        self.precision = MixedPrecision.for_device(run.precision, self.device)
        self.carried = self._carried_stages()
        self.initialised_from: tuple[int, int] | None = None  # (tensors copied, tensors in all) from init_from
        two_view = self._two_view_fusion() if run.stage == "fusion" and not resume else None
        if two_view is not None:
            self._init_from_two_view(two_view)
        elif run.stage == "fusion" and "initial" in self.carried and not resume:
            self._init_from_initial(self.carried["initial"])
        self.optimizer = torch.optim.Adam(self.field.parameters(), lr=self.train.lr, betas=self.train.betas)
        samples = sample_config(preset, run.stage, self.train)
        if run.source_yaws is not None:
            samples = dataclasses.replace(samples, source_yaws=tuple(run.source_yaws))
        # Many views per subject make an epoch long, so a DataLoader (and its workers) lives for many steps
        # even on a handful of subjects; every index still draws its own source yaw and samples.
        self.dataset = self._dataset(samples, views_per_subject=VIEWS_PER_SUBJECT, cache_size=run.cache_subjects or 1)
        self.workers = loader.default_workers(self.device, world=self.world) if run.workers is None else run.workers
        if run.cache_subjects is None:  # before any worker copies the dataset
            self.dataset.cache_size = loader.cache_subjects(self.dataset, workers=self.workers)
        self.step_index = 0
        self.position = DataPosition(self._epoch_order, rank=self.rank, world=self.world, make=self._loader)
        # On the field's device: torch.rand(device=cuda) refuses a CPU generator.
        self.render_generator = torch.Generator(device=self.device).manual_seed(run.seed + 7919 * self.rank)
        if resume:
            self._resume()

    # ----------------------------------------------------------------------------------- data
    @property
    def target_views(self) -> int:
        """T, the target views of the fusion field (0 for the initial stage)."""
        return self.field.config.num_targets

    def _dataset(self, samples, **kwargs) -> RefuDataset:
        """The training views; with T > 1 target views, each carrying its ground-truth targets."""
        common = dict(split="train", config=samples, seed=self.run.seed, scans=self.run.scans, **kwargs)
        if self.target_views > 1:
            return TargetViewDataset(self.run.data, targets=target_names(self.target_views), **common)
        return RefuDataset(self.run.data, **common)

    def _epoch_order(self, epoch: int) -> list[list[int]]:
        """Global batches of dataset indices for ``epoch`` (the same on every rank)."""
        return epoch_order(len(self.dataset), self.train.batch_size * self.world, (self.run.seed, epoch))

    def _loader(self, epoch: int, batches: list[list[int]]):
        self.dataset.set_epoch(epoch)
        make = make_target_loader if self.target_views > 1 else loader.make_loader
        return make(self.dataset, batches, workers=self.workers, device=self.device)

    def _next_batch(self) -> TrainingBatch:
        return self.position.next().to(self.device)

    def _encode(self, batch: TrainingBatch):
        if self.target_views > 1:  # (B, T, 3, H, W) and T cameras per subject
            return self.field.encode(batch.image, batch.body_volume, list(batch.source_camera),
                                     back_image=batch.target_images, back_camera=batch.target_cameras)
        if self.stage == "fusion":
            return self.field.encode(batch.image, batch.body_volume, list(batch.source_camera),
                                     back_image=batch.back_image, back_camera=list(batch.back_camera))
        return self.field.encode(batch.image, batch.body_volume, list(batch.source_camera))

    # ------------------------------------------------------------------------------ init_from
    def _carried_stages(self) -> dict[str, StageState]:
        """The stages of ``init_from`` other than the one trained here (checked to be the same preset)."""
        if self.run.init_from is None:
            return {}
        ckpt = load_init_from(self.run.init_from, self.run.preset.name)
        return {name: st for name, st in ckpt.stages.items() if name != self.stage}

    def _two_view_fusion(self) -> StageState | None:
        """A 4-view run's ``init_from`` 2-view fusion stage (the source of its start), else None."""
        if self.run.init_from is None or self.target_views <= 1:
            return None
        stage = load_init_from(self.run.init_from, self.run.preset.name).stages.get("fusion")
        if stage is None or int(stage.config.get("target_views", 1)) != 1:
            return None
        return stage

    def _init_from_two_view(self, fusion: StageState) -> None:
        """Start from the 2-view fusion field's weights, expanded to answer as it does (module docstring)."""
        from refu.training.target_views import expand_fusion_state

        config = self.field.config
        state = expand_fusion_state(fusion.state_dict, dataclasses.replace(config, target_views=1), config)
        self.field.load_state_dict(state)
        self.initialised_from = (len(state), len(self.field.state_dict()))

    def _init_from_initial(self, initial: StageState) -> None:
        """Copy the initial stage's tensors that fit (encoders); the back encoder starts as the image encoder."""
        given = dict(initial.state_dict)
        given.update({"back_image_encoder." + k[len("image_encoder."):]: v for k, v in initial.state_dict.items()
                      if k.startswith("image_encoder.")})
        own = self.field.state_dict()
        fits = {k: v for k, v in given.items() if k in own and own[k].shape == v.shape}
        self.field.load_state_dict(fits, strict=False)
        self.initialised_from = (len(fits), len(own))

    # ----------------------------------------------------------------------------------- step
    def step(self, *, lr: float | None = None) -> dict[str, float]:
        """One optimiser step; returns the loss terms (this rank's values). ``lr`` overrides the preset's
        schedule for this step (time-budgeted runs such as the overfit benchmark)."""
        batch = self._next_batch()
        for group in self.optimizer.param_groups:
            group["lr"] = self.train.lr_at(self.step_index, self.total_steps) if lr is None else lr
        self.field.train()
        with self.precision.autocast():
            condition = self._encode(batch)
            terms_per_stack = []
            for stack in range(condition.num_stacks):
                occ = self.field.query(condition, batch.occ_points, stack=stack)
                col = self.field.query(condition, batch.color_points, stack=stack)
                last = stack == condition.num_stacks - 1
                rendered = None
                if last and self.weights["volume"] + self.weights["volume_composited"] > 0:
                    rays = render_rays(self.field.query_fn(condition, stack=stack), batch.ray_origins,
                                       batch.ray_directions, batch.ray_near, batch.ray_far,
                                       config=self.run.preset.renderer, generator=self.render_generator,
                                       values=("rgb", "rgb_composited"))
                    rendered = dict(rays.values)
                terms_per_stack.append(initial_losses(occ, batch.occ_alpha, col, batch.color_rgb, rendered,
                                                      batch.ray_rgb, self.weights))
            loss = sum(t["total"] for t in terms_per_stack)
        self.optimizer.zero_grad(set_to_none=True)
        self.precision.backward(loss)  # scaled under fp16
        dist_utils.average_gradients(self.field)
        self.precision.step(self.optimizer)
        self.precision.update()
        self.step_index += 1
        last_terms = terms_per_stack[-1]
        return {k: float(v.detach()) for k, v in last_terms.items()}

    # ------------------------------------------------------------------------------ save/load
    @property
    def checkpoint_path(self) -> Path:
        return self.run.out / checkpoint_name(self.stage)

    def save(self, metrics: dict[str, float] | None = None) -> None:
        """Write the checkpoint and the training state (rank 0 only; atomic), after checking that every
        rank holds the same weights."""
        dist_utils.assert_in_sync(self.field)
        require_finite_weights({self.stage: self.field}, self.step_index)
        if self.rank != 0:
            return
        info = {"steps": self.step_index, "volume_loss": self.run.volume_loss, "metrics": metrics or {},
                "body_model": self.dataset.conditioning, "precision": self.precision.describe(),
                "init_from": None if self.run.init_from is None else str(self.run.init_from), "recipe": self.train}
        meta = run_meta(self.run.preset, data=self.run.data, metrics=metrics, steps=self.step_index,
                        seed=self.run.seed)
        save_run(self.checkpoint_path, stages={**self.carried, self.stage: StageState.from_module(
                     self.field, config=self.field.config, info=info)}, meta=meta, step=self.step_index,
                 parts=self._parts(), settings=self.settings(), extra=self.position.state())

    def _parts(self) -> RunParts:
        return RunParts(models={self.stage: self.field}, optimizers={self.stage: self.optimizer},
                        generators={"render_generator": self.render_generator})

    def _resume(self) -> None:
        self.step_index = resume_run(self.checkpoint_path, parts=self._parts(), settings=self.settings(),
                                     force=self.run.force_resume, legacy_recipe=self.stage, position=self.position,
                                     map_location=self.device).step

    def settings(self) -> FieldSettings:
        """What decides this run's results beyond its step count (compared on resume)."""
        return FieldSettings(stage=self.stage, preset=self.run.preset.name, seed=self.run.seed,
                             volume_loss=self.run.volume_loss, source_yaws=self.run.source_yaws,
                             preset_config=self.run.preset, recipe=self.train)

    # ------------------------------------------------------------------------------- previews
    @torch.no_grad()
    def preview(self, path: Path) -> None:
        """Save source | volume-rendered back view (c') | ground-truth back view of the first subject."""
        import cv2

        from refu.training.target_views import collate_targets

        cfg = dataclasses.replace(sample_config(self.run.preset, "fusion", self.train), source_yaws=(0,))
        sample = self._dataset(cfg).assemble(0)
        self.field.train(False)
        cond = self._encode((collate_targets if self.target_views > 1 else collate)([sample]).to(self.device))
        back = render_image(self.field.query_fn(cond), sample.back_camera.with_resolution(self.run.preview_size),
                            config=self.run.preset.renderer.deterministic(), values=("rgb_composited",))
        size = self.run.preview_size
        as_img = lambda t: cv2.resize((t.permute(1, 2, 0).clamp(0, 1).cpu().numpy() * 255).astype(np.uint8),  # noqa: E731
                                      (size, size), interpolation=cv2.INTER_AREA)
        strip = np.concatenate([as_img(sample.image), as_img(back.values["rgb_composited"]),
                                as_img(sample.back_image)], axis=1)
        path.parent.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(path), cv2.cvtColor(strip, cv2.COLOR_RGB2BGR))
        self.field.train()


def train_field(run: FieldRunConfig, *, resume: bool = False, progress: bool = True) -> Path:
    """Train (or continue) the run's field stage; returns the checkpoint path."""
    dist_utils.init_if_launched()
    trainer = FieldTrainer(run, resume=resume)
    if trainer.rank == 0 and progress:
        for note in trainer.precision.notes:
            print(f"refu-train {run.stage}: {note}", flush=True)
        print(f"refu-train {run.stage}: {trainer.workers} data workers, {trainer.dataset.cache_size} subjects cached "
              f"per data process, {trainer.precision.describe()}, bodies: {trainer.dataset.conditioning}", flush=True)
    return run_training(trainer, out=run.out, resume=resume, progress=progress, desc=run.stage, log_fields=LOG_FIELDS,
                        postfix=("total", "occupancy", "volume"),
                        every=Intervals(run.log_every, run.checkpoint_every, run.preview_every))
