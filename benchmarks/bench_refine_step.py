"""One refiner training step, an L1-only recipe with and without the discriminator, in the same run.

    OMP_NUM_THREADS=1 python benchmarks/bench_refine_step.py [--data data/demo/train] [--ckpt assets/demo.safetensors]
                                                             [--preset demo] [--steps 20] [--rounds 3]

An L1-only recipe (``refu-train refine --adv-weight 0 --feature-match-weight 0``) used to run the whole GAN
step: a discriminator update, a second generator forward and the discriminator's forward and backward
into the generator, all with weight 0, so none of it could change the generator.
``RefineTrainer.discriminator_used`` now skips them.

**Old** is the full step with those zero weights. **New** is the generator-only step. Both come from the
same recipe, start from the same weights and train on the same fixed batch.

**Method.**
- The cache is ``--views-per-subject`` (default 1) view per training subject of ``--data``, rendered
  by the guided renderer under ``--out``; it is reused when run again.
- Each round times ``--steps`` steps of each path, alternating the order.
- Before timing, each path takes 2 warm-up steps.

**Prints:**
- seconds per step for each round;
- the medians and the ratio old / new;
- the L1 of the two paths' last steps (they differ only by the noise draws).
"""

from __future__ import annotations

import argparse
import dataclasses
import statistics
import time
from pathlib import Path

import torch


def trainers(data: Path, ckpt: Path, preset_name: str, out: Path, views_per_subject: int):
    """(old, new): two RefineTrainers of the same L1-only recipe; ``old`` always runs the discriminator."""
    from refu.configs import preset
    from refu.training.recipes import recipe
    from refu.training.refine import RefineRunConfig, RefineTrainer

    r = recipe(preset_name).refine
    l1_only = dataclasses.replace(r, losses=dataclasses.replace(r.losses, adv=0.0, feature_match=0.0))
    run = RefineRunConfig(data=data, out=out, preset=preset(preset_name), init_from=ckpt, training=l1_only,
                          views_per_subject=views_per_subject, cache_renderer="guided", steps=10**6)

    class FullStep(RefineTrainer):
        discriminator_used = property(lambda self: True)

    old = FullStep(run, progress=True)
    new = RefineTrainer(run)
    assert not new.discriminator_used
    batch = new._next_batch()
    for t in (old, new):
        t._next_batch = lambda: batch
    return old, new


def seconds_per_step(trainer, steps: int) -> tuple[float, float]:
    """(seconds per step over ``steps`` steps, the last step's L1)."""
    start = time.perf_counter()
    for _ in range(steps):
        terms = trainer.step()
    return (time.perf_counter() - start) / steps, terms["l1"]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--data", type=Path, default=Path("data/demo/train"), help="refu data folder (its train split)")
    p.add_argument("--ckpt", type=Path, default=Path("assets/demo.safetensors"))
    p.add_argument("--preset", default="demo")
    p.add_argument("--out", type=Path, default=Path("runs/bench_refine_step"), help="where the cache is kept")
    p.add_argument("--views-per-subject", type=int, default=1)
    p.add_argument("--steps", type=int, default=20, help="timed steps per path and round")
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    args = p.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    old, new = trainers(args.data, args.ckpt, args.preset, args.out, args.views_per_subject)
    for t in (old, new):
        seconds_per_step(t, 2)
    times = {"old": [], "new": []}
    l1 = {}
    for k in range(args.rounds):
        order = [("old", old), ("new", new)] if k % 2 == 0 else [("new", new), ("old", old)]
        for name, t in order:
            s, l1[name] = seconds_per_step(t, args.steps)
            times[name].append(s)
        print(f"round {k + 1}: old {times['old'][-1]:.3f} s/step, new {times['new'][-1]:.3f} s/step")
    o, n = statistics.median(times["old"]), statistics.median(times["new"])
    print(f"preset {args.preset}, batch {new.train.batch_size}, {torch.get_num_threads()} thread(s)")
    print(f"old (full GAN step, zero weights): {o:.3f} s/step ({1 / o:.2f} steps/s)")
    print(f"new (generator only):              {n:.3f} s/step ({1 / n:.2f} steps/s)")
    print(f"ratio old / new: {o / n:.2f}x; last L1 old {l1['old']:.4f}, new {l1['new']:.4f}")


if __name__ == "__main__":
    main()
