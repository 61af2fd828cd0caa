"""Refinement stage: is the refined back view closer to the ground truth than the coarse one?

    python benchmarks/bench_refine.py --ckpt runs/demo_refine/refine.safetensors --data data/synth_demo
                                      [--split test] [--views 4] [--sheet runs/refine_sheet.png]

For each subject of the split and ``--views`` source yaws, the checkpoint's initial field renders the
coarse back view, warp and mask as at inference (footprint from a quarter-resolution render, rendered
mask), the generator refines it, and both are scored against the ground-truth back render: L1 over the
ground-truth mask (mean over its pixels and channels) and PSNR over the same pixels. Prints per-view and
mean figures and saves a sheet (rows: source | coarse | refined | ground truth).
"""

from __future__ import annotations

import argparse
import dataclasses
import math
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch


def masked_scores(pred: torch.Tensor, gt: torch.Tensor, mask: torch.Tensor) -> tuple[float, float]:
    """(L1, PSNR) of ``pred`` vs ``gt`` (3, H, W) over ``mask`` (1, H, W) > 0.5."""
    m = (mask > 0.5).expand_as(gt)
    diff = (pred - gt)[m]
    mse = float((diff ** 2).mean())
    return float(diff.abs().mean()), (math.inf if mse == 0 else 10 * math.log10(1.0 / mse))


@dataclass(frozen=True)
class BackViews:
    """One held-out source view and its back views, as at inference; images ``(3, S, S)`` sRGB in [0, 1],
    masks ``(1, S, S)`` in [0, 1], all in their own camera's pixels (row 0 at the top)."""

    subject_id: str
    """The subject's folder name."""
    yaw: float
    """World yaw of the source view (degrees)."""
    source: torch.Tensor
    """The source image (yaw 0 of the canonical frame)."""
    source_mask: torch.Tensor
    """The source silhouette."""
    coarse: torch.Tensor
    """The initial field's back view I'_trg (yaw 180), composited over the renderer's background."""
    refined: torch.Tensor
    """The generator's refined back view, composited as the pipeline shows it (``composite_refined``; by
    default mirror-averaged, as the pipeline refines it)."""
    truth: torch.Tensor
    """The ground-truth back render."""
    truth_mask: torch.Tensor
    """The ground-truth back silhouette (the scoring mask)."""
    mask: torch.Tensor | None = None
    """The rendered mask the refined view is composited with (``composite_refined``)."""
    refined_once: torch.Tensor | None = None
    """The generator's single pass, composited alike (the paper's refined view), where ``refined`` is the
    mirror average."""
    warp: torch.Tensor | None = None
    """The warp ``(2, S, S)`` the generator was given (``BackView.warp``)."""

    @property
    def perfect(self) -> torch.Tensor | None:
        """What a perfect refiner would show: the true view where the rendered mask is on, the coarse view
        elsewhere, composited as the refined view is; its scores bound any refiner's."""
        from refu.refine.generator import composite_refined

        return None if self.mask is None else composite_refined(self.truth, self.coarse, self.mask)


@torch.no_grad()
def back_views(ckpt: Path, data: Path, *, split: str = "test", views: int = 4,
               target: str = "back", mirror_average: bool = True) -> Iterator[BackViews]:
    """Every source view of ``split`` (yaws 360 / views apart, subjects inner) with its coarse and refined
    ``target`` view (the back; ``left`` or ``right``: a side view of the 4-view variant, from
    ``refu.refine.warp.TARGET_VIEWS[target]``'s camera), rendered as at inference (footprint from a
    quarter-resolution render, rendered mask, noise-free), refined by the generator with that view's warp and
    mask and composited as the pipeline shows it. The truth is the dataset's back render, or for a side view
    ``TargetViewDataset``'s render from the same camera (its items are ``RefuDataset``'s, bit for bit). The
    initial field and the generator (with the architecture its stage recorded) come from ``ckpt``. With
    ``mirror_average`` (the default, as ``refu.pipeline.ReconstructOptions``) the refined view is the
    generator's output averaged with its output for the mirrored subject
    (``refu.refine.generator.refine_mirror_averaged``) and ``refined_once`` its single pass; without, the
    single pass is ``refined``."""
    from refu.checkpoint import config_from_dict, load_checkpoint, load_into
    from refu.configs import Preset
    from refu.data.dataset import RefuDataset, sample_config
    from refu.refine.generator import RefineConfig, RefineGenerator, composite_refined, refine_and_mirror
    from refu.refine.warp import TARGET_NAMES, TARGET_VIEWS, estimate_footprint, render_back_view
    from refu.training.refine import load_initial_field
    from refu.training.target_views import TargetViewDataset

    if target not in TARGET_NAMES:
        raise ValueError(f"target must be one of {', '.join(TARGET_NAMES)}, got {target!r}")
    loaded = load_checkpoint(ckpt)
    if not loaded.has("refine"):
        raise SystemExit(f"{ckpt} has no refine stage (it has: {', '.join(loaded.available)})")
    preset = Preset.from_dict(loaded.meta["preset_config"])
    field, _ = load_initial_field(ckpt, preset, torch.device("cpu"))
    stage = loaded.stages["refine"]
    gen = RefineGenerator(config_from_dict(RefineConfig, stage.config) if stage.config else preset.refine)
    load_into(gen, stage)
    gen.eval()
    renderer, view_of = preset.renderer.deterministic(), TARGET_VIEWS[target]
    for yaw in (float(360 * k / views) for k in range(views)):
        cfg = dataclasses.replace(sample_config(preset), source_yaws=(yaw,))
        ds = (RefuDataset(data, split=split, config=cfg, seed=0) if target == "back" else
              TargetViewDataset(data, split=split, config=cfg, seed=0, targets=(target,)))
        for i in range(len(ds)):
            s = ds.assemble(i)
            cond = field.encode(s.image[None], s.body_volume[None], [s.source_camera])
            q = field.query_fn(cond)
            fp = estimate_footprint(q, s.source_camera, resolution=preset.image_size, config=renderer,
                                    target=view_of)
            view = render_back_view(q, s.source_camera, target=view_of, config=renderer, footprint=fp)
            coarse = view.coarse_back.clamp(0, 1)
            inputs = (s.image[None], coarse, view.warp, view.mask)
            direct, mirrored = (refine_and_mirror(gen, *inputs, noise_mode="const") if mirror_average else
                                (gen(*inputs, noise_mode="const"), None))
            once = composite_refined(direct[0].clamp(0, 1), coarse[0], view.mask[0])
            refined = (composite_refined((0.5 * (direct + mirrored))[0].clamp(0, 1), coarse[0], view.mask[0])
                       if mirror_average else once)
            truth, truth_mask = ((s.back_image, s.back_mask) if target == "back" else
                                 (s.target_images[0], s.target_masks[0]))
            yield BackViews(subject_id=s.subject_id, yaw=yaw, source=s.image, source_mask=s.mask, coarse=coarse[0],
                            refined=refined, truth=truth, truth_mask=truth_mask, mask=view.mask[0],
                            refined_once=once if mirror_average else None, warp=view.warp[0])


def sheet_row(v: BackViews) -> torch.Tensor:
    """source | coarse | refined | ground truth, ``(3, S, 4S)``."""
    return torch.cat([v.source, v.coarse, v.refined, v.truth], dim=2)


def score_refiner(ckpt: Path, data: Path, *, split: str = "test", views: int = 4):
    """Per source view of :func:`back_views`: ``(subject_id, yaw, (coarse L1, PSNR), (refined L1, PSNR), sheet
    row)``; the row is source | coarse | refined | ground truth ``(3, S, 4S)``."""
    for v in back_views(ckpt, data, split=split, views=views):
        yield (v.subject_id, v.yaw, masked_scores(v.coarse, v.truth, v.truth_mask),
               masked_scores(v.refined, v.truth, v.truth_mask), sheet_row(v))


def save_sheet(rows: list[torch.Tensor], path: Path) -> None:
    """Stack sheet rows ``(3, S, W)`` top to bottom into an 8-bit PNG at ``path``."""
    import cv2

    sheet = torch.cat(rows, dim=1).permute(1, 2, 0).clamp(0, 1).numpy()
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), cv2.cvtColor((sheet * 255).round().astype(np.uint8), cv2.COLOR_RGB2BGR))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--ckpt", type=Path, required=True, help="checkpoint with initial and refine stages")
    p.add_argument("--data", type=Path, required=True)
    p.add_argument("--split", default="test")
    p.add_argument("--views", type=int, default=4, help="source yaws per subject (evenly spaced from 0)")
    p.add_argument("--sheet", type=Path, default=Path("runs/refine_sheet.png"))
    args = p.parse_args()
    rows, scores = [], []
    for subject, yaw, c, r, row in score_refiner(args.ckpt, args.data, split=args.split, views=args.views):
        scores.append((c, r))
        print(f"{subject} yaw {yaw:5.1f}: coarse L1 {c[0]:.4f} PSNR {c[1]:.2f} dB | refined L1 {r[0]:.4f} "
              f"PSNR {r[1]:.2f} dB")
        rows.append(row)
    c = np.array([x[0] for x in scores])
    r = np.array([x[1] for x in scores])
    print(f"mean over {len(scores)} views of split {args.split!r}: coarse L1 {c[:, 0].mean():.4f} PSNR "
          f"{c[:, 1].mean():.2f} dB; refined L1 {r[:, 0].mean():.4f} PSNR {r[:, 1].mean():.2f} dB -> refined "
          f"{'better' if r[:, 0].mean() < c[:, 0].mean() and r[:, 1].mean() > c[:, 1].mean() else 'NOT better'}")
    save_sheet(rows, args.sheet)
    print(f"sheet: {args.sheet} (source | coarse | refined | ground truth)")


if __name__ == "__main__":
    main()
