"""``refu-train``: train ReFu's stages. ``refu-train initial`` trains the initial stage (paper 3.2)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="refu-train", description="Train ReFu's stages on a refu data folder.")
    sub = p.add_subparsers(dest="stage", required=True, metavar="STAGE")
    q = sub.add_parser("initial", help="the initial stage: implicit field with L_R + L_vol",
                       description="Train the initial stage's implicit field with 3D supervision (occupancy MSE, "
                                   "colour L1 on c and c') and the occupancy-based volume-rendering loss. Writes "
                                   "OUT/initial.safetensors, OUT/initial.training.safetensors, OUT/log.csv and "
                                   "OUT/previews/. Multi-process: torchrun --nproc_per_node N -m "
                                   "refu.scripts.train initial ...")
    q.add_argument("--data", required=True, type=Path, help="refu-synth folder (or scan folder)")
    q.add_argument("--out", required=True, type=Path, help="run folder (must be new unless --resume)")
    q.add_argument("--preset", choices=("paper", "demo", "test"), default="demo", help="default: demo")
    q.add_argument("--steps", type=int, default=None, help="optimiser steps in all (default: the preset's)")
    q.add_argument("--no-volume-loss", action="store_true",
                   help="3D supervision only (the paper's PaMIR-like baseline)")
    q.add_argument("--resume", action="store_true", help="continue the run in --out exactly where it stopped")
    q.add_argument("--seed", type=int, default=0)
    q.add_argument("--workers", type=int, default=0, help="data-loader worker processes per rank (default: 0)")
    q.add_argument("--device", default="cpu", help="cpu, cuda, cuda:1 ... (default: cpu)")
    q.add_argument("--checkpoint-every", type=int, default=200, help="steps between checkpoints (default: 200)")
    q.add_argument("--preview-every", type=int, default=500, help="steps between preview images, 0 = never")
    q.add_argument("--log-every", type=int, default=10, help="steps between rows of log.csv")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from refu.configs import preset
    from refu.training.initial import CHECKPOINT_NAME, InitialRunConfig, train_initial

    if args.out.exists() and (args.out / CHECKPOINT_NAME).exists() and not args.resume:
        print(f"refu-train: {args.out} already holds a run; pass --resume to continue it, or choose a new --out "
              "(nothing is overwritten)", file=sys.stderr)
        return 2
    if args.resume and not (args.out / CHECKPOINT_NAME).exists():
        print(f"refu-train: --resume, but {args.out} holds no run to continue", file=sys.stderr)
        return 2
    for name in ("steps", "checkpoint_every", "log_every"):
        value = getattr(args, name)
        if value is not None and value < 1:
            print(f"refu-train: --{name.replace('_', '-')} must be at least 1", file=sys.stderr)
            return 2
    run = InitialRunConfig(data=args.data, out=args.out, preset=preset(args.preset), steps=args.steps,
                           volume_loss=not args.no_volume_loss, seed=args.seed, workers=args.workers,
                           checkpoint_every=args.checkpoint_every, preview_every=args.preview_every,
                           log_every=args.log_every, device=args.device)
    try:
        path = train_initial(run, resume=args.resume)
    except (FileNotFoundError, ValueError) as err:
        print(f"refu-train: {err}", file=sys.stderr)
        return 2
    print(f"checkpoint: {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
