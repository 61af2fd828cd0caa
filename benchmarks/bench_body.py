"""Body estimation on held-out synthetic subjects: per-vertex error of the estimator alone and after body
reference optimisation, in cm.

    python benchmarks/bench_body.py --data data/synth_demo --body-ckpt runs/body_demo/body.safetensors
                                    [--split test] [--views 8] [--ckpt runs/demo_initial/initial.safetensors]
                                    [--steps 50] [--threads 1]
    python benchmarks/bench_body.py --data data/synth_demo --init perturbed      # the fit alone
    python benchmarks/bench_body.py --data data/synth_demo --train runs/body_quick --train-steps 1500
                                    --train-views 16                             # train first, then measure

For every subject of ``--split`` and ``--views`` source views (the dataset's own draws, as in training)
it predicts the body from the framed view and its mask (``--init estimator``) or starts from the true
body with its shape, three joints and its placement perturbed (``--init perturbed``), then runs
:func:`refu.inputs.body_fit.optimise_body` against the silhouette and an occupancy field: the trained
initial field of ``--ckpt`` conditioned on the source view and the estimate's V_O, or, without
``--ckpt``, the ground-truth CLOTHED subject voxelised at 128^3 (what a perfect field would say).
``--sectors K`` fits the estimator's K most likely yaw sectors and keeps the lowest-energy fit.
Errors are mean distances between corresponding vertices of the estimate and the true body in the
source-canonical frame, in cm (the subject's ``cm_per_unit``). ``--train`` first trains an estimator
(``refu.training.body.train_body``, one thread) and reports how long it took.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch


def perturbed(truth, rng: np.random.Generator):
    """The true body with its phenotypes (sigma 0.12), three joints (sigma 0.15 rad per axis) and its
    placement (2% scale, 2.5 cm-ish translation) perturbed."""
    from refu.body.frames import Normalisation

    shape = {k: float(np.clip(v + rng.normal(0.0, 0.12), 0.0, 1.0)) for k, v in truth.shape.items()}
    pose = dict(truth.pose)
    for joint in ("upperarm01.L", "lowerleg01.R", "spine03"):
        pose[joint] = tuple(float(a) for a in np.add(pose.get(joint, (0.0, 0.0, 0.0)), rng.normal(0.0, 0.15, 3)))
    n = truth.normalisation
    return replace(truth, shape=shape, pose=pose, normalisation=Normalisation(
        n.scale * float(np.exp(rng.normal(0.0, 0.02))), tuple(np.add(n.translation, rng.normal(0.0, 0.025, 3)))))


def vertex_error_cm(body, params, true_vertices: np.ndarray, cm_per_unit: float) -> float:
    """Mean distance (cm) between the vertices of ``params`` and the corresponding ``true_vertices (V, 3)``."""
    return float(np.linalg.norm(body.pose(params).vertices - true_vertices, axis=1).mean()) * cm_per_unit


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", type=Path, default=Path("data/synth_demo"))
    p.add_argument("--split", default="test", help="split of index.json to measure on (default: test)")
    p.add_argument("--preset", choices=("paper", "demo", "test"), default="demo")
    p.add_argument("--body-ckpt", type=Path, default=None, help="checkpoint with a 'body' stage")
    p.add_argument("--ckpt", type=Path, default=None, help="checkpoint whose initial field is the occupancy")
    p.add_argument("--init", choices=("estimator", "perturbed"), default=None,
                   help="start from the estimator (default with --body-ckpt/--train) or a perturbed true body")
    p.add_argument("--views", type=int, default=8, help="source views per subject")
    p.add_argument("--steps", type=int, default=50, help="body-fit steps")
    p.add_argument("--sectors", type=int, default=1,
                   help="fit the estimator's K most likely yaw sectors and keep the lowest-energy fit (default 1)")
    p.add_argument("--seed", type=int, default=123, help="seeds the views (not the training seed: unseen yaws)")
    p.add_argument("--threads", type=int, default=None, help="torch threads (1 on a busy 2-core machine)")
    p.add_argument("--train", type=Path, default=None, metavar="OUT", help="train an estimator into OUT first")
    p.add_argument("--train-steps", type=int, default=1500)
    p.add_argument("--train-views", type=int, default=16, help="cached views per training subject")
    args = p.parse_args(argv)
    if args.threads is not None:
        torch.set_num_threads(args.threads)

    from refu.body.anny_backend import AnnyBody
    from refu.body.voxelize import voxelize
    from refu.configs import preset as get_preset
    from refu.data.dataset import RefuDataset, sample_config, source_canonical_rotation
    from refu.data.scans import load_scan
    from refu.inputs.body_estimator import BodyEstimator, canonical_params
    from refu.inputs.body_fit import VolumeOccupancy, optimise_body
    from refu.training.body import BodyRunConfig, subject_body, train_body

    if args.train is not None:
        start = time.perf_counter()
        args.body_ckpt = train_body(BodyRunConfig(data=args.data, out=args.train, preset=args.preset,
                                                  steps=args.train_steps, cache_views=args.train_views,
                                                  threads=args.threads or 1), progress=True)
        print(f"trained {args.train_steps} steps in {time.perf_counter() - start:.0f} s -> {args.body_ckpt}")
    init = args.init or ("estimator" if args.body_ckpt is not None else "perturbed")
    if init == "estimator" and args.body_ckpt is None:
        p.error("--init estimator needs --body-ckpt (or --train)")
    preset = get_preset(args.preset)
    body = AnnyBody(verbose=False)
    estimator = BodyEstimator.from_checkpoint(args.body_ckpt).eval() if init == "estimator" else None
    field = None
    if args.ckpt is not None:
        from refu.checkpoint import load_checkpoint, load_into
        from refu.fields import ImplicitField

        ckpt = load_checkpoint(args.ckpt, stages=("initial",))
        field = ImplicitField(preset.field_config("initial"))
        load_into(field, ckpt.stages["initial"], name=f"{args.ckpt} initial stage")
        field.eval().requires_grad_(False)
    dataset = RefuDataset(args.data, split=args.split, config=sample_config(preset), seed=args.seed,
                          views_per_subject=args.views)
    rng = np.random.default_rng(args.seed)
    rows = []
    print(f"{len(dataset.subjects)} subject(s) of split {args.split!r} x {args.views} views; init {init}; occupancy "
          f"{'initial field of ' + str(args.ckpt) if field is not None else 'ground-truth clothed subject (128^3)'}")
    print(f"{'subject':>14} {'yaw':>5} {'start cm':>9} {'fit cm':>7} {'fit s':>6}")
    for i, info in enumerate(dataset.subjects):
        truth_world = subject_body(dataset, i)
        mesh = load_scan(info, with_body=False).mesh if field is None else None
        for k in range(args.views):
            sample = dataset.assemble(i * args.views + k)
            yaw = float(sample.source_yaw)
            truth = canonical_params(truth_world, yaw)
            true_vertices = body.pose(truth).vertices
            cm = float(sample.cm_per_unit)
            if estimator is not None:
                candidates = estimator.predict_sectors(sample.image, sample.mask, body=body, k=args.sectors)[0]
            else:
                candidates = [perturbed(truth, rng)]
            fits = []
            if field is None:
                R = source_canonical_rotation(yaw)
                truth_occupancy = VolumeOccupancy.from_mesh(mesh.vertices @ R.T, mesh.faces, resolution=128)
            for start_params in candidates:
                if field is None:
                    occupancy = truth_occupancy
                else:
                    posed = body.pose(start_params)
                    volume = voxelize(posed.vertices, posed.faces, resolution=preset.body_resolution)
                    volume = torch.from_numpy(volume.astype(np.float32))[None, None]
                    with torch.no_grad():
                        condition = field.encode(sample.image[None], volume, sample.source_camera)
                    occupancy = field.query_fn(condition)
                fits.append(optimise_body(body, start_params, occupancy=occupancy, mask=sample.mask[0],
                                          camera=sample.source_camera, steps=args.steps))
            fit = min(fits, key=lambda f: f.losses[f.best_step]["total"])
            rows.append((vertex_error_cm(body, candidates[0], true_vertices, cm),
                         vertex_error_cm(body, fit.after, true_vertices, cm), sum(f.seconds for f in fits)))
            print(f"{info.id:>14} {yaw:5.0f} {rows[-1][0]:9.2f} {rows[-1][1]:7.2f} {rows[-1][2]:6.2f}", flush=True)
    start_cm, fit_cm, seconds = (np.array(c) for c in zip(*rows))
    print(f"mean over {len(rows)} views: {'estimator' if init == 'estimator' else 'perturbed start'} "
          f"{start_cm.mean():.2f} cm (median {np.median(start_cm):.2f}), after body fit {fit_cm.mean():.2f} cm "
          f"(median {np.median(fit_cm):.2f}), fit {seconds.mean():.2f} s per view ({args.steps} steps"
          f"{f' x {args.sectors} sectors' if args.sectors > 1 else ''})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
