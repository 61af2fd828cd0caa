"""Trainer of the body estimator (``refu.inputs.body_estimator``): framed source view + mask -> Anny body,
supervised per vertex in the source-canonical frame.

Data. :class:`~refu.data.dataset.RefuDataset` samples of the ``refine`` stage (source view and mask, no
points or rays) give the image, the mask, the subject and the source yaw theta. The ground truth comes
from each subject's ``body.json``: the posed, normalised body in the world box, turned into the
canonical frame by ``R_y(-theta)`` (exactly what the dataset does before voxelising V_O), plus its
global rotation turned the same way, its joint rotations (local, so frame-free) and its phenotypes.
The views look like photographs when the recipe's ``appearance`` says so (the demo's:
:meth:`~refu.data.appearance.AppearanceConfig.photo`, shaded and over viser's packaged HDRI photographs,
``SampleConfig.appearance``); the ground truth never depends on it. Rendering costs ~0.1 s a view,
more than a demo training step, so by default ``cache_views`` views per subject (the dataset's own
epoch-0 draws) are rendered once into ``OUT/cache/`` (uint8 safetensors per
subject, atomic, reused by a resumed run) and held in memory; ``cache_views=0`` renders fresh views
every step through a DataLoader instead (GPU-scale runs with many subjects).

Loss. The mean per-vertex Euclidean distance between the predicted and the true posed body (world box
units; logged in cm too), with the global rotation taken in the true yaw sector (teacher forcing),
plus small auxiliary terms: a cross-entropy on the yaw-sector scores, the squared Frobenius distance
of the global rotation and of the joint rotations to the truth (a direct signal early on, when the
vertex loss is flat), an L1 on the phenotypes (small: scale and height trade off in an image) and a
pull of the joint rotations towards rest. The batch of step ``s`` and its colour
jitter come from ``np.random.default_rng([seed, s])``, so a resumed run continues exactly.

A run folder holds ``body.safetensors`` (stage ``body`` with the stages carried from ``init_from``),
``body.training.safetensors`` (weights, Adam, RNG), ``log.csv`` and ``cache/``.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path
from typing import ClassVar, Literal

import numpy as np
import torch
from safetensors import safe_open
from safetensors.torch import save as safetensors_bytes

from refu.body.anny_backend import PHENOTYPES, AnnyBody
from refu.body.model import BodyParams
from refu.checkpoint import StageState, load_into
from refu.configs import Preset, PresetName, preset
from refu.data.appearance import AppearanceConfig
from refu.data.dataset import RefuDataset, sample_config
from refu.data.scans import load_scan, read_body_params
from refu.inputs.body_estimator import STAGE_NAME, BodyEstimator, BodyPrediction, rotation_y, yaw_bin
from refu.serialization import atomic_write
from refu.training.body_config import BodyTrainingConfig
from refu.training.loop import Intervals, run_training
from refu.training.scaffold import RunParts, load_init_from, resume_run, run_meta, save_run
from refu.training.recipes import recipe
from refu.training.state import plain_settings, require_finite_weights

CHECKPOINT_NAME = "body.safetensors"
LOG_FIELDS = ("step", "seconds", "lr", "total", "vertex", "vertex_cm", "yaw", "yaw_accuracy", "rotation", "joints",
              "shape", "prior")
_CACHE_VERSION = 1


@dataclass(frozen=True)
class BodyRunConfig:
    """What one ``refu-train body`` run does."""

    data: Path
    """refu-layout data folder (the ``train`` split is used); every subject needs an Anny body.json."""
    out: Path
    """Run folder."""
    preset: PresetName = "demo"
    """Sizes (image size, camera) and the estimator's architecture (``Preset.body``), and the training
    numbers (``refu.training.recipes.recipe(preset).body``)."""
    steps: int | None = None
    """Optimiser steps in all (None: the preset's)."""
    lr: float | None = None
    """Starting learning rate (None: the preset's)."""
    batch: int | None = None
    """Images per step (None: the preset's)."""
    seed: int = 0
    """Seeds the weights, the cached views and every batch."""
    checkpoint_every: int = 500
    """Steps between checkpoints (and at the end)."""
    log_every: int = 10
    """Steps between rows of log.csv."""
    device: str = "cpu"
    """torch device ("cpu", "cuda", ...)."""
    init_from: Path | None = None
    """A checkpoint of the same preset: its other stages are carried into ours; a ``body`` stage in it
    starts the estimator (fine-tuning)."""
    cache_views: int | None = None
    """Views per subject to cache (None: the preset's; 0: fresh views every step)."""
    workers: int = 0
    """DataLoader processes rendering fresh views (cache_views=0 only)."""
    threads: int | None = None
    """torch CPU threads (None: torch's default). On a 2-core machine shared with other jobs, 2 threads
    ran a demo step ~10x slower than 1 (OpenMP threads waiting on a descheduled peer); pass 1 there."""
    cache_subjects: int = 64
    """Subjects the dataset keeps loaded while rendering."""
    force_resume: bool = False
    """Resume even when the saved run's settings (:meth:`BodyTrainer.settings`) differ from these."""
    appearance: Literal["flat", "photo"] | None = None
    """Training views: flat albedo over white, or photo-like (shaded, over packaged photographs, jittered,
    blurred, JPEG'd, half of them cut out over white as refu-recon frames a photo; refu.data.appearance)
    (None: the preset's; demo: photo)."""

    def training(self) -> BodyTrainingConfig:
        """The preset's training numbers with this run's overrides."""
        base = recipe(self.preset).body
        overrides = {k: v for k, v in (("iterations", self.steps), ("lr", self.lr), ("batch_size", self.batch),
                                       ("cache_views", self.cache_views)) if v is not None}
        if self.appearance is not None:
            overrides["appearance"] = (AppearanceConfig.photo(recomposite=0.5) if self.appearance == "photo"
                                       else AppearanceConfig())
        return replace(base, **overrides)


# ------------------------------------------------------------------------------ ground truth
@dataclass(frozen=True, eq=False)
class BodyTruths:
    """Ground-truth bodies of ``S`` subjects in the WORLD frame of their data (world box units)."""

    vertices: torch.Tensor
    """(S, V, 3) posed, normalised vertices."""
    global_rotation: torch.Tensor
    """(S, 3, 3) global rotation (our axes)."""
    joint_rotations: torch.Tensor
    """(S, J, 3, 3) local-ref rotations of the estimator's joints (identity where not posed)."""
    shape: torch.Tensor
    """(S, 6) phenotypes in ``PHENOTYPES`` order."""

    def canonical(self, subject: torch.Tensor, source_yaw: torch.Tensor) -> BodyTruths:
        """The bodies of ``subject (B,)`` seen from ``source_yaw (B,)`` degrees, in the source-canonical
        frame: vertices and global rotation turned by ``R_y(-source_yaw)``."""
        R = rotation_y(-source_yaw.to(self.vertices))
        return BodyTruths(vertices=self.vertices[subject] @ R.transpose(-1, -2),
                          global_rotation=R @ self.global_rotation[subject],
                          joint_rotations=self.joint_rotations[subject], shape=self.shape[subject])

    def to(self, device: torch.device | str) -> BodyTruths:
        return BodyTruths(*(t.to(device) for t in (self.vertices, self.global_rotation, self.joint_rotations,
                                                    self.shape)))


def subject_body(dataset: RefuDataset, index: int) -> BodyParams:
    """The body parameters of subject ``index`` of ``dataset`` (normalised into its box)."""
    info = dataset.subjects[index]
    # The dataset's own reading (load_scan) composes generic layouts' normalisations; a refu-layout
    # body.json is read alone (no mesh load) unless it leaves the normalisation to meta.json.
    data = read_body_params(info.body_path) if info.layout == "refu" and info.body_path is not None else None
    if data is None or "normalisation" not in data:
        data = load_scan(info, with_body=True).body
    if data is None:
        raise ValueError(f"subject {info.id}: no body parameters")
    params = BodyParams.from_dict(data)
    if params.backend != "anny":
        raise ValueError(f"subject {info.id}: the body estimator learns Anny bodies, its body.json is "
                         f"{params.backend!r}")
    if params.normalisation is None:
        raise ValueError(f"subject {info.id}: body parameters lack the normalisation into the box")
    return params


def body_truths(dataset: RefuDataset, body: AnnyBody, joints: tuple[str, ...]) -> BodyTruths:
    """Ground truth of every subject of ``dataset`` (one Anny forward each)."""
    import roma

    verts, rots, joint_rots, shapes = [], [], [], []
    for i in range(len(dataset.subjects)):
        params = subject_body(dataset, i)
        unknown = set(params.pose) - set(joints)
        if unknown:
            raise ValueError(f"subject {dataset.subjects[i].id} poses bones {sorted(unknown)} that the estimator "
                             f"does not predict (its joints: {joints})")
        verts.append(torch.from_numpy(body.pose(params).vertices).float())
        rots.append(roma.rotvec_to_rotmat(torch.tensor(params.global_rotation, dtype=torch.float64)).float())
        aa = torch.tensor([params.pose.get(j, (0.0, 0.0, 0.0)) for j in joints], dtype=torch.float64)
        joint_rots.append(roma.rotvec_to_rotmat(aa).float())
        shapes.append(torch.tensor([params.shape.get(k, 0.5) for k in PHENOTYPES], dtype=torch.float32))
    return BodyTruths(torch.stack(verts), torch.stack(rots), torch.stack(joint_rots), torch.stack(shapes))


# ------------------------------------------------------------------------------------- losses
def body_losses(prediction: BodyPrediction, truth: BodyTruths, *, body: AnnyBody, config: BodyTrainingConfig,
                cm_per_unit: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
    """Loss terms of one batch against the canonical ``truth`` (:meth:`BodyTruths.canonical`). The geometry
    is taken in the TRUE yaw sector (teacher forcing, :meth:`BodyPrediction.with_yaw_bins`); the sector
    scores learn from a cross-entropy. ``total`` is the weighted sum; ``vertex`` is the mean per-vertex
    distance in box units, ``vertex_cm`` the same in cm (with ``cm_per_unit (B,)``) and ``yaw_accuracy``
    the share of most-likely sectors that are the true one (neither is part of the total)."""
    bins = yaw_bin(truth.global_rotation, prediction.yaw_logits.shape[-1])
    forced = prediction.with_yaw_bins(bins)
    vertices, _, _ = forced.vertices(body)
    if vertices.shape != truth.vertices.shape:
        raise ValueError(f"predicted vertices {tuple(vertices.shape)} and truth {tuple(truth.vertices.shape)} differ")
    distance = (vertices - truth.vertices).norm(dim=-1)  # (B, V)
    eye = torch.eye(3, dtype=vertices.dtype, device=vertices.device)
    terms = {
        "vertex": distance.mean(),
        "yaw": torch.nn.functional.cross_entropy(prediction.yaw_logits, bins),
        "rotation": (forced.global_rotation - truth.global_rotation).square().sum((-1, -2)).mean(),
        "joints": (forced.joint_rotations - truth.joint_rotations).square().sum((-1, -2)).mean(),
        "shape": (forced.shape - truth.shape).abs().mean(),
        "prior": (forced.joint_rotations - eye).square().sum((-1, -2)).mean(),
    }
    terms["total"] = (terms["vertex"] + config.weight_yaw * terms["yaw"] + config.weight_rotation * terms["rotation"]
                      + config.weight_joints * terms["joints"] + config.weight_shape * terms["shape"]
                      + config.weight_prior * terms["prior"])
    terms["yaw_accuracy"] = (prediction.yaw_logits.argmax(-1) == bins).float().mean().detach()
    if cm_per_unit is not None:
        terms["vertex_cm"] = (distance.mean(1) * cm_per_unit.to(distance)).mean().detach()
    return terms


# -------------------------------------------------------------------------------------- views
@dataclass(frozen=True, eq=False)
class ViewSet:
    """Training views held in memory: ``N`` framed source views of the dataset's subjects."""

    images: torch.Tensor
    """(N, 3, H, W) uint8."""
    masks: torch.Tensor
    """(N, 1, H, W) uint8 (0 or 255, anti-aliased edges in between)."""
    subject: torch.Tensor
    """(N,) int64 subject index in the dataset."""
    source_yaw: torch.Tensor
    """(N,) float32 degrees."""
    cm_per_unit: torch.Tensor
    """(N,) float32."""

    def __len__(self) -> int:
        return int(self.subject.shape[0])


def _to_uint8(x: torch.Tensor) -> torch.Tensor:
    return (x.clamp(0, 1) * 255.0).round().to(torch.uint8)


def cached_views(dataset: RefuDataset, views: int, folder: Path, *, progress: bool = True) -> ViewSet:
    """``views`` source views of every subject of ``dataset`` (items ``i * views + k`` of the dataset,
    which must have ``views_per_subject == views``), rendered once into ``folder/<subject>.safetensors``
    and read back from there afterwards."""
    from tqdm import tqdm

    if dataset.views_per_subject != views:
        raise ValueError(f"the dataset has views_per_subject={dataset.views_per_subject}, expected {views}")
    size = dataset.config.image_size
    tag = {"version": _CACHE_VERSION, "views": views, "seed": dataset.seed, "image_size": size,
           "camera": repr(dataset.config.camera), "background": list(dataset.config.background)}
    if not dataset.config.appearance.is_flat:  # flat views keep the tag (and the caches) they always had
        tag["appearance"] = repr(dataset.config.appearance)
    parts = []
    for i in tqdm(range(len(dataset.subjects)), desc="body views", unit="subject", disable=not progress):
        path = folder / f"{dataset.subjects[i].id}.safetensors"
        part = _read_cache(path, tag)
        if part is None:
            samples = [dataset.assemble(i * views + k) for k in range(views)]
            part = {"images": _to_uint8(torch.stack([s.image for s in samples])),
                    "masks": _to_uint8(torch.stack([s.mask for s in samples])),
                    "source_yaw": torch.stack([s.source_yaw for s in samples]),
                    "cm_per_unit": torch.stack([s.cm_per_unit for s in samples])}
            import json

            blob = safetensors_bytes(part, metadata={"refu.body_views": json.dumps(tag)})
            atomic_write(path, lambda tmp, blob=blob: tmp.write_bytes(blob))
        part["subject"] = torch.full((views,), i, dtype=torch.int64)
        parts.append(part)
    return ViewSet(**{k: torch.cat([p[k] for p in parts]) for k in ("images", "masks", "subject", "source_yaw",
                                                                    "cm_per_unit")})


def _read_cache(path: Path, tag: dict) -> dict[str, torch.Tensor] | None:
    import json

    if not path.is_file():
        return None
    try:
        with safe_open(str(path), framework="pt") as f:
            if json.loads((f.metadata() or {}).get("refu.body_views", "null")) != tag:
                return None
            return {k: f.get_tensor(k) for k in ("images", "masks", "source_yaw", "cm_per_unit")}
    except Exception:  # a damaged cache file is rebuilt, never trusted
        return None


def jitter_colours(images: torch.Tensor, masks: torch.Tensor, rng: np.random.Generator, amount: float) -> torch.Tensor:
    """Per-image, per-channel gains in [1 - amount, 1 + amount] on the subject's pixels (mask-weighted)."""
    if amount == 0:
        return images
    gain = torch.from_numpy(rng.uniform(1 - amount, 1 + amount, size=(images.shape[0], 3, 1, 1))).to(images)
    return (images * (1 + masks * (gain - 1))).clamp(0, 1)


# ------------------------------------------------------------------------------------ trainer
@dataclass(frozen=True)
class BodySettings:
    """What decides a body-estimator run's results beyond its step count: saved with its training state,
    compared field by field on resume (``refu.training.state.check_settings``)."""

    preset: PresetName
    """The preset's name (a differing name hides the differences of ``preset_config`` and ``recipe``)."""
    seed: int
    """The run's seed."""
    preset_config: Preset
    """The architecture (the estimator is ``preset_config.body``; sizes and camera of the views)."""
    recipe: BodyTrainingConfig
    """The training numbers, with the recipe's ``iterations`` (``--steps`` extends a run)."""

    ADDED_SINCE: ClassVar[tuple[tuple[str, object], ...]] = (("preset_config.field.target_views", 1),)
    """Settings gained after runs were saved, with their value then (``refu.training.state.fill_added_settings``)."""


class BodyTrainer:
    """Holds the estimator, the body model, the optimiser and the data; ``step()`` runs one step."""

    def __init__(self, run: BodyRunConfig, *, resume: bool = False, progress: bool = False) -> None:
        self.run = run
        self.train_config = run.training()
        self.preset = preset(run.preset)
        self.device = torch.device(run.device)
        self.total_steps = int(self.train_config.iterations)
        torch.manual_seed(run.seed)
        self.model = BodyEstimator(self.preset.body).to(self.device)
        self.body = AnnyBody(verbose=progress)
        self.carried = self._carried_stages()
        self.optimizer = torch.optim.Adam(self.model.parameters(), lr=self.train_config.lr)
        views = self.train_config.cache_views
        config = replace(sample_config(self.preset, "refine"), appearance=self.train_config.appearance)
        self.dataset = RefuDataset(run.data, split="train", config=config, seed=run.seed,
                                   views_per_subject=views or 360, cache_size=run.cache_subjects)
        self.truths = body_truths(self.dataset, self.body, self.model.config.joints).to(self.device)
        self.body.model.to(self.device)  # after the truths: AnnyBody.pose builds its inputs on the CPU
        self.views = cached_views(self.dataset, views, run.out / "cache", progress=progress) if views else None
        self.step_index = 0
        self.rank = 0  # one process (run_training's logging rank)
        self.recent: list[dict[str, float]] = []  # the last steps' terms, for checkpoint_metrics
        if resume:
            self._resume()
        self._loader = None

    # ------------------------------------------------------------------------------- data
    def _indices(self, step: int) -> np.ndarray:
        n = len(self.views) if self.views is not None else len(self.dataset)
        B = self.train_config.batch_size
        return np.random.default_rng([self.run.seed, step]).choice(n, size=B, replace=n < B)

    def batch(self, step: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """Step ``step``'s (images (B, 3, H, W), masks (B, 1, H, W), subject (B,), source_yaw (B,),
        cm_per_unit (B,)), colour-jittered, on the run's device."""
        if self.views is not None:
            idx = torch.from_numpy(self._indices(step))
            v = self.views
            images, masks = v.images[idx].float() / 255.0, v.masks[idx].float() / 255.0
            subject, yaw, cm = v.subject[idx], v.source_yaw[idx], v.cm_per_unit[idx]
        else:
            images, masks, subject, yaw, cm = self._fresh(step)
        images = jitter_colours(images, masks, np.random.default_rng([self.run.seed, step, 1]),
                                self.train_config.colour_jitter)
        return tuple(t.to(self.device) for t in (images, masks, subject, yaw, cm))

    def _fresh(self, step: int):
        from refu.data.dataset import collate

        if self._loader is None or self._loader[0] != step:
            sampler = [self._indices(s).tolist() for s in range(step, self.total_steps)]
            loader = torch.utils.data.DataLoader(self.dataset, batch_sampler=sampler, collate_fn=collate,
                                                 num_workers=self.run.workers)
            self._loader = [step, iter(loader)]
        batch = next(self._loader[1])
        self._loader[0] += 1
        return batch.image, batch.mask, batch.subject_index, batch.source_yaw, batch.cm_per_unit

    # ------------------------------------------------------------------------------- step
    def losses(self, images, masks, subject, yaw, cm) -> dict[str, torch.Tensor]:
        """Loss terms of one batch (differentiable)."""
        truth = self.truths.canonical(subject, yaw)
        return body_losses(self.model(images, masks), truth, body=self.body, config=self.train_config,
                           cm_per_unit=cm)

    def step(self) -> dict[str, float]:
        """One optimiser step; returns the loss terms and the learning rate."""
        lr = self.train_config.lr_at(self.step_index, self.total_steps)
        for group in self.optimizer.param_groups:
            group["lr"] = lr
        self.model.train()
        terms = self.losses(*self.batch(self.step_index))
        self.optimizer.zero_grad(set_to_none=True)
        terms["total"].backward()
        self.optimizer.step()
        self.step_index += 1
        out = {"lr": lr, **{k: float(v.detach()) for k, v in terms.items()}}
        self.recent = (self.recent + [out])[-50:]
        return out

    def checkpoint_metrics(self, terms: dict[str, float]) -> dict[str, float]:
        """What a checkpoint records: the vertex error and the loss averaged over the last (up to) 50
        steps of this process (``terms``, the last step's, are among them)."""
        return {f"{k}_last{len(self.recent)}": round(float(np.mean([r[k] for r in self.recent])), 6)
                for k in ("vertex_cm", "total")}

    def preview(self, path: Path) -> None:
        """No previews for the body stage (``run_training`` never asks: its preview interval is 0)."""

    # -------------------------------------------------------------------------- save/load
    @property
    def checkpoint_path(self) -> Path:
        return self.run.out / CHECKPOINT_NAME

    def _carried_stages(self) -> dict[str, StageState]:
        if self.run.init_from is None:
            return {}
        ckpt = load_init_from(self.run.init_from, self.run.preset)
        if STAGE_NAME in ckpt.stages:
            load_into(self.model, ckpt.stages[STAGE_NAME], name=f"{self.run.init_from} stage '{STAGE_NAME}'")
        return {name: st for name, st in ckpt.stages.items() if name != STAGE_NAME}

    def save(self, metrics: dict[str, float] | None = None) -> None:
        """Write the checkpoint and the training state (both atomic)."""
        metrics = metrics or {}
        require_finite_weights({STAGE_NAME: self.model}, self.step_index)
        info = {"steps": self.step_index, "metrics": metrics, "recipe": self.train_config,
                "init_from": None if self.run.init_from is None else str(self.run.init_from)}
        meta = run_meta(self.preset, data=self.run.data, metrics=metrics, steps=self.step_index, seed=self.run.seed)
        save_run(self.checkpoint_path, stages={**self.carried, STAGE_NAME: StageState.from_module(
                     self.model, config=self.model.config, info=info)}, meta=meta, step=self.step_index,
                 parts=self._parts(), settings=self._saved_settings())

    def _parts(self) -> RunParts:
        return RunParts(models={STAGE_NAME: self.model}, optimizers={STAGE_NAME: self.optimizer})

    def _resume(self) -> None:
        self.step_index = resume_run(self.checkpoint_path, parts=self._parts(), settings=self._saved_settings(),
                                     force=self.run.force_resume, legacy_recipe="training").step

    def settings(self) -> BodySettings:
        """What decides this run's results beyond its step count (compared on resume)."""
        # The recipe's own step count, not this run's: a longer --steps extends a run, it does not change it.
        numbers = replace(self.train_config, iterations=recipe(self.run.preset).body.iterations)
        return BodySettings(preset=self.run.preset, seed=self.run.seed, preset_config=self.preset, recipe=numbers)

    def _saved_settings(self) -> dict:
        """:meth:`settings` as the training state saves and compares them; a flat appearance is left out, so runs
        on flat views save (and resume from) exactly the settings they did before the appearance existed."""
        plain = plain_settings(self.settings())
        if self.train_config.appearance.is_flat:
            del plain["recipe"]["appearance"]
        return plain


def train_body(run: BodyRunConfig, *, resume: bool = False, progress: bool = True) -> Path:
    """Train (or continue) the body estimator; returns ``OUT/body.safetensors``."""
    previous_threads = torch.get_num_threads()
    if run.threads is not None:
        torch.set_num_threads(int(run.threads))  # see BodyRunConfig.threads; restored on return
    try:
        return _train(run, resume=resume, progress=progress)
    finally:
        torch.set_num_threads(previous_threads)


def _train(run: BodyRunConfig, *, resume: bool, progress: bool) -> Path:
    run.out.mkdir(parents=True, exist_ok=True)
    trainer = BodyTrainer(run, resume=resume, progress=progress)
    path = run_training(trainer, out=run.out, resume=resume, progress=progress, desc="body", log_fields=LOG_FIELDS,
                        postfix=("vertex_cm", "total"), every=Intervals(run.log_every, run.checkpoint_every),
                        metrics=trainer.checkpoint_metrics)
    if not path.is_file():
        trainer.save()
    return path
