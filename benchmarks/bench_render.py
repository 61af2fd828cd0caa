"""Speed of the data-side renderer and samplers, and whether pre-rendering views to disk pays.

Builds a ~100k-face test mesh (a bumpy, vertex-coloured ellipsoid "body" and "head" made of
subdivided icospheres, 1.8 units tall in the box) or loads ``--mesh`` (a PLY with vertex colours,
already in the world box), then prints the median (and, for the main figures, the minimum) of
several runs for: a 512^2 render under both camera models, split into ray generation, cast and
colour lookup; inside() for 10k and 100k points with each method; one subject's occupancy + colour
samples (5000 + 5000); reading a pre-rendered view (PNG rgb, mask, 16-bit depth) against rendering
it, with a one-line verdict. Run: ``python benchmarks/bench_render.py``; with
``OPENBLAS_NUM_THREADS=1`` it shows what a DataLoader worker sees (camera rays use small matmuls
that threaded BLAS slows down on a busy machine)."""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time
from collections.abc import Callable

import numpy as np

from refu.cameras import Camera
from refu.data.inside import inside
from refu.data.mesh import TexturedMesh, load_ply
from refu.data.points import DEFAULT_POINTS, sample_color_points, sample_occupancy_points
from refu.data.render import MeshRenderer, RayCaster, load_view, save_view


def test_mesh() -> TexturedMesh:
    """~100k faces: a bumpy ellipsoid "body" (icosphere subdivision 6, 81,920 faces) 1.8 units tall
    and a "head" (subdivision 5, 20,480 faces) overlapping it, with smoothly varying vertex colours.
    The bumps keep neighbouring rays from all landing on a few large faces."""
    import trimesh

    def shell(subdivisions: int, semi_axes, centre) -> trimesh.Trimesh:
        m = trimesh.creation.icosphere(subdivisions=subdivisions)
        v = m.vertices
        bump = 1.0 + 0.03 * np.sin(9 * v[:, 0]) * np.sin(11 * v[:, 1]) * np.sin(7 * v[:, 2])
        m.vertices = v * bump[:, None] * semi_axes + centre
        return m

    body = shell(6, (0.45, 0.8, 0.25), (0.0, -0.1, 0.0))
    head = shell(5, (0.15, 0.2, 0.17), (0.0, 0.7, 0.05))
    mesh = trimesh.util.concatenate([body, head])
    colors = (0.5 + 0.5 * np.sin(mesh.vertices * [5.0, 7.0, 3.0])).astype(np.float32)
    return TexturedMesh(np.asarray(mesh.vertices), np.asarray(mesh.faces), vertex_colors=colors)


def timings_ms(fn: Callable[[], object], repeats: int) -> tuple[float, float]:
    """(median, minimum) wall time of ``fn`` over ``repeats`` runs after one warm-up, in ms; the
    minimum is the better estimate of the uncontended cost on a shared machine."""
    fn()  # warm-up (lazy Embree commit, caches)
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return 1e3 * statistics.median(times), 1e3 * min(times)


def median_ms(fn: Callable[[], object], repeats: int) -> float:
    return timings_ms(fn, repeats)[0]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--mesh", help="PLY with vertex colours in the world box (default: synthetic)")
    parser.add_argument("--resolution", type=int, default=512, help="render size in pixels")
    parser.add_argument("--repeats", type=int, default=7, help="runs per timing (median reported)")
    args = parser.parse_args()

    mesh = load_ply(args.mesh) if args.mesh else test_mesh()
    print(f"mesh: {len(mesh.vertices)} vertices, {len(mesh.faces)} faces")
    start = time.perf_counter()
    renderer = MeshRenderer(mesh)
    renderer.render(Camera(resolution=8))  # Embree commits (builds its BVH) on the first cast
    print(f"scene build + commit: {1e3 * (time.perf_counter() - start):.1f} ms")

    res, reps = args.resolution, args.repeats
    render_ms, render_min_ms = {}, {}
    for model in ("perspective", "orthographic"):
        camera = Camera(model=model, yaw=30.0, resolution=res)
        render_ms[model], render_min_ms[model] = timings_ms(lambda: renderer.render(camera), reps)
        uv = np.ascontiguousarray(camera.pixel_centres().reshape(-1, 2), dtype=np.float32)
        rays_ms = median_ms(lambda: camera.rays(uv), reps)
        origins, directions = camera.rays(uv)
        cast_ms = median_ms(lambda: renderer.cast(origins, directions), reps)
        hits = renderer.cast(origins, directions)
        face_ids, weights = hits.face_ids[hits.hit], hits.barycentrics[hits.hit]
        color_ms = median_ms(lambda: mesh.colors_at(face_ids, weights), reps)
        print(f"render {res}^2 {model:12s}: {render_ms[model]:6.1f} ms (min {render_min_ms[model]:.1f}; rays "
              f"{rays_ms:.1f}, cast {cast_ms:.1f}, colour lookup {color_ms:.1f} for {hits.hit.sum()} hits)")

    caster = RayCaster(mesh.vertices, mesh.faces)
    rng = np.random.default_rng(0)
    for n in (10_000, 100_000):
        points = rng.uniform(-1.0, 1.0, size=(n, 3))
        for method in ("winding", "parity"):
            ms = median_ms(lambda: inside(mesh, points, method=method, caster=caster), max(3, reps // 2))
            print(f"inside {method:7s} {n:6d} points: {ms:7.1f} ms")

    occ_ms, occ_min = timings_ms(lambda: sample_occupancy_points(mesh, DEFAULT_POINTS, rng), reps)
    col_ms, col_min = timings_ms(lambda: sample_color_points(mesh, DEFAULT_POINTS, rng), reps)
    print(f"samples {DEFAULT_POINTS} occupancy (winding): {occ_ms:.1f} ms (min {occ_min:.1f}), "
          f"{DEFAULT_POINTS} colour: {col_ms:.1f} ms (min {col_min:.1f})")

    camera = Camera(yaw=30.0, resolution=res)
    view = renderer.render(camera)
    with tempfile.TemporaryDirectory() as tmp:
        save_view(view, tmp, "view")
        read_ms, read_min = timings_ms(lambda: load_view(tmp, "view"), reps)
        size_kb = sum(os.path.getsize(os.path.join(tmp, f)) for f in os.listdir(tmp)) / 1024
    print(f"read pre-rendered view (rgb + mask + depth PNG): {read_ms:.1f} ms (min {read_min:.1f}), "
          f"{size_kb:.0f} KiB per view ({360 * size_kb / 1024:.0f} MiB for 360 yaws)")
    # A training sample needs one random-yaw view plus its 3D points. Pre-rendering saves
    # (render - read) per sample for 360 views of disk per subject; it pays only when rendering is a
    # large share of the sample's loader time. Minimum times: robust to other load on the machine.
    render = render_min_ms["perspective"]
    loader = render + occ_min + col_min
    share = (render - read_min) / loader
    choice = "pre-render" if share > 0.5 else "render on the fly"
    print(f"verdict: {choice} (a read saves {render - read_min:.0f} ms of a {loader:.0f} ms sample, "
          f"{100 * share:.0f}%, for {360 * size_kb / 1024:.0f} MiB of views per subject)")


if __name__ == "__main__":
    main()
