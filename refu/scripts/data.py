"""``refu-data``: look at a scan folder the way the trainers will read it, and write a split file.

    refu-data list  --data DIR [--splits FILE] [--fits DIR] [--smpl-dir DIR]
    refu-data split --data DIR --out split.json [--test 50] [--seed 0]
    refu-data prerender --data DIR --view-cache VIEWS [--preset paper] [--workers N]

``list`` prints the detected layout and why, the subjects, the skipped sub-folders with their reasons, the
fits folder, the splits and which body model poses the fits. ``split`` draws ``--test`` subjects (seeded)
for the test split and puts the rest in train: THUman2.0 ships no official split, and the paper holds out
50 of its 526 scans without naming them (``refu.data.thuman``). ``prerender`` writes the 360 source/back
views of every subject for a preset's camera (``refu.data.views``), which the trainers then read instead of
rendering them."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from refu.data.thuman import add_scan_arguments, scan_options_from


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="refu-data", description="Inspect a scan folder and write split files.")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")
    q = sub.add_parser("list", help="layout, subjects, skipped folders, fits, splits and body model of a folder")
    q.add_argument("--data", required=True, type=Path, help="refu-synth folder or THUman2.0 scan folder")
    add_scan_arguments(q)
    q = sub.add_parser("prerender", help="render the 360 source/back views of every subject into --view-cache")
    q.add_argument("--data", required=True, type=Path, help="refu-synth folder or THUman2.0 scan folder")
    q.add_argument("--preset", choices=("paper", "demo", "test"), default="paper",
                   help="whose camera and image size (default: paper, 512^2)")
    q.add_argument("--workers", type=int, default=1, help="processes rendering subjects (default: 1)")
    add_scan_arguments(q)
    q = sub.add_parser("split", help="write a seeded train/test split file by subject")
    q.add_argument("--data", required=True, type=Path, help="refu-synth folder or THUman2.0 scan folder")
    q.add_argument("--out", required=True, type=Path, help="JSON file to write ({\"train\": [...], \"test\": [...]})")
    q.add_argument("--test", type=int, default=50, help="subjects in the test split (default: 50, the paper's)")
    q.add_argument("--seed", type=int, default=0)
    add_scan_arguments(q)
    return p


def _fail(message: str) -> int:
    print(f"refu-data: {message}", file=sys.stderr)
    return 2


def _prerender(args, listing) -> int:
    from refu.configs import preset
    from refu.data.dataset import sample_config
    from refu.data.views import ViewCache, prerender

    if args.view_cache is None:
        return _fail("prerender needs --view-cache DIR (where the views go)")
    config = sample_config(preset(args.preset))  # the views' camera and background
    cache = ViewCache.for_folder(args.view_cache, args.data, config.camera, config.background)
    rendered = prerender(listing.subjects, cache, workers=args.workers)
    print(f"{cache.folder}: {rendered} views rendered, {360 * len(listing.subjects) - rendered} were there; pass "
          f"--view-cache {args.view_cache} to refu-train and refu-eval (same --preset)")
    return 0


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from refu.data.scans import list_scan_folder
    from refu.data.thuman import body_model_factory, conditioning, write_split_file

    options = scan_options_from(args)
    try:
        listing = list_scan_folder(args.data, layout=options.layout, body_root=options.body_root)
        if args.command == "prerender":
            return _prerender(args, listing)
        if args.command == "split":
            if args.out.exists():
                return _fail(f"{args.out} exists; choose another --out (nothing is overwritten)")
            splits = write_split_file(args.out, [s.id for s in listing.subjects], test=args.test, seed=args.seed)
            print(f"{args.out}: train {len(splits['train'])}, test {len(splits['test'])} subjects (seed {args.seed})")
            return 0
        splits = options.splits() if options.split_file is not None else listing.splits
        bodies = conditioning(body_model_factory(listing.subjects, options))
    except (FileNotFoundError, ValueError) as err:
        return _fail(str(err))
    with_fits = sum(s.body_path is not None for s in listing.subjects)
    print(f"{listing.root}: {listing.layout} layout ({listing.reason})")
    print(f"{len(listing.subjects)} subjects, {with_fits} with body fits; bodies posed by: {bodies}")
    if listing.body_root is not None:
        print(f"fits folder: {listing.body_root}")
    for name, ids in sorted(splits.items()):
        found = sum(s.id in set(ids) for s in listing.subjects)
        print(f"split {name}: {len(ids)} listed, {found} found here")
    if not splits:
        print("no splits: give --splits FILE (refu-data split writes one)")
    for s in listing.skipped:
        print(f"skipped {s.path}: {s.reason}")
    for note in listing.notes:
        print(f"note: {note}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
