"""Training the pose lifter (``refu.body.pose_lifter``, issue 15): MediaPipe over renders of the training subjects
(:func:`harvest`, which renders through the pipeline's framing and therefore lives here, not in ``refu.body``), then
the regressors cross-validated subject-wise and the best one written to the tracked npz::

    python -m refu.training.pose_lifter --data data/demo/train [--cache runs/lifter_views.npz] [--yaws 0,30,...]
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

import numpy as np

from refu.body.pose_lifter import (DEFAULT_PATH, DEFAULT_YAWS, NAMES, cross_validate, fit_lifter, fit_mlp_lifter,
                                   training_set, view_arrays)


def harvest(data: Path, yaws: tuple[float, ...], cache: Path, *, ckpt: Path, every: int = 20) -> dict:
    """MediaPipe over every subject of ``data`` (all splits) rendered from every source yaw in ``yaws`` (the
    dataset's renderer and framing, as the bench renders), with the true keypoints; kept in ``cache`` (an npz,
    written every ``every`` views and reused: views already there are not rendered again). Returns the arrays:
    ``uv (N, 21, 2)``, ``vis (N, 21)``, ``world (N, 21, 3)``, ``truth (N, 21, 3)`` (true keypoints in the axes of
    ``KeypointTargets.world``), ``subject (N,)``, ``yaw (N,)``."""
    import torch

    from refu.body.anny_backend import AnnyBody
    from refu.data.dataset import RefuDataset, sample_config
    from refu.inputs.body_estimator import canonical_params
    from refu.pipeline import Reconstructor
    from refu.pipeline.body import keypoints_for
    from refu.pipeline.stages import frame_inputs
    from refu.training.body import subject_body

    got = dict(np.load(cache)) if cache.exists() else {}
    rows = {k: list(v) for k, v in got.items()} or {k: [] for k in ("uv", "vis", "world", "truth", "subject", "yaw")}
    done = {(str(s), float(y)) for s, y in zip(rows["subject"], rows["yaw"])}
    base = sample_config(Reconstructor.from_checkpoint(ckpt).preset)
    body = AnnyBody(verbose=False)
    t0, count = time.perf_counter(), 0
    for split in ("train", "test"):
        for yaw in yaws:
            dataset = RefuDataset(data, split=split, config=replace(base, source_yaws=(yaw,)), seed=0,
                                  views_per_subject=1)
            for i, info in enumerate(dataset.subjects):
                if (info.id, yaw) in done:
                    continue
                sample = dataset.assemble(i)
                truth = canonical_params(subject_body(dataset, i), float(sample.source_yaw))
                inputs = frame_inputs(sample.image, sample.mask, camera=sample.source_camera,
                                      background=(1.0, 1.0, 1.0))
                with torch.no_grad():
                    targets, _ = keypoints_for(inputs, enabled=True)
                    mesh = body.pose(truth)
                if targets is None or targets.world is None:
                    continue
                K = mesh.keypoints[[mesh.keypoint_names.index(n) for n in NAMES]]
                to_targets = np.asarray(inputs.camera.R_world_cam) @ np.diag([1.0, -1.0, -1.0])
                uv, vis, world = view_arrays(targets)
                for key, value in (("uv", uv), ("vis", vis), ("world", world), ("truth", K @ to_targets),
                                   ("subject", info.id), ("yaw", yaw)):
                    rows[key].append(value)
                count += 1
                if count % every == 0:
                    _write(cache, rows)
                    print(f"{len(rows['yaw'])} views ({time.perf_counter() - t0:.0f} s)", flush=True)
    _write(cache, rows)
    return {k: np.asarray(v) for k, v in rows.items()}


def _write(cache: Path, rows: dict) -> None:
    cache.parent.mkdir(parents=True, exist_ok=True)
    np.savez(cache, **{k: np.asarray(v) for k, v in rows.items()})


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", type=Path, required=True, help="training subjects (never the held-out ones)")
    p.add_argument("--cache", type=Path, default=Path("runs/lifter_views.npz"),
                   help="MediaPipe's landmarks and the truth per view, reused (views there are not rendered again)")
    p.add_argument("--yaws", default=",".join(f"{y:.0f}" for y in DEFAULT_YAWS), help="source yaws (degrees)")
    p.add_argument("--ckpt", type=Path, default=Path("assets/demo.safetensors"), help="for the preset's framing")
    p.add_argument("--ridge", type=float, default=None, help="ridge penalty (default: the best cross-validated)")
    p.add_argument("--ridge-only", action="store_true", help="ridge regressions only (no MLP)")
    p.add_argument("--out", type=Path, default=DEFAULT_PATH)
    args = p.parse_args(argv)
    if "demo/test" in str(args.data).replace("\\", "/"):
        raise SystemExit("the lifter is fitted to training subjects; data/demo/test is held out")
    import torch

    torch.set_num_threads(1)
    views = harvest(args.data, tuple(float(y) for y in args.yaws.split(",") if y.strip()), args.cache, ckpt=args.ckpt)
    X, Y, who = training_set(views)
    print(f"{len(views['yaw'])} views of {len(np.unique(who))} subjects, {len(X)} with mirror images")
    fits: dict[str, Callable] = {f"ridge {r:g}": (lambda X, Y, r=r: fit_lifter(X, Y, ridge=r))
                                 for r in (args.ridge,) if r is not None} or {
        f"ridge {r:g}": (lambda X, Y, r=r: fit_lifter(X, Y, ridge=r)) for r in (3.0, 30.0, 300.0)}
    if not args.ridge_only:
        fits["mlp"] = lambda X, Y: fit_mlp_lifter(X, Y)
    scores = {}
    for name, fit in fits.items():
        scores[name] = cross_validate(X, Y, who, fit)
        sc = scores[name]
        print(f"{name}: limb directions {sc['mediapipe_deg']:.2f} deg (MediaPipe) -> {sc['lifter_deg']:.2f} deg, "
              f"torso yaw {sc['mediapipe_torso_deg']:.2f} -> {sc['lifter_torso_deg']:.2f} deg (subject-wise 5-fold, "
              f"{sc['views']} views with mirror images)", flush=True)
    best = min(scores, key=lambda n: scores[n]["lifter_deg"])
    fits[best](X, Y).save(args.out, model=best, views=len(views["yaw"]),
                          yaws=np.asarray(sorted(set(views["yaw"].tolist()))),
                          cv_limb_deg=[scores[best]["mediapipe_deg"], scores[best]["lifter_deg"]])
    print(f"wrote {args.out} ({best}, the lowest cross-validated limb error)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
