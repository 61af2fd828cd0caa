"""Image to meshes: wall time per stage of the Reconstructor (refu-recon's work) on this machine.

    python benchmarks/bench_recon.py --ckpt runs/demo.safetensors --data data/synth_demo [--resolution 256]
    python benchmarks/bench_recon.py --paper     # the paper preset's per-stage cost on CPU (untrained weights)

With --ckpt: reconstructs the first held-out subject (source view yaw 0, its ground-truth body) twice
and prints the second run's per-stage times, the total and the target (<= 20 s for the demo preset at
256^3), and which meshes the checkpoint gives. With --paper: builds the paper preset's networks with
random weights and times encoding, the 512^2 back view and the refinement generator once, and the
field's query rate; the extraction is estimated from that rate and the 1.5% of the dense 257^3 lattice
that the coarse-to-fine grid queries on a person-shaped field (benchmarks/bench_extraction.py), because an
untrained field has no surface to refine towards.
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path

import torch


def bench_checkpoint(ckpt: Path, data: Path, split: str, resolution: int) -> None:
    from refu.body.model import BodyParams
    from refu.data.dataset import RefuDataset, sample_config
    from refu.pipeline import Reconstructor, ReconstructOptions

    rec = Reconstructor.from_checkpoint(ckpt)
    cfg = dataclasses.replace(sample_config(rec.preset), source_yaws=(0.0,))
    ds = RefuDataset(data, split=split, config=cfg, seed=0)
    s = ds.assemble(0)
    body = BodyParams.load(ds.subjects[0].body_path)
    options = ReconstructOptions(resolution=resolution)
    rec.reconstruct(s.image, s.mask, body, options=options)  # warm-up: body model, allocations
    t0 = time.perf_counter()
    out = rec.reconstruct(s.image, s.mask, body, options=options)
    total = time.perf_counter() - t0
    print(f"checkpoint {ckpt} ({rec.preset.name} preset), subject {s.subject_id}, {resolution}^3 grids:")
    for stage, seconds in out.timings.items():
        print(f"  {stage:10s} {seconds:6.2f} s")
    grid = {k: v.num_queries for k, v in out.surfaces.grids.items()}
    meshes = {k: f"{len(m.vertices)} vertices" for k, m in out.meshes.items()}
    print(f"  total      {total:6.2f} s (target for the demo preset: <= 20 s) | grid queries {grid} | meshes {meshes}")
    if out.missing:
        print(f"  missing: {'; '.join(out.missing)}")


@torch.no_grad()
def bench_paper() -> None:
    from refu.configs import paper
    from refu.fields import ImplicitField
    from refu.refine.generator import RefineGenerator
    from refu.refine.warp import render_back_view

    p = paper()
    torch.manual_seed(0)
    field = ImplicitField(p.field_config("initial")).eval()
    S = p.image_size
    image = torch.rand(1, 3, S, S)
    volume = (torch.rand(1, 1, p.body_resolution, p.body_resolution, p.body_resolution) > 0.5).float()
    cam = p.camera
    t = time.perf_counter()
    cond = field.encode(image, volume, [cam])
    t_encode = time.perf_counter() - t
    query = field.query_fn(cond)
    pts = torch.rand(1, 65536, 3) * 2 - 1
    t = time.perf_counter()
    query(pts)
    rate = 65536 / (time.perf_counter() - t)
    # Back view on a typical footprint (a fifth of the pixels), timed on a 128^2 crop and scaled.
    fp = torch.zeros(1, 1, S, S, dtype=torch.bool)
    fp[:, :, S // 2 - 64:S // 2 + 64, S // 2 - 64:S // 2 + 64] = True
    t = time.perf_counter()
    render_back_view(query, cam, config=p.renderer.deterministic(), footprint=fp)
    t_back = (time.perf_counter() - t) * (0.2 * S * S) / (128 * 128)
    gen = RefineGenerator(p.refine).eval()
    t = time.perf_counter()
    gen(image, image, torch.zeros(1, 2, S, S), torch.ones(1, 1, S, S), noise_mode="const")
    t_refine = time.perf_counter() - t
    queries = 0.015 * 257 ** 3
    t_grid = queries / rate
    print(f"paper preset on this CPU (untrained weights, {torch.get_num_threads()} threads): encode {t_encode:.1f} s, "
          f"field {rate:,.0f} points/s, back view 512^2 (a fifth of the pixels) ~{t_back:.0f} s, refinement "
          f"generator {t_refine:.1f} s, 256^3 grid ~{queries:,.0f} queries ~{t_grid:.0f} s per field; "
          f"image to three meshes ~{2 * t_encode + t_back + t_refine + 2 * t_grid:.0f} s (a GPU setting)")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--ckpt", type=Path, default=None)
    p.add_argument("--data", type=Path, default=None)
    p.add_argument("--split", default="test")
    p.add_argument("--resolution", type=int, default=256)
    p.add_argument("--paper", action="store_true")
    args = p.parse_args()
    if args.ckpt is not None:
        if args.data is None:
            p.error("--ckpt needs --data (a subject to reconstruct)")
        bench_checkpoint(args.ckpt, args.data, args.split, args.resolution)
    if args.paper:
        bench_paper()
    if args.ckpt is None and not args.paper:
        p.error("pass --ckpt CKPT --data DIR and/or --paper")


if __name__ == "__main__":
    main()
