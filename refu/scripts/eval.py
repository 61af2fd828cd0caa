"""``refu-eval``: the paper's evaluation protocol on held-out subjects (see refu.evaluation.protocol).

    refu-eval --ckpt C --data DIR --out OUT [--split test] [--views 4] [--body gt|estimated] [--shard i/n]
    refu-eval --merge OUT

A single shard (the default 0/1) merges at the end; with ``--shard i/n`` every shard writes its own CSV
and ``--merge OUT`` combines them into results.csv and summary.md."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from refu.data.thuman import add_scan_arguments, scan_options_from


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="refu-eval", description="Evaluate a checkpoint the paper's way: P2S, Chamfer "
                                "and NC per stage, and back-view PSNR/SSIM (LPIPS/ReID with their weights) of "
                                "colours predicted on the ground-truth vertices.")
    p.add_argument("--ckpt", type=Path, help="checkpoint to evaluate")
    p.add_argument("--data", type=Path, help="refu data folder or THUman2.0 scan folder with the split")
    p.add_argument("--out", type=Path, help="output folder (CSV per shard, sheet, results.csv, summary.md)")
    p.add_argument("--split", default="test", help="split of --splits or index.json (default: test)")
    p.add_argument("--views", type=int, default=4, help="source views per subject, 360/views apart (default 4)")
    p.add_argument("--body", choices=("gt", "estimated"), default="gt",
                   help="ground-truth body params, or the checkpoint's estimator + optimisation (default gt)")
    p.add_argument("--shard", default="0/1", help="i/n: evaluate every n-th item from the i-th (default 0/1)")
    p.add_argument("--resolution", type=int, default=256, help="occupancy grid resolution (default 256)")
    p.add_argument("--lpips-vgg", type=Path, default=None, help="torchvision VGG16 state dict for LPIPS")
    p.add_argument("--lpips-lin", type=Path, default=None, help="LPIPS v0.1 linear heads (lpips weights/v0.1/vgg.pth)")
    p.add_argument("--reid-weights", type=Path, default=None, help="TorchScript/torch.export ReID model file")
    p.add_argument("--no-mirror-average", dest="mirror_average", action="store_false",
                   help="refine each back view once, as the paper (default: as seen and mirrored, averaged)")
    p.add_argument("--device", default="cpu")
    p.add_argument("--merge", type=Path, default=None, metavar="OUT", help="only merge the shard CSVs in OUT")
    add_scan_arguments(p)
    return p


def _fail(message: str) -> int:
    print(f"refu-eval: {message}", file=sys.stderr)
    return 2


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from refu.evaluation.protocol import EvalConfig, merge_results, parse_shard, run_protocol

    if args.merge is not None:
        try:
            summary = merge_results(args.merge)
        except (FileNotFoundError, ValueError) as err:
            return _fail(str(err))
        print(summary.read_text())
        return 0
    missing = [f"--{k}" for k in ("ckpt", "data", "out") if getattr(args, k) is None]
    if missing:
        return _fail(f"{', '.join(missing)} required (or --merge OUT)")
    try:
        shard = parse_shard(args.shard)
    except ValueError as err:
        return _fail(str(err))
    from refu.checkpoint import CheckpointError
    from refu.evaluation.lpips import lpips_or_none
    from refu.evaluation.texture import ReIDModel, reid_distance
    from refu.pipeline import ReconstructionError

    try:
        lpips, message = lpips_or_none(args.lpips_vgg, args.lpips_lin)
        print(message)
        reid = None
        if args.reid_weights is not None:
            model = ReIDModel.load(args.reid_weights)
            reid = lambda pred, ref: reid_distance(model, pred, ref)  # noqa: E731
        else:
            print("ReID distance not computed: no --reid-weights given")
        config = EvalConfig(split=args.split, views=args.views, body=args.body, resolution=args.resolution,
                            mirror_average=args.mirror_average)
        path = run_protocol(args.ckpt, args.data, args.out, config, shard=shard, device=args.device, lpips=lpips,
                            reid=reid, scans=scan_options_from(args))
    except (CheckpointError, ReconstructionError, ValueError, FileNotFoundError, ImportError) as err:
        return _fail(str(err))
    print(f"results: {path}")
    if shard[1] == 1:
        try:
            print(merge_results(args.out).read_text())
        except ValueError as err:  # other shards in --out, run with other settings
            return _fail(str(err))
    return 0


if __name__ == "__main__":
    sys.exit(main())
