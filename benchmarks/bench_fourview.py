"""The 4-view variant (supplementary C.2) against the 2-view default: its cost, and (given a trained 4-view
checkpoint and held-out data) its gain.

    python benchmarks/bench_fourview.py --ckpt assets/demo.safetensors [--resolution 256]
    python benchmarks/bench_fourview.py --ckpt assets/demo.safetensors --four runs/four/fusion.safetensors \\
        --data data/demo/test [--split test] [--views 4]

**Cost** (always): one input (``--image``/``--mask``/``--body``, default the first bundled sample) reconstructed
by the 2-view checkpoint ``--ckpt`` and by a 4-view one, in the same run, alternating; one warm-up run of
each, then ``--repeats`` runs of each, the minimum reported per stage and in all (wall seconds and this
process's CPU seconds), with the 4-view / 2-view ratio. The 4-view checkpoint is
``--four`` when given, else ``--ckpt`` with its fusion field expanded to three target views by
:func:`refu.training.target_views.expand_fusion_state` (untrained side-view weights that answer as the 2-view
field: the same surface, so the grids cost what a trained field's would; the cost is the architecture's:
two more coarse views and refinements, a 4-view condition, a 9-output MLP with 2 more image features per
point, two more views colouring the refined mesh).

**Gain** (``--four`` and ``--data``): for every subject of the split and ``--views`` source yaws, both
checkpoints reconstruct with the true body (as ``refu-eval``), and the benchmark prints the means of:

- refined target views (each checkpoint's generator, from its own camera) against the ground-truth renders
  of back, left and right (``TargetViewDataset``), masked L1 and PSNR over the true mask; the 2-view
  checkpoint's side views are its generator run on the side cameras' coarse views (``render_back`` /
  ``refine_back``: what it would fuse, had it been trained to), and the coarse views are listed beside;
- fused texture: the fused field's c' at the true surface's vertices, rendered from the back, left and right
  cameras (as ``refu-eval``'s texture rows), PSNR and L1 over the true mask;
- fused geometry: Chamfer and P2S (cm) of the fused mesh against the true surface (``refu-eval``'s metrics).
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

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / "assets" / "samples" / "heldout-subject_00000"
NAMES = ("back", "left", "right")


def masked_scores(pred: torch.Tensor, truth: torch.Tensor, mask: torch.Tensor) -> tuple[float, float]:
    """(L1, PSNR dB) of ``pred`` vs ``truth`` (3, H, W) over ``mask`` (1, H, W) > 0.5 (nan when empty)."""
    m = (mask > 0.5).expand_as(truth)
    if not bool(m.any()):
        return math.nan, math.nan
    diff = (pred.float() - truth.float())[m]
    mse = float((diff ** 2).mean())
    return float(diff.abs().mean()), (math.inf if mse == 0 else 10 * math.log10(1.0 / mse))


def four_view_checkpoint(path: Path):
    """The checkpoint of ``path`` (a 2-view one) with its fusion field expanded to 3 target views (module
    docstring), as a loaded :class:`refu.checkpoint.Checkpoint` the Reconstructor takes."""
    from refu.checkpoint import StageState, config_from_dict, load_checkpoint
    from refu.fields import FieldConfig
    from refu.training.target_views import expand_fusion_state

    ckpt = load_checkpoint(path)
    if not ckpt.has("fusion"):
        raise SystemExit(f"{path} has no fusion stage to expand to 4 views")
    stage = ckpt.stages["fusion"]
    two = config_from_dict(FieldConfig, stage.config)
    if two.target_views != 1:
        raise SystemExit(f"{path}'s fusion field already takes {two.target_views} target views")
    four = dataclasses.replace(two, target_views=3)
    state = expand_fusion_state(stage.state_dict, two, four)
    meta = {**ckpt.meta, "preset_config": {**ckpt.meta["preset_config"],
                                           "field": {**ckpt.meta["preset_config"]["field"], "target_views": 3}}}
    stages = {**ckpt.stages, "fusion": StageState(state_dict=state, config=dataclasses.asdict(four),
                                                  info=dict(stage.info))}
    return dataclasses.replace(ckpt, meta=meta, stages=stages)


def bench_cost(two, four, image, mask, body, resolution: int, repeats: int = 3) -> None:
    """Time both reconstructions, alternating, ``repeats`` times each after one warm-up run of each; print
    the per-stage minimum wall seconds and the minimum process CPU seconds (steadier than wall time on a
    shared machine: other processes' load does not count), with the 4-view / 2-view ratios."""
    from refu.pipeline import ReconstructOptions

    options = ReconstructOptions(resolution=resolution)
    runs: dict[str, dict[str, list[float]]] = {"2-view": defaultdict(list), "4-view": defaultdict(list)}
    faces = {}
    for rep in range(repeats + 1):
        for name, rec in (("2-view", two), ("4-view", four)):
            t0, c0 = time.perf_counter(), time.process_time()
            out = rec.reconstruct(image, mask, body, options=options)
            wall, cpu = time.perf_counter() - t0, time.process_time() - c0
            faces[name] = len(out.meshes["fused"].faces) if "fused" in out.meshes else 0
            if rep == 0:  # warm-up: allocations, the body model, first-call costs
                continue
            for stage, seconds in out.timings.items():
                runs[name][stage].append(seconds)
            runs[name]["total"].append(wall)
            runs[name]["total CPU"].append(cpu)
    print(f"cost: {resolution}^3 grids, {torch.get_num_threads()} threads, minimum of {repeats} runs each "
          f"(seconds; CPU = this process's CPU time)")
    print(f"  {'stage':12s}{'2-view':>10s}{'4-view':>10s}{'ratio':>8s}")
    for stage in runs["2-view"]:
        a, b = min(runs["2-view"][stage]), min(runs["4-view"].get(stage, [math.nan]))
        print(f"  {stage:12s}{a:10.2f}{b:10.2f}{(b / a if a > 0 else math.nan):8.2f}")
    print(f"  fused mesh faces: 2-view {faces['2-view']}, 4-view {faces['4-view']}")


def _side_views(rec, out):
    """The refined and coarse views of back, left, right: the reconstruction's own, else (a 2-view
    checkpoint) its generator run on the side cameras' coarse views."""
    from refu.pipeline.stages import refine_back, render_back
    from refu.refine.warp import TARGET_VIEWS

    views = {v.name: v for v in out.target_views}
    result = {}
    for name in NAMES:
        if name in views:
            coarse, refined = views[name].coarse, views[name].refined
        else:
            coarse = render_back(out.initial_field, out.inputs.camera, rec.preset.renderer,
                                 grid=out.surfaces.grids["initial"], target=TARGET_VIEWS[name])
            refined = refine_back(rec.generator, out.inputs, coarse) if rec.generator is not None else None
        result[name] = (coarse.coarse_back[0].clamp(0, 1), None if refined is None else refined.image, coarse.camera[0])
    return result


def _score_item(rec, out, sample, gt_v, gt_f, cm: float) -> dict[str, float]:
    """Every score of one reconstruction of ``sample`` (a ``TargetSample`` of back, left, right)."""
    from refu.evaluation.geometry import geometry_metrics
    from refu.evaluation.protocol import field_colours
    from refu.extraction.views import render_vertex_colours

    scores = {}
    fused_c = field_colours(out.fusion_field, gt_v) if out.fusion_field is not None else None
    for (name, (coarse, refined, camera)), truth, mask in zip(_side_views(rec, out).items(), sample.target_images,
                                                             sample.target_masks):
        for kind, image in (("coarse", coarse), ("refined", refined)):
            if image is not None:
                scores[f"{name} {kind} L1"], scores[f"{name} {kind} PSNR"] = masked_scores(image.cpu(), truth, mask)
        if fused_c is not None:
            pred = torch.from_numpy(render_vertex_colours(gt_v, gt_f, fused_c, sample.target_cameras[
                NAMES.index(name)].with_resolution(camera.resolution))).permute(2, 0, 1)
            scores[f"{name} fused L1"], scores[f"{name} fused PSNR"] = masked_scores(pred, truth, mask)
    fused = out.meshes.get("fused")
    if fused is not None and not fused.is_empty:
        g = geometry_metrics((fused.vertices, fused.faces), (gt_v, gt_f), cm_per_unit=cm)
        scores["fused Chamfer cm"], scores["fused P2S cm"] = g.chamfer_cm, g.p2s_cm
    return scores


def bench_gain(two, four, data: Path, split: str, views: int, resolution: int) -> None:
    """Score both checkpoints on every (subject, yaw) of ``data``'s ``split`` and print the means."""
    from refu.data.dataset import sample_config, source_canonical_rotation
    from refu.data.scans import load_scan
    from refu.data.thuman import body_params
    from refu.evaluation.protocol import canonical_body
    from refu.pipeline import ReconstructOptions
    from refu.training.target_views import TargetViewDataset

    options = ReconstructOptions(resolution=resolution)
    yaws = [360.0 * k / views for k in range(views)]
    scores: dict[str, dict[str, list[float]]] = {"2-view": defaultdict(list), "4-view": defaultdict(list)}
    for yaw in yaws:
        config = dataclasses.replace(sample_config(two.preset, "refine"), source_yaws=(yaw,))
        ds = TargetViewDataset(data, split=split, config=config, seed=0, targets=NAMES)
        model = ds.body_model()
        for index in range(len(ds.subjects)):
            sample, info = ds.assemble(index), ds.subjects[index]
            scan = load_scan(info)
            R = source_canonical_rotation(yaw)
            gt_v, gt_f = scan.mesh.vertices @ R.T, scan.mesh.faces
            body = canonical_body(model, body_params(scan.body, model, source=str(info.body_path)), yaw)
            for name, rec in (("2-view", two), ("4-view", four)):
                out = rec.reconstruct(sample.image, sample.mask, body, options=options)
                for key, value in _score_item(rec, out, sample, gt_v, gt_f, float(sample.cm_per_unit)).items():
                    scores[name][key].append(value)
            print(f"  {info.id} yaw {yaw:.0f}: done", flush=True)
    n = len(next(iter(scores["2-view"].values()), []))
    print(f"gain: {data} split {split}, {n} views, true bodies, {resolution}^3 grids; means")
    print(f"  {'score':24s}{'2-view':>10s}{'4-view':>10s}")
    for key in dict.fromkeys(k for s in scores.values() for k in s):
        a, b = (float(np.nanmean(scores[m][key])) if scores[m][key] else math.nan for m in ("2-view", "4-view"))
        print(f"  {key:24s}{a:10.4f}{b:10.4f}")


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--ckpt", type=Path, default=ROOT / "assets" / "demo.safetensors", help="the 2-view checkpoint")
    p.add_argument("--four", type=Path, default=None, help="a trained 4-view checkpoint (default: --ckpt expanded)")
    p.add_argument("--image", type=Path, default=SAMPLE / "image.png")
    p.add_argument("--mask", type=Path, default=SAMPLE / "mask.png")
    p.add_argument("--body", type=Path, default=SAMPLE / "body.json")
    p.add_argument("--resolution", type=int, default=256, help="grid resolution (default 256)")
    p.add_argument("--data", type=Path, default=None, help="held-out data for the gain (needs --four)")
    p.add_argument("--split", default="test")
    p.add_argument("--views", type=int, default=4, help="source yaws per subject for the gain (default 4)")
    p.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    p.add_argument("--repeats", type=int, default=3, help="timed runs of each after a warm-up (default 3)")
    args = p.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    from refu.checkpoint import load_checkpoint
    from refu.pipeline import Reconstructor

    two = Reconstructor(load_checkpoint(args.ckpt))
    if two.target_views() != 1:
        raise SystemExit(f"--ckpt {args.ckpt} must be a 2-view checkpoint")
    four = Reconstructor(load_checkpoint(args.four) if args.four else four_view_checkpoint(args.ckpt),
                         body_model=two.body_model())
    if four.target_views() != 3:
        raise SystemExit(f"--four {args.four} is not a 4-view checkpoint")
    print(f"2-view: {args.ckpt}; 4-view: {args.four or f'{args.ckpt} expanded (untrained side-view weights)'}")
    bench_cost(two, four, args.image, args.mask, args.body, args.resolution, args.repeats)
    if args.data is not None:
        if args.four is None:
            print("gain: skipped (needs a trained 4-view checkpoint, --four)")
        else:
            bench_gain(two, four, args.data, args.split, args.views, args.resolution)


if __name__ == "__main__":
    main()
