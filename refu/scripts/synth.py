"""``refu-synth``: make a folder of synthetic clothed humans (meshes, exact body parameters, metadata)."""

from __future__ import annotations

import argparse
import sys
import time


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="refu-synth",
        description="Generate synthetic clothed humans on the Anny body model: watertight vertex-coloured "
                    "meshes normalised into the world box, their exact body parameters, metadata, a "
                    "train/test split by subject and a contact sheet (front/back renders). Re-running on "
                    "the same folder keeps finished subjects and builds the missing ones.")
    p.add_argument("--out", required=True, help="output folder (new, empty, or an earlier refu-synth folder)")
    p.add_argument("--subjects", type=int, default=8, help="number of subjects (default: 8)")
    p.add_argument("--seed", type=int, default=0, help="run seed; subject i is rebuilt exactly from (seed, i)")
    p.add_argument("--workers", type=int, default=2, help="parallel worker processes (default: 2)")
    p.add_argument("--voxel-size", type=float, default=0.006,
                   help="metres per voxel of the solid the meshes are extracted from (default: 0.006)")
    p.add_argument("--test-fraction", type=float, default=0.1, help="share of subjects in the test split")
    p.add_argument("--accessories", type=float, default=0.0, metavar="RATE",
                   help="each subject's chance of each opt-in accessory, in [0, 1]: a backpack, whose straps show "
                        "on the front (default: 0, none; the subjects are then exactly those of earlier versions)")
    p.add_argument("--accessory-kinds", default="backpack", metavar="KINDS",
                   help="comma-separated kinds --accessories draws: backpack, hood (a hoodie's hood on the back, "
                        "its rim and drawstrings on the front) (default: backpack, as before hoods existed)")
    p.add_argument("--synth-version", type=int, choices=(1, 2), default=None,
                   help="2: textures where they are drawn; 1: the ~21 cm low textures of folders made before the "
                        "eleventh session, to remake them exactly (default: 2 for a new folder, the folder's own "
                        "when extending one)")
    p.add_argument("--no-contact-sheet", action="store_true", help="skip contact_sheet.png")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if not 0.002 <= args.voxel_size <= 0.02:
        print("refu-synth: --voxel-size must be between 0.002 and 0.02 metres", file=sys.stderr)
        return 2
    from tqdm import tqdm

    from refu.body.anny_backend import ensure_anny_cache
    from refu.data.synth.folder import synthesise, write_contact_sheet

    ensure_anny_cache(verbose=True)
    start = time.perf_counter()
    bar = tqdm(total=args.subjects, desc="subjects", unit="subject")
    try:
        result = synthesise(args.out, subjects=args.subjects, seed=args.seed, workers=args.workers,
                            voxel_size=args.voxel_size, test_fraction=args.test_fraction,
                            accessory_rate=args.accessories, progress=lambda n, total: bar.update(1),
                            accessory_kinds=[k.strip() for k in args.accessory_kinds.split(",") if k.strip()],
                            synth_version=args.synth_version)
    except (FileExistsError, ValueError) as err:
        bar.close()
        print(f"refu-synth: {err}", file=sys.stderr)
        return 2
    bar.close()
    ids = sorted(result.built + result.kept)
    if not args.no_contact_sheet:
        sheet = write_contact_sheet(result.out, ids)
        print(f"contact sheet: {sheet}")
    print(f"{len(result.built)} built, {len(result.kept)} kept, in {time.perf_counter() - start:.1f} s "
          f"({result.seconds_per_subject:.1f} s per subject per worker) -> {result.out}")
    for sid, err in result.failed.items():
        print(f"refu-synth: {sid} failed: {err}", file=sys.stderr)
    return 1 if result.failed else 0


if __name__ == "__main__":
    sys.exit(main())
