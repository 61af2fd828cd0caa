"""The photo-like source appearance (``refu.data.appearance``): a contact sheet of held-out views, flat against
photo-like, and the augmentation's cost per image.

    python benchmarks/bench_appearance.py --data /tmp/i15-heldout [--split test] [--subjects 3] [--views 2]
                                          [--size 256] [--out /tmp/bench_appearance.png] [--repeats 20]

Each row is one source view of a ``--split`` subject, drawn by the dataset as training draws it (demo preset
sizes and camera, ``refine`` stage): the flat albedo render over white (what every stage trained on before issue
15), the training appearance (``AppearanceConfig.photo()``: shaded, over viser's packaged HDRI photographs,
jittered, blurred, JPEG'd), the body estimator's demo recipe (the same, half of it cut out over white through
an imperfect mask as ``refu-recon`` frames a photo) and the evaluation appearance
(``AppearanceConfig.photo("heldout")``: the same over scikit-image's photographs, which training never sees).
The sheet is written to ``--out`` and its path printed.

With ``--ckpt`` (a checkpoint with a body stage, e.g. ``assets/demo.safetensors``) it then measures the body
estimator on the held-out views of every subject from ``--yaws``, flat against photo-like over the HELD-OUT
photographs (``AppearanceConfig.photo("heldout")``, one draw per view), fed four ways: ``flat`` (the framed render
tensor, as trained), ``photo`` (the photo-like tensor, backdrop visible), ``photo+mask`` (the photo-like picture
as an array through the pipeline's framing with the TRUE mask: composited over white, as ``refu-recon`` does with
``--mask``) and ``photo+auto`` (the same with the mask found by the pipeline, MediaPipe when installed; a picture
it refuses is counted and left out). Per way: the estimator alone (its most likely sector) and, with
``--fit-steps N``, the pipeline's body stage (``refu.pipeline.body.estimated_body``, MediaPipe keypoints when
found, N steps): mean per-vertex error (cm) and facing error (degrees) against the true body, framed results
mapped back through the framing's similarity (as ``bench_photo.py`` does).

    python benchmarks/bench_appearance.py --data data/demo/test --ckpt assets/demo.safetensors [--fit-steps 20]

``--masks``: on the same ``--yaws`` views, flat and photo-like over either set of photographs, the share in which
the pipeline's automatic mask (``segmentation="auto"``, MediaPipe when installed) finds a person and its IoU with
the true mask.

Cost: milliseconds per image of :func:`apply_appearance` alone (the photographs already read, the render and the
face normals given), over ``--repeats`` draws per view, for the training mix and for each step forced on (every
probability 1 for that step alone); the render of the view is timed beside it for scale.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace
from pathlib import Path

import numpy as np


def _label(tile: np.ndarray, text: str) -> np.ndarray:
    import cv2

    strip = np.full((20, tile.shape[1], 3), 255, np.uint8)
    cv2.putText(strip, text[:60], (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (40, 40, 40), 1, cv2.LINE_AA)
    return np.concatenate([tile, strip], axis=0)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", type=Path, required=True, help="refu-synth folder of held-out subjects")
    p.add_argument("--split", default="test")
    p.add_argument("--subjects", type=int, default=3, help="first N subjects of the split")
    p.add_argument("--views", type=int, default=2, help="source views per subject")
    p.add_argument("--size", type=int, default=256, help="image side (demo 256)")
    p.add_argument("--seed", type=int, default=7, help="seeds the views and their appearance")
    p.add_argument("--repeats", type=int, default=20, help="timed draws per view")
    p.add_argument("--out", type=Path, default=Path("/tmp/bench_appearance.png"))
    p.add_argument("--ckpt", type=Path, default=None, help="also measure this checkpoint's body estimator")
    p.add_argument("--yaws", default="0,30,330,90,270,180", help="source yaws of the estimator views")
    p.add_argument("--fit-steps", type=int, default=0, help="also run the pipeline's body stage (N steps)")
    p.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    p.add_argument("--masks", action="store_true",
                   help="also: the pipeline's automatic mask (MediaPipe when installed) on the --yaws views")
    args = p.parse_args(argv)
    import torch

    torch.set_num_threads(args.threads)

    from refu.cameras import Camera
    from refu.configs import preset
    from refu.data.appearance import AppearanceConfig, PhotoBank
    from refu.data.contact_sheet import contact_sheet, save_rgb
    from refu.data.dataset import RefuDataset, sample_config

    base = replace(sample_config(preset("demo"), "refine"), image_size=args.size)
    from refu.training.body_config import body_training

    looks = {"flat": AppearanceConfig(), "photo (train)": AppearanceConfig.photo(),
             "body demo recipe": body_training("demo").appearance,
             "photo (held-out)": AppearanceConfig.photo("heldout")}
    t0 = time.perf_counter()
    banks = {"train": PhotoBank("train"), "heldout": PhotoBank("heldout")}
    load_ms = (time.perf_counter() - t0) * 1e3
    datasets = {name: RefuDataset(args.data, split=args.split, config=replace(base, appearance=look), seed=args.seed,
                                  views_per_subject=args.views) for name, look in looks.items()}
    first = next(iter(datasets.values()))
    n = min(args.subjects, len(first.subjects))
    tiles, render_ms = [], []
    costs: dict[str, list[float]] = {}
    for i in range(n):
        for k in range(args.views):
            item = i * args.views + k
            for name, dataset in datasets.items():
                sample = dataset.assemble(item)
                image = (sample.image.permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)
                tiles.append(_label(image, f"{first.subjects[i].id} yaw {float(sample.source_yaw):.0f}: {name}"))
            camera = replace(base.camera, pitch=float(sample.pitch)).with_yaw(float(sample.source_yaw))
            render_ms.append(time_view(first._subject(i), camera, banks, costs, seed=[args.seed, item],
                                       repeats=args.repeats))
    sheet = contact_sheet(tiles, columns=len(looks))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    save_rgb(args.out, sheet)
    print(f"contact sheet ({n} subject(s) x {args.views} views; columns: {', '.join(looks)}): {args.out}")
    print(f"{args.size}^2 images; photographs read once: {len(banks['train'])} train (viser HDRI), "
          f"{len(banks['heldout'])} held-out (skimage) in {load_ms:.0f} ms; camera {Camera().model}")
    print(f"render of the view (for scale): {np.mean(render_ms):.1f} ms (median {np.median(render_ms):.1f})")
    for label, ms in costs.items():
        print(f"apply_appearance, {label:>12}: {np.mean(ms):6.2f} ms per image (median {np.median(ms):.2f}, "
              f"max {np.max(ms):.2f}, {len(ms)} draws)")
    if args.masks:
        mask_check(args)
    if args.ckpt is not None:
        estimator_gap(args)
    return 0


def mask_check(args) -> None:
    """Share of the ``--yaws`` views in which the pipeline's automatic mask (``segmentation="auto"``: MediaPipe
    when installed) finds a person, and its IoU with the true mask, per appearance."""
    from refu.configs import preset
    from refu.data.appearance import AppearanceConfig
    from refu.data.dataset import RefuDataset, sample_config
    from refu.inputs.image import from_array
    from refu.inputs.mask import NoPersonError, foreground_mask, mask_iou

    base = sample_config(preset("demo"), "refine")
    yaws = [float(y) for y in args.yaws.split(",") if y.strip()]
    print(f"automatic masks on {args.data} ({args.split}) x yaws {yaws}:")
    for name, look in (("flat", AppearanceConfig()), ("photo (train)", AppearanceConfig.photo()),
                       ("photo (held-out)", AppearanceConfig.photo("heldout"))):
        ious, missed = [], 0
        for yaw in yaws:
            dataset = RefuDataset(args.data, split=args.split, config=replace(base, source_yaws=(yaw,),
                                                                               appearance=look), seed=args.seed)
            for i in range(min(args.subjects, len(dataset.subjects)) if args.subjects else len(dataset.subjects)):
                sample = dataset.assemble(i)
                picture = np.round(sample.image.permute(1, 2, 0).numpy() * 255).astype(np.uint8)
                try:
                    found = foreground_mask(from_array(picture), segmentation="auto")
                except NoPersonError:
                    missed += 1
                    continue
                ious.append(mask_iou(found.mask, sample.mask[0].numpy()))
        n = len(ious) + missed
        print(f"  {name:>16}: person found in {len(ious)} of {n} views ({100 * len(ious) / n:.0f}%), mask IoU median "
              f"{np.median(ious) if ious else float('nan'):.3f}, mean {np.mean(ious) if ious else float('nan'):.3f}, "
              f"min {np.min(ious) if ious else float('nan'):.3f}")


def time_view(entry, camera, banks, costs: dict[str, list[float]], *, seed: list[int], repeats: int) -> float:
    """Render one view of the dataset's cached subject ``entry`` (returns its ms) and time ``apply_appearance`` on
    it ``repeats`` times for the training mix and each step forced on alone (ms appended to ``costs``)."""
    from refu.data.appearance import AppearanceConfig, apply_appearance, face_normals

    forced = {"shading": dict(shading_probability=1.0), "background": dict(background_probability=1.0),
              "jitter": dict(jitter_probability=1.0), "blur": dict(blur_probability=1.0),
              "jpeg": dict(jpeg_probability=1.0), "cut-out": dict(recomposite_probability=1.0)}
    timed = {"training mix": AppearanceConfig.photo(),
             **{k: replace(AppearanceConfig(), **v) for k, v in forced.items()}}
    t0 = time.perf_counter()
    view = entry.renderer.render(camera)
    render_ms = (time.perf_counter() - t0) * 1e3
    normals = face_normals(entry.scan.mesh.vertices, entry.scan.mesh.faces) @ camera.R_world_cam.astype(np.float32)
    for label, cfg in timed.items():
        for r in range(repeats):
            rng = np.random.default_rng([*seed, r])
            t0 = time.perf_counter()
            apply_appearance(view, normals, cfg, rng, photos=banks[cfg.backgrounds])
            costs.setdefault(label, []).append((time.perf_counter() - t0) * 1e3)
    return render_ms


WAYS = ("flat", "photo", "photo+mask", "photo+auto")


def estimator_gap(args) -> None:
    """The body estimator (alone and, with ``--fit-steps``, the body stage) on flat and photo-like held-out views;
    see the module docstring."""
    from bench_body_init import angle_between, facing_deg
    from bench_photo import framed_similarity

    from refu.data.appearance import AppearanceConfig
    from refu.data.dataset import RefuDataset, sample_config
    from refu.inputs.body_estimator import canonical_params
    from refu.pipeline import ReconstructionError, Reconstructor
    from refu.pipeline.body import BodyStageSettings, estimated_body, keypoints_for
    from refu.pipeline.stages import frame_inputs
    from refu.training.body import subject_body

    rec = Reconstructor.from_checkpoint(args.ckpt)
    if rec.estimator is None:
        raise SystemExit(f"{args.ckpt} has no body stage")
    body, base = rec.body_model(), sample_config(rec.preset)
    yaws = [float(y) for y in args.yaws.split(",") if y.strip()]
    rows: dict[str, list[tuple[float, ...]]] = {w: [] for w in WAYS}
    refused = 0
    print(f"estimator of {args.ckpt} on {args.data} ({args.split}) x yaws {yaws}; fit steps {args.fit_steps}")
    print(f"{'subject':>14} {'yaw':>4} " + " ".join(f"{w + ' cm':>13} {'deg':>7}" for w in WAYS)
          + "   (estimator / body stage)")
    for yaw in yaws:
        config = replace(base, source_yaws=(yaw,))
        flat = RefuDataset(args.data, split=args.split, config=config, seed=args.seed)
        photo = RefuDataset(args.data, split=args.split, config=replace(
            config, appearance=AppearanceConfig.photo("heldout")), seed=args.seed)
        for i in range(min(args.subjects, len(flat.subjects)) if args.subjects else len(flat.subjects)):
            a, b = flat.assemble(i), photo.assemble(i)
            truth = canonical_params(subject_body(flat, i), yaw)
            true_vertices, cm = body.pose(truth).vertices, float(a.cm_per_unit)
            picture = np.round(b.image.permute(1, 2, 0).numpy() * 255).astype(np.uint8)
            inputs = {"flat": frame_inputs(a.image, a.mask, camera=a.source_camera, background=(1.0, 1.0, 1.0)),
                      "photo": frame_inputs(b.image, b.mask, camera=b.source_camera, background=(1.0, 1.0, 1.0)),
                      "photo+mask": frame_inputs(picture, (a.mask[0].numpy() > 0.5), camera=a.source_camera,
                                                 background=(1.0, 1.0, 1.0))}
            try:
                inputs["photo+auto"] = frame_inputs(picture, None, camera=a.source_camera, background=(1.0, 1.0, 1.0))
            except ReconstructionError:
                refused += 1
            cells = []
            for way in WAYS:
                if way not in inputs:
                    cells.append(f"{'refused':>13} {'':>7}")
                    continue
                x = inputs[way]
                s, t = (1.0, np.zeros(3)) if x.framing is None else framed_similarity(x.framing, x.camera)
                params = rec.estimator.predict(x.image, x.mask, body=body)[0]
                fit = params
                if args.fit_steps:
                    keypoints, _ = keypoints_for(x, enabled=True)
                    fit = estimated_body(rec.estimator, body, rec.initial, x, steps=args.fit_steps,
                                         resolution=rec.preset.body_resolution, keypoints=keypoints,
                                         settings=BodyStageSettings()).params
                errs = [float(np.linalg.norm((body.pose(q).vertices - t) / s - true_vertices, axis=1).mean()) * cm
                        for q in (params, fit)]
                degs = [angle_between(facing_deg(q), facing_deg(truth)) for q in (params, fit)]
                rows[way].append((errs[0], degs[0], errs[1], degs[1]))
                cells.append(f"{errs[0]:6.2f}/{errs[1]:6.2f} {degs[0]:3.0f}/{degs[1]:3.0f}")
            print(f"{flat.subjects[i].id:>14} {yaw:4.0f} " + " ".join(cells), flush=True)
    print(f"means (estimator alone{'; after the body stage' if args.fit_steps else ''}):")
    for way, r in rows.items():
        if not r:
            continue
        e = np.array(r)
        after = (f"; body stage {e[:, 2].mean():.2f} cm (median {np.median(e[:, 2]):.2f}), facing {e[:, 3].mean():.1f} "
                 f"deg, within 30 deg {np.mean(e[:, 3] <= 30) * 100:.0f}%") if args.fit_steps else ""
        print(f"  {way:>10} ({len(r)} views): estimator {e[:, 0].mean():.2f} cm (median {np.median(e[:, 0]):.2f}), "
              f"facing {e[:, 1].mean():.1f} deg, within 30 deg {np.mean(e[:, 1] <= 30) * 100:.0f}%{after}")
    if refused:
        print(f"  photo+auto: {refused} picture(s) refused (no person found)")


if __name__ == "__main__":
    raise SystemExit(main())
