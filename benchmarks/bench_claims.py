"""The paper's claims measured on held-out synthetic subjects, as one Markdown table (README, *Claims*).

    python benchmarks/bench_claims.py --run runs/demo --data data/demo [--lvol-steps 500] [--views 2]
                                      [--ablation-steps 500] [--only lvol_on,lvol_off,report]
                                      [--out docs/claims.md]

``--run`` is a ``refu-train all`` folder (its ``initial/``, ``refine/``, ``eval/`` and ``eval_estimated/``);
``--data`` holds its ``train/`` and held-out ``test/`` folders. Parts (``--only``, comma-separated; several
processes may run different training parts at once, one thread each):

- ``lvol_on`` / ``lvol_off``: train the initial stage for ``--lvol-steps`` with and without L_vol from the same
  seed on the same data (``RUN/claims/lvol_on|off``, resumable). The report measures each on the test subjects
  from ``--views`` source views: mean alpha of points 2-8 cm outside the surface (more than 2 cm from it; the
  "diffused occupancy" of the paper's Fig. 2), occupancy IoU on held-out points, and the volume-rendered back
  view's PSNR over the ground-truth back mask; the demo run's own initial stage is measured alongside.
- ``ablation_coarse_target`` / ``ablation_adain``: train the refiner for ``--ablation-steps`` with Table 3's
  modulation variants on the demo run's cached back views (``RUN/claims/refine_<mode>``); with
  ``ablation_warped`` the same for the full method at the same step count, for a like-for-like comparison.
- ``report``: everything measured: the L_vol pair, coarse vs refined back views (the demo refiner and
  any ablation runs present), and initial / refined / fused from ``RUN/eval*/results.csv``; prints the table
  and writes it to ``--out``.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import math
import shutil
import time
from pathlib import Path

import numpy as np
import torch

from bench_refine import masked_scores, score_refiner  # noqa: E402  (the sibling benchmark, run as a script)

PARTS = ("lvol_on", "lvol_off", "ablation_warped", "ablation_coarse_target", "ablation_adain", "report")


def train_lvol(run: Path, data: Path, *, volume_loss: bool, steps: int) -> Path:
    from refu.configs import preset
    from refu.training.field import FieldRunConfig, train_field
    from refu.training.recipe import train_or_resume

    out = run / "claims" / ("lvol_on" if volume_loss else "lvol_off")
    config = FieldRunConfig(data=data / "train", out=out, preset=preset("demo"), steps=steps, volume_loss=volume_loss,
                            seed=0, workers=0, checkpoint_every=100, preview_every=0)
    return train_or_resume(out.name, out, "initial", steps, lambda resume: train_field(config, resume=resume),
                           say=print)


def train_ablation(run: Path, data: Path, *, modulation: str, steps: int) -> Path:
    from refu.configs import preset
    from refu.training.recipe import train_or_resume
    from refu.training.refine import RefineRunConfig, train_refine

    out = run / "claims" / f"refine_{modulation}"
    if not (out / "cache").exists() and (run / "refine" / "cache").is_dir():
        out.mkdir(parents=True, exist_ok=True)
        shutil.copytree(run / "refine" / "cache", out / "cache")  # same views and initial field: same cache
    demo = preset("demo")
    chosen = dataclasses.replace(demo, refine=dataclasses.replace(demo.refine, modulation=modulation))
    extra = (data / "refine",) if (data / "refine").is_dir() else ()  # the recipe's refiner-only subjects
    config = RefineRunConfig(data=data / "train", out=out, preset=chosen, extra_data=extra,
                             init_from=run / "initial" / "initial.safetensors", steps=steps, seed=0,
                             checkpoint_every=100, preview_every=0)
    return train_or_resume(out.name, out, "refine", steps, lambda resume: train_refine(config, resume=resume),
                           say=print)


def _test_samples(data: Path, preset, views: int, stage: str):
    from refu.data.dataset import RefuDataset, sample_config
    from refu.training.recipes import recipe

    for k in range(views):
        yaw = 360.0 * k / views
        counts = None if stage == "refine" else recipe(preset.name).field(stage)
        cfg = dataclasses.replace(sample_config(preset, stage, counts), source_yaws=(yaw,))
        ds = RefuDataset(data / "test", split="test", config=cfg, seed=0)
        for i in range(len(ds)):
            yield ds.subjects[i], yaw, ds.assemble(i)


@torch.no_grad()
def measure_initial(ckpt: Path, data: Path, views: int) -> dict[str, float]:
    """Mean diffused alpha, held-out IoU and back-view PSNR of the initial stage of ``ckpt`` on the test split."""
    from refu.configs import Preset
    from refu.checkpoint import load_checkpoint
    from refu.data.dataset import source_canonical_rotation
    from refu.data.inside import inside
    from refu.data.points import sample_occupancy_points, sample_surface
    from refu.data.scans import load_scan
    from refu.data.synth.distance import near_surface_distance
    from refu.rendering.volume import render_image
    from refu.training.refine import load_initial_field

    preset = Preset.from_dict(load_checkpoint(ckpt, stages=()).meta["preset_config"])
    field, _ = load_initial_field(ckpt, preset, torch.device("cpu"))
    renderer = preset.renderer.deterministic()
    out = {"diffused_alpha": [], "iou": [], "back_psnr": []}
    for info, yaw, s in _test_samples(data, preset, views, "fusion"):
        scan = load_scan(info)
        R = source_canonical_rotation(yaw).astype(np.float32)
        cond = field.encode(s.image[None], s.body_volume[None], [s.source_camera])
        held = sample_occupancy_points(scan.mesh, 20000, np.random.default_rng(987654), method="parity")
        alpha = field.query(cond, torch.from_numpy((held.points @ R.T).astype(np.float32))[None]).alpha[0].numpy()
        pred, gt = alpha > 0.5, held.alpha > 0.5
        out["iou"].append(float((pred & gt).sum() / max((pred | gt).sum(), 1)))
        rng = np.random.default_rng(55)
        surf = sample_surface(scan.mesh, 20000, rng)
        pts = surf.points + surf.normals * rng.uniform(2.0, 8.0, size=(20000, 1)) / scan.cm_per_unit
        dist, _ = near_surface_distance(scan.mesh.vertices, scan.mesh.faces, pts.astype(np.float64))
        pts_c = pts @ R.T
        keep = (~inside(scan.mesh, pts, method="parity")) & (dist * scan.cm_per_unit > 2.0) & (np.abs(pts_c).max(1) < 1)
        far = field.query(cond, torch.from_numpy(pts_c[keep].astype(np.float32))[None]).alpha[0].numpy()
        out["diffused_alpha"].append(float(far.mean()))
        back = render_image(field.query_fn(cond), s.back_camera, config=renderer, values=("rgb_composited",))
        out["back_psnr"].append(masked_scores(back.values["rgb_composited"].clamp(0, 1), s.back_image, s.back_mask)[1])
    return {k: float(np.mean(v)) for k, v in out.items()} | {"items": len(out["iou"])}


def measure_refiner(ckpt: Path, data: Path, views: int) -> dict[str, float]:
    """Coarse and refined back views (L1, PSNR over the ground-truth back mask) on the test split, as at
    inference (``bench_refine.score_refiner``); ``ckpt`` holds the refiner and the initial stage it trained on."""
    from refu.checkpoint import load_checkpoint

    scored = [(c, r) for _, _, c, r, _ in score_refiner(ckpt, data / "test", split="test", views=views)]
    c, r = np.array([x[0] for x in scored]), np.array([x[1] for x in scored])
    stage = load_checkpoint(ckpt, stages=("refine",)).stages["refine"]
    return {"coarse_l1": float(c[:, 0].mean()), "coarse_psnr": float(c[:, 1].mean()),
            "refined_l1": float(r[:, 0].mean()), "refined_psnr": float(r[:, 1].mean()),
            "better_views": int(((r[:, 0] < c[:, 0]) & (r[:, 1] > c[:, 1])).sum()), "items": len(c),
            "steps": int(stage.info.get("steps", 0)), "modulation": stage.config.get("modulation", "warped")}


def stage_means(path: Path) -> dict[str, dict[str, float]]:
    """Per stage, the mean of each metric column of a refu-eval ``results.csv``."""
    if not path.is_file():
        return {}
    rows = list(csv.DictReader(path.open()))
    out: dict[str, dict[str, float]] = {}
    for stage in ("initial", "refined", "fused"):
        mine = [r for r in rows if r["stage"] == stage]
        if mine:
            out[stage] = {k: float(np.nanmean([float(r[k]) for r in mine if r[k] not in ("", "nan")] or [math.nan]))
                          for k in ("p2s_cm", "chamfer_cm", "nc", "psnr", "ssim")} | {"items": len(mine)}
    return out


def report(args: argparse.Namespace) -> str:
    from refu.training.recipe import stage_steps

    lines = ["# The paper's claims on held-out synthetic subjects", "",
             f"Regenerate: `python benchmarks/bench_claims.py --run {args.run} --data {args.data} "
             f"--lvol-steps {args.lvol_steps} --ablation-steps {args.ablation_steps} --views {args.views}` (after "
             f"`refu-train all`). Test subjects: "
             f"`{args.data}/test` (another seed than the training subjects).", ""]
    lines += ["## Volume-rendering loss (Fig. 2): diffused occupancy with vs without L_vol", "",
              "| initial stage | steps | mean alpha 2-8 cm outside (lower = less diffused) | occupancy IoU "
              "| back-view PSNR (dB, c') | views |",
              "|---|---|---|---|---|---|"]
    claims = args.run / "claims"
    for label, ckpt in ((f"with L_vol ({args.lvol_steps} steps)", claims / "lvol_on" / "initial.safetensors"),
                        (f"without L_vol ({args.lvol_steps} steps)", claims / "lvol_off" / "initial.safetensors"),
                        ("demo run, with L_vol", args.run / "initial" / "initial.safetensors")):
        if not ckpt.is_file():
            lines.append(f"| {label} | not trained | | | | |")
            continue
        m = measure_initial(ckpt, args.data, args.views)
        lines.append(f"| {label} | {stage_steps(ckpt, 'initial')} | {m['diffused_alpha']:.4f} | {m['iou']:.3f} | "
                     f"{m['back_psnr']:.2f} | {m['items']} |")
        print(lines[-1], flush=True)
    lines += ["", "## Refinement (Table 3's direction): coarse vs refined back view", "",
              "| refiner | modulation | steps | coarse L1 / PSNR | refined L1 / PSNR | views better on both | views |",
              "|---|---|---|---|---|---|---|"]
    candidates = [("demo run", args.run / "refine" / "refine.safetensors")]
    candidates += [(f"ablation run ({m})", args.run / "claims" / f"refine_{m}" / "refine.safetensors")
                   for m in ("warped", "coarse_target", "adain")]
    for label, ckpt in candidates:
        if not ckpt.is_file():
            if label.startswith("ablation"):
                lines.append(f"| {label} | | not trained | | | | |")
            continue
        m = measure_refiner(ckpt, args.data, args.views)
        lines.append(f"| {label} | {m['modulation']} | {m['steps']} | {m['coarse_l1']:.4f} / {m['coarse_psnr']:.2f} | "
                     f"{m['refined_l1']:.4f} / {m['refined_psnr']:.2f} | {m['better_views']} | {m['items']} |")
        print(lines[-1], flush=True)
    lines += ["", "## Refine and fuse (Tables 1-2's direction): per stage, `refu-eval` with 4 views per test subject",
              "",
              "| body | stage | P2S (cm) | Chamfer (cm) | NC | back PSNR (dB) | back SSIM | items |",
              "|---|---|---|---|---|---|---|---|"]
    for body, folder in (("ground truth", "eval"), ("estimated + optimised", "eval_estimated")):
        for stage, m in stage_means(args.run / folder / "results.csv").items():
            lines.append(f"| {body} | {stage} | {m['p2s_cm']:.3f} | {m['chamfer_cm']:.3f} | {m['nc']:.3f} | "
                         f"{m['psnr']:.2f} | {m['ssim']:.4f} | {m['items']} |")
    return "\n".join(lines) + "\n"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--run", type=Path, default=Path("runs/demo"))
    p.add_argument("--data", type=Path, default=Path("data/demo"))
    p.add_argument("--lvol-steps", type=int, default=500)
    p.add_argument("--ablation-steps", type=int, default=500)
    p.add_argument("--views", type=int, default=2, help="source views per test subject (360/views apart)")
    p.add_argument("--only", default="lvol_on,lvol_off,report", help=f"comma-separated parts of: {', '.join(PARTS)}")
    p.add_argument("--out", type=Path, default=Path("docs/claims.md"))
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads (1 when parts run side by side)")
    args = p.parse_args()
    parts = [s.strip() for s in args.only.split(",") if s.strip()]
    if bad := sorted(set(parts) - set(PARTS)):
        p.error(f"unknown parts {bad}; choose from {', '.join(PARTS)}")
    if args.threads:
        torch.set_num_threads(args.threads)
    t0 = time.perf_counter()
    for part in parts:
        if part in ("lvol_on", "lvol_off"):
            print(f"{part}: {train_lvol(args.run, args.data, volume_loss=part == 'lvol_on', steps=args.lvol_steps)}")
        elif part.startswith("ablation_"):
            mode = part[len("ablation_"):]
            print(f"{part}: {train_ablation(args.run, args.data, modulation=mode, steps=args.ablation_steps)}")
        elif part == "report":
            text = report(args)
            args.out.parent.mkdir(parents=True, exist_ok=True)
            args.out.write_text(text)
            print(text)
            print(f"written: {args.out}")
    print(f"{', '.join(parts)}: {(time.perf_counter() - t0) / 60:.1f} min")


if __name__ == "__main__":
    main()
