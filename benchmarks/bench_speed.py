"""Image to three meshes, the old path against the new one in the same run: per-stage profile, totals, ratio.

    python benchmarks/bench_speed.py                 # demo preset, bundled checkpoint and sample, 256^3
    python benchmarks/bench_speed.py --paper         # + the paper preset's networks (see below)
    python benchmarks/bench_speed.py --data DATA --split test   # + back-view PSNR against the true back view

**Old** = ``ReconstructOptions(back_view="exact", mesh_colours="query")``: the exact volume renderer over
every footprint ray's box interval and mesh colours queried at every vertex (the path before issue 20, but
with its 8192-point query chunks, which cannot be switched off). **New** = the defaults: the initial field's
grid first, then the back view queries the field only where the grid does not call the space empty
(``refu.rendering.guided``), and the grids record the meshes' colours (``refu.extraction.recorded``). Each path runs twice, alternating;
the second run of each is reported (the first warms allocations and the body model up).

**Paper preset.** The paper-size networks have no trained weights here, and an untrained field has no
surface for the grids and the guided renderer to find, so their cost would be wrong either way. The
benchmark therefore runs the paper preset's real encoders, MLPs and refinement generator at the paper's
sizes (512^2 images, 128^3 body volume, 256 x 128^2 hourglass features, MLP 1024-512-256-128, 48 samples
per ray) on every point and every image the pipeline asks for, but gives the pipeline the demo field's
answers at those points (a trained, person-shaped surface). The demo field's own queries are timed and
subtracted (``donor`` in the output), so the figures are the paper networks' cost on a person's surface.
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path

import torch
import torch.nn.functional as F

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / "assets" / "samples" / "heldout-subject_00000"


def psnr(a: torch.Tensor, b: torch.Tensor) -> float:
    return float(10 * torch.log10(1.0 / ((a.float() - b.float()) ** 2).mean().clamp_min(1e-12)))


def _print_profile(title: str, runs: dict[str, dict[str, float]]) -> None:
    stages = list(dict.fromkeys(k for r in runs.values() for k in r))
    print(title)
    print(f"  {'stage':12s}" + "".join(f"{name:>10s}" for name in runs))
    for s in stages:
        print(f"  {s:12s}" + "".join(f"{r.get(s, 0.0):10.2f}" for r in runs.values()))
    totals = {name: sum(r.values()) for name, r in runs.items()}
    print(f"  {'total':12s}" + "".join(f"{t:10.2f}" for t in totals.values()))
    names = list(runs)
    if len(names) == 2:
        print(f"  ratio old/new: {totals[names[0]] / totals[names[1]]:.2f}x")


def bench_demo(resolution: int, data: Path | None, split: str) -> None:
    from refu.body.model import BodyParams
    from refu.pipeline import Reconstructor, ReconstructOptions

    rec = Reconstructor.from_checkpoint(ROOT / "assets" / "demo.safetensors")
    if data is not None:
        from refu.data.dataset import RefuDataset, sample_config

        cfg = dataclasses.replace(sample_config(rec.preset), source_yaws=(0.0,))
        ds = RefuDataset(data, split=split, config=cfg, seed=0)
        s = ds.assemble(0)
        image, mask, body, truth = s.image, s.mask, BodyParams.load(ds.subjects[0].body_path), s.back_image
        label = f"subject {s.subject_id} of {data}"
    else:
        image, mask, body, truth = SAMPLE / "image.png", SAMPLE / "mask.png", SAMPLE / "body.json", None
        label = f"bundled sample {SAMPLE.name}"
    out, runs = {}, {}
    for _ in range(2):
        for mode in ("exact", "guided"):
            t0 = time.perf_counter()
            options = ReconstructOptions(resolution=resolution, back_view=mode,
                                         mesh_colours="query" if mode == "exact" else "grid")
            out[mode] = rec.reconstruct(image, mask, body, options=options)
            runs["old" if mode == "exact" else "new"] = dict(out[mode].timings)
            runs["old" if mode == "exact" else "new"]["(other)"] = (time.perf_counter() - t0
                                                                    - sum(out[mode].timings.values()))
    _print_profile(f"demo preset, {label}, {resolution}^3, {torch.get_num_threads()} threads "
                   f"(seconds; new: the back view stage includes the initial grid):", runs)
    old, new = out["exact"], out["guided"]
    print(f"  back view: guided vs exact {psnr(new.back_view.coarse_back, old.back_view.coarse_back):.2f} dB PSNR; "
          f"mask IoU {_iou(new.back_view.mask, old.back_view.mask):.4f}")
    if truth is not None:
        t = truth[None]
        print(f"  back view against the true back: exact {psnr(old.back_view.coarse_back, t):.2f} dB, guided "
              f"{psnr(new.back_view.coarse_back, t):.2f} dB; refined: exact {psnr(old.refined.image, truth):.2f} "
              f"dB, guided {psnr(new.refined.image, truth):.2f} dB")
    for name in ("initial", "refined", "fused"):
        a, b = old.meshes.get(name), new.meshes.get(name)
        if a is not None and b is not None:
            print(f"  {name:8s} mesh: {len(a.vertices)} vs {len(b.vertices)} vertices, mean distance "
                  f"{_mesh_distance(a.vertices, b.vertices) * 100:.3f} cm-units (x0.01 world)")


def _iou(a: torch.Tensor, b: torch.Tensor) -> float:
    a, b = a > 0.5, b > 0.5
    return float((a & b).sum() / (a | b).sum().clamp_min(1))


def _mesh_distance(a, b) -> float:
    from scipy.spatial import cKDTree

    if not len(a) or not len(b):
        return float("nan")
    return 0.5 * (cKDTree(b).query(a)[0].mean() + cKDTree(a).query(b)[0].mean())


class Donor:
    """Runs ``cost`` (the paper-size field) on every point it is asked about, answers with ``answer`` (the
    demo field: a trained surface); times the answering part so it can be subtracted."""

    def __init__(self, cost, answer):
        self.cost, self.answer = cost, answer
        self.donor_seconds, self.points = 0.0, 0

    def __call__(self, points: torch.Tensor):
        self.cost(points)
        self.points += points.shape[0] * points.shape[1]
        t = time.perf_counter()
        out = self.answer(points)
        self.donor_seconds += time.perf_counter() - t
        return out


@torch.no_grad()
def bench_paper(resolution: int, *, new_only: bool = False) -> None:
    from refu.configs import paper
    from refu.fields import ImplicitField
    from refu.pipeline import Reconstructor, ReconstructOptions
    from refu.pipeline.body import posed_body
    from refu.pipeline.stages import (MESH_KEYS, GridSettings, build_surfaces, initial_grid, reconstruction_meshes,
                                      refine_back, render_back)
    from refu.refine.generator import RefineGenerator

    p = paper()
    torch.manual_seed(0)
    initial_net = ImplicitField(p.field_config("initial")).eval()
    fusion_net = ImplicitField(p.field_config("fusion")).eval()
    generator = RefineGenerator(p.refine).eval()
    demo = Reconstructor.from_checkpoint(ROOT / "assets" / "demo.safetensors")
    d = demo.reconstruct(SAMPLE / "image.png", SAMPLE / "mask.png", SAMPLE / "body.json",
                         options=ReconstructOptions(resolution=64))
    S = p.image_size
    inputs = dataclasses.replace(
        d.inputs, image=F.interpolate(d.inputs.image[None], size=(S, S), mode="bilinear", align_corners=False)[0],
        mask=(F.interpolate(d.inputs.mask[None], size=(S, S), mode="bilinear", align_corners=False)[0] > 0.5).float(),
        camera=d.inputs.camera.with_resolution(S))
    posed = posed_body(d.posed.mesh, p.body_resolution, params=d.posed.params)
    settings = {"exact": GridSettings(resolution=resolution), "guided": GridSettings(resolution=resolution,
                                                                                      record=MESH_KEYS)}

    def run(mode: str) -> dict[str, float]:
        times, donors = {}, []

        def stage(name, fn):
            t = time.perf_counter()
            result = fn()
            times[name] = time.perf_counter() - t
            return result

        cond = stage("initial", lambda: initial_net.encode(inputs.image[None], posed.volume[None], [inputs.camera]))
        initial = Donor(initial_net.query_fn(cond), d.initial_field)
        donors.append(initial)
        grid = stage("grid init.", lambda: initial_grid(initial, settings[mode])) if mode == "guided" else None
        back = stage("back view", lambda: render_back(initial, inputs.camera, p.renderer, grid=grid))
        refined = stage("refine", lambda: refine_back(generator, inputs, back))
        fcond = stage("fusion", lambda: fusion_net.encode(inputs.image[None], posed.volume[None], [inputs.camera],
                                                          back_image=refined.image[None],
                                                          back_camera=[back.camera[0].with_resolution(S)]))
        fusion = Donor(fusion_net.query_fn(fcond), d.fusion_field)
        donors.append(fusion)
        grids = {} if grid is None else {"initial": grid}
        surfaces = stage("grids", lambda: build_surfaces(initial, fusion, inputs, back, refined,
                                                         grid=settings[mode], grids=grids))
        stage("meshes", lambda: reconstruction_meshes(surfaces, 0.5))
        times["(donor)"] = -sum(x.donor_seconds for x in donors)
        print(f"  {mode}: {sum(x.points for x in donors):,} field queries")
        return times

    runs = {"new": run("guided")} if new_only else {"old": run("exact"), "new": run("guided")}
    _print_profile(f"paper preset networks on the demo's surface, bundled sample, {resolution}^3, "
                   f"{torch.get_num_threads()} threads (seconds; '(donor)' subtracts the demo field's answers):",
                   runs)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--resolution", type=int, default=256)
    ap.add_argument("--paper", action="store_true", help="also the paper preset's networks (several minutes)")
    ap.add_argument("--paper-only", action="store_true", help="only the paper preset")
    ap.add_argument("--data", type=Path, default=None, help="a refu-synth folder: PSNR against the true back view")
    ap.add_argument("--split", default="test")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--new-only", action="store_true", help="paper preset: skip the old path (no ratio)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    if not args.paper_only:
        bench_demo(args.resolution, args.data, args.split)
    if args.paper or args.paper_only:
        bench_paper(args.resolution, new_only=args.new_only)


if __name__ == "__main__":
    main()
