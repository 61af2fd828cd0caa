"""The viewer's still frame in every render mode and its threshold re-extraction, old path against new in one run.

    python benchmarks/bench_still.py [--resolution 256] [--height 256] [--aspect 1.28] [--threads 2]

Reconstructs the bundled sample with the bundled demo checkpoint at ``--resolution``^3, then, as
``refu-view`` does once the camera stops:

1. renders the still frame of each mode (c', c, alpha, depth, gamma, warp) at ``--height`` rows through
   ``refu_viewer.frames.render_frame``: **old** = the exact renderer (``ExactRenderer``, the preset's
   48/32 samples over every ray's box interval), **new** = the renderer the viewer now uses
   (``still_renderer``: guided by the field's occupancy grid). It prints each frame's time, the ratio and the
   PSNR of the new frame against the old one (8-bit images);
2. re-extracts the meshes at five thresholds in the band through the reconstruction's ``Surfaces`` (the
   cached route the threshold slider takes, cached volumes built first), per mesh (the median of
   ``--repeats``) and for all three; and
   the refined mesh's colouring from the source and back views both ways: **old** = Embree ray casts
   (``colours_from_views(method="raycast")``, a scene built per mesh), **new** = the splatted z-buffer the
   viewer uses (``method="zbuffer"``), with the ratio and how much the colours differ.

``--skip-stills`` runs part 2 alone.

Frames of the fused field use the fusion renderer, as the viewer does for the fused mesh's modes.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import time
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import numpy as np  # noqa: E402
import torch  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / "assets" / "samples" / "heldout-subject_00000"
MODES = ("c'", "c", "alpha", "depth", "gamma", "warp")


def psnr8(a: np.ndarray, b: np.ndarray) -> float:
    mse = float(((a.astype(np.float64) - b.astype(np.float64)) ** 2).mean())
    return float("inf") if mse == 0 else 10 * np.log10(255.0 ** 2 / mse)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--resolution", type=int, default=256)
    ap.add_argument("--height", type=int, default=256)
    ap.add_argument("--aspect", type=float, default=1.28, help="width / height of the browser view (328 x 256)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--skip-stills", action="store_true", help="only the threshold re-extraction")
    ap.add_argument("--repeats", type=int, default=3, help="re-extractions per mesh and threshold (median printed)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)

    from refu.cameras import Camera
    from refu.pipeline import Reconstructor, ReconstructOptions
    from refu_viewer.camera import named_view, view_rays
    from refu_viewer.frames import ExactRenderer, GuidedRenderer, render_frame, still_renderer

    rec = Reconstructor.from_checkpoint(ROOT / "assets" / "demo.safetensors")
    out = rec.reconstruct(SAMPLE / "image.png", SAMPLE / "mask.png", SAMPLE / "body.json",
                          options=ReconstructOptions(resolution=args.resolution))
    config = dataclasses.replace(rec.preset.renderer, background=(1.0, 1.0, 1.0))
    view = dataclasses.replace(named_view(Camera(yaw=30.0), "front"), aspect=args.aspect)
    rays = view_rays(view, args.height)
    print(f"still frames, {rays.shape[0]} x {rays.shape[1]} px, demo checkpoint, bundled sample, "
          f"{args.resolution}^3 grids, {torch.get_num_threads()} threads, load average {os.getloadavg()[0]:.1f}")
    print(f"  {'mode':6s} {'field':8s} {'old (s)':>8s} {'new (s)':>8s} {'ratio':>7s} {'PSNR new vs old':>16s}")
    for field_name, query in (("initial", out.initial_field), ("fusion", out.fusion_field)):
        if query is None or args.skip_stills:
            continue
        old = ExactRenderer(query, config)
        new = still_renderer(query, out.surfaces.grids[field_name], config)
        if isinstance(new, GuidedRenderer):
            t = time.perf_counter()
            new.guide()  # built once per field, on its first still frame
            print(f"  (the {field_name} field's guide: {time.perf_counter() - t:.2f} s, once)")
        for mode in MODES:
            t = time.perf_counter()
            a = render_frame(old, rays, mode=mode)
            t_old = time.perf_counter() - t
            t = time.perf_counter()
            b = render_frame(new, rays, mode=mode)
            t_new = time.perf_counter() - t
            print(f"  {mode:6s} {field_name:8s} {t_old:8.2f} {t_new:8.2f} {t_old / t_new:6.1f}x "
                  f"{psnr8(b.rgb, a.rgb):13.1f} dB")

    surfaces = out.surfaces
    t = time.perf_counter()
    for name in surfaces.grids:
        surfaces.build_cache(name)
    print(f"threshold re-extraction ({args.resolution}^3, cached route; caches built in "
          f"{time.perf_counter() - t:.1f} s):")
    for tau in (0.45, 0.55, 0.4, 0.6, 0.5):
        per = {}
        for name in surfaces.names:
            times = []
            for _ in range(args.repeats):
                t = time.perf_counter()
                surfaces.mesh(name, tau)
                times.append(time.perf_counter() - t)
            per[name] = float(np.median(times))
        t = time.perf_counter()
        surfaces.meshes(tau)
        total = time.perf_counter() - t
        print(f"  tau {tau:.2f}: " + ", ".join(f"{k} {v * 1000:.0f} ms" for k, v in per.items())
              + f"; all three {total * 1000:.0f} ms")
    if "refined" in surfaces.names:
        refined_colouring(surfaces)


def refined_colouring(surfaces) -> None:
    """The refined mesh's colouring at five thresholds, ray-cast (old) against z-buffer (new), in one run."""
    from refu.extraction.views import colours_from_views

    views = list(surfaces.rule("refined").views)
    print("refined mesh colouring (source + back view), old = ray-cast visibility, new = z-buffer:")
    for tau in (0.45, 0.55, 0.4, 0.6, 0.5):
        mesh = surfaces.mesh("initial", tau)
        times = {}
        for method in ("raycast", "zbuffer"):
            t = time.perf_counter()
            times[method] = (colours_from_views(mesh.vertices, mesh.faces, views, mesh.vertex_colors,
                                                method=method).colors, time.perf_counter() - t)
        t = time.perf_counter()
        surfaces.mesh("refined", tau)
        t_refined = time.perf_counter() - t
        (old, t_old), (new, t_new) = times["raycast"], times["zbuffer"]
        diff = np.abs(old - new).max(1) * 255
        print(f"  tau {tau:.2f}: {len(mesh.vertices)} vertices, colouring old {t_old * 1000:.0f} ms new "
              f"{t_new * 1000:.0f} ms ({t_old / t_new:.1f}x); colours differ by {diff.mean():.2f}/255 on "
              f"average, {(diff > 8).mean() * 100:.1f}% of vertices by > 8/255; refined mesh now "
              f"{t_refined * 1000:.0f} ms")


if __name__ == "__main__":
    main()
