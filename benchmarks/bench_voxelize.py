"""Voxelisation of posed Anny bodies into V_O: column winding vs a winding-number query per voxel.

    python benchmarks/bench_voxelize.py [--resolution 128] [--bodies 8]

Target (issue 2): <= 0.2 s per body at 128^3 on a 2-core CPU. The baseline (libigl's fast winding
number at every voxel centre) is measured in the same run and the ratio printed.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--resolution", type=int, default=128)
    p.add_argument("--bodies", type=int, default=8)
    args = p.parse_args()
    from refu.body.anny_backend import AnnyBody
    from refu.body.frames import fit_normalisation
    from refu.body.sampling import sample_body
    from refu.body.voxelize import voxelize, voxelize_reference

    model = AnnyBody()
    rng = np.random.default_rng(0)
    bodies = []
    for _ in range(args.bodies):
        _, params = sample_body(rng)
        m = model.pose(params)
        bodies.append(fit_normalisation(m.vertices).apply(m.vertices))
    voxelize(bodies[0], model.faces, resolution=args.resolution)  # warm-up
    fast = []
    for v in bodies:
        t = time.perf_counter()
        voxelize(v, model.faces, resolution=args.resolution)
        fast.append(time.perf_counter() - t)
    t = time.perf_counter()
    ref = voxelize_reference(bodies[0], model.faces, resolution=args.resolution)
    slow = time.perf_counter() - t
    agree = (ref == voxelize(bodies[0], model.faces, resolution=args.resolution)).mean()
    med = statistics.median(fast)
    print(f"voxelise {args.resolution}^3, {args.bodies} posed bodies: median {med * 1e3:.1f} ms, "
          f"max {max(fast) * 1e3:.1f} ms  (target <= 200 ms: {'met' if med <= 0.2 else 'NOT met'})")
    print(f"baseline winding number per voxel: {slow * 1e3:.0f} ms  -> column winding is {slow / med:.0f}x faster; "
          f"voxels agreeing {agree * 100:.4f}%")


if __name__ == "__main__":
    main()
