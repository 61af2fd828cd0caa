"""``refu-train``: train ReFu's stages. ``initial`` trains the initial field (paper 3.2), ``refine`` the
refinement generator on the initial field's coarse back views (3.3.1), ``fusion`` the fusion field on
ground-truth back views (3.3.2); each writes a checkpoint that also carries the stages of
the checkpoint given with ``--from``, so the last stage's file holds the whole model. ``--preset`` names the
architecture (``refu.configs``) and the training recipe (``refu.training.recipes``); a few of the recipe's
numbers may be overridden per run (the *training numbers* options, generated from the recipe dataclasses).
``all`` runs the demo pipeline (``refu.training.recipe``): data, every stage, merge, evaluation and the
bundled assets."""

from __future__ import annotations

import argparse
import sys

from refu.configs import PRESET_NAMES
from refu.scripts.options import add_options, options_from

FIELD_STAGES = {
    "initial": ("the initial stage: implicit field with L_R + L_vol",
                "Train the initial stage's implicit field with 3D supervision (occupancy MSE, colour L1 on c and "
                "c') and the occupancy-based volume-rendering loss."),
    "fusion": ("the fusion stage: the field conditioned on the source and back views",
               "Train the fusion stage's implicit field (7 outputs, softmax gammas over source image, back view "
               "and predicted colour) with the same losses, on ground-truth back views as the paper does. "
               "--from a checkpoint holding the initial stage starts the encoders from it and carries its "
               "stages into the output. --views 4 trains the 4-view variant (supplementary C.2): conditioned "
               "on ground-truth back, left and right views (9 outputs, softmax gammas over source, the three "
               "target views and predicted colour)."),
}


# The options of each subcommand are generated from its run config's fields (refu.scripts.options); these
# are the fields each one exposes, and where the command line differs from the dataclass.
FIELD_OPTIONS = ("data", "out", "steps", "init_from", "force_resume", "seed", "workers", "cache_subjects", "device",
                 "checkpoint_every", "log_every", "volume_loss", "preview_every", "preview_size")
REFINE_OPTIONS = ("data", "out", "steps", "init_from", "force_resume", "seed", "device", "checkpoint_every",
                  "log_every", "vgg_weights", "warm_start", "views_per_subject", "extra_data", "footprint_dilation",
                  "cache_renderer", "cache_workers", "preview_every", "targets")
BODY_OPTIONS = ("data", "out", "preset", "steps", "lr", "batch", "init_from", "force_resume", "seed", "device",
                "checkpoint_every", "log_every", "cache_views", "workers", "threads", "cache_subjects", "appearance")
RECIPE_OPTIONS = ("out", "data", "preset", "seed", "train_subjects", "test_subjects", "refine_subjects",
                  "refine_accessories", "synth_version", "synth_workers", "voxel_size", "eval_views", "eval_resolution",
                  "eval_estimated", "assets", "samples", "device", "workers", "views", "force_resume")
# Training numbers a field or refine run may override (fields of FieldTrainingConfig / RefineTrainingConfig;
# the step count is --steps).
FIELD_RECIPE_OPTIONS = ("batch_size", "lr", "lr_schedule", "lr_final", "n_occupancy", "n_color", "n_rays")
REFINE_RECIPE_OPTIONS = ("batch_size", "lr", "ema_half_life")
# Loss weights a refine run may override (fields of RefineLossWeights, under RefineTrainingConfig.losses), with
# the flags they take (``--l1-weight`` rather than ``--l1``); their argparse names start with ``loss_``.
REFINE_LOSS_OPTIONS = ("l1", "adv", "adv_warmup", "feature_match", "l2")
_LOSS_FLAGS = {"l1": "--l1-weight", "adv": "--adv-weight", "adv_warmup": "--adv-warmup",
               "feature_match": "--feature-match-weight", "l2": "--l2-weight"}
_FLAGS = {"init_from": "--from"}
_METAVARS = {"init_from": "CKPT", "warm_start": "CKPT", "vgg_weights": "FILE", "extra_data": "DIR",
             "cache_subjects": "N"}


def _add_resume(q: argparse.ArgumentParser) -> None:
    q.add_argument("--resume", action="store_true", help="continue the run in --out exactly where it stopped")


def _recipe_options(stage: str) -> tuple[type, tuple[str, ...]]:
    """The recipe dataclass of ``stage`` (a field stage or refine) and the fields the command line overrides."""
    from refu.training.field_config import FieldTrainingConfig
    from refu.training.refine_config import RefineTrainingConfig

    if stage == "refine":
        return RefineTrainingConfig, REFINE_RECIPE_OPTIONS
    return FieldTrainingConfig, FIELD_RECIPE_OPTIONS


def recipe_overrides(args: argparse.Namespace, stage: str):
    """The stage's training numbers: the preset's recipe with the options given (None when none is)."""
    import dataclasses

    from refu.training.recipes import recipe

    cls, names = _recipe_options(stage)
    given = {k: v for k, v in options_from(args, cls, names).items() if v is not None}
    base = recipe(args.preset)
    if stage == "refine":
        from refu.training.refine_config import RefineLossWeights

        losses = options_from(args, RefineLossWeights, REFINE_LOSS_OPTIONS, dest_prefix="loss_")
        losses = {k: v for k, v in losses.items() if v is not None}
        if losses:
            given["losses"] = dataclasses.replace(base.refine.losses, **losses)  # validated by __post_init__
    if not given:
        return None
    return dataclasses.replace(base.refine if stage == "refine" else base.field(stage), **given)


def _add_stage(q: argparse.ArgumentParser, stage: str) -> None:
    """The options of a field or refine stage: its run config's, the preset name, the recipe overrides, the
    scan reading and the precision."""
    from refu.data.thuman import add_scan_arguments
    from refu.training.field import FieldRunConfig
    from refu.training.precision import PrecisionConfig
    from refu.training.refine import RefineRunConfig

    if stage == "refine":
        # --from is checked in _train_refine, with advice, rather than by argparse.
        add_options(q, RefineRunConfig, REFINE_OPTIONS, flags=_FLAGS, metavars=_METAVARS,
                    defaults={"init_from": None})
    else:
        # None: sized to the machine (see the fields' docstrings), the command line's defaults.
        add_options(q, FieldRunConfig, FIELD_OPTIONS, flags=_FLAGS, metavars=_METAVARS,
                    defaults={"workers": None, "cache_subjects": None})
    q.add_argument("--preset", choices=PRESET_NAMES, default="demo", help="architecture (refu.configs) and "
                   "training recipe (refu.training.recipes) (default: demo)")
    _add_resume(q)
    cls, names = _recipe_options(stage)
    group = q.add_argument_group("training numbers", "override the preset's recipe (default: the preset's values, "
                                 "saved with the run and compared on --resume)")
    add_options(group, cls, names, defaults=dict.fromkeys(names))
    if stage == "refine":
        from refu.training.refine_config import RefineLossWeights

        losses = q.add_argument_group("loss weights", "override the recipe's weights of eq. 11 (default: the preset "
                                      "recipe's, refu.training.refine_config; saved with the run and compared on "
                                      "--resume)")
        add_options(losses, RefineLossWeights, REFINE_LOSS_OPTIONS, flags=_LOSS_FLAGS,
                    defaults=dict.fromkeys(REFINE_LOSS_OPTIONS), dest_prefix="loss_")
    add_scan_arguments(q)
    add_options(q, PrecisionConfig, ("amp", "tf32"))


def build_parser() -> argparse.ArgumentParser:
    from refu.training.body import BodyRunConfig
    from refu.training.recipe import RecipeConfig

    p = argparse.ArgumentParser(prog="refu-train", description="Train ReFu's stages on a refu data folder.")
    sub = p.add_subparsers(dest="stage", required=True, metavar="STAGE")
    for stage, (short, long) in FIELD_STAGES.items():
        q = sub.add_parser(stage, help=short,
                           description=f"{long} Writes OUT/{stage}.safetensors, OUT/{stage}.training.safetensors, "
                                       f"OUT/log.csv and OUT/previews/. Multi-process: torchrun --nproc_per_node N "
                                       f"-m refu.scripts.train {stage} ...")
        _add_stage(q, stage)
        if stage == "fusion":
            q.add_argument("--views", type=int, choices=(2, 4), default=2, help="views the fusion field fuses: 2 "
                           "(source and back, the paper's default) or 4 (source, back, left and right: the 4-view "
                           "variant; saved in the checkpoint, refu-recon then renders and refines the side views "
                           "too); pass it again with --resume (default 2)")
    q = sub.add_parser("refine", help="the refinement stage: StyleGAN2 generator on coarse back views",
                       description="Train the refinement generator and its discriminator (non-saturating GAN + R1, "
                                   "masked L1, VGG perceptual loss with --vgg-weights) on coarse back views, warps "
                                   "and masks that the initial stage of --from renders once into OUT/cache/. Writes "
                                   "OUT/refine.safetensors (with --from's stages), OUT/refine.training.safetensors, "
                                   "OUT/log.csv and OUT/previews/. Multi-process: torchrun --nproc_per_node N -m "
                                   "refu.scripts.train refine ...")
    _add_stage(q, "refine")
    q.add_argument("--modulation", choices=("warped", "coarse_target", "adain"), default="warped",
                   help="style-block modulation: warped source features (the paper), or the Table 3 ablations "
                        "(a) coarse_target: features of the coarse back view, (b) adain: a pooled source style vector")
    q.add_argument("--width-multiplier", type=float, default=1.0, metavar="M",
                   help="every generator, source-encoder and FPN channel count times M (the preset's when 1): a "
                        "wider demo generator, to measure whether its narrow levels limit it; recorded in the "
                        "checkpoint, which refu-recon, refu-eval and refu-view load as they are (default 1)")
    q = sub.add_parser("all", help="the recipe: data, every stage, merge, evaluation, bundled assets",
                       description="Generate the synthetic data (train and held-out test folders), train the "
                                   "initial, refine, fusion and body stages, merge them into "
                                   "OUT/checkpoint.safetensors, evaluate it on the test subjects and (with "
                                   "--assets) copy it and sample inputs there. Seeded; run it again after an "
                                   "interruption and it skips finished steps and resumes the others.")
    add_options(q, RecipeConfig, RECIPE_OPTIONS)
    q.add_argument("--only", default=None, help="comma-separated steps to run, of: data, initial, refine, fusion, "
                   "body, merge, eval, assets (default: all, in that order)")
    q = sub.add_parser("body", help="the body estimator: image + mask -> Anny pose, shape and placement",
                       description="Train the body estimator on synthetic renders with a per-vertex loss through "
                                   "the differentiable body model (the inference pipeline follows it with body "
                                   "reference optimisation). Writes OUT/body.safetensors (with --from's stages), "
                                   "OUT/body.training.safetensors, OUT/log.csv and OUT/cache/.")
    add_options(q, BodyRunConfig, BODY_OPTIONS, flags=_FLAGS, metavars=_METAVARS)
    _add_resume(q)
    return p


def _fail(message: str) -> int:
    print(f"refu-train: {message}", file=sys.stderr)
    return 2


def _check_run_folder(args: argparse.Namespace, name: str) -> str | None:
    if args.force_resume and not args.resume:
        return "--force-resume goes with --resume"
    from refu.checkpoint import training_state_path

    # A run is its checkpoint or its training state: a run folder carried between sessions may hold only the
    # training state and log (checkpoints/refine-long), and that resumes.
    held = (args.out / name).exists() or training_state_path(args.out / name).is_file()
    if held and not args.resume:
        return (f"{args.out} already holds a run; pass --resume to continue it, or choose a new --out "
                "(nothing is overwritten)")
    if args.resume and not held:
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
    try:
        training = recipe_overrides(args, args.stage)
    except ValueError as err:
        return _fail(str(err))
    from refu.training.target_views import preset_with_views

    chosen = preset_with_views(preset(args.preset), args.views) if args.stage == "fusion" else preset(args.preset)
    run = FieldRunConfig(preset=chosen, stage=args.stage, scans=scan_options_from(args), training=training,
                         precision=PrecisionConfig(**options_from(args, PrecisionConfig, ("amp", "tf32"))),
                         **options_from(args, FieldRunConfig, FIELD_OPTIONS))
    try:
        path = train_field(run, resume=args.resume)
    except (FileNotFoundError, ValueError, CheckpointError, ImportError) as err:
        return _fail(str(err))
    print(f"checkpoint: {path}")
    return 0


def _train_body(args: argparse.Namespace) -> int:
    from refu.checkpoint import CheckpointError
    from refu.training.body import BodyRunConfig, train_body

    run = BodyRunConfig(**options_from(args, BodyRunConfig, BODY_OPTIONS))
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
    if not args.width_multiplier > 0:
        return _fail(f"--width-multiplier must be positive, got {args.width_multiplier}")
    refine = dataclasses.replace(chosen.refine, modulation=args.modulation)
    chosen = dataclasses.replace(chosen, refine=refine if args.width_multiplier == 1 else
                                 refine.widened(args.width_multiplier))
    try:
        training = recipe_overrides(args, "refine")
    except ValueError as err:
        return _fail(str(err))
    run = RefineRunConfig(preset=chosen, scans=scan_options_from(args), training=training,
                          precision=PrecisionConfig(**options_from(args, PrecisionConfig, ("amp", "tf32"))),
                          **options_from(args, RefineRunConfig, REFINE_OPTIONS))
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
    if not 0.0 <= args.refine_accessories <= 1.0:
        return _fail(f"--refine-accessories must be a rate in [0, 1], got {args.refine_accessories}")
    if args.synth_version not in (1, 2):
        return _fail(f"--synth-version must be 1 or 2, got {args.synth_version}")
    if args.views not in (2, 4):
        return _fail(f"--views must be 2 (source and back) or 4 (source, back, left, right), got {args.views}")
    config = RecipeConfig(**options_from(args, RecipeConfig, RECIPE_OPTIONS))
    try:
        path = run_recipe(config, only=only)
    except (FileNotFoundError, ValueError, RuntimeError, CheckpointError) as err:
        return _fail(str(err))
    print(f"checkpoint: {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
