"""``refu-ckpt``: look into checkpoints and assemble one from the stages of several.

``refu-ckpt info CKPT`` prints the preset, each stage (steps, size, metrics, or missing, and for a merged file
the input it came from), the training data and the provenance. ``refu-ckpt merge --out OUT A B ...`` writes
one checkpoint with the stages of A, B, ... (a later file's stage replaces an earlier one's), e.g. an initial +
refine run and a fusion run trained side by side. Since every training run's checkpoint carries every stage
of its ``--from``, ``--take STAGE=FILE`` (repeatable) takes that stage from that file whatever the order, e.g.
``refu-ckpt merge --out four.safetensors --take refine=sides.safetensors --take fusion=fusion4.safetensors
demo.safetensors``; the inputs A, B, ... may be left out when every stage comes from ``--take``. The meta
(preset configuration, camera, provenance) is the last input's, or the ``--take fusion`` file's where there
is one (:func:`refu.checkpoint.merge_checkpoints`). The inputs are never modified and OUT is never
overwritten without ``--overwrite``; every error (an unknown stage, a file without the stage taken, a stage
taken twice, different presets) is one line and exit status 2.

``refu-ckpt export RUN/STAGE.training.safetensors --out OUT`` remakes, from a run's training state alone, the
one-stage checkpoint the run wrote at that step (the refiner's running average; the architecture from the
state's recorded preset, checked), e.g. for a run committed part-way as its training state only
(:mod:`refu.training.export`); merge it with ``--take STAGE=OUT``."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="refu-ckpt", description="Inspect and merge refu checkpoints.")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")
    q = sub.add_parser("info", help="describe a checkpoint")
    q.add_argument("ckpt", type=Path)
    q = sub.add_parser("merge", help="one checkpoint from the stages of several")
    q.add_argument("inputs", type=Path, nargs="*",
                   help="checkpoints, earlier first (later stages win); optional when --take gives every stage")
    q.add_argument("--out", type=Path, required=True)
    q.add_argument("--take", action="append", default=[], metavar="STAGE=FILE",
                   help="take STAGE (initial, refine, fusion, body) from FILE whatever the order; repeatable, "
                        "once per stage; --take fusion also takes FILE's preset configuration")
    q.add_argument("--overwrite", action="store_true", help="replace an existing --out")
    q = sub.add_parser("export", help="the stage checkpoint a run's training state holds",
                       description="Write the one-stage checkpoint (initial, refine, fusion or body) that a run "
                                   "wrote at the step of its training state STATE (RUN/<stage>.training"
                                   ".safetensors), without the run's data or cache; put it into a pipeline with "
                                   "refu-ckpt merge --take STAGE=OUT.")
    q.add_argument("state", type=Path, help="a run's <stage>.training.safetensors")
    q.add_argument("--out", type=Path, required=True)
    q.add_argument("--overwrite", action="store_true", help="replace an existing --out")
    return p


def parse_take(items: list[str]) -> list[tuple[str, Path]]:
    """``["refine=a.safetensors", ...]`` -> ``[("refine", Path("a.safetensors")), ...]``; ValueError (one
    line) for an item without ``=``, an empty stage or an empty file."""
    pairs = []
    for item in items:
        stage, sep, file = item.partition("=")
        if not (sep and stage.strip() and file.strip()):
            raise ValueError(f"--take {item!r}: expected STAGE=FILE, e.g. --take refine=runs/refine/refine.safetensors")
        pairs.append((stage.strip(), Path(file.strip())))
    return pairs


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from refu.checkpoint import CheckpointError, load_checkpoint, merge_checkpoints

    try:
        if args.command == "info":
            print(load_checkpoint(args.ckpt).describe())
            return 0
        if args.out.exists() and not args.overwrite:
            print(f"refu-ckpt: {args.out} exists; pass --overwrite to replace it", file=sys.stderr)
            return 2
        if args.command == "export":
            from refu.training.export import export_training_state

            print(load_checkpoint(export_training_state(args.state, args.out)).describe())
            return 0
        take = parse_take(args.take)
        if not args.inputs and not take:
            raise ValueError("merge needs input checkpoints, --take STAGE=FILE, or both")
        path = merge_checkpoints(args.inputs, args.out, take=take)
        print(load_checkpoint(path).describe())
        return 0
    except (CheckpointError, ValueError, FileNotFoundError) as err:
        print(f"refu-ckpt: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
