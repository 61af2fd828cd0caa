"""``refu-train``: train ReFu's stages. ``initial`` trains the initial field (paper 3.2), ``refine`` the
refinement generator on the initial field's coarse back views (3.3.1), ``fusion`` the fusion field on
ground-truth back views (3.3.2); each writes a checkpoint that also carries the stages of
the checkpoint given with ``--from``, so the last stage's file holds the whole model. ``all`` runs the
demo recipe (``refu.training.recipe``): data, every stage, merge, evaluation and the bundled assets."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

FIELD_STAGES = {
    "initial": ("the initial stage: implicit field with L_R + L_vol",
                "Train the initial stage's implicit field with 3D supervision (occupancy MSE, colour L1 on c and "
                "c') and the occupancy-based volume-rendering loss."),
    "fusion": ("the fusion stage: the field conditioned on the source and back views",
               "Train the fusion stage's implicit field (7 outputs, softmax gammas over source image, back view "
               "and predicted colour) with the same losses, on ground-truth back views as the paper does. "
               "--from a checkpoint holding the initial stage starts the encoders from it and carries its "
               "stages into the output."),
}


def _add_common(q: argparse.ArgumentParser, stage: str) -> None:
    from refu.data.thuman import add_scan_arguments

    q.add_argument("--data", required=True, type=Path, help="refu-synth folder, or a THUman2.0 scan folder "
                   "(with --splits, and --smpl-dir for its SMPL-X fits)")
    add_scan_arguments(q)
    q.add_argument("--out", required=True, type=Path, help="run folder (must be new unless --resume)")
    q.add_argument("--preset", choices=("paper", "demo", "test"), default="demo", help="default: demo")
    q.add_argument("--steps", type=int, default=None, help="optimiser steps in all (default: the preset's)")
    q.add_argument("--from", dest="init_from", type=Path, default=None, metavar="CKPT",
                   help="checkpoint of the same preset whose stages this run carries" +
                        (" (and whose initial stage starts the encoders)" if stage == "fusion" else ""))
    q.add_argument("--resume", action="store_true", help="continue the run in --out exactly where it stopped")
    q.add_argument("--force-resume", action="store_true", help="with --resume: continue even though the settings "
                   "differ from the saved run's (a resume refuses that by default)")
    q.add_argument("--seed", type=int, default=0)
    if stage != "refine":  # the refiner reads its cached inputs in the training process
        q.add_argument("--workers", type=int, default=None,
                       help="data-loader worker processes per rank (default: sized to the cores: cores / ranks - 1 "
                            "on CUDA, a quarter of them, at most 2, on the CPU)")
        q.add_argument("--cache-subjects", type=int, default=None, metavar="N",
                       help="subjects each data process keeps loaded (default: what half the free memory holds)")
    q.add_argument("--device", default="cpu", help="cpu, cuda, cuda:1 ... (default: cpu)")
    q.add_argument("--amp", choices=("off", "bf16", "fp16"), default="off",
                   help="mixed precision on CUDA: bf16 autocast, or fp16 with loss scaling (default: off; ignored "
                        "on the CPU)")
    q.add_argument("--tf32", action="store_true", help="TF32 tensor cores for float32 maths on CUDA")
    q.add_argument("--checkpoint-every", type=int, default=200, help="steps between checkpoints (default: 200)")
    q.add_argument("--log-every", type=int, default=10, help="steps between rows of log.csv")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="refu-train", description="Train ReFu's stages on a refu data folder.")
    sub = p.add_subparsers(dest="stage", required=True, metavar="STAGE")
    for stage, (short, long) in FIELD_STAGES.items():
        q = sub.add_parser(stage, help=short,
                           description=f"{long} Writes OUT/{stage}.safetensors, OUT/{stage}.training.safetensors, "
                                       f"OUT/log.csv and OUT/previews/. Multi-process: torchrun --nproc_per_node N "
                                       f"-m refu.scripts.train {stage} ...")
        _add_common(q, stage)
        q.add_argument("--no-volume-loss", action="store_true",
                       help="3D supervision only (the paper's PaMIR-like baseline)")
        q.add_argument("--preview-every", type=int, default=500, help="steps between preview images, 0 = never")
    q = sub.add_parser("refine", help="the refinement stage: StyleGAN2 generator on coarse back views",
                       description="Train the refinement generator and its discriminator (non-saturating GAN + R1, "
                                   "masked L1, VGG perceptual loss with --vgg-weights) on coarse back views, warps "
                                   "and masks that the initial stage of --from renders once into OUT/cache/. Writes "
                                   "OUT/refine.safetensors (with --from's stages), OUT/refine.training.safetensors, "
                                   "OUT/log.csv and OUT/previews/. Multi-process: torchrun --nproc_per_node N -m "
                                   "refu.scripts.train refine ...")
    _add_common(q, "refine")
    q.add_argument("--vgg-weights", type=Path, default=None, metavar="FILE",
                   help="torchvision VGG19 state dict (.pth or .safetensors) for the perceptual loss; without it "
                        "the perceptual term is off and the checkpoint records that")
    q.add_argument("--modulation", choices=("warped", "coarse_target", "adain"), default="warped",
                   help="style-block modulation: warped source features (the paper), or the Table 3 ablations "
                        "(a) coarse_target: features of the coarse back view, (b) adain: a pooled source style vector")
    q.add_argument("--views-per-subject", type=int, default=None,
                   help="source views per subject rendered into the cache (default: the preset's)")
    q.add_argument("--extra-data", type=Path, action="append", default=None, metavar="DIR",
                   help="another refu-synth folder whose training split joins --data's (repeatable); best made of "
                        "subjects the initial stage never saw, so the coarse views carry its test-time errors")
    q.add_argument("--preview-every", type=int, default=250, help="steps between preview images, 0 = never")
    q = sub.add_parser("all", help="the recipe: data, every stage, merge, evaluation, bundled assets",
                       description="Generate the synthetic data (train and held-out test folders), train the "
                                   "initial, refine, fusion and body stages, merge them into "
                                   "OUT/checkpoint.safetensors, evaluate it on the test subjects and (with "
                                   "--assets) copy it and sample inputs there. Seeded; run it again after an "
                                   "interruption and it skips finished steps and resumes the others.")
    q.add_argument("--out", type=Path, default=Path("runs/demo"), help="run folder (default: runs/demo)")
    q.add_argument("--data", type=Path, default=Path("data/demo"), help="holds train/ and test/ (default: data/demo)")
    q.add_argument("--preset", choices=("paper", "demo", "test"), default="demo", help="default: demo")
    q.add_argument("--seed", type=int, default=0, help="training subjects' and stages' seed (test: seed + 1)")
    q.add_argument("--train-subjects", type=int, default=40)
    q.add_argument("--test-subjects", type=int, default=6)
    q.add_argument("--refine-subjects", type=int, default=80,
                   help="subjects (seed + 2, in DATA/refine) only the refiner trains on, beside the training "
                        "folder's (0: none; default: 80)")
    q.add_argument("--synth-workers", type=int, default=2, help="processes building subjects (default: 2)")
    q.add_argument("--eval-views", type=int, default=4, help="source views per test subject (default: 4)")
    q.add_argument("--eval-resolution", type=int, default=256, help="occupancy grid of the evaluation (default 256)")
    q.add_argument("--no-eval-estimated", action="store_true", help="evaluate with ground-truth bodies only")
    q.add_argument("--assets", type=Path, default=None, help="copy the checkpoint and samples here (the "
                   "repository's bundled ones: --assets assets)")
    q.add_argument("--samples", type=int, default=3, help="test subjects written as samples (default: 3)")
    q.add_argument("--only", default=None, help="comma-separated steps to run, of: data, initial, refine, fusion, "
                   "body, merge, eval, assets (default: all, in that order)")
    q.add_argument("--device", default="cpu", help="cpu, cuda, ... (default: cpu)")
    q.add_argument("--workers", type=int, default=1, help="data-loader processes of the field stages (default: 1)")
    q.add_argument("--force-resume", action="store_true", help="resume interrupted stages even though their "
                   "settings differ from the saved runs' (a resume refuses that by default)")
    q = sub.add_parser("body", help="the body estimator: image + mask -> Anny pose, shape and placement",
                       description="Train the body estimator on synthetic renders with a per-vertex loss through "
                                   "the differentiable body model (the inference pipeline follows it with body "
                                   "reference optimisation). Writes OUT/body.safetensors (with --from's stages), "
                                   "OUT/body.training.safetensors, OUT/log.csv and OUT/cache/.")
    q.add_argument("--data", required=True, type=Path, help="refu-synth folder (train split)")
    q.add_argument("--out", required=True, type=Path, help="run folder (must be new unless --resume)")
    q.add_argument("--preset", choices=("paper", "demo", "test"), default="demo", help="default: demo")
    q.add_argument("--steps", type=int, default=None, help="optimiser steps (default: the preset's)")
    q.add_argument("--lr", type=float, default=None, help="starting learning rate (default: the preset's)")
    q.add_argument("--batch", type=int, default=None, help="images per step (default: the preset's)")
    q.add_argument("--from", dest="init_from", type=Path, default=None, metavar="CKPT",
                   help="checkpoint of the same preset whose stages this run carries (its body stage is fine-tuned)")
    q.add_argument("--resume", action="store_true", help="continue the run in --out exactly where it stopped")
    q.add_argument("--force-resume", action="store_true", help="with --resume: continue even though the settings "
                   "differ from the saved run's (a resume refuses that by default)")
    q.add_argument("--seed", type=int, default=0)
    q.add_argument("--device", default="cpu", help="cpu, cuda, ... (default: cpu)")
    q.add_argument("--checkpoint-every", type=int, default=500, help="steps between checkpoints (default: 500)")
    q.add_argument("--log-every", type=int, default=10, help="steps between rows of log.csv")
    q.add_argument("--cache-views", type=int, default=None, help="views per subject to cache (0: fresh views)")
    q.add_argument("--workers", type=int, default=0, help="data-loader processes for fresh views (default: 0)")
    q.add_argument("--threads", type=int, default=None, help="torch CPU threads (1 on a busy 2-core machine)")
    return p


def _fail(message: str) -> int:
    print(f"refu-train: {message}", file=sys.stderr)
    return 2


def _check_run_folder(args: argparse.Namespace, name: str) -> str | None:
    if args.force_resume and not args.resume:
        return "--force-resume goes with --resume"
    if (args.out / name).exists() and not args.resume:
        return (f"{args.out} already holds a run; pass --resume to continue it, or choose a new --out "
                "(nothing is overwritten)")
    if args.resume and not (args.out / name).exists():
        return f"--resume, but {args.out} holds no run to continue"
    for key in ("steps", "checkpoint_every", "log_every", "cache_subjects"):
        value = getattr(args, key, None)
        if value is not None and value < 1:
            return f"--{key.replace('_', '-')} must be at least 1"
    if args.init_from is not None and not args.init_from.is_file():
        return f"--from {args.init_from}: no such checkpoint file"
    return None


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.stage == "all":
        return _train_all(args)
    from refu.checkpoint import CheckpointError
    from refu.configs import preset
    from refu.data.thuman import scan_options_from
    from refu.training.field import FieldRunConfig, checkpoint_name, train_field
    from refu.training.precision import PrecisionConfig

    if problem := _check_run_folder(args, checkpoint_name(args.stage)):
        return _fail(problem)
    if args.stage == "refine":
        return _train_refine(args)
    if args.stage == "body":
        return _train_body(args)
    run = FieldRunConfig(data=args.data, out=args.out, preset=preset(args.preset), steps=args.steps,
                         volume_loss=not args.no_volume_loss, seed=args.seed, workers=args.workers,
                         checkpoint_every=args.checkpoint_every, preview_every=args.preview_every,
                         log_every=args.log_every, device=args.device, stage=args.stage, init_from=args.init_from,
                         scans=scan_options_from(args), cache_subjects=args.cache_subjects,
                         precision=PrecisionConfig(amp=args.amp, tf32=args.tf32),
                         force_resume=args.force_resume)
    try:
        path = train_field(run, resume=args.resume)
    except (FileNotFoundError, ValueError, CheckpointError, ImportError) as err:
        return _fail(str(err))
    print(f"checkpoint: {path}")
    return 0


def _train_body(args: argparse.Namespace) -> int:
    from refu.checkpoint import CheckpointError
    from refu.training.body import BodyRunConfig, train_body

    run = BodyRunConfig(data=args.data, out=args.out, preset=args.preset, steps=args.steps, lr=args.lr,
                        batch=args.batch, seed=args.seed, checkpoint_every=args.checkpoint_every,
                        log_every=args.log_every, device=args.device, init_from=args.init_from,
                        cache_views=args.cache_views, workers=args.workers, threads=args.threads,
                        force_resume=args.force_resume)
    try:
        path = train_body(run, resume=args.resume)
    except (FileNotFoundError, ValueError, CheckpointError) as err:
        return _fail(str(err))
    print(f"checkpoint: {path}")
    return 0


def _train_refine(args: argparse.Namespace) -> int:
    from refu.checkpoint import CheckpointError
    from refu.configs import preset
    from refu.nets.vgg import WeightsFileError
    from refu.data.thuman import scan_options_from
    from refu.training.precision import PrecisionConfig
    from refu.training.refine import RefineRunConfig, train_refine

    if args.init_from is None:
        return _fail("refine needs --from CKPT, a checkpoint holding the trained initial stage")
    if args.vgg_weights is not None and not args.vgg_weights.is_file():
        return _fail(f"--vgg-weights {args.vgg_weights}: no such file")
    if args.views_per_subject is not None and args.views_per_subject < 1:
        return _fail("--views-per-subject must be at least 1")
    import dataclasses

    chosen = preset(args.preset)
    chosen = dataclasses.replace(chosen, refine=dataclasses.replace(chosen.refine, modulation=args.modulation))
    run = RefineRunConfig(data=args.data, out=args.out, preset=chosen, init_from=args.init_from,
                          extra_data=tuple(args.extra_data or ()),
                          steps=args.steps, views_per_subject=args.views_per_subject, vgg_weights=args.vgg_weights,
                          seed=args.seed,
                          checkpoint_every=args.checkpoint_every, preview_every=args.preview_every,
                          log_every=args.log_every, device=args.device, scans=scan_options_from(args),
                          precision=PrecisionConfig(amp=args.amp, tf32=args.tf32),
                          force_resume=args.force_resume)
    try:
        path = train_refine(run, resume=args.resume)
    except (FileNotFoundError, ValueError, CheckpointError, WeightsFileError, ImportError) as err:
        return _fail(str(err))
    print(f"checkpoint: {path}")
    return 0


def _train_all(args: argparse.Namespace) -> int:
    from refu.checkpoint import CheckpointError
    from refu.training.recipe import STEPS, RecipeConfig, run_recipe

    only = None if args.only is None else [s.strip() for s in args.only.split(",") if s.strip()]
    if only is not None and (bad := sorted(set(only) - set(STEPS))):
        return _fail(f"--only: unknown steps {', '.join(bad)}; choose from {', '.join(STEPS)}")
    for key in ("train_subjects", "test_subjects", "eval_views", "synth_workers"):
        if getattr(args, key) < 1:
            return _fail(f"--{key.replace('_', '-')} must be at least 1")
    if args.refine_subjects < 0:
        return _fail("--refine-subjects must be 0 or more")
    config = RecipeConfig(out=args.out, data=args.data, preset=args.preset, seed=args.seed,
                          train_subjects=args.train_subjects, test_subjects=args.test_subjects,
                          refine_subjects=args.refine_subjects,
                          synth_workers=args.synth_workers, eval_views=args.eval_views,
                          eval_resolution=args.eval_resolution, eval_estimated=not args.no_eval_estimated,
                          assets=args.assets, samples=args.samples, device=args.device, workers=args.workers,
                          force_resume=args.force_resume)
    try:
        path = run_recipe(config, only=only)
    except (FileNotFoundError, ValueError, RuntimeError, CheckpointError) as err:
        return _fail(str(err))
    print(f"checkpoint: {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
