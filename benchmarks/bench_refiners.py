"""Several refiners on the same held-out back views: the coarse views rendered once, every refiner scored on them.

    python benchmarks/bench_refiners.py --data data/demo/test --ckpt A.safetensors [B.safetensors ...]
                                        [--split test] [--views 4] [--cache runs/back_views_demo_test.pt]

``bench_back_view.py`` renders the coarse back views again for every checkpoint (the initial field's exact
render, most of its minutes). Where the refiners to compare share one initial stage (runs of the same recipe,
snapshots of one run, a fine-tune), this renders them once, with the first checkpoint's initial field, exactly
as ``bench_refine.back_views`` does, and scores each checkpoint's generator on them, its single pass and its
mirror average (``refu.refine.generator.refine_mirror_averaged``), with ``bench_refine.masked_scores``: the same
L1 and PSNR ``bench_back_view.py`` prints for that checkpoint. A checkpoint whose initial stage differs from the
first one's is refused (its coarse views would be other views). For a folder made with ``refu-synth
--accessories`` the views are also scored by the accessories their subject carries. ``--cache`` keeps the
rendered views (a torch file) for the next run; it is only reused for the same data, split, views and initial
weights. Front leak and faces are ``bench_back_view.py``'s. Each refiner's line also gives its generator's
parameter count and the median wall time per view of its two passes (as seen and mirrored, one call, the
threads torch was given), so a wider refiner's cost is measured beside its gain, in the same run.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_refine import BackViews, back_views, masked_scores  # noqa: E402  (sibling script)


def initial_sha1(ckpt: Path) -> str:
    """SHA-1 of the initial stage's weights (what the coarse views depend on)."""
    from refu.checkpoint import load_checkpoint
    from refu.training.refine import weights_sha1

    stage = load_checkpoint(ckpt).stages.get("initial")
    if stage is None:
        raise SystemExit(f"{ckpt} has no initial stage")
    return weights_sha1(dict(stage.state_dict))


def rendered_views(ckpt: Path, data: Path, *, split: str, views: int, cache: Path | None) -> list[BackViews]:
    """The coarse back views of ``bench_refine.back_views`` (the refined ones dropped), from ``cache`` when it
    holds the same views of the same initial stage."""
    key = {"data": str(data.resolve()), "split": split, "views": views, "initial": initial_sha1(ckpt)}
    if cache is not None and cache.is_file():
        try:
            saved = torch.load(cache, weights_only=True)  # plain tensors, strings and numbers only
        except Exception as err:  # noqa: BLE001 - an older (pickled) or damaged file: render again
            print(f"{cache} is not a cache this script can read ({type(err).__name__}); rendering again")
            saved = {}
        if isinstance(saved, dict) and saved.get("key") == key:
            return [BackViews(**fields) for fields in saved["views"]]
        if saved:
            print(f"{cache} holds other views; rendering again")
    out = [BackViews(subject_id=v.subject_id, yaw=v.yaw, source=v.source, source_mask=v.source_mask,
                     coarse=v.coarse, refined=v.coarse, truth=v.truth, truth_mask=v.truth_mask, mask=v.mask,
                     warp=v.warp)
           for v in back_views(ckpt, data, split=split, views=views, mirror_average=False)]
    for n, v in enumerate(out, 1):
        print(f"rendered {n}/{len(out)}: {v.subject_id} yaw {v.yaw:.0f}", flush=True)
    if cache is not None:
        cache.parent.mkdir(parents=True, exist_ok=True)
        torch.save({"key": key, "views": [dataclasses.asdict(v) for v in out]}, cache)
    return out


@torch.no_grad()
def refined_views(ckpt: Path, views: list[BackViews]) -> tuple[dict[str, list[torch.Tensor]], int, float]:
    """``ckpt``'s refined views of ``views``, ``once`` (the single pass) and ``mirror`` (the mirror average),
    composited as the pipeline shows them; the generator's parameter count; the median seconds per view of
    its two passes."""
    from refu.checkpoint import config_from_dict, load_checkpoint, load_into
    from refu.configs import Preset
    from refu.refine.generator import RefineConfig, RefineGenerator, composite_refined, refine_and_mirror

    loaded = load_checkpoint(ckpt)
    if not loaded.has("refine"):
        raise SystemExit(f"{ckpt} has no refine stage (it has: {', '.join(loaded.available)})")
    preset = Preset.from_dict(loaded.meta["preset_config"])
    stage = loaded.stages["refine"]
    gen = RefineGenerator(config_from_dict(RefineConfig, stage.config) if stage.config else preset.refine)
    load_into(gen, stage)
    gen.eval()
    out: dict[str, list[torch.Tensor]] = {"once": [], "mirror": []}
    seconds = []
    for v in views:
        start = time.perf_counter()
        direct, mirrored = refine_and_mirror(gen, v.source[None], v.coarse[None], v.warp[None], v.mask[None],
                                             noise_mode="const")
        seconds.append(time.perf_counter() - start)
        for kind, image in (("once", direct), ("mirror", 0.5 * (direct + mirrored))):
            out[kind].append(composite_refined(image[0].clamp(0, 1), v.coarse, v.mask))
    return out, sum(p.numel() for p in gen.parameters()), float(np.median(seconds))


def accessory_groups(views: list[BackViews], data: Path) -> dict[str, list[int]]:
    """View indices by the accessories of their subject (``meta.json``); empty without the record."""
    groups: dict[str, list[int]] = {}
    for i, v in enumerate(views):
        meta = data / v.subject_id / "meta.json"
        acc = json.loads(meta.read_text()).get("accessories") if meta.is_file() else None
        if acc is None:
            return {}
        groups.setdefault("with " + " and ".join(acc) if acc else "without accessories", []).append(i)
    return groups


def line(name: str, coarse: np.ndarray, scores: np.ndarray) -> str:
    """Mean L1 and PSNR of ``scores`` ``(N, 2)`` and the change from ``coarse`` ``(N, 2)``."""
    cl1, cp = coarse.mean(0)
    l1, p = scores.mean(0)
    return (f"{name}: L1 {l1:.4f} ({abs(100 * (1 - l1 / cl1)):.1f}% {'lower' if l1 <= cl1 else 'higher'}) "
            f"PSNR {p:.2f} dB ({p - cp:+.2f})")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--ckpt", type=Path, nargs="+", required=True,
                   help="checkpoints with refine stages; the first one's initial stage renders the views")
    p.add_argument("--data", type=Path, required=True, help="refu-layout folder of held-out subjects")
    p.add_argument("--split", default="test")
    p.add_argument("--views", type=int, default=4, help="source yaws per subject (evenly spaced from 0)")
    p.add_argument("--cache", type=Path, default=None, help="torch file to keep the rendered views in")
    args = p.parse_args()
    first = initial_sha1(args.ckpt[0])
    for ckpt in args.ckpt[1:]:
        if initial_sha1(ckpt) != first:
            raise SystemExit(f"{ckpt}'s initial stage differs from {args.ckpt[0]}'s: its coarse views would be "
                             f"other views; score it with bench_back_view.py")
    views = rendered_views(args.ckpt[0], args.data, split=args.split, views=args.views, cache=args.cache)
    if not views:
        raise SystemExit(f"no source views in split {args.split!r} of {args.data}")
    coarse = np.array([masked_scores(v.coarse, v.truth, v.truth_mask) for v in views])
    groups = accessory_groups(views, args.data)
    print(line(f"coarse, {len(views)} views of split {args.split!r}", coarse, coarse))
    for ckpt in args.ckpt:
        refined, parameters, seconds = refined_views(ckpt, views)
        print(f"{ckpt}: generator {parameters:,} parameters, {1000 * seconds:.0f} ms per view for both passes "
              f"(median of {len(views)}, {torch.get_num_threads()} threads)")
        for kind, label in (("once", "single pass"), ("mirror", "mirror-averaged")):
            scores = np.array([masked_scores(r, v.truth, v.truth_mask) for r, v in zip(refined[kind], views)])
            print(line(f"{ckpt} {label}", coarse, scores))
            for group, idx in sorted(groups.items()):
                print("    " + line(f"{len(idx)} views {group}", coarse[idx], scores[idx]))


if __name__ == "__main__":
    main()
