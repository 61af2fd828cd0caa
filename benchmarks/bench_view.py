"""The viewer's live volume-rendered view: cached-grid renderer against the exact field query.

    python benchmarks/bench_view.py [--ckpt runs/demo_initial/initial.safetensors --data data/synth_demo]
                                    [--threads 1,2] [--exact-threads 1] [--repeats 6] [--exact-512]

For each field, (a) an analytic person-like occupancy (soft capsules, sigmoid profile 1 cm wide, with c',
c, gamma and pi(p)) and (b) a demo-preset ImplicitField (untrained, conditioned on a render of (a) and its
voxelised body, or with ``--ckpt`` a checkpoint's initial stage conditioned on the first training subject
of ``--data``), it prints:

1. the cache build time at 128^3 (``cache_field``): for the network field with every vertex queried; for
   (a) and a checkpoint, from the 256^3 coarse-to-fine occupancy grid the pipeline builds anyway (its own
   time printed apart), querying values only where alpha > eps;
2. frame time at 128^2 and 512^2 of ``render_cached`` (c', orbiting views: yaw in 60-degree steps, pitch
   10) with 1 and 2 torch threads, median wall and process-CPU time, and of the exact renderer
   (``render_image`` with the preset's renderer config, deterministic);
3. the ratio exact / cached at each resolution and the cached frames/s at 128^2 (target >= 20).

The machine is shared: the load average is printed, and the CPU time of a 1-thread run is what an idle
core would take. On a loaded machine 2 threads with OpenMP's default (spinning) wait policy are 10-30x
slower than 1, so the script sets ``OMP_WAIT_POLICY=PASSIVE`` unless the environment sets it, and builds
and the exact renderer run on ``--exact-threads`` (1). The exact 512^2 frame
of the network field is estimated as 16x its 128^2 frame (a fixed 32 queries per ray in fixed chunks:
linear in the rays) unless ``--exact-512`` renders it (1-2 minutes more). The run takes ~2-3 minutes.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import statistics
import time
from collections.abc import Callable
from pathlib import Path

# On a shared machine OpenMP workers that spin while waiting make 2 threads 10-30x slower than 1 (measured
# here: a 128^2 cached frame 1357 ms vs 39 ms); passive waiting must be chosen before torch loads.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import torch  # noqa: E402

from refu.cameras import Camera  # noqa: E402
from refu.rendering.cached import CachedVolume, cache_field, render_cached  # noqa: E402
from refu.rendering.volume import VolumeRendererConfig, render_image  # noqa: E402

ORBIT = tuple((float(yaw), 10.0) for yaw in range(0, 360, 60))


# ----------------------------------------------------------------------------------------- fields
def _capsule(p: torch.Tensor, a, b, r: float) -> torch.Tensor:
    a, b = p.new_tensor(a), p.new_tensor(b)
    pa, ba = p - a, b - a
    h = ((pa * ba).sum(-1) / (ba * ba).sum().clamp_min(1e-12)).clamp(0.0, 1.0)
    return (pa - h[..., None] * ba).norm(dim=-1) - r


def person_field(width: float = 0.01) -> Callable[[torch.Tensor], dict[str, torch.Tensor]]:
    """A person-like field in the world box (1.8 units tall, facing +Z, arms slightly out): occupancy
    ``sigmoid(-sdf / width)`` of the union of head, torso, arm and leg capsules; smooth colours c and c',
    gamma (1 channel) and pi(p) of the default source camera."""
    camera = Camera()
    parts = (((0.0, 0.72, 0.0), (0.0, 0.72, 0.0), 0.11), ((0.0, 0.55, 0.0), (0.0, 0.05, 0.0), 0.17),
             ((-0.1, 0.0, 0.0), (-0.12, -0.85, 0.02), 0.075), ((0.1, 0.0, 0.0), (0.12, -0.85, 0.02), 0.075),
             ((-0.2, 0.5, 0.0), (-0.42, 0.02, 0.05), 0.05), ((0.2, 0.5, 0.0), (0.42, 0.02, 0.05), 0.05))

    def query(points: torch.Tensor) -> dict[str, torch.Tensor]:
        sdf = torch.stack([_capsule(points, a, b, r) for a, b, r in parts]).amin(0)
        rgb = torch.stack([0.5 + 0.4 * torch.sin(6.0 * points[..., 1]), 0.4 + 0.3 * torch.cos(5.0 * points[..., 0]),
                           0.5 + 0.2 * points[..., 2]], dim=-1)
        gamma = torch.sigmoid(8.0 * points[..., 2:3])
        source = 0.5 + 0.5 * torch.cos(4.0 * points)
        return {"alpha": torch.sigmoid(-sdf / width), "rgb": rgb, "gamma": gamma,
                "rgb_composited": gamma * source + (1.0 - gamma) * rgb, "uv_source": camera.project(points)[0]}

    return query


def untrained_demo_field(person: CachedVolume):
    """A demo-preset initial field with fresh weights, conditioned on a front render of the analytic person
    and its body volume (alpha > 1/2 at the voxel centres). Returns (query, renderer config)."""
    from refu.configs import demo
    from refu.fields import ImplicitField

    preset = demo()
    torch.manual_seed(0)
    field = ImplicitField(preset.field_config("initial")).eval()
    camera = preset.camera
    image = render_cached(person, camera, values=("rgb_composited",)).values["rgb_composited"]
    n = preset.body_resolution
    c = (torch.arange(n, dtype=torch.float32) + 0.5) * (2.0 / n) - 1.0
    z, y, x = torch.meshgrid(c, c, c, indexing="ij")
    body = person_field()(torch.stack([x, y, z], dim=-1).reshape(1, -1, 3))["alpha"].reshape(1, 1, n, n, n)
    with torch.no_grad():
        condition = field.encode(image[None], (body > 0.5).float(), [camera])
    return field.query_fn(condition), preset.renderer


def checkpoint_field(path: Path, data: Path):
    """A checkpoint's initial field conditioned on the first training subject of ``data`` (source yaw 0)."""
    from refu.checkpoint import load_checkpoint, load_into
    from refu.configs import Preset
    from refu.data.dataset import RefuDataset, sample_config
    from refu.fields import ImplicitField

    ckpt = load_checkpoint(path, stages=("initial",))
    if not ckpt.has("initial"):
        raise SystemExit(f"{path} has no initial stage (it holds {list(ckpt.available)})")
    preset = Preset.from_dict(ckpt.meta["preset_config"])
    field = ImplicitField(preset.field_config("initial")).eval()
    load_into(field, ckpt.stages["initial"], name="initial")
    from refu.training.recipes import recipe

    config = dataclasses.replace(sample_config(preset, "initial", recipe(preset.name).initial), source_yaws=(0,))
    sample = RefuDataset(data, split="train", config=config, seed=123).assemble(0)
    with torch.no_grad():
        condition = field.encode(sample.image[None], sample.body_volume[None], [sample.source_camera])
    return field.query_fn(condition), preset.renderer, sample.subject_id


# ----------------------------------------------------------------------------------------- timing
def frame_times(render: Callable[[Camera], object], resolution: int, repeats: int) -> tuple[float, float]:
    """Median (wall, process-CPU) ms per frame over ``repeats`` frames cycling through the orbit views,
    after one warm-up frame."""
    cams = [Camera(yaw=yaw, pitch=pitch, resolution=resolution) for yaw, pitch in ORBIT]
    render(cams[0])
    wall, cpu = [], []
    for i in range(repeats):
        w, c = time.perf_counter(), time.process_time()
        render(cams[i % len(cams)])
        wall.append(1e3 * (time.perf_counter() - w))
        cpu.append(1e3 * (time.process_time() - c))
    return statistics.median(wall), statistics.median(cpu)


def timed(fn: Callable[[], object]) -> tuple[object, float]:
    start = time.perf_counter()
    out = fn()
    return out, time.perf_counter() - start


def bench_field(name: str, query, renderer: VolumeRendererConfig, *, args, dense: bool, grid: bool,
                exact_512: bool) -> None:
    from refu.extraction.grid import evaluate_coarse_to_fine

    R = args.cache_resolution
    print(f"\n== {name}")
    torch.set_num_threads(args.exact_threads)
    volume = None
    if dense:
        volume, dense_s = timed(lambda: cache_field(query, resolution=R))
        print(f"cache build {R}^3, every vertex queried: {dense_s:.1f} s ({volume.num_queries / dense_s / 1e3:.0f}k "
              f"points/s, {volume.num_queries} points)")
    if grid:
        occupancy, grid_s = timed(lambda: evaluate_coarse_to_fine(query, resolution=2 * R, coarse=32))
        volume, cached_s = timed(lambda: cache_field(query, resolution=R, occupancy_grid=occupancy))
        print(f"cache build {R}^3 from the pipeline's {2 * R}^3 occupancy grid: {cached_s:.1f} s "
              f"({volume.num_queries} points, {100 * volume.num_queries / (R + 1) ** 3:.1f}% of the vertices; "
              f"the grid itself took {grid_s:.1f} s)")
    else:
        print("(no grid build: an untrained field's alpha is ~0.5 everywhere, so its grid would be dense too)")
    occupied = int((volume.distance == 0).sum())
    print(f"occupied cells (a corner alpha > {volume.eps:g}): {100 * occupied / R ** 3:.1f}%")
    config = renderer.deterministic()
    cached: dict[tuple[int, int], tuple[float, float]] = {}
    for threads in args.threads:
        torch.set_num_threads(threads)
        for res, reps in ((128, 2 * args.repeats), (512, 2)):
            cached[threads, res] = frame_times(
                lambda cam: render_cached(volume, cam, values=("rgb_composited",), n_samples=args.n_samples),
                res, reps)
            wall, cpu = cached[threads, res]
            print(f"cached {res}^2, {threads} thread(s): {wall:7.1f} ms wall, {cpu:7.1f} ms CPU per frame")
    torch.set_num_threads(args.exact_threads)

    def exact(cam: Camera):
        with torch.no_grad():
            return render_image(query, cam, config=config, values=("rgb_composited",))

    exact_ms = {128: frame_times(exact, 128, 2)[0]}
    exact_ms[512] = frame_times(exact, 512, 1)[0] if exact_512 else 16.0 * exact_ms[128]
    reference = args.exact_threads if args.exact_threads in args.threads else min(args.threads)
    for res in (128, 512):
        how = "rendered" if res == 128 or exact_512 else "estimated as 16x the 128^2 frame"
        wall = cached[reference, res][0]
        print(f"exact {res}^2 ({config.n_samples} samples/ray, {args.exact_threads} thread(s), {how}): "
              f"{exact_ms[res]:9.1f} ms; exact / cached ({reference} thread(s)) = {exact_ms[res] / wall:6.1f}x")
    for t in args.threads:
        wall, cpu = cached[t, 128]
        print(f"cached 128^2, {t} thread(s): {1e3 / wall:5.1f} frames/s wall ({1e3 / cpu:5.1f} from CPU time); "
              f"target >= 20")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--ckpt", type=Path, default=None, help="checkpoint whose initial stage is the network field")
    p.add_argument("--data", type=Path, default=None, help="scan folder of the subject to condition on (with --ckpt)")
    p.add_argument("--threads", default="1,2", help="comma-separated torch thread counts for the cached renderer")
    p.add_argument("--exact-threads", type=int, default=1,
                   help="torch threads for the cache builds and the exact renderer")
    p.add_argument("--repeats", type=int, default=6, help="cached frames at 128^2 (x2; 2 frames at 512^2)")
    p.add_argument("--cache-resolution", type=int, default=128, help="cells per axis of the cache")
    p.add_argument("--n-samples", type=int, default=64, help="cached renderer: samples per box edge")
    p.add_argument("--exact-512", action="store_true",
                   help="network field: render the exact 512^2 frame (~1-2 min) instead of estimating it as 16x 128^2")
    args = p.parse_args()
    args.threads = tuple(int(t) for t in args.threads.split(","))
    if (args.ckpt is None) != (args.data is None):
        p.error("--ckpt and --data go together")
    print(f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores; torch {torch.__version__}; "
          f"OMP_WAIT_POLICY={os.environ['OMP_WAIT_POLICY']}")

    person = person_field()
    bench_field("analytic person-like field", person, VolumeRendererConfig.demo(), args=args, dense=False,
                grid=True, exact_512=True)
    torch.set_num_threads(args.exact_threads)
    if args.ckpt is None:
        query, renderer = untrained_demo_field(cache_field(person, resolution=64, keys=("rgb_composited",)))
        bench_field("demo-preset ImplicitField (untrained)", query, renderer, args=args, dense=True, grid=False,
                    exact_512=args.exact_512)
    else:
        query, renderer, subject = checkpoint_field(args.ckpt, args.data)
        bench_field(f"{args.ckpt} initial stage, subject {subject}", query, renderer, args=args, dense=True,
                    grid=True, exact_512=args.exact_512)
    print(f"\nload average {os.getloadavg()[0]:.1f} at the end")


if __name__ == "__main__":
    main()
