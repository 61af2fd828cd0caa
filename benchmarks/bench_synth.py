"""Synthetic subjects: wall time of `refu-synth` for N subjects after the first body-model build.

    python benchmarks/bench_synth.py [--subjects 8] [--workers 2] [--out DIR]

Target (issue 2): N = 8 in <= 60 s on a 2-core CPU. Writes into a temporary folder unless --out.
"""

from __future__ import annotations

import argparse
import tempfile
import time


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--subjects", type=int, default=8)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=None)
    args = p.parse_args()
    from refu.body.anny_backend import ensure_anny_cache
    from refu.data.synth.folder import synthesise, write_contact_sheet

    ensure_anny_cache()
    with tempfile.TemporaryDirectory() as tmp:
        out = args.out or f"{tmp}/synth"
        t = time.perf_counter()
        r = synthesise(out, subjects=args.subjects, seed=args.seed, workers=args.workers)
        built = time.perf_counter() - t
        t = time.perf_counter()
        write_contact_sheet(out, r.built + r.kept)
        sheet = time.perf_counter() - t
    total = built + sheet
    print(f"synth {args.subjects} subjects with {args.workers} workers: {total:.1f} s in all "
          f"({built:.1f} s subjects incl. worker start-up, {sheet:.1f} s contact sheet; "
          f"{r.seconds_per_subject:.1f} s per subject per worker)  (target <= 60 s: {'met' if total <= 60 else 'NOT met'})")
    if r.failed:
        print(f"failed subjects: {r.failed}")


if __name__ == "__main__":
    main()
