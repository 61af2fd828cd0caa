"""Trainer of the refinement stage (paper 3.3.1, 4.1): the spatially modulated StyleGAN2 generator and its
conditional discriminator, on coarse back views rendered by a trained, frozen initial field.

Inputs. For every training subject, ``views_per_subject`` source views (the dataset's epoch-0 draws)
give the source image, the ground-truth back view and its mask; the initial field (from ``init_from``)
renders the coarse back view I'_trg, the warp f and the rendered mask from each, once, into ``cache/``
(one safetensors file per view, float16, written atomically, so an interrupted build resumes). Caching
is faster than rendering each step by the full render time (demo: ~2 s a view with footprint skipping,
against a ~1 s training step), and exact, since the initial field does not change while the refiner
trains; the cost is that the refiner sees ``views_per_subject`` source yaws per subject, not 360.
Two renderers (``cache_renderer``, recorded in the cache's manifest and the run's settings, so a cache is
never reused by the other): ``guided``, as inference renders its back view: per view the initial
field's coarse-to-fine occupancy grid at 128^3 guides a render of the whole view
(:mod:`refu.rendering.guided`), so the refiner trains on the coarse views it will be given, floaters
included; ``exact`` (the default, what the bundled refiner trained on), the exact volume renderer on the
ground-truth back mask dilated by ``footprint_dilation`` pixels (floaters further out are not in the training
inputs). Demo preset, 8 views,
1 thread (``benchmarks/bench_refine_cache.py``): exact 5.04 s/view, guided 2.11 s/view (2.39x); guided vs
exact coarse view 36.8 dB PSNR (min 35.2), rendered masks IoU >= 0.987.

Target views (``targets``): ``back`` (the default, the paper's) trains on back views only; ``back+sides``
draws each cached view's target among the back, left and right views (source yaw + 180, + 90, + 270;
:class:`refu.training.target_views.TargetViewDataset` with ``draw=True``), so the one generator that the
4-view variant runs on every target view learns side views too. The generator is not told which view it
refines (as at inference): the coarse view and the warp say what it sees. The choice is in the cache's
manifest (only when not ``back``, so older caches stay valid) and in the run's settings.

Training subjects. ``data``'s training split, plus that of every ``extra_data`` folder (the recipe adds
``DATA/refine``, 80 subjects of another seed). The initial stage trained on ``data``'s subjects and renders
their coarse back views better than anyone else's (demo: cached L1 0.078 against 0.088 on held-out
subjects), so a refiner that only sees those learns corrections for errors smaller than the ones it meets
at test time; subjects the initial stage never saw give coarse views with its test-time errors (our
addition for small data sets; the paper trains every stage on THUman2.0's training scans).

Exported weights. The checkpoint's ``refine`` stage holds a running average of the generator's weights,
as StyleGAN2 evaluates and ships G_ema (half-life ``ema_half_life`` images, capped by StyleGAN2-ADA's
ramp-up at ``ema_rampup`` of the images seen); the training state keeps the trained weights beside it.

One step: the discriminator on the ground-truth back view (real) and the generator's refined view
(fake), both composited over the background with the ground-truth target mask M_trg (the paper uses the
ground-truth mask in training and the rendered one at inference) and conditioned on I'_trg, with lazy R1
every ``r1_every`` steps; then the generator on eq. 11 (non-saturating loss through D, masked L1, and
the VGG perceptual loss when ``vgg_weights`` is given: without them the term is off, the run says so and
the checkpoint records it) plus pix2pixHD's feature matching through the same frozen D at weight
``feature_match`` (computed and logged as ``fm`` at any weight; the real branch's features without
autograd). Adam as the paper: lr 2e-3 * ratio, betas (0, 0.99 ** ratio), ratio 4/5
for G and 16/17 for D.

A run folder holds ``refine.safetensors`` (the generator as stage ``refine`` with the stages carried
from ``init_from``), ``refine.training.safetensors`` (both networks, both optimisers, RNG and data
position), ``log.csv``, ``previews/`` (source | coarse | refined | ground truth) and ``cache/``.
Under ``torchrun`` each rank renders its share of the cache and takes its share of every batch;
gradients are averaged across ranks.
"""

from __future__ import annotations

import copy
import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar

import numpy as np
import torch

from refu.checkpoint import CheckpointError, StageState, load_into
from refu.configs import Preset, PresetName
from refu.data.dataset import RefuDataset, sample_config
from refu.data.thuman import ScanOptions
from refu.fields import ImplicitField
from refu.nets.discriminator import Discriminator
from refu.refine.generator import RefineConfig, RefineGenerator
from refu.training import distributed as dist_utils
from refu.training.loop import Intervals, run_training
from refu.training.precision import MixedPrecision, PrecisionConfig
from refu.training.refine_data import (BackViewCache, CacheRenderer, ConcatViews, RefineInputs, RefineTargets,
                                      mirror_views, render_inputs)
from refu.training.target_views import TargetViewDataset
from refu.training.scaffold import DataPosition, RunParts, epoch_order, load_init_from, resume_run, run_meta, save_run
from refu.training.recipes import recipe
from refu.training.refine_config import RefineTrainingConfig
from refu.training.state import require_finite_weights
from refu.training.refine_losses import (discriminator_adv_loss, feature_matching_loss, generator_adv_loss,
                                         generator_total, masked_l1, masked_l2, perceptual_loss_from,
                                         r1_penalty)

CHECKPOINT_NAME = "refine.safetensors"
LOG_FIELDS = ("step", "seconds", "g_total", "l1", "vgg", "adv", "d_adv", "r1", "fm", "l2")
"""log.csv's columns (``fm`` and ``l2`` last: a run logged before them resumes with its older columns in place)."""


@dataclass(frozen=True)
class RefineRunConfig:
    """What one ``refu-train refine`` run does."""

    data: Path
    """refu-layout data folder (the training split is used)."""
    out: Path
    """Run folder."""
    preset: Preset
    """Architecture (``preset.refine``; the initial field of ``init_from`` is ``preset.field``)."""
    init_from: Path
    """Checkpoint holding the trained initial stage (same preset); its stages are carried into ours."""
    warm_start: Path | None = None
    """Checkpoint whose refinement stage (same preset and architecture) starts the generator and its running
    average, instead of the seed's initialisation (None). The optimisers and the discriminator start afresh.
    For going on from a trained refiner on other or more data (issue 16: the bundled refiner continued on 3x
    the subjects); the starting weights' digest is part of the run's settings."""
    extra_data: tuple[Path, ...] = ()
    """More refu-layout folders whose training split joins ``data``'s (module docstring: subjects the initial
    stage never saw give coarse views with its test-time errors)."""
    training: RefineTrainingConfig | None = None
    """Training numbers (None: the preset's recipe's, ``refu.training.recipes.recipe(name).refine``)."""
    steps: int | None = None
    """Steps in all (None: the training numbers' ``iterations``)."""
    vgg_weights: Path | None = None
    """torchvision VGG19 state dict for the perceptual loss (None: the term is off)."""
    seed: int = 0
    """Seeds the weights, the data order, the cached views and the noise."""
    views_per_subject: int | None = None
    """Cached source views per subject (None: the training numbers' ``views_per_subject``)."""
    footprint_dilation: int = 6
    """Pixels the ground-truth back mask is dilated by to choose the rays the exact cache renderer renders."""
    cache_renderer: CacheRenderer = "exact"
    """How the cached coarse views are rendered (:data:`refu.training.refine_data.CacheRenderer`): ``exact``
    (the default: the exact renderer on the dilated ground-truth mask, what the bundled refiner and the runs
    before this option trained on, so their caches and resumes stay valid), or ``guided`` as inference renders
    them (the initial field's 128^3 occupancy grid guides the render; 2.4x faster on demo views, measured by
    ``benchmarks/bench_refine_cache.py``; on the test preset's tiny views the 128^3 grid costs more than it
    saves)."""
    targets: RefineTargets = "back"
    """Target views of the cached training views (:data:`refu.training.refine_data.RefineTargets`): ``back``
    (the default: the back view, as the paper and every run before this option) or ``back+sides`` (each view's
    target drawn among back, left and right, for the 4-view variant's side views)."""
    cache_workers: int = 1
    """Processes that render the missing cached views (1: this one). More: that many spawned processes
    each render every N-th missing view (disjoint shares, each file written atomically) with this
    process's threads split among them; not under torchrun, where each rank renders its own share. Pays only
    with idle cores: on this 2-core machine under a background load (8 demo views, guided, 1 thread each)
    1 process took 2.10 s/view and 2 processes 3.82 s/view, their start-up included."""
    checkpoint_every: int = 200
    """Steps between checkpoints (and at the end)."""
    preview_every: int = 250
    """Steps between preview images (0 = never)."""
    log_every: int = 10
    """Steps between rows of log.csv."""
    device: str = "cpu"
    """torch device; under torchrun each rank takes its local GPU."""
    force_resume: bool = False
    """Resume even when the saved run's settings (:meth:`RefineTrainer.settings`) differ from these."""
    scans: ScanOptions = ScanOptions()
    """How ``data`` is read (layout, split file, SMPL-X fits and files); ``extra_data`` keeps only the SMPL-X
    files and gender."""
    precision: PrecisionConfig = PrecisionConfig()
    """Mixed precision / TF32 on CUDA (``refu.training.precision``; R1 stays float32)."""


# ------------------------------------------------------------------------------------------ inputs
def weights_sha1(weights: dict[str, torch.Tensor]) -> str:
    """SHA-1 over a state dict's names and tensor bytes (sorted by name): which weights these are."""
    import hashlib

    digest = hashlib.sha1()
    for name in sorted(weights):
        digest.update(name.encode())
        digest.update(weights[name].detach().cpu().contiguous().numpy().tobytes())
    return digest.hexdigest()


def load_initial_field(path: Path, preset: Preset, device: torch.device) -> tuple[ImplicitField, dict]:
    """The frozen initial field of checkpoint ``path`` and every stage the file holds (to carry over)."""
    ckpt = load_init_from(path, preset.name)
    if not ckpt.has("initial"):
        raise CheckpointError(f"--from {path} holds no initial stage ({', '.join(ckpt.available) or 'nothing'}); "
                              "train it first with refu-train initial")
    field = ImplicitField(preset.field_config("initial"))
    load_into(field, ckpt.stages["initial"], name=f"{path} initial stage")
    field.to(device).eval().requires_grad_(False)
    return field, ckpt.stages


def cached_views(run: RefineRunConfig, views_per_subject: int) -> ConcatViews:
    """The views the cache holds: ``views_per_subject`` source views of each training subject of ``data``
    and then of each ``extra_data`` folder (index ``i`` is cache file ``i``)."""
    config = dataclasses.replace(sample_config(run.preset, "refine"), source_yaws=None)
    extra = ScanOptions(smpl_dir=run.scans.smpl_dir, smpl_gender=run.scans.smpl_gender)
    sources = [(run.data, run.scans)] + [(folder, extra) for folder in run.extra_data]
    if run.targets not in ("back", "back+sides"):
        raise ValueError(f"targets must be 'back' or 'back+sides', got {run.targets!r}")

    def views(folder: Path, scans: ScanOptions) -> RefuDataset:
        common = dict(split="train", config=config, seed=run.seed, views_per_subject=views_per_subject, scans=scans)
        if run.targets == "back":
            return RefuDataset(folder, **common)
        return TargetViewDataset(folder, targets=("back", "left", "right"), draw=True, **common)

    return ConcatViews([views(folder, scans) for folder, scans in sources])


def render_cache_share(run: RefineRunConfig, views_per_subject: int, indices: list[int], threads: int) -> None:
    """Render cached views ``indices`` of ``run`` into its cache (a ``--cache-workers`` process, started by
    spawn: the frozen initial field and the views are loaded again here)."""
    torch.set_num_threads(max(1, int(threads)))
    device = torch.device(run.device)
    field, _ = load_initial_field(run.init_from, run.preset, device)
    views = cached_views(run, views_per_subject)
    views.set_epoch(0)
    cache = BackViewCache(run.out / "cache", len(views))
    for index in indices:
        cache.write(index, render_inputs(field, views.assemble(index), preset=run.preset,
                                         dilation=run.footprint_dilation, device=device,
                                         renderer=run.cache_renderer))


@dataclass(frozen=True)
class RefineSettings:
    """What decides a refinement run's results beyond its step count: saved with its training state,
    compared field by field on resume (``refu.training.state.check_settings``)."""

    preset: PresetName
    """The preset's name (a differing name hides the differences of ``preset_config`` and ``recipe``)."""
    seed: int
    """The run's seed."""
    views_per_subject: int
    """Cached source views per subject."""
    perceptual: bool
    """Whether the VGG perceptual loss is on."""
    extra_data: int
    """How many extra data folders join the training split."""
    preset_config: Preset
    """The architecture (the generator's modulation among it)."""
    recipe: RefineTrainingConfig
    """The training numbers."""
    cache_renderer: str = "exact"
    """How the cached coarse views were rendered (``guided`` or ``exact``)."""
    targets: str = "back"
    """The cached views' target views (``back`` or ``back+sides``)."""
    warm_start: str = ""
    """SHA-1 of the refine weights the generator started from (``--warm-start``); empty: from the seed."""

    ADDED_SINCE: ClassVar[tuple[tuple[str, object], ...]] = (("recipe.losses.feature_match", 0.0),
                                                             ("cache_renderer", "exact"), ("targets", "back"),
                                                             ("preset_config.field.target_views", 1),
                                                             ("warm_start", ""), ("recipe.losses.l2", 0.0))
    """Settings gained after runs were saved, with the value those runs trained with (filled into their
    saved settings on resume, ``refu.training.state.fill_added_settings``)."""
    NOT_COMPARED: ClassVar[tuple[str, ...]] = ("recipe.iterations",)
    """Saved but not compared: the recipe's step count is only the default of ``--steps``, and the refiner's
    learning rate is constant, so it does not change what a step does (the demo recipe went 1500 -> 30000
    steps in issue 16; the runs saved before resume as they were)."""


def _width_hint(saved: dict, wanted: RefineConfig) -> str:
    """Where a saved refiner differs from ``wanted`` only by its channel counts (``RefineConfig.widened``), the
    factor between them, as the option that sets it; otherwise nothing."""
    from refu.serialization import config_to_dict

    widths = saved.get("widths")
    if not widths or not wanted.widths or not widths[0]:
        return ""
    factor = widths[0] / wanted.widths[0]
    for candidate in {factor, round(factor, 2)}:
        if config_to_dict(wanted.widened(candidate)) == dict(saved):
            return (f"; its channel counts are {candidate:g}x this run's, so --width-multiplier {candidate:g} "
                    f"(times any given already) builds this run at its width")
    return ""


class RefineTrainer:
    """Generator, discriminator, their optimisers, the cache and the data position; ``step()`` trains both."""

    def __init__(self, run: RefineRunConfig, *, resume: bool = False, progress: bool = False) -> None:
        self.run = run
        self.rank, self.world = dist_utils.rank_and_world()
        self.device = dist_utils.device_for_rank(run.device)
        preset = run.preset
        self.train = run.training if run.training is not None else recipe(preset.name).refine
        self.total_steps = int(run.steps or self.train.iterations)
        self.initial, stages = load_initial_field(run.init_from, preset, self.device)
        self.carried = {name: st for name, st in stages.items() if name != "refine"}
        torch.manual_seed(run.seed)
        self.generator = RefineGenerator(preset.refine).to(self.device)
        self.discriminator = Discriminator(preset.refine.discriminator).to(self.device)
        self.warm_start_sha1 = "" if run.warm_start is None else self._warm_start(Path(run.warm_start))
        self.generator_ema = copy.deepcopy(self.generator).eval().requires_grad_(False)
        self.precision = MixedPrecision.for_device(run.precision, self.device)
        lr_g, betas_g = self.train.adam("generator")
        lr_d, betas_d = self.train.adam("discriminator")
        self.opt_g = torch.optim.Adam(self.generator.parameters(), lr=lr_g, betas=betas_g)
        self.opt_d = torch.optim.Adam(self.discriminator.parameters(), lr=lr_d, betas=betas_d)
        self.perceptual, self.perceptual_message = perceptual_loss_from(run.vgg_weights)
        if self.perceptual is not None:
            self.perceptual.to(self.device)
        self.weights = self.train.losses if self.perceptual is not None else self.train.losses.without_perceptual()
        self.views_per_subject = int(run.views_per_subject or self.train.views_per_subject)
        self.dataset = cached_views(run, self.views_per_subject)
        self.cache = BackViewCache(run.out / "cache", len(self.dataset))
        self._check_cache_manifest()
        self.build_cache(progress=progress)
        self.step_index = 0
        self.position = DataPosition(self._epoch_order, rank=self.rank, world=self.world,
                                     make=lambda epoch, batches: batches)
        self.noise = torch.Generator(device=self.device).manual_seed(run.seed + 7919 * self.rank)
        if resume:
            self._resume()

    # ------------------------------------------------------------------------------------ data
    def build_cache(self, *, progress: bool = False) -> None:
        """Render every missing cached view (each rank its share), then wait for all ranks."""
        from tqdm import tqdm

        todo = self.cache.missing(range(self.rank, len(self.dataset), self.world))
        if int(self.run.cache_workers) < 1:
            raise ValueError(f"cache_workers must be at least 1, got {self.run.cache_workers}")
        if int(self.run.cache_workers) > 1 and self.world == 1 and len(todo) > 1:
            self._build_cache_in_workers(todo, progress=progress)
            return
        self.dataset.set_epoch(0)
        for index in tqdm(todo, desc="caching coarse back views", unit="view",
                          disable=not progress or self.rank != 0 or not todo):
            sample = self.dataset.assemble(index)
            self.cache.write(index, render_inputs(self.initial, sample, preset=self.run.preset,
                                                  dilation=self.run.footprint_dilation, device=self.device,
                                                  renderer=self.run.cache_renderer))
        dist_utils.barrier()

    def _build_cache_in_workers(self, todo: list[int], *, progress: bool) -> None:
        """Render the views ``todo`` in ``cache_workers`` spawned processes, worker k taking ``todo[k::N]``
        (disjoint; files written atomically), with a progress bar counting the files as they appear."""
        import multiprocessing
        import time

        from tqdm import tqdm

        n = min(int(self.run.cache_workers), len(todo))
        threads = max(1, torch.get_num_threads() // n)
        context = multiprocessing.get_context("spawn")
        workers = [context.Process(target=render_cache_share, args=(self.run, self.views_per_subject, todo[k::n],
                                                                     threads), daemon=True) for k in range(n)]
        for worker in workers:
            worker.start()
        with tqdm(total=len(todo), desc=f"caching coarse back views ({n} processes)", unit="view",
                  disable=not progress) as bar:
            while any(w.is_alive() for w in workers):
                time.sleep(1.0)
                bar.update(len(todo) - len(self.cache.missing(todo)) - bar.n)
        failed = [k for k, w in enumerate(workers) if w.exitcode != 0]
        left = self.cache.missing(todo)
        if failed or left:
            raise RuntimeError(f"cache workers {failed} failed (exit codes "
                               f"{[workers[k].exitcode for k in failed]}); {len(left)} views are not cached: "
                               "rerun with --resume to render them (the cached ones are kept)")

    def _check_cache_manifest(self) -> None:
        """The cache's files are only valid for the views and the initial field they were rendered with:
        record those, and refuse a cache made with others."""
        import json

        manifest = {"data": str(Path(self.run.data).resolve()), "seed": self.run.seed,
                    "views_per_subject": self.views_per_subject, "subjects": [s.id for s in self.dataset.subjects],
                    "initial_weights_sha1": weights_sha1(self.initial.state_dict()),
                    "footprint_dilation": self.run.footprint_dilation,
                    "preset": self.run.preset.name, "cache_renderer": self.run.cache_renderer}
        if self.run.targets != "back":  # only then, so caches made before the option stay valid
            manifest["targets"] = self.run.targets
        if self.run.extra_data:  # only then, so caches made before extra_data existed stay valid
            manifest["extra_data"] = [str(Path(p).resolve()) for p in self.run.extra_data]
            manifest["subjects"] = [f"{k}/{s.id}" for k, ds in enumerate(self.dataset.parts) for s in ds.subjects]
        path = self.cache.folder / "manifest.json"
        if path.is_file():
            old = json.loads(path.read_text())
            old.setdefault("cache_renderer", "exact")  # caches made before the option were rendered exactly
            if old["cache_renderer"] != manifest["cache_renderer"]:
                raise ValueError(f"{self.cache.folder} was rendered with --cache-renderer {old['cache_renderer']}, "
                                 f"this run asks for {manifest['cache_renderer']}: pass --cache-renderer "
                                 f"{old['cache_renderer']}, delete the cache, or choose another --out")
            if old != manifest:
                diff = sorted(k for k in {**old, **manifest} if old.get(k) != manifest.get(k))
                raise ValueError(f"{self.cache.folder} was rendered for other inputs (differs in {', '.join(diff)}); "
                                 f"delete it or choose another --out")
        elif self.rank == 0:
            self.cache.folder.mkdir(parents=True, exist_ok=True)
            path.write_text(json.dumps(manifest, indent=1))

    def _warm_start(self, path: Path) -> str:
        """Load the refine stage of checkpoint ``path`` into the generator (refusing another preset or
        architecture, or a file without the stage); returns the weights' SHA-1."""
        from refu.serialization import config_to_dict

        ckpt = load_init_from(path, self.run.preset.name, option="--warm-start", stages=("refine",))
        if not ckpt.has("refine"):
            held = ", ".join(ckpt.available) or "nothing"
            raise CheckpointError(f"--warm-start {path} holds no refine stage ({held}); pass a checkpoint with a "
                                  "trained refiner, or leave --warm-start out")
        stage = ckpt.stages["refine"]
        wanted = config_to_dict(self.run.preset.refine)
        if stage.config and dict(stage.config) != wanted:
            keys = sorted(k for k in {**stage.config, **wanted} if stage.config.get(k) != wanted.get(k))
            raise CheckpointError(f"--warm-start {path}: its refiner was built with other settings "
                                  f"(differs in {', '.join(keys)}); pass one of this architecture"
                                  f"{_width_hint(stage.config, self.run.preset.refine)}")
        load_into(self.generator, stage, name=f"--warm-start {path} refine stage")
        return weights_sha1(self.generator.state_dict())

    def _epoch_order(self, epoch: int) -> list[list[int]]:
        """Global batches of view indices for ``epoch`` (the same on every rank)."""
        return epoch_order(len(self.dataset), self.train.batch_size * self.world, (self.run.seed, epoch, 1))

    def _next_batch(self) -> RefineInputs:
        return RefineInputs.stack([self.cache.read(i) for i in self.position.next()]).to(self.device)

    # ------------------------------------------------------------------------------------ step
    def refine(self, batch: RefineInputs, mask: torch.Tensor, **kw) -> torch.Tensor:
        """The generator's refined view of ``batch`` with target mask ``mask`` ``(B, 1, H, W)``."""
        return self.generator(batch.source, batch.coarse, batch.warp, mask, **kw)

    def _composite(self, image: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """``image`` over the renderer's background colour with ``mask`` (what D and the viewer see)."""
        bg = torch.as_tensor(self.run.preset.renderer.background or (0.0, 0.0, 0.0), dtype=image.dtype,
                             device=image.device).view(1, -1, 1, 1)
        return image * mask + bg * (1 - mask)

    @property
    def discriminator_used(self) -> bool:
        """Whether the discriminator reaches the generator's loss: an adversarial weight (its ramp included) or
        feature matching above 0. Without either (an L1-only recipe such as ``--adv-weight 0
        --feature-match-weight 0``), :meth:`step` skips the discriminator altogether: it could not change the
        generator, and it cost more than half of each step. It then stays as loaded (or initialised)."""
        return self.weights.adv > 0 or self.weights.feature_match > 0

    def step(self) -> dict[str, float]:
        """One discriminator step and one generator step (the generator alone where
        :attr:`discriminator_used` is false); returns the loss terms (this rank's)."""
        batch = self._next_batch()
        if self.train.mirror:
            flips = torch.rand(len(batch), generator=torch.Generator().manual_seed(
                self.run.seed * 1_000_003 + 7919 * self.rank + self.step_index)) < 0.5
            batch = mirror_views(batch, flips.to(self.device))
        mask, target, coarse = batch.target_mask, batch.target, batch.coarse
        if not self.discriminator_used:
            return self._step_generator_only(batch, mask, target)
        real = self._composite(target, mask)
        self.generator.train()
        self.discriminator.train()
        # Discriminator: softplus(D(fake)) + softplus(-D(real)) (+ lazy R1 on the real images, in float32).
        with self.precision.autocast():
            with torch.no_grad():
                fake = self.refine(batch, mask, generator=self.noise)
            d_adv = discriminator_adv_loss(self.discriminator(real, coarse),
                                           self.discriminator(self._composite(fake, mask), coarse))
        d_loss, r1 = d_adv, None
        if self.weights.r1_due(self.step_index):
            real_r1 = real.detach().requires_grad_(True)
            r1 = r1_penalty(self.discriminator(real_r1, coarse), real_r1)
            d_loss = d_loss + self.weights.r1_scale * r1
        self.opt_d.zero_grad(set_to_none=True)
        self.precision.backward(d_loss)
        dist_utils.average_gradients(self.discriminator)
        self.precision.step(self.opt_d)
        # Generator: eq. 11 and feature matching, through the frozen D (its real features without autograd).
        self.discriminator.requires_grad_(False)
        with self.precision.autocast():
            fake = self.refine(batch, mask, generator=self.noise)
            fake_logits, fake_features = self.discriminator.forward_with_features(self._composite(fake, mask), coarse)
            with torch.no_grad():
                real_features = self.discriminator.forward_with_features(real, coarse)[1]
            fm = feature_matching_loss(fake_features, real_features)
            vgg = None if self.perceptual is None else self.perceptual(fake, target, mask)
            terms = generator_total(l1=masked_l1(fake, target, mask), adv=generator_adv_loss(fake_logits), vgg=vgg,
                                    weights=self.weights, adv_weight=self.weights.adv_at(self.step_index), fm=fm,
                                    l2=masked_l2(fake, target, mask))
        self._generator_update(terms["total"])
        self.discriminator.requires_grad_(True)
        out = {"g_total": terms["total"], "l1": terms["l1"], "adv": terms["adv"], "d_adv": d_adv, "fm": fm,
               "l2": terms["l2"]}
        if vgg is not None:
            out["vgg"] = vgg
        if r1 is not None:
            out["r1"] = r1
        return {k: float(v.detach()) for k, v in out.items()}

    def _step_generator_only(self, batch: RefineInputs, mask: torch.Tensor, target: torch.Tensor) -> dict[str, float]:
        """The generator step of :meth:`step` without a discriminator: L1, the squared error (logged at any
        weight) and the perceptual term where it is on. ``adv``, ``d_adv`` and ``fm`` are not computed: they
        are absent from the terms, and ``log.csv`` writes them as ``nan``."""
        self.generator.train()
        with self.precision.autocast():
            fake = self.refine(batch, mask, generator=self.noise)
            vgg = None if self.perceptual is None else self.perceptual(fake, target, mask)
            terms = generator_total(l1=masked_l1(fake, target, mask), adv=fake.new_zeros(()), vgg=vgg,
                                    weights=self.weights, adv_weight=0.0, l2=masked_l2(fake, target, mask))
        self._generator_update(terms["total"])
        return {("g_total" if k == "total" else k): float(v.detach()) for k, v in terms.items() if k != "adv"}

    def _generator_update(self, loss: torch.Tensor) -> None:
        """Backpropagate ``loss`` into the generator, average across ranks, take the optimiser and scaler
        steps, count the step and update G_ema (the end of either kind of :meth:`step`)."""
        self.opt_g.zero_grad(set_to_none=True)
        self.precision.backward(loss)
        dist_utils.average_gradients(self.generator)
        self.precision.step(self.opt_g)
        self.precision.update()
        self.step_index += 1
        self._update_ema()

    @torch.no_grad()
    def _update_ema(self) -> None:
        """generator_ema <- beta * generator_ema + (1 - beta) * generator (buffers copied)."""
        images = self.train.batch_size * self.world
        beta = self.train.ema_beta(self.step_index * images, images)
        for avg, live in zip(self.generator_ema.parameters(), self.generator.parameters()):
            avg.lerp_(live.detach(), 1.0 - beta)
        for avg, live in zip(self.generator_ema.buffers(), self.generator.buffers()):
            avg.copy_(live)

    # ------------------------------------------------------------------------------- save/load
    @property
    def checkpoint_path(self) -> Path:
        return self.run.out / CHECKPOINT_NAME

    def save(self, metrics: dict[str, float] | None = None) -> None:
        """Checkpoint (generator + carried stages) and training state, rank 0, atomically."""
        dist_utils.assert_in_sync(self.generator)
        require_finite_weights({"generator": self.generator, "discriminator": self.discriminator}, self.step_index)
        if self.rank != 0:
            return
        info = {"steps": self.step_index, "perceptual": self.perceptual is not None,
                "body_model": self.dataset.parts[0].conditioning, "precision": self.precision.describe(),
                "weights": f"running average (ema_half_life {self.train.ema_half_life:g} images, "
                           f"ramp-up {self.train.ema_rampup})",
                "perceptual_message": self.perceptual_message, "metrics": metrics or {},
                "views_per_subject": self.views_per_subject, "init_from": str(self.run.init_from),
                "warm_start": None if self.run.warm_start is None else str(self.run.warm_start),
                "recipe": self.train}
        meta = run_meta(self.run.preset, data=self.run.data, metrics=metrics, steps=self.step_index,
                        seed=self.run.seed)
        stages = {**self.carried, "refine": StageState.from_module(self.generator_ema, config=self.run.preset.refine,
                                                                   info=info)}
        save_run(self.checkpoint_path, stages=stages, meta=meta, step=self.step_index, parts=self._parts(),
                 settings=self.settings(), extra=self.position.state())

    def _parts(self) -> RunParts:
        # A run saved before the average existed starts it from its trained weights.
        return RunParts(models={"generator": self.generator, "generator_ema": self.generator_ema,
                                "discriminator": self.discriminator},
                        optimizers={"generator": self.opt_g, "discriminator": self.opt_d},
                        generators={"noise": self.noise}, fallbacks={"generator_ema": "generator"})

    def _resume(self) -> None:
        self.step_index = resume_run(self.checkpoint_path, parts=self._parts(), settings=self.settings(),
                                     force=self.run.force_resume, legacy_recipe="refine_training",
                                     position=self.position, map_location=self.device).step

    def settings(self) -> RefineSettings:
        """What decides this run's results beyond its step count (compared on resume)."""
        return RefineSettings(preset=self.run.preset.name, seed=self.run.seed, views_per_subject=self.views_per_subject,
                              perceptual=self.perceptual is not None, extra_data=len(self.run.extra_data),
                              preset_config=self.run.preset, recipe=self.train,
                              cache_renderer=self.run.cache_renderer, targets=self.run.targets,
                              warm_start=self.warm_start_sha1)

    # -------------------------------------------------------------------------------- previews
    @torch.no_grad()
    def preview(self, path: Path, index: int = 0) -> None:
        """Save source | coarse | refined | ground truth of cached view ``index``."""
        import cv2

        item = RefineInputs.stack([self.cache.read(index)]).to(self.device)
        refined = self.generator_ema(item.source, item.coarse, item.warp, item.target_mask, noise_mode="const")
        refined = self._composite(refined.clamp(0, 1), item.target_mask)
        tiles = [item.source, item.coarse, refined, item.target]
        strip = torch.cat([t[0] for t in tiles], dim=2).permute(1, 2, 0).clamp(0, 1).cpu().numpy()
        path.parent.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(path), cv2.cvtColor((strip * 255).round().astype(np.uint8), cv2.COLOR_RGB2BGR))


def train_refine(run: RefineRunConfig, *, resume: bool = False, progress: bool = True) -> Path:
    """Train (or continue) the refinement stage; returns the checkpoint path."""
    dist_utils.init_if_launched()
    trainer = RefineTrainer(run, resume=resume, progress=progress)
    if trainer.rank == 0:
        print(f"refu-train refine: {trainer.perceptual_message}", flush=True)
        for note in trainer.precision.notes:
            print(f"refu-train refine: {note}", flush=True)
    return run_training(trainer, out=run.out, resume=resume, progress=progress, desc="refine", log_fields=LOG_FIELDS,
                        postfix=("l1", "adv", "fm", "d_adv"),
                        every=Intervals(run.log_every, run.checkpoint_every, run.preview_every))
