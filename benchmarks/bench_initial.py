"""Initial stage: overfit check, the diffused-occupancy effect of L_vol, and step times.

    python benchmarks/bench_initial.py --data data/synth [--subject subject_00000] [--minutes 5]
                                       [--lr 1e-3] [--skip-paper]

1. Overfit: the demo preset trains on one subject (source view fixed at yaw 0) for --minutes of wall
   time, then prints the occupancy IoU on held-out points of that subject (target >= 0.90) and the
   PSNR of its volume-rendered back view (c') against the ground-truth render (target >= 20 dB).
2. Diffused occupancy (the paper's Fig. 2 claim): the same short training (--diffused-steps steps
   each) with and without L_vol, then the mean alpha of points more than 2 cm outside the surface;
   the paper predicts "with" < "without".
3. Step time of the demo and paper presets (batch as the preset) on this machine.

The overfit runs get minutes, not 200k iterations, so they take a higher learning rate (--lr 5e-3)
cosine-annealed over the time budget to lr * --decay (0.05), and weight L_R's occupancy term 5x
(--occupancy-weight); everything else is the demo preset's. Earlier trials (README, *Measured*):
constant 1e-3 / 3e-3 / 5e-3 reached IoU 0.85 / 0.88 / 0.88-0.89.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np
import torch


def one_subject_folder(data: Path, subject: str, tmp: Path) -> Path:
    """A refu folder listing only ``subject`` (symlinked), so a run trains on it alone."""
    out = tmp / "one"
    out.mkdir()
    (out / subject).symlink_to((data / subject).resolve())
    index = {"format": "refu.synth/1", "seed": 0, "subjects": [subject], "splits": {"train": [subject], "test": []}}
    (out / "index.json").write_text(json.dumps(index))
    return out


def train_for(data: Path, out: Path, *, minutes: float, lr: float, volume_loss: bool, steps: int | None = None,
              workers: int = 1, decay: float = 1.0, occupancy_weight: float = 1.0):
    """Train on ``data`` for ``minutes`` of wall time, or exactly ``steps`` steps when given.

    ``decay`` < 1 anneals the learning rate from ``lr`` to ``lr * decay`` along a cosine over the budget
    (wall time or steps), the usual end-of-run annealing of a short fit; 1 keeps it constant.
    """
    from refu.configs import demo
    from refu.training.field import FieldRunConfig, FieldTrainer
    from refu.training.recipes import recipe

    p = demo()
    training = dataclasses.replace(recipe("demo").initial, lr=lr, weight_occupancy=occupancy_weight)
    trainer = FieldTrainer(FieldRunConfig(data=data, out=out, preset=p, training=training, steps=10**9,
                                          volume_loss=volume_loss, source_yaws=(0,), seed=0, workers=workers))
    start = time.perf_counter()

    def progress() -> float:
        return trainer.step_index / steps if steps else (time.perf_counter() - start) / (60 * minutes)

    while progress() < 1.0:
        t = min(progress(), 1.0)
        terms = trainer.step(lr=lr * (decay + (1 - decay) * 0.5 * (1 + math.cos(math.pi * t))))
    return trainer, trainer.step_index, terms


@torch.no_grad()
def evaluate(trainer, data: Path, subject: str) -> dict[str, float]:
    from refu.data.dataset import RefuDataset
    from refu.data.inside import inside
    from refu.data.points import sample_occupancy_points
    from refu.data.scans import load_scan, read_scan_folder
    from refu.data.synth.distance import near_surface_distance
    from refu.rendering.volume import render_image

    cfg = dataclasses.replace(trainer.dataset.config, stage="fusion", source_yaws=(0,))
    sample = RefuDataset(data, split="train", config=cfg, seed=123).assemble(0)
    field = trainer.field.eval()
    cond = field.encode(sample.image[None], sample.body_volume[None], [sample.source_camera])
    # Held-out occupancy points (another seed than training ever drew), in the canonical frame = world (yaw 0).
    scan = load_scan(next(i for i in read_scan_folder(data) if i.id == subject))
    held = sample_occupancy_points(scan.mesh, 20000, np.random.default_rng(987654), method="parity")
    alpha = field.query(cond, torch.from_numpy(held.points)[None]).alpha[0].numpy()
    pred, gt = alpha > 0.5, held.alpha > 0.5
    iou = float((pred & gt).sum() / max((pred | gt).sum(), 1))
    # Back view: volume-rendered c' vs the ground-truth render.
    back = render_image(field.query_fn(cond), sample.back_camera, config=trainer.run.preset.renderer.deterministic(),
                        values=("rgb_composited",))
    mse = float(((back.values["rgb_composited"] - sample.back_image) ** 2).mean())
    psnr = 10 * math.log10(1.0 / max(mse, 1e-12))
    # Diffused occupancy: mean alpha of points > 2 cm outside the surface (2 cm = 2 / cm_per_unit units).
    rng = np.random.default_rng(55)
    from refu.data.points import sample_surface

    surf = sample_surface(scan.mesh, 20000, rng)
    offset = rng.uniform(2.0, 8.0, size=(20000, 1)) / scan.cm_per_unit
    pts = surf.points + surf.normals * offset
    dist, _ = near_surface_distance(scan.mesh.vertices, scan.mesh.faces, pts.astype(np.float64))
    keep = (~inside(scan.mesh, pts, method="parity")) & (dist * scan.cm_per_unit > 2.0) & (np.abs(pts).max(1) < 1)
    far_alpha = field.query(cond, torch.from_numpy(pts[keep].astype(np.float32))[None]).alpha[0].numpy()
    return {"iou": iou, "psnr": psnr, "diffused_alpha": float(far_alpha.mean()), "diffused_points": int(keep.sum())}


def step_time(name: str, data: Path, steps: int) -> float:
    from refu.configs import preset
    from refu.training.field import FieldRunConfig, FieldTrainer

    with tempfile.TemporaryDirectory() as tmp:
        trainer = FieldTrainer(FieldRunConfig(data=data, out=Path(tmp), preset=preset(name), steps=10**9))
        trainer.step()  # warm-up: loads and caches subjects
        times = []
        for _ in range(steps):
            t = time.perf_counter()
            trainer.step()
            times.append(time.perf_counter() - t)
    return float(np.median(times))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", type=Path, required=True)
    p.add_argument("--subject", default=None, help="default: the first training subject")
    p.add_argument("--minutes", type=float, default=5.0)
    p.add_argument("--lr", type=float, default=5e-3)
    p.add_argument("--decay", type=float, default=0.05,
                   help="cosine-anneal the overfit's learning rate to lr * DECAY over the budget (1: constant)")
    p.add_argument("--occupancy-weight", type=float, default=5.0, help="weight of L_R's occupancy term in the overfit")
    p.add_argument("--skip-paper", action="store_true", help="skip the paper preset's step time (~1 min/step on CPU)")
    p.add_argument("--only", choices=("overfit", "diffused", "steps"), default=None, help="run one part only")
    p.add_argument("--diffused-steps", type=int, default=150, help="steps of each diffused-occupancy run")
    args = p.parse_args()
    torch.manual_seed(0)
    from refu.data.scans import read_scan_folder

    subject = args.subject or read_scan_folder(args.data)[0].id
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        one = one_subject_folder(args.data, subject, tmp)
        if args.only in (None, "overfit"):
            trainer, steps, _ = train_for(one, tmp / "overfit", minutes=args.minutes, lr=args.lr, volume_loss=True,
                                         decay=args.decay, occupancy_weight=args.occupancy_weight)
            m = evaluate(trainer, one, subject)
            print(f"overfit {subject}, demo preset, {args.minutes:g} min ({steps} steps, lr {args.lr:g}, "
                  f"decay to x{args.decay:g}, occupancy weight {args.occupancy_weight:g}): "
                  f"occupancy IoU on held-out points {m['iou']:.3f} (target >= 0.90: {'met' if m['iou'] >= 0.9 else 'NOT met'}), "
                  f"back-view PSNR {m['psnr']:.2f} dB (target >= 20: {'met' if m['psnr'] >= 20 else 'NOT met'})")
        if args.only in (None, "diffused"):
            res = {}
            for vol in (True, False):
                tr, n, _ = train_for(one, tmp / f"vol{vol}", minutes=0, lr=args.lr, volume_loss=vol,
                                     steps=args.diffused_steps)
                res[vol] = (evaluate(tr, one, subject), n)
            w, wo = res[True][0]["diffused_alpha"], res[False][0]["diffused_alpha"]
            print(f"diffused occupancy (mean alpha of {res[True][0]['diffused_points']} points > 2 cm outside), "
                  f"{args.diffused_steps} steps each: with L_vol {w:.4f} ({res[True][1]} steps), without {wo:.4f} ({res[False][1]} steps) "
                  f"-> {'with < without, as the paper predicts' if w < wo else 'NOT smaller with L_vol'}; "
                  f"back-view PSNR with {res[True][0]['psnr']:.2f} dB, without {res[False][0]['psnr']:.2f} dB")
        shutil.rmtree(tmp / "overfit", ignore_errors=True)
    if args.only not in (None, "steps"):
        return
    print(f"step time, demo preset (batch 1): {step_time('demo', args.data, 5):.2f} s")
    if not args.skip_paper:
        print(f"step time, paper preset (batch 3): {step_time('paper', args.data, 1):.1f} s  (CPU; a GPU setting)")


if __name__ == "__main__":
    main()
