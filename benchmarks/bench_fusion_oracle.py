"""Where does the fused mesh lose to the initial one? The fusion field fed three back views (issue 16).

    python benchmarks/bench_fusion_oracle.py --ckpt assets/demo.safetensors --data data/demo/test \\
        [--views 2] [--resolution 128] [--threads 1]

The fusion stage is trained on the ground-truth back view and fed the refined one at inference (paper 3.4;
``refu.training.field``). If the fused mesh is worse than the initial one, either the field itself is (it
would be worse even given the true back), or the gap between the refined and the true back view costs it.
For every held-out subject of ``--split`` and ``--views`` source yaws (360 / views apart), with the true
body, as ``refu-eval`` reconstructs it, this prints per view and on average the Chamfer and P2S distance (cm)
to the true surface and the back-view PSNR (the field's c' at the true vertices rendered from the back, over
the true mask: ``refu-eval``'s texture row) of:

- ``initial``: the initial stage's mesh (no back view);
- ``fused/refined``: the fusion field conditioned on the refined back view (what ``refu-recon`` makes);
- ``fused/coarse``: conditioned on the coarse back view (the initial field's render, unrefined);
- ``fused/true``: conditioned on the ground-truth back view (the training condition; an oracle).

The coarse and true variants re-encode the fusion field with that back view and extract its mesh from a fresh
grid at ``--resolution`` (threshold 0.5), with the reconstruction's other records unchanged; the refined one is
the reconstruction's own. Geometry metrics use
``refu.evaluation.geometry.geometry_metrics`` with refu-eval's sample count and seed.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import time
from collections import defaultdict
from pathlib import Path

import numpy as np
import torch

VARIANTS = ("initial", "fused/refined", "fused/coarse", "fused/true")


def fused_variants(rec, sample, reconstructor, resolution: int) -> dict[str, tuple[object, object]]:
    """``{variant: (mesh, field query)}`` for the fused variants of the module docstring."""
    from refu.pipeline.records import RefinedBack
    from refu.pipeline.stages import GridSettings, build_surfaces, encode_fusion

    # The refined variant is the reconstruction's own fusion field and fused mesh (what refu-recon makes).
    out = {"fused/refined": (rec.meshes["fused"], rec.fusion_field)}
    backs = {"fused/coarse": None, "fused/true": RefinedBack(image=sample.back_image.clamp(0, 1))}
    for name, back in backs.items():
        fusion = encode_fusion(reconstructor.fusion, rec.inputs, rec.posed, rec.back_view, back)
        surfaces = build_surfaces(rec.initial_field, fusion, rec.inputs, rec.back_view, None,
                                  grid=GridSettings(resolution=resolution),
                                  grids={"initial": rec.surfaces.grids["initial"]})
        out[name] = (surfaces.meshes(0.5)["fused"], fusion)
    return out


def score(mesh, query, sample, gt_v: np.ndarray, gt_f: np.ndarray) -> tuple[float, float, float]:
    """(Chamfer cm, P2S cm, back-view PSNR dB) of one variant (module docstring)."""
    from refu.evaluation.geometry import geometry_metrics
    from refu.evaluation.protocol import EvalConfig, field_colours
    from refu.evaluation.texture import psnr
    from refu.extraction.views import render_vertex_colours

    config = EvalConfig()
    cm = float(sample.cm_per_unit)
    if mesh.is_empty:
        chamfer = p2s = math.nan
    else:
        g = geometry_metrics((mesh.vertices, mesh.faces), (gt_v, gt_f), n_samples=config.n_samples,
                             seed=config.seed, cm_per_unit=cm)
        chamfer, p2s = g.chamfer_cm, g.p2s_cm
    colours = field_colours(query, gt_v)
    pred = torch.from_numpy(render_vertex_colours(gt_v, gt_f, colours, sample.back_camera)).permute(2, 0, 1)
    return chamfer, p2s, float(psnr(pred, sample.back_image, mask=sample.back_mask))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--ckpt", type=Path, required=True, help="checkpoint with all three stages")
    p.add_argument("--data", type=Path, required=True, help="refu-layout folder of held-out subjects")
    p.add_argument("--split", default="test")
    p.add_argument("--views", type=int, default=2, help="source yaws per subject (default 2: 0 and 180)")
    p.add_argument("--resolution", type=int, default=128, help="grid resolution (default 128, as refu-eval's table)")
    p.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    args = p.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)

    from refu.data.dataset import RefuDataset, sample_config, source_canonical_rotation
    from refu.data.scans import load_scan
    from refu.data.thuman import body_params
    from refu.evaluation.protocol import canonical_body
    from refu.pipeline import ReconstructOptions, Reconstructor

    reconstructor = Reconstructor.from_checkpoint(args.ckpt)
    if reconstructor.fusion is None or reconstructor.fusion.config.target_views != 1:
        raise SystemExit(f"{args.ckpt}: needs a 2-view fusion stage")
    preset = reconstructor.preset
    base = RefuDataset(args.data, split=args.split, config=sample_config(preset), seed=0)
    options = ReconstructOptions(resolution=args.resolution)
    scores: dict[str, list[tuple[float, float, float]]] = defaultdict(list)
    for k in range(args.views):
        yaw = 360.0 * k / args.views
        data = RefuDataset(args.data, split=args.split, seed=0,
                           config=dataclasses.replace(sample_config(preset), source_yaws=(yaw,)))
        for i, info in enumerate(base.subjects):
            t0 = time.perf_counter()
            sample = data.assemble(i)
            scan = load_scan(info)
            R = source_canonical_rotation(yaw)
            gt_v, gt_f = scan.mesh.vertices @ R.T, scan.mesh.faces
            model = base.body_model()
            body = canonical_body(model, body_params(scan.body, model, source=str(info.body_path)), yaw)
            rec = reconstructor.reconstruct(sample.image, sample.mask, body, options=options)
            row = {"initial": score(rec.meshes["initial"], rec.initial_field, sample, gt_v, gt_f)}
            for name, (mesh, query) in fused_variants(rec, sample, reconstructor, args.resolution).items():
                row[name] = score(mesh, query, sample, gt_v, gt_f)
            for name, values in row.items():
                scores[name].append(values)
            print(f"{sample.subject_id} yaw {yaw:5.1f} ({time.perf_counter() - t0:.0f} s): " + " | ".join(
                f"{n} Chamfer {v[0]:.3f} P2S {v[1]:.3f} PSNR {v[2]:.2f}" for n, v in row.items()), flush=True)
    n = len(scores["initial"])
    print(f"\nmeans over {n} views of split {args.split!r} at {args.resolution}^3 (true bodies):")
    print("| variant | Chamfer (cm) | P2S (cm) | back-view PSNR (dB) |\n|---|---|---|---|")
    for name in VARIANTS:
        a = np.array(scores[name], dtype=float)
        print(f"| {name} | {np.nanmean(a[:, 0]):.3f} | {np.nanmean(a[:, 1]):.3f} | {np.nanmean(a[:, 2]):.2f} |")


if __name__ == "__main__":
    main()
