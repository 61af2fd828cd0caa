"""The real-photo path on held-out synthetic subjects composited over real photographs: mask IoU of MediaPipe's
segmentation and of the colour model, body error of the estimator alone and after body reference optimisation
(with MediaPipe's keypoints when the ``photo`` extra is installed), and the final mesh's Chamfer distance with
the estimated and with the ground-truth body.

    python benchmarks/bench_photo.py --ckpt runs/demo/checkpoint.safetensors [--data data/demo/test]
                                     [--split test] [--views 2] [--resolution 128] [--steps 50] [--threads 1]
                                     [--keypoint-ablation]

For every subject of ``--split`` and ``--views`` source views (the dataset's own draws, as in bench_body.py) the
source render is composited, through its exact mask, over a crop of one of scikit-image's bundled photographs
(``skimage.data``: rocket, coffee, chelsea, the stereo motorcycle's left view, immunohistochemistry; cycled per
view, the square centre crop resized to the render's size). Per view:

- mask IoU against the render's own mask of ``foreground_mask(segmentation="mediapipe")`` ("miss" when MediaPipe
  finds nobody) and of ``segmentation="colour"``, and which mask the pipeline used (``segmentation="auto"``; where
  the default refuses the picture because MediaPipe finds nobody, the view is measured with ``"colour"``, marked
  ``*``, and counted);
- ``Reconstructor.reconstruct`` of the composite as a plain array (mask, framing and body all estimated, the
  pipeline's defaults): body error (cm, mean distance between corresponding vertices) of the estimator's body and
  of the fitted one against the true body in the source-canonical frame; with ``--keypoint-ablation`` (extra
  installed) the same fit without keypoints too;
- Chamfer distance (cm, 10,000 samples) of the fused mesh (the initial one when the checkpoint has no fusion
  stage) against the ground truth, with the estimated body and with the true body (passed posed).

The pipeline frames the composite by the mask it found, so its world differs from the render's by a similarity;
results are mapped back through it (the image-plane similarity of the framing, as a world scale about the origin
and a shift along the source camera's image axes: exact for the orthographic camera, within the perspective
camera's small depth magnification otherwise) before they are compared.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

BACKGROUNDS = ("rocket", "coffee", "chelsea", "motorcycle", "immunohistochemistry")
REFERENCE_BACKGROUNDS = ("white",)
"""Not photos: the training renders' own backdrop, for a reference run (``--backgrounds white``)."""


def background_photo(name: str, size: int) -> np.ndarray:
    """(size, size, 3) float32 sRGB: the centre square of a photograph bundled with scikit-image, resized."""
    import cv2
    import skimage.data

    if name == "white":
        return np.ones((size, size, 3), np.float32)
    photo = skimage.data.stereo_motorcycle()[0] if name == "motorcycle" else getattr(skimage.data, name)()
    h, w = photo.shape[:2]
    side = min(h, w)
    y0, x0 = (h - side) // 2, (w - side) // 2
    crop = np.ascontiguousarray(photo[y0:y0 + side, x0:x0 + side, :3])
    return cv2.resize(crop, (size, size), interpolation=cv2.INTER_AREA).astype(np.float32) / 255.0


def framed_similarity(framed, camera) -> tuple[float, np.ndarray]:
    """(s, t): the framing ``framed`` (image-plane ``p' = s p + b``, original and framed images the size of
    ``camera``) as a world map ``x_framed = s x + t`` for the yaw-0, pitch-0 source ``camera``."""
    if camera.yaw != 0.0 or camera.pitch != 0.0:
        raise ValueError("the framing is mapped for a yaw-0, pitch-0 source camera")
    S = camera.resolution
    s = float(framed.transform[0, 0])
    offset = s - 1.0 + (1.0 - s) / S + 2.0 * framed.transform[:, 2] / S  # u' = s u + offset (normalised units)
    h = camera.half_extent
    return s, np.array([h * offset[0], -h * offset[1], 0.0])  # image x = world +X, image y = world -Y


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--ckpt", type=Path, default=None,
                   help="checkpoint with initial (+ fusion) and body stages "
                        "(default: runs/demo/checkpoint.safetensors)")
    p.add_argument("--data", type=Path, default=Path("data/demo/test"))
    p.add_argument("--split", default="test", help="split of index.json to measure on (default: test)")
    p.add_argument("--views", type=int, default=2, help="source views per subject (default 2)")
    p.add_argument("--subjects", type=int, default=None, help="only the first N subjects")
    p.add_argument("--resolution", type=int, default=128, help="occupancy-grid resolution of the meshes")
    p.add_argument("--steps", type=int, default=50, help="body-fit steps")
    p.add_argument("--seed", type=int, default=123, help="seeds the views")
    p.add_argument("--backgrounds", default=",".join(BACKGROUNDS),
                   help=f"comma-separated, from {BACKGROUNDS + REFERENCE_BACKGROUNDS} (white: a reference run)")
    p.add_argument("--keypoint-ablation", action="store_true",
                   help="also fit the body without keypoints (photo extra only; one more body fit per view)")
    p.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    ckpt = args.ckpt or Path("runs/demo/checkpoint.safetensors")
    if not ckpt.exists():
        p.error(f"no checkpoint at {ckpt}; pass --ckpt")
    backgrounds = tuple(b.strip() for b in args.backgrounds.split(",") if b.strip())
    if not backgrounds or any(b not in BACKGROUNDS + REFERENCE_BACKGROUNDS for b in backgrounds):
        p.error(f"--backgrounds must name some of {BACKGROUNDS + REFERENCE_BACKGROUNDS}")

    from refu.data.dataset import RefuDataset, sample_config, source_canonical_rotation
    from refu.data.scans import load_scan
    from refu.evaluation.geometry import geometry_metrics
    from refu.inputs.body_estimator import canonical_params
    from refu.inputs.image import InputError, from_array
    from refu.inputs.mask import foreground_mask, mask_iou
    from refu.inputs.photo import mediapipe_available
    from refu.pipeline import ReconstructionError, Reconstructor, ReconstructOptions
    from refu.training.body import subject_body

    rec_model = Reconstructor.from_checkpoint(ckpt)
    if rec_model.estimator is None:
        p.error(f"{ckpt} has no body stage")
    body = rec_model.body_model()
    preset = rec_model.preset
    S = preset.image_size
    dataset = RefuDataset(args.data, split=args.split, config=sample_config(preset), seed=args.seed,
                          views_per_subject=args.views)
    photos = {name: background_photo(name, S) for name in backgrounds}
    have_mp = mediapipe_available()
    options = ReconstructOptions(resolution=args.resolution, body_fit_steps=args.steps)
    final = "fused" if rec_model.fusion is not None else "initial"
    n_subjects = len(dataset.subjects) if args.subjects is None else min(args.subjects, len(dataset.subjects))
    print(f"checkpoint {ckpt} (stages {', '.join(rec_model.checkpoint.available)}); {n_subjects} subject(s) of "
          f"split {args.split!r} x {args.views} views at {S}^2 over photos {', '.join(backgrounds)}; photo extra "
          f"(MediaPipe) {'installed' if have_mp else 'NOT installed: colour masks, no keypoints'}; grid "
          f"{args.resolution}^3, {args.steps} fit steps, {final} mesh")
    head = (f"{'subject':>14} {'yaw':>4} {'photo':>10} {'IoU mp':>7} {'IoU col':>7} {'used':>9} {'kp':>3} "
            f"{'est cm':>7} {'fit cm':>7}" + (f" {'nokp cm':>7}" if args.keypoint_ablation and have_mp else "")
            + f" {'CD est':>7} {'CD gt':>7} {'s':>5}")
    print(head)
    rows, refused = [], 0
    for i in range(n_subjects):
        info = dataset.subjects[i]
        truth_world = subject_body(dataset, i)
        scan = load_scan(info, with_body=False)
        for k in range(args.views):
            t0 = time.perf_counter()
            item = i * args.views + k
            sample = dataset.assemble(item)
            yaw = float(sample.source_yaw)
            cm = float(sample.cm_per_unit)
            R = source_canonical_rotation(yaw)
            gt_v, gt_f = scan.mesh.vertices @ R.T, scan.mesh.faces
            truth = canonical_params(truth_world, yaw)
            true_mesh = body.pose(truth)
            name = backgrounds[item % len(backgrounds)]
            gt_mask = sample.mask[0].numpy()
            a = gt_mask[..., None]
            composite = sample.image.permute(1, 2, 0).numpy() * a + photos[name] * (1.0 - a)
            loaded = from_array(np.round(composite * 255).astype(np.uint8))
            iou_colour = mask_iou(foreground_mask(loaded, segmentation="colour").mask, gt_mask)
            iou_mp = float("nan")
            if have_mp:
                try:
                    iou_mp = mask_iou(foreground_mask(loaded, segmentation="mediapipe").mask, gt_mask)
                except InputError:
                    pass
            image = np.round(composite * 255).astype(np.uint8)
            try:
                view_options = options
                rec = rec_model.reconstruct(image, None, None, options=view_options)
            except ReconstructionError:  # the default refuses a picture MediaPipe finds nobody in: measure the
                view_options = replace(options, segmentation="colour")  # colour model, as it did before issue 15
                rec = rec_model.reconstruct(image, None, None, options=view_options)
                refused += 1
            s, t = framed_similarity(rec.inputs.framing, rec.inputs.camera)
            back = lambda v: (np.asarray(v) - t) / s  # noqa: E731  framed world -> render's world

            def err(params) -> float:
                return float(np.linalg.norm(back(body.pose(params).vertices) - true_mesh.vertices, axis=1).mean()) * cm
            est_cm, fit_cm = err(rec.posed.estimated), err(rec.posed.params)
            nokp_cm = float("nan")
            if args.keypoint_ablation and have_mp:
                without = replace(view_options, resolution=32, keypoints="off")
                plain = rec_model.reconstruct(image, None, None, options=without)
                nokp_cm = err(plain.posed.params)

            def chamfer(r) -> float:
                mesh = r.meshes.get(final)
                if mesh is None or mesh.is_empty:
                    return float("nan")
                return geometry_metrics((back(mesh.vertices), mesh.faces), (gt_v, gt_f), cm_per_unit=cm).chamfer_cm

            cd_est = chamfer(rec)
            framed_body = replace(true_mesh, vertices=true_mesh.vertices * s + t, joints=true_mesh.joints * s + t,
                                  keypoints=true_mesh.keypoints * s + t)
            cd_gt = chamfer(rec_model.reconstruct(image, None, framed_body, options=view_options))
            used = rec.inputs.mask_source.replace("segmentation:", "") + ("*" if view_options is not options else "")
            keypoints_used = rec.posed.keypoints is not None
            row = (iou_mp, iou_colour, est_cm, fit_cm, nokp_cm, cd_est, cd_gt, float(keypoints_used))
            rows.append(row)
            print(f"{info.id:>14} {yaw:4.0f} {name[:10]:>10} {('miss' if have_mp else '-') if np.isnan(iou_mp) else f'{iou_mp:.3f}':>7} "
                  f"{iou_colour:7.3f} {used:>9} {'yes' if keypoints_used else 'no':>3} {est_cm:7.2f} {fit_cm:7.2f}"
                  + (f" {nokp_cm:7.2f}" if args.keypoint_ablation and have_mp else "")
                  + f" {cd_est:7.2f} {cd_gt:7.2f} {time.perf_counter() - t0:5.0f}", flush=True)
    table = np.array(rows, dtype=np.float64)
    found = ~np.isnan(table[:, 0])
    print(f"means over {len(rows)} views:")
    mean = lambda a: float(np.mean(a)) if len(a) else float("nan")  # noqa: E731
    if have_mp:
        print(f"  mask IoU: MediaPipe {mean(table[found, 0]):.3f} on the {int(found.sum())} views it found a person "
              f"in ({int((~found).sum())} missed; colour model on those {mean(table[~found, 1]):.3f}), colour model "
              f"{table[:, 1].mean():.3f} on all (on the MediaPipe-found views {mean(table[found, 1]):.3f})")
    else:
        print(f"  mask IoU: colour model {table[:, 1].mean():.3f} (MediaPipe not installed)")
    print(f"  body error: estimator {table[:, 2].mean():.2f} cm, after body fit {table[:, 3].mean():.2f} cm"
          + (f" (without keypoints {np.nanmean(table[:, 4]):.2f} cm)" if args.keypoint_ablation and have_mp else "")
          + f"; keypoints used on {int(table[:, 7].sum())} of {len(rows)} views")
    if refused:
        print(f"  refused by the default (MediaPipe found nobody): {refused} of {len(rows)} views, measured with "
              "segmentation='colour' (marked * under 'used')")
    print(f"  Chamfer ({final} mesh): estimated body {np.nanmean(table[:, 5]):.2f} cm, ground-truth body "
          f"{np.nanmean(table[:, 6]):.2f} cm")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
