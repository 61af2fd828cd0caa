"""The viewer's turntable export: 60 frames at 512^2 of a mesh orbit (target <= 30 s), and of the live view.

    python benchmarks/bench_turntable.py [--ckpt assets/demo.safetensors] [--sample assets/samples/NAME]
                                         [--resolution 256] [--frames 60] [--size 512] [--live] [--synthetic]

Reconstructs a bundled sample with the demo checkpoint (grid ``--resolution``; ``--synthetic``: a person-sized
capsule of ~80k faces instead, no reconstruction), then times what ``refu-view``'s "Export turntable" does:
``refu_viewer.turntable.mesh_orbit`` of the fused mesh (Embree ray casting, one scene for the orbit) and the
MP4 (OpenCV ``mp4v``) and GIF (Pillow) encodings, and with ``--live`` the live view's orbit from the cached
128^3 grids (``render_cached``, built first; build time printed apart). Prints the seconds of each part and the
machine's load average (the machine may be shared: a loaded machine gives slower numbers).
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # see benchmarks/bench_view.py

ROOT = Path(__file__).resolve().parent.parent


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--ckpt", type=Path, default=ROOT / "assets" / "demo.safetensors")
    parser.add_argument("--sample", type=Path, default=None, help="a bundled sample folder (default: the first)")
    parser.add_argument("--resolution", type=int, default=256, help="occupancy grid of the reconstruction")
    parser.add_argument("--frames", type=int, default=60)
    parser.add_argument("--size", type=int, default=512)
    parser.add_argument("--live", action="store_true", help="also time the live-view orbit (cached grids)")
    parser.add_argument("--synthetic", action="store_true", help="a capsule mesh instead of a reconstruction")
    args = parser.parse_args()

    import numpy as np

    from refu.configs import preset
    from refu_viewer.turntable import live_orbit, mesh_orbit, video_info, write_video

    print(f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores; torch threads: "
          f"{__import__('torch').get_num_threads()}")
    rec = None
    if args.synthetic:
        import trimesh

        tm = trimesh.creation.capsule(height=1.2, radius=0.3, count=[200, 200])
        tm.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0]))
        vertices, faces = np.asarray(tm.vertices, np.float32), np.asarray(tm.faces)
        colours = ((vertices - vertices.min(0)) / np.ptp(vertices, axis=0)).astype(np.float32)
        camera = preset("demo").camera
    else:
        from refu.pipeline import Reconstructor, ReconstructOptions
        from refu_viewer.samples import bundled_samples

        samples = bundled_samples(ROOT / "assets" / "samples")
        sample = next(s for s in samples if args.sample is None or s.name == Path(args.sample).name)
        reconstructor = Reconstructor.from_checkpoint(args.ckpt)
        t0 = time.perf_counter()
        rec = reconstructor.reconstruct(sample.image, sample.mask, sample.body,
                                        options=ReconstructOptions(resolution=args.resolution))
        print(f"reconstruction of {sample.name} at {args.resolution}^3: {time.perf_counter() - t0:.1f} s")
        name = "fused" if "fused" in rec.meshes else "initial"
        mesh = rec.meshes[name]
        vertices, faces = mesh.vertices, mesh.faces
        colours = mesh.vertex_colors if mesh.vertex_colors is not None else np.full(vertices.shape, 0.7, np.float32)
        camera = rec.inputs.camera
    print(f"mesh: {len(vertices):,} vertices, {len(faces):,} faces")

    t0 = time.perf_counter()
    frames = list(mesh_orbit(vertices, faces, colours, camera, frames=args.frames, size=args.size))
    render_s = time.perf_counter() - t0
    with tempfile.TemporaryDirectory() as tmp:
        t1 = time.perf_counter()
        mp4 = write_video(frames, Path(tmp) / "t.mp4", fps=30, format="mp4")
        mp4_s = time.perf_counter() - t1
        t1 = time.perf_counter()
        gif = write_video(frames, Path(tmp) / "t.gif", fps=30, format="gif")
        gif_s = time.perf_counter() - t1
        assert video_info(mp4) == (args.frames, args.size, args.size), video_info(mp4)
        sizes = mp4.stat().st_size / 1e6, gif.stat().st_size / 1e6
    print(f"mesh turntable {args.frames} frames at {args.size}^2: render {render_s:.1f} s "
          f"({1000 * render_s / args.frames:.0f} ms/frame), MP4 {mp4_s:.1f} s ({sizes[0]:.1f} MB), "
          f"GIF {gif_s:.1f} s ({sizes[1]:.1f} MB)")
    print(f"total (render + MP4): {render_s + mp4_s:.1f} s (target <= 30 s)")

    if args.live and rec is not None:
        field = "fusion" if rec.fusion_field is not None else "initial"
        t0 = time.perf_counter()
        rec.surfaces.build_cache(field, resolution=128)
        print(f"cache build ({field}, 128^3): {time.perf_counter() - t0:.1f} s")
        t0 = time.perf_counter()
        live = list(live_orbit(rec.surfaces.cached(field), camera, frames=args.frames, size=args.size))
        live_s = time.perf_counter() - t0
        print(f"live turntable {len(live)} frames at {args.size}^2: {live_s:.1f} s "
              f"({1000 * live_s / args.frames:.0f} ms/frame)")


if __name__ == "__main__":
    main()
