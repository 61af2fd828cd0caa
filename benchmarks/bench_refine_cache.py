"""The refinement cache's two renderers (issue 16 support): seconds per cached view, exact vs guided, and
how far the guided coarse views, warps and rendered masks are from the exact ones.

    OMP_NUM_THREADS=1 python benchmarks/bench_refine_cache.py --data data/demo --ckpt assets/demo.safetensors
                                                              [--preset demo] [--views 8] [--threads 1]

The views are the first ``--views`` of the training split as ``refu-train refine`` caches them (the same
dataset, seed and views per subject), rendered by the checkpoint's frozen initial field with
``refu.training.refine_data.render_inputs`` both ways in this one process: ``exact`` (the exact volume
renderer on the ground-truth back mask dilated by 6 px) and ``guided`` (per view, the field's 128^3
coarse-to-fine occupancy grid guides the render, as inference does; its time includes the grid's). The
first view is rendered once before timing (warm-up). Per view and in all, against the exact view:

- coarse back view I'_trg: PSNR (peak 1) over the pixels either rendered mask covers, and max |diff|;
- warp f: max |diff| over the pixels both masks cover (off the mask both carry the same sentinel);
- rendered mask: pixels that differ, as a fraction of the exact mask's pixels, and the mask IoU.
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path

import torch


def compare(exact, guided) -> dict[str, float]:
    """Differences of one view's guided inputs from its exact ones (:class:`RefineInputs`, ``(C, H, W)``)."""
    me, mg = exact.rendered_mask[0] > 0.5, guided.rendered_mask[0] > 0.5
    either, both = me | mg, me & mg
    diff = (exact.coarse - guided.coarse).abs()
    mse = float((diff[:, either] ** 2).mean()) if bool(either.any()) else 0.0
    warp = (exact.warp - guided.warp).abs()[:, both]
    return {"psnr": float("inf") if mse == 0 else -10.0 * torch.log10(torch.tensor(mse)).item(),
            "max_coarse": float(diff.max()), "max_warp": float(warp.max()) if warp.numel() else 0.0,
            "mask_diff": float((me ^ mg).sum()) / max(int(me.sum()), 1),
            "iou": float(both.sum()) / max(int(either.sum()), 1)}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--data", type=Path, default=Path("data/demo"), help="refu data folder (its train split)")
    p.add_argument("--ckpt", type=Path, default=Path("assets/demo.safetensors"))
    p.add_argument("--preset", default="demo")
    p.add_argument("--views", type=int, default=8)
    p.add_argument("--threads", type=int, default=1)
    args = p.parse_args()
    torch.set_num_threads(args.threads)

    from refu.configs import preset as get_preset
    from refu.data.dataset import RefuDataset, sample_config
    from refu.training.recipes import recipe
    from refu.training.refine import RefineRunConfig, load_initial_field
    from refu.training.refine_data import render_inputs

    chosen = get_preset(args.preset)
    device = torch.device("cpu")
    field, _ = load_initial_field(args.ckpt, chosen, device)
    run = RefineRunConfig(data=args.data, out=Path("unused"), preset=chosen, init_from=args.ckpt)
    config = dataclasses.replace(sample_config(chosen, "refine"), source_yaws=None)
    dataset = RefuDataset(args.data, split="train", config=config, seed=run.seed,
                          views_per_subject=recipe(chosen.name).refine.views_per_subject)
    dataset.set_epoch(0)
    samples = [dataset.assemble(i) for i in range(min(args.views, len(dataset)))]

    def render(sample, renderer):
        return render_inputs(field, sample, preset=chosen, dilation=run.footprint_dilation, device=device,
                             renderer=renderer)

    for renderer in ("exact", "guided"):  # warm-up
        render(samples[0], renderer)
    seconds = {"exact": [], "guided": []}
    rows = []
    for k, sample in enumerate(samples):
        views = {}
        for renderer in ("exact", "guided"):
            t = time.perf_counter()
            views[renderer] = render(sample, renderer)
            seconds[renderer].append(time.perf_counter() - t)
        rows.append(compare(views["exact"], views["guided"]))
        r = rows[-1]
        print(f"view {k}: exact {seconds['exact'][-1]:.2f} s, guided {seconds['guided'][-1]:.2f} s; coarse PSNR "
              f"{r['psnr']:.1f} dB (max |d| {r['max_coarse']:.3f}), warp max |d| {r['max_warp']:.4f}, mask "
              f"differs on {100 * r['mask_diff']:.2f}% (IoU {r['iou']:.4f})", flush=True)
    n = len(samples)
    te, tg = sum(seconds["exact"]) / n, sum(seconds["guided"]) / n
    print(f"\n{n} views, {args.threads} thread(s): exact {te:.2f} s/view, guided {tg:.2f} s/view, "
          f"exact / guided = {te / tg:.2f}x")
    print(f"guided vs exact: coarse PSNR mean {sum(r['psnr'] for r in rows) / n:.1f} dB, min "
          f"{min(r['psnr'] for r in rows):.1f} dB; max |d| coarse {max(r['max_coarse'] for r in rows):.3f}, warp "
          f"{max(r['max_warp'] for r in rows):.4f}; mask differs on {100 * max(r['mask_diff'] for r in rows):.2f}% "
          f"at most (IoU min {min(r['iou'] for r in rows):.4f})")


if __name__ == "__main__":
    main()
