"""The demo recipe (``refu-train all``): data, every stage, evaluation and the bundled assets, in order.

One seeded command makes the synthetic data (a training folder and a held-out test folder of other subjects,
generated from another seed, so the split is by subject), trains the initial stage, the refiner on the
initial stage's cached coarse back views, the fusion stage (on ground-truth back views as the paper, its
encoders started from the initial stage's, so it does not wait for the refiner) and the body estimator,
merges them into ``OUT/checkpoint.safetensors``, evaluates it on the test subjects (``OUT/eval/summary.md``)
and, with ``assets``, copies the checkpoint and a few test inputs into the repository's ``assets/`` folder.

``--only refine`` and ``--only fusion`` may run at the same time in two processes (each depends on the
initial stage only), which is how the bundled checkpoint was made on a 2-core machine.

Every step is resumable: a finished step (its checkpoint holds the preset's step count, or its outputs
exist) is skipped, an interrupted training step continues from its last save with ``--resume`` semantics,
so running the same command again after an interruption finishes the job. Nothing outside ``OUT``,
``data`` and ``assets`` is written; the data folders are only ever extended.

Layout::

    DATA/train/  DATA/test/  DATA/refine/        refu-synth folders (seed, seed + 1, seed + 2)
    OUT/initial/ OUT/refine/ OUT/fusion/ OUT/body/   the stage runs (log.csv, previews, checkpoints)
    OUT/checkpoint.safetensors                   initial + refine + fusion + body
    OUT/eval/ (OUT/eval_estimated/)              refu-eval results with ground-truth (estimated) bodies
    ASSETS/demo.safetensors  ASSETS/samples/heldout-<subject>/{image.png, mask.png, body.json}
"""

from __future__ import annotations

import dataclasses
import json
import shutil
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

from refu.configs import PresetName

STEPS = ("data", "initial", "refine", "fusion", "body", "merge", "eval", "assets")
"""The recipe's steps, in order."""

ASSET_LIMIT_BYTES = 50 * 1024 * 1024
"""The bundled checkpoint must stay under this size (it is committed)."""


@dataclass(frozen=True)
class RecipeConfig:
    """What one ``refu-train all`` run does."""

    out: Path = Path("runs/demo")
    """Run folder of the stages, the merged checkpoint and the evaluation."""
    data: Path = Path("data/demo")
    """Holds the ``train`` and ``test`` refu-synth folders (made or completed here)."""
    preset: PresetName = "demo"
    """Architecture of every stage (``refu.configs``) and their training numbers (``refu.training.recipes``)."""
    seed: int = 0
    """Seeds the training subjects (the test subjects use seed + 1) and every stage."""
    train_subjects: int = 40
    """Subjects of the training folder (its own 10 % test split is left out of training too)."""
    test_subjects: int = 6
    """Held-out subjects for the evaluation and the samples."""
    refine_subjects: int = 80
    """Subjects (seed + 2) that only the refiner trains on, beside the training folder's: the initial stage
    never saw them, so their coarse back views have the errors it makes at test time (0: none)."""
    refine_accessories: float = 0.6
    """Each refiner-only subject's chance of each accessory (``refu-synth --accessories``: backpacks so far), so
    the refiner sees backs that differ from their fronts (issue 16). A folder made at another rate is refused
    rather than mixed: pass the rate it was made with, or another ``--data``."""
    synth_version: int = 1
    """Version of the synthetic subjects (``refu-synth --synth-version``). 1, the data the bundled checkpoint
    trained on, whose landmark-placed textures sit ~21 cm low (``refu.data.synth.build``), so the recipe
    remakes that checkpoint; 2 places them where they are drawn. A folder of another version is refused."""
    synth_workers: int = 2
    """Processes building synthetic subjects."""
    voxel_size: float = 0.006
    """Metres per voxel of the synthetic subjects' solids (refu-synth's default)."""
    eval_views: int = 4
    """Source views per test subject in the evaluation (paper: 4)."""
    eval_resolution: int = 256
    """Occupancy-grid resolution of the evaluation's reconstructions."""
    eval_estimated: bool = True
    """Also evaluate with the estimated (and optimised) body instead of the ground-truth one."""
    assets: Path | None = None
    """Where to put ``demo.safetensors`` and ``samples/`` (None: skip the assets step)."""
    samples: int = 3
    """Test subjects written as bundled samples."""
    device: str = "cpu"
    """torch device of every stage."""
    workers: int = 1
    """Data-loader processes of the field stages."""
    views: int = 2
    """Views the fusion field fuses: 2 (source and refined back, the paper's default) or 4 (supplementary C.2:
    the refiner also trains on left and right targets, ``--targets back+sides``, and the fusion field takes
    the back, left and right views, ``refu-train fusion --views 4``)."""
    force_resume: bool = False
    """Resume an interrupted stage even when its saved settings differ from this run's (a stage's resume
    refuses that by default, listing the differences)."""

    @property
    def train_data(self) -> Path:
        return self.data / "train"

    @property
    def test_data(self) -> Path:
        return self.data / "test"

    @property
    def refine_data(self) -> Path:
        return self.data / "refine"

    @property
    def checkpoint(self) -> Path:
        return self.out / "checkpoint.safetensors"


def _say(message: str) -> None:
    print(f"[refu-train all] {message}", flush=True)


def stage_steps(path: Path, stage: str) -> int | None:
    """Steps recorded for ``stage`` in the checkpoint at ``path`` (None: no such file or stage)."""
    from refu.checkpoint import load_checkpoint

    if not path.is_file():
        return None
    ckpt = load_checkpoint(path, stages=(stage,))
    if stage not in ckpt.stages:
        return None
    steps = ckpt.stages[stage].info.get("steps")
    return None if steps is None else int(steps)


def train_or_resume(name: str, folder: Path, stage: str, target: int, train: Callable[[bool], Path], *,
                    say: Callable[[str], None] = _say) -> Path:
    """Run one training step whose checkpoint is ``folder/<stage>.safetensors``: skipped when that holds
    ``target`` steps, ``train(True)`` (resume) when its training state exists, else ``train(False)``; ``say``
    reports which."""
    from refu.checkpoint import training_state_path

    ckpt = folder / f"{stage}.safetensors"
    done = stage_steps(ckpt, stage)
    if done is not None and done >= target:
        say(f"{name}: done ({done} steps in {ckpt}), skipped")
        return ckpt
    resume = training_state_path(ckpt).is_file()
    say(f"{name}: {'resuming at step ' + str(done) if resume else 'starting'}, {target} steps -> {ckpt}")
    t0 = time.perf_counter()
    path = train(resume)
    say(f"{name}: finished in {(time.perf_counter() - t0) / 60:.1f} min")
    return path


def make_data(config: RecipeConfig) -> None:
    """The training and test folders (each completed if it exists)."""
    from refu.data.synth.folder import synthesise

    folders = [(config.train_data, config.train_subjects, config.seed, 0.1, 0.0),
               (config.test_data, config.test_subjects, config.seed + 1, 1.0, 0.0)]
    if config.refine_subjects:
        folders.append((config.refine_data, config.refine_subjects, config.seed + 2, 0.0, config.refine_accessories))
    for folder, count, seed, fraction, accessories in folders:
        _say(f"data: {count} subjects in {folder} (seed {seed}" + (f", accessories {accessories:g})" if accessories
                                                                  else ")"))
        try:
            result = synthesise(folder, subjects=count, seed=seed, workers=config.synth_workers,
                                test_fraction=fraction, voxel_size=config.voxel_size, accessory_rate=accessories,
                                synth_version=config.synth_version)
        except FileExistsError as err:
            if "--synth-version" in str(err):
                raise ValueError(f"{err} (refu-train all: --synth-version)") from None
            if folder != config.refine_data or "--accessories" not in str(err):
                raise
            raise ValueError(f"{err} (refu-train all: --refine-accessories)") from None
        if result.failed:
            raise RuntimeError(f"data: {len(result.failed)} subjects failed: {result.failed}")


def write_samples(config: RecipeConfig, folder: Path) -> list[Path]:
    """The first ``config.samples`` test subjects seen from yaw 0, framed as the checkpoint expects:
    ``image.png`` (RGB), ``mask.png`` and the ground-truth ``body.json`` (world frame = source frame at yaw 0)."""
    import numpy as np
    from PIL import Image

    from refu.configs import preset as preset_named
    from refu.data.dataset import RefuDataset, sample_config

    samples = dataclasses.replace(sample_config(preset_named(config.preset), "refine"), source_yaws=(0.0,),
                                  pitch_range=(0.0, 0.0))
    dataset = RefuDataset(config.test_data, split="test", config=samples, seed=0, views_per_subject=1)
    written = []
    for i, subject in enumerate(dataset.subjects[:config.samples]):
        sample = dataset.assemble(i)
        target = folder / f"heldout-{subject.id}"  # not one of the training subject_* (another seed)
        tmp = folder / f".{target.name}.tmp"
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir(parents=True)
        rgb = (sample.image.permute(1, 2, 0).clamp(0, 1).numpy() * 255 + 0.5).astype(np.uint8)
        Image.fromarray(rgb).save(tmp / "image.png")
        mask = (sample.mask[0].clamp(0, 1).numpy() * 255 + 0.5).astype(np.uint8)
        Image.fromarray(mask).save(tmp / "mask.png")
        shutil.copyfile(subject.body_path, tmp / "body.json")
        if target.exists():
            shutil.rmtree(target)
        tmp.rename(target)
        written.append(target)
    return written


def run_recipe(config: RecipeConfig, *, only: Sequence[str] | None = None, progress: bool = True) -> Path:
    """Run the recipe's steps (all, or those named in ``only``, in recipe order); returns the checkpoint."""
    from refu.checkpoint import merge_checkpoints
    from refu.configs import preset as preset_named
    from refu.training.body import BodyRunConfig, train_body
    from refu.training.field import FieldRunConfig, train_field
    from refu.training.recipes import recipe
    from refu.training.refine import RefineRunConfig, train_refine
    from refu.training.target_views import preset_with_views

    unknown = sorted(set(only or ()) - set(STEPS))
    if unknown:
        raise ValueError(f"unknown recipe steps {unknown}; choose from {', '.join(STEPS)}")
    wanted = [s for s in STEPS if only is None or s in only]
    preset, numbers = preset_named(config.preset), recipe(config.preset)
    fusion_preset = preset_with_views(preset, config.views)  # refuses anything but 2 or 4
    out = Path(config.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "recipe.json").write_text(json.dumps({k: str(v) if isinstance(v, Path) else v
                                                 for k, v in dataclasses.asdict(config).items()}, indent=1))
    t_start = time.perf_counter()
    for step in wanted:
        if step == "data":
            make_data(config)
        elif step == "initial":
            train_or_resume("initial", out / "initial", "initial", numbers.initial.iterations,
                        lambda resume: train_field(FieldRunConfig(
                            data=config.train_data, out=out / "initial", preset=preset, seed=config.seed,
                            workers=config.workers, device=config.device, stage="initial", checkpoint_every=100,
                            preview_every=500, force_resume=config.force_resume), resume=resume, progress=progress))
        elif step == "refine":
            train_or_resume("refine", out / "refine", "refine", numbers.refine.iterations,
                        lambda resume: train_refine(RefineRunConfig(
                            data=config.train_data, out=out / "refine", preset=preset,
                            extra_data=(config.refine_data,) if config.refine_subjects else (),
                            init_from=out / "initial" / "initial.safetensors", seed=config.seed,
                            device=config.device, checkpoint_every=100, preview_every=500,
                            targets="back+sides" if config.views == 4 else "back",
                            force_resume=config.force_resume),
                            resume=resume, progress=progress))
        elif step == "fusion":
            train_or_resume("fusion", out / "fusion", "fusion", numbers.fusion.iterations,
                        lambda resume: train_field(FieldRunConfig(
                            data=config.train_data, out=out / "fusion", preset=fusion_preset, seed=config.seed,
                            workers=config.workers, device=config.device, stage="fusion", checkpoint_every=100,
                            preview_every=500, init_from=out / "initial" / "initial.safetensors",
                            force_resume=config.force_resume),
                            resume=resume, progress=progress))
        elif step == "body":
            train_or_resume("body", out / "body", "body", numbers.body.iterations,
                        lambda resume: train_body(BodyRunConfig(
                            data=config.train_data, out=out / "body", preset=config.preset, seed=config.seed,
                            device=config.device, force_resume=config.force_resume), resume=resume, progress=progress))
        elif step == "merge":
            tmp = out / ".checkpoint.merging.safetensors"
            parts = [out / "refine" / "refine.safetensors", out / "fusion" / "fusion.safetensors",
                     out / "body" / "body.safetensors"]
            if config.views == 4:  # the merged meta is the last file's: the 4-view fusion run's preset
                parts = [parts[0], parts[2], parts[1]]
            merge_checkpoints(parts, tmp)
            tmp.replace(config.checkpoint)
            _say(f"merge: {config.checkpoint} ({config.checkpoint.stat().st_size / 2**20:.1f} MiB)")
        elif step == "eval":
            _evaluate(config, progress=progress)
        elif step == "assets":
            if config.assets is None:
                _say("assets: no --assets folder given, skipped")
                continue
            size = config.checkpoint.stat().st_size
            if size > ASSET_LIMIT_BYTES:
                raise RuntimeError(f"assets: the checkpoint is {size / 2**20:.1f} MiB, over the "
                                   f"{ASSET_LIMIT_BYTES / 2**20:.0f} MiB limit of a committed asset")
            assets = Path(config.assets)
            assets.mkdir(parents=True, exist_ok=True)
            tmp = assets / ".demo.safetensors.tmp"
            shutil.copyfile(config.checkpoint, tmp)
            tmp.replace(assets / "demo.safetensors")
            samples = write_samples(config, assets / "samples")
            _say(f"assets: {assets / 'demo.safetensors'} ({size / 2**20:.1f} MiB) and {len(samples)} samples "
                 f"in {assets / 'samples'}")
    _say(f"finished {', '.join(wanted)} in {(time.perf_counter() - t_start) / 60:.1f} min")
    return config.checkpoint


def _evaluate(config: RecipeConfig, *, progress: bool) -> None:
    from refu.evaluation.protocol import EvalConfig, merge_results, run_protocol

    bodies = ("gt", "estimated") if config.eval_estimated else ("gt",)
    for body in bodies:
        folder = config.out / ("eval" if body == "gt" else "eval_estimated")
        if (folder / "summary.md").is_file() and (folder / "summary.md").stat().st_mtime > \
                config.checkpoint.stat().st_mtime:
            _say(f"eval ({body} body): {folder / 'summary.md'} is newer than the checkpoint, skipped")
            continue
        _say(f"eval ({body} body): {config.eval_views} views of each test subject -> {folder}")
        eval_config = EvalConfig(split="test", views=config.eval_views, body=body, resolution=config.eval_resolution)
        run_protocol(config.checkpoint, config.test_data, folder, eval_config, device=config.device,
                     progress=progress)
        summary = merge_results(folder)
        _say(f"eval ({body} body): {summary}")
