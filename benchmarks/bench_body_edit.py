"""The viewer's body edit: a re-run from an edited body to new meshes against a full reconstruction, in the
same run, and what one kept reconstruction (an undo step) holds in memory.

    python benchmarks/bench_body_edit.py [--ckpt assets/demo.safetensors] [--resolution 128] [--repeats 2]

Reconstructs a bundled sample (image, mask, its body) once to warm up, then alternates ``repeats`` times: a
full ``reconstruct`` from the files with the body estimated and fitted (what a fit one wants to fix comes
from), the same with the sample's body given, and ``rerun(rec.inputs, edited body)`` (facing yaw +30 degrees,
weight +0.2: what ``refu-view``'s "Re-run from body" runs). Prints each run's per-stage times, the medians and
the fastest runs, the re-run's ratio to each full reconstruction and the target (<= 5 s for the re-run at 128^3), the
machine's load average (a shared machine's figures move with it), and the tensor and array bytes one
reconstruction keeps (what an undo step that keeps its reconstruction costs).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import statistics
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]


def kept_bytes(obj, *, seen: set[int] | None = None, depth: int = 0) -> int:
    """Bytes of the tensors and arrays reachable from ``obj`` through records, mappings, sequences and plain
    objects' attributes (networks, ``torch.nn.Module``, are shared between reconstructions: not counted)."""
    seen = set() if seen is None else seen
    if id(obj) in seen or depth > 12 or isinstance(obj, (str, bytes, int, float, bool, type(None), torch.nn.Module)):
        return 0
    seen.add(id(obj))
    if isinstance(obj, torch.Tensor):
        return obj.untyped_storage().nbytes() if obj.numel() else 0
    if isinstance(obj, np.ndarray):
        return int(obj.nbytes)
    if isinstance(obj, dict) or hasattr(obj, "items") and callable(obj.items):
        try:
            return sum(kept_bytes(v, seen=seen, depth=depth + 1) for _, v in obj.items())
        except TypeError:
            return 0
    if isinstance(obj, (list, tuple, set, frozenset)):
        return sum(kept_bytes(v, seen=seen, depth=depth + 1) for v in obj)
    fields = getattr(obj, "__dict__", None)
    if fields is None and dataclasses.is_dataclass(obj):
        fields = {f.name: getattr(obj, f.name) for f in dataclasses.fields(obj)}
    return sum(kept_bytes(v, seen=seen, depth=depth + 1) for v in (fields or {}).values())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--ckpt", type=Path, default=ROOT / "assets" / "demo.safetensors")
    parser.add_argument("--sample", type=Path, default=ROOT / "assets" / "samples" / "heldout-subject_00001")
    parser.add_argument("--resolution", type=int, default=128)
    parser.add_argument("--repeats", type=int, default=2)
    args = parser.parse_args()

    from refu.body.model import BodyParams
    from refu.pipeline import Reconstructor, ReconstructOptions
    from refu_viewer.body_edit import facing_yaw, with_facing_yaw, with_phenotype

    rec = Reconstructor.from_checkpoint(args.ckpt)
    image, mask = args.sample / "image.png", args.sample / "mask.png"
    body = BodyParams.load(args.sample / "body.json")
    edited = with_phenotype(with_facing_yaw(body, facing_yaw(body) + 30.0), "weight",
                            min(1.0, body.shape.get("weight", 0.5) + 0.2))
    options = ReconstructOptions(resolution=args.resolution)
    first = rec.reconstruct(image, mask, body, options=options)  # warm-up: body model, allocations
    estimated, full, rerun = [], [], []
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        out = rec.reconstruct(image, mask, None, options=options)
        estimated.append((time.perf_counter() - t0, out.timings))
        t0 = time.perf_counter()
        out = rec.reconstruct(image, mask, body, options=options)
        full.append((time.perf_counter() - t0, out.timings))
        t0 = time.perf_counter()
        again = rec.rerun(first.inputs, edited, options=options)
        rerun.append((time.perf_counter() - t0, again.timings))
    assert again.inputs is first.inputs and "inputs" not in again.timings
    print(f"checkpoint {args.ckpt.name} ({rec.preset.name} preset), {args.sample.name}, {args.resolution}^3 grids, "
          f"torch threads {torch.get_num_threads()}, load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
    runs = {"full, body estimated + fitted": estimated, "full, body given": full, "re-run from the edited body": rerun}
    for name, timed in runs.items():
        for seconds, timings in timed:
            stages = ", ".join(f"{k} {v:.2f}" for k, v in timings.items())
            print(f"  {name:30s} {seconds:6.2f} s  ({stages})")
    # The fastest run is the least disturbed by other work on a shared machine; the median is what one meets.
    for what, pick in (("median", statistics.median), ("fastest", min)):
        t_est, t_full, t_rerun = (pick(s for s, _ in timed) for timed in runs.values())
        print(f"{what}: full (estimated) {t_est:.2f} s, full (given) {t_full:.2f} s, re-run {t_rerun:.2f} s; "
              f"ratio re-run / full {t_rerun / t_est:.2f} (estimated), {t_rerun / t_full:.2f} (given); "
              "target for the re-run: <= 5 s at 128^3")
    bare = kept_bytes(again)
    for name in again.surfaces.grids:  # what the viewer adds for its previews (ViewerConfig.cache_resolution)
        again.surfaces.build_cache(name, resolution=128)
    print(f"one kept reconstruction (an undo step): {bare / 2**20:.0f} MiB of tensors and arrays as the pipeline "
          f"returns it, {kept_bytes(again) / 2**20:.0f} MiB with the viewer's 128^3 cached volumes")


if __name__ == "__main__":
    main()
