"""Paper-preset training samples per second through the trainers' DataLoader (``refu.training.loader``),
against the number of worker processes, in one run; and how many workers one GPU needs.

    python benchmarks/bench_loader.py --data DIR [--workers 0,2] [--samples 48] [--batch 3]
                                      [--splits FILE --smpl-dir DIR]   # a THUman2.0 folder
                                      [--stage fusion] [--view-cache VIEWS]  # 3 renders; pre-rendered views

DIR is a refu-synth folder (``refu-synth --out DIR --subjects 4``) or a THUman2.0 folder. For each worker
count the loader runs the field trainers' batches (paper sample config of ``--stage``: two 512^2 renders
for the initial stage, three for fusion, 5000 + 5000 points, 1000 rays, a 128^3 body volume), first one
warm-up batch per subject and worker (each process loads and caches every subject, as a long run does),
then ``--samples`` timed samples in random order. It prints samples/s, the per-sample cost of one
process by part, and from that cost the workers that keep one GPU step of batch 3 fed for steps of 0.2
to 0.5 s (the range we expect of a paper step on one GPU; not measured here), against the workers a
16-core machine gives
(``refu.training.loader.default_workers``).
"""

from __future__ import annotations

import argparse
import math
import os
import statistics
import time
from pathlib import Path

import numpy as np
import torch

from refu.configs import preset
from refu.data.dataset import RefuDataset, sample_config
from refu.data.thuman import ScanOptions
from refu.training.loader import available_cores, default_workers, make_loader
from refu.training.recipes import recipe

VIEWS = 360
STEP_SECONDS = (0.2, 0.3, 0.5)


def dataset_for(args) -> RefuDataset:
    scans = ScanOptions(split_file=args.splits, smpl_dir=args.smpl_dir, view_cache=args.view_cache)
    config = sample_config(preset("paper"), args.stage, recipe("paper").field(args.stage))
    probe = RefuDataset(args.data, split=args.split, config=config, scans=scans)
    return RefuDataset(args.data, split=args.split, config=config, seed=0, views_per_subject=VIEWS,
                       cache_size=len(probe.subjects), scans=scans)


def per_sample_parts(dataset: RefuDataset, n: int) -> tuple[float, dict[str, float], float]:
    """(median seconds per warm sample, median seconds per part, mean cold seconds per subject), one process."""
    start = time.perf_counter()
    for s in range(len(dataset.subjects)):
        dataset.assemble(s * VIEWS)
    cold = (time.perf_counter() - start) / len(dataset.subjects)
    rng = np.random.default_rng(1)
    parts = []
    for i in rng.choice(len(dataset), size=n, replace=False):
        t: dict[str, float] = {}
        dataset.assemble(int(i), timings=t)
        parts.append(t)
    warm = statistics.median(sum(p.values()) for p in parts)
    return warm, {k: statistics.median(p[k] for p in parts) for k in parts[0]}, cold


def loader_rate(dataset: RefuDataset, workers: int, samples: int, batch: int) -> float:
    """Warm samples/s of the trainers' loader with ``workers`` processes (module docstring)."""
    procs = max(1, workers)
    warmup = [[s * VIEWS] for s in range(len(dataset.subjects)) for _ in range(procs)]  # batch b -> worker b % procs
    order = np.random.default_rng(0).choice(len(dataset), size=samples, replace=False)
    timed = [order[i:i + batch].tolist() for i in range(0, samples, batch)]
    it = iter(make_loader(dataset, warmup + timed, workers=workers, device="cpu"))
    for _ in warmup:
        next(it)
    start = time.perf_counter()
    count = sum(len(next(it)) for _ in timed)
    return count / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", required=True, type=Path)
    parser.add_argument("--split", default="train")
    parser.add_argument("--splits", type=Path, default=None, help="split file (THUman2.0 folders)")
    parser.add_argument("--smpl-dir", type=Path, default=None, help="SMPL-X model files (THUman2.0 fits)")
    parser.add_argument("--view-cache", type=Path, default=None,
                        help="pre-rendered views (refu-data prerender --preset paper) to read source/back views from")
    parser.add_argument("--workers", default="0,2", help="comma-separated worker counts (default 0,2)")
    parser.add_argument("--samples", type=int, default=48, help="timed samples per worker count (default 48)")
    parser.add_argument("--batch", type=int, default=3, help="samples per batch (paper: 3)")
    parser.add_argument("--parts-samples", type=int, default=12, help="samples timed by part in process")
    parser.add_argument("--stage", choices=("initial", "fusion"), default="initial",
                        help="initial: source and ray views; fusion: also the back view (3 renders)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    dataset = dataset_for(args)
    cfg = dataset.config
    print(f"paper preset, {args.stage} stage: {cfg.image_size}^2 views, {cfg.n_occupancy} + {cfg.n_color} points, "
          f"{cfg.n_rays} rays, {cfg.body_resolution}^3 body volume; {len(dataset.subjects)} subjects of {args.data}"
          f"{'' if args.view_cache is None else ', source/back views pre-rendered'}; "
          f"{available_cores()} cores here, torch threads 1 per process")
    warm, parts, cold = per_sample_parts(dataset, args.parts_samples)
    print(f"load average {os.getloadavg()[0]:.1f} (other processes share these cores)")
    print(f"one process: {1 / warm:.2f} samples/s warm ({1000 * warm:.0f} ms per sample, median of "
          f"{args.parts_samples}); a subject's first load {cold:.2f} s")
    for k, v in parts.items():
        print(f"    {k:<10} {1000 * v:7.1f} ms  {100 * v / warm:5.1f} %")
    for workers in (int(w) for w in args.workers.split(",")):
        rate = loader_rate(dataset, workers, args.samples, args.batch)
        print(f"workers {workers}: {rate:.2f} samples/s ({args.samples} samples, batch {args.batch}, warm caches)")
    gpu_workers = default_workers("cuda", cores=16)
    for step in STEP_SECONDS:
        need = math.ceil(args.batch * warm / step)
        print(f"a {step:.1f} s GPU step of batch {args.batch} needs {args.batch / step:.1f} samples/s = {need} workers "
              f"at this per-sample cost; a 16-core machine gives {gpu_workers} per GPU "
              f"({'enough' if gpu_workers >= need else 'NOT enough'})")


if __name__ == "__main__":
    main()
