"""The body stage, old path and new side by side on held-out synthetic renders: the estimator's two facing sectors
with 50 steps of body reference optimisation (``LEGACY_BODY_STAGE``) against MediaPipe's 3D landmarks as the start
(``refu.inputs.landmark_init``; a person whose face is not towards the camera from the estimator's sectors that
agree with MediaPipe's facing) with a shorter fit (``BodyStageSettings()``): per-vertex body error (cm), facing
error (degrees) and the stage's seconds.

    python benchmarks/bench_body_init.py --ckpt assets/demo.safetensors --data data/heldout_s1
                                         [--yaws 0,30,330,90,270,180] [--steps-old 50] [--steps-new 20]
                                         [--after-landmarks 0] [--away estimator] [--threads 1] [--subjects N]

Held-out data: ``refu-synth --out data/heldout_s1 --subjects 6 --seed 1 --test-fraction 1`` (seed 1: subjects the
demo checkpoint never trained on). Every subject is rendered from every ``--yaws`` source yaw (the dataset's own
renderer and framing, as in training), framed as a tensor input (``frame_inputs``), MediaPipe runs on the framed
view (``keypoints_for``; its time is counted in both paths, as the body stage counts it), then each path runs
``refu.pipeline.body.estimated_body``. Errors: mean distance between corresponding vertices of the fitted and the
true body in the source-canonical frame (cm, the subject's ``cm_per_unit``); facing: the difference of the yaws of
the global rotations (the way the body faces). ``front`` rows are views whose true facing is within 90 degrees of
the camera. Needs the photo extra (MediaPipe); without it the new path is the estimator's, as in the pipeline.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch


def facing_deg(params) -> float:
    """Yaw (degrees) of the body's forward axis under its global rotation."""
    from scipy.spatial.transform import Rotation

    R = Rotation.from_rotvec(params.global_rotation).as_matrix()
    return float(np.degrees(np.arctan2(R[0, 2], R[2, 2])))


def angle_between(a: float, b: float) -> float:
    """|a - b| in degrees, wrapped into [0, 180]."""
    return abs((a - b + 180.0) % 360.0 - 180.0)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--ckpt", type=Path, default=Path("assets/demo.safetensors"))
    p.add_argument("--data", type=Path, default=Path("data/heldout_s1"))
    p.add_argument("--split", default="test")
    p.add_argument("--subjects", type=int, default=None, help="only the first N subjects")
    p.add_argument("--yaws", default="0,30,330,90,270,180", help="source yaws (degrees), comma-separated")
    p.add_argument("--steps-old", type=int, default=50)
    p.add_argument("--steps-new", type=int, default=20)
    p.add_argument("--after-landmarks", type=int, default=0,
                   help="estimator sectors fitted after the landmark start too (new path)")
    p.add_argument("--no-old", action="store_true", help="measure the new path only")
    p.add_argument("--away", choices=("landmarks", "estimator"), default="estimator",
                   help="new path: what starts a person whose face is not towards the camera (BodyStageSettings.away)")
    p.add_argument("--estimator-path", action="store_true",
                   help="also the path without MediaPipe: the estimator's sectors with the new fit sampling "
                        "(--steps-old steps)")
    p.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)

    from refu.data.dataset import RefuDataset, sample_config
    from refu.inputs.body_estimator import canonical_params
    from refu.inputs.photo import mediapipe_available
    from refu.pipeline import Reconstructor
    from refu.pipeline.body import LEGACY_BODY_STAGE, BodyStageSettings, estimated_body, keypoints_for
    from refu.pipeline.stages import frame_inputs
    from refu.training.body import subject_body

    rec = Reconstructor.from_checkpoint(args.ckpt)
    if rec.estimator is None:
        p.error(f"{args.ckpt} has no body stage")
    body, preset = rec.body_model(), rec.preset
    yaws = [float(y) for y in args.yaws.split(",") if y.strip()]
    new_settings = BodyStageSettings(estimator_after_landmarks=args.after_landmarks, landmark_steps=args.steps_new,
                                     away=args.away)
    paths = ([] if args.no_old else [("old", LEGACY_BODY_STAGE, args.steps_old)]) + [
        ("new", new_settings, args.steps_new)]
    if args.estimator_path:
        paths.append(("est", replace(new_settings, start="estimator"), args.steps_old))
    base = sample_config(preset)
    first = RefuDataset(args.data, split=args.split, config=base, seed=0, views_per_subject=1)
    n = len(first.subjects) if args.subjects is None else min(args.subjects, len(first.subjects))
    print(f"{n} subject(s) of {args.data} x yaws {yaws}; MediaPipe {'installed' if mediapipe_available() else 'ABSENT'}"
          f"; {args.threads} thread(s); old: {args.steps_old} steps x 2 estimator sectors, 2000 occupancy vertices; "
          f"new: {args.steps_new} steps from the landmarks (+{args.after_landmarks} sectors), "
          f"{new_settings.occupancy_vertices} vertices")
    print(f"{'subject':>14} {'yaw':>4} {'facing':>6} {'det s':>5} " + " ".join(
        f"{name + ' cm':>7} {name + ' deg':>7} {name + ' s':>6}" for name, _, _ in paths) + "  new path's start")
    rows = []
    for yaw in yaws:
        dataset = RefuDataset(args.data, split=args.split, config=replace(base, source_yaws=(yaw,)), seed=0,
                              views_per_subject=1)
        for i in range(n):
            sample = dataset.assemble(i)
            truth = canonical_params(subject_body(dataset, i), float(sample.source_yaw))
            true_vertices = body.pose(truth).vertices
            cm = float(sample.cm_per_unit)
            true_facing = facing_deg(truth)
            inputs = frame_inputs(sample.image, sample.mask, camera=sample.source_camera, background=(1.0, 1.0, 1.0))
            t0 = time.perf_counter()
            keypoints, _ = keypoints_for(inputs, enabled=True)
            detect = time.perf_counter() - t0
            row = {"front": angle_between(true_facing, 0.0) < 90.0, "detect": detect}
            cells, how = [], ""
            for name, settings, steps in paths:
                t0 = time.perf_counter()
                posed = estimated_body(rec.estimator, body, rec.initial, inputs, steps=steps,
                                       resolution=preset.body_resolution, keypoints=keypoints, settings=settings)
                seconds = time.perf_counter() - t0 + detect
                err = float(np.linalg.norm(body.pose(posed.params).vertices - true_vertices, axis=1).mean()) * cm
                fe = angle_between(facing_deg(posed.params), true_facing)
                row[name] = (err, fe, seconds)
                cells.append(f"{err:7.2f} {fe:7.1f} {seconds:6.2f}")
                if name == "new":
                    how = posed.notes[0].split(",")[0].replace("body: ", "")
            rows.append(row)
            print(f"{dataset.subjects[i].id:>14} {yaw:4.0f} {true_facing:6.0f} {detect:5.2f} " + " ".join(cells)
                  + f"  {how}", flush=True)
    for label, keep in (("all", lambda r: True), ("front", lambda r: r["front"]), ("away", lambda r: not r["front"])):
        chosen = [r for r in rows if keep(r)]
        if not chosen:
            continue
        parts = []
        for name, _, _ in paths:
            err, fe, sec = (np.array(c) for c in zip(*(r[name] for r in chosen)))
            parts.append(f"{name}: {err.mean():.2f} cm (median {np.median(err):.2f}), facing {fe.mean():.1f} deg "
                         f"(max {fe.max():.0f}), {sec.mean():.2f} s (max {sec.max():.2f})")
        print(f"{label:>5} ({len(chosen)} views): " + " | ".join(parts))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
