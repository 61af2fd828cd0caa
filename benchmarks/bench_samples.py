"""Training-sample throughput of ``refu.data.dataset.RefuDataset`` and whether it holds a training step back.

For each preset (demo: 256^2 views, 64^3 body volume; paper: 512^2, 128^3; both with 5000 + 5000 points
and 1000 rays, initial stage) it prints: the cold cost of a subject's first sample (PLY load, Embree
scene, body posing: paid once per subject per worker while the subject stays in the LRU cache), the warm
samples/s in this process with a per-part breakdown (renders, occupancy labels, colour points, rays,
body voxelisation, tensor conversion), optionally the samples/s of a DataLoader with worker processes,
and a verdict against a training step. The demo step is timed for real here (stacked hourglass, volume
encoder, implicit MLP of the demo preset; occupancy, colour and volume-rendering losses; backward and
Adam, batch 1) unless ``--step-time`` gives one; the paper step is a GPU matter, so for it the script
prints the step time below which one worker could not keep up (or the verdict for ``--paper-step-time``).
Run: ``python benchmarks/bench_samples.py --data DIR [--preset demo|paper|both] [--workers 0|2]``
with DIR a refu-synth folder (``refu-synth --out DIR --subjects 8 --seed 0``).
"""

from __future__ import annotations

import argparse
import statistics
import time
import torch

from refu.data.dataset import RefuDataset, SampleConfig, TrainingBatch, collate

REFERENCE_DEMO_STEP = 1.4
"""Seconds of a demo initial-stage step at batch 1 measured by a colleague on this 2-core CPU."""
PARTS = ("load", "renders", "occupancy", "color", "rays", "body", "tensors")
PART_NAMES = {"load": "subject load + Embree scene", "renders": "renders (source, ray view)",
              "occupancy": "occupancy points + labels", "color": "colour points", "rays": "rays",
              "body": "body posing + voxelisation", "tensors": "tensors"}


def measure_in_process(ds: RefuDataset, n: int) -> tuple[float, dict, float, dict]:
    """(cold seconds per subject, cold part times, warm seconds per sample, warm part times per sample).

    Warm figures are medians over ``n`` samples (this machine's cores are shared: means follow the
    neighbours' load); cold ones are means over the subjects (each paid once)."""
    subjects = len(ds.subjects)
    cold_parts: dict[str, float] = {}
    start = time.perf_counter()
    for s in range(subjects):
        ds.assemble(s * ds.views_per_subject, timings=cold_parts)
    cold = (time.perf_counter() - start) / subjects
    per_sample: list[dict[str, float]] = []
    for i in range(n):
        parts: dict[str, float] = {}
        ds.assemble(i % len(ds), timings=parts)
        per_sample.append(parts)
    warm = statistics.median(sum(p.values()) for p in per_sample)
    warm_parts = {k: statistics.median(p[k] for p in per_sample) for k in per_sample[0]}
    return cold, {k: v / subjects for k, v in cold_parts.items()}, warm, warm_parts


def measure_loader(ds: RefuDataset, workers: int, batch_size: int) -> float:
    """Samples/s of a DataLoader once its workers' caches are warm (second pass over the data)."""
    # In order, so the second pass hands each worker the items (and subjects) it cached in the first.
    loader = torch.utils.data.DataLoader(ds, batch_size=batch_size, num_workers=workers, collate_fn=collate,
                                         persistent_workers=workers > 0)
    for _ in loader:  # warm-up pass: each worker loads the subjects it meets
        pass
    start = time.perf_counter()
    count = sum(len(b) for b in loader)
    return count / (time.perf_counter() - start)


def demo_step_seconds(batch: TrainingBatch, repeats: int = 3) -> float:
    """Median seconds of one demo initial-stage training step on ``batch`` (forward, backward, Adam)."""
    from refu.nets.encoding import PositionalEncodingConfig, positional_encoding
    from refu.nets.hourglass import HourglassConfig, StackedHourglass
    from refu.nets.implicit_mlp import (ImplicitMLP, ImplicitMLPConfig, composite_initial, condition_features,
                                        decode_initial)
    from refu.nets.sampling import sample_image, sample_volume
    from refu.nets.volume_encoder import VolumeEncoder, VolumeEncoderConfig
    from refu.rendering.volume import VolumeRendererConfig, render_rays

    torch.manual_seed(0)
    hg_cfg, ve_cfg, pe = HourglassConfig.demo(), VolumeEncoderConfig.demo(), PositionalEncodingConfig.demo()
    image_encoder, volume_encoder = StackedHourglass(hg_cfg), VolumeEncoder(ve_cfg)
    mlp = ImplicitMLP(ImplicitMLPConfig.demo(in_features=condition_features(
        image_channels=hg_cfg.out_channels, volume_channels=ve_cfg.out_channels, encoding=pe)))
    params = [*image_encoder.parameters(), *volume_encoder.parameters(), *mlp.parameters()]
    optimiser = torch.optim.Adam(params, lr=1e-4)
    camera = batch.source_camera[0]

    def step() -> None:
        features = image_encoder(batch.image)
        volume_features = volume_encoder(batch.body_volume)

        def query(points: torch.Tensor) -> dict[str, torch.Tensor]:
            uv, _ = camera.project(points)
            condition = torch.cat([sample_image(features[-1], uv), sample_volume(volume_features, points),
                                   positional_encoding(points, num_frequencies=pe.num_frequencies,
                                                       include_input=pe.include_input)], dim=-1)
            out = decode_initial(mlp(condition))
            return {"alpha": out.alpha, "rgb": composite_initial(out.gamma, sample_image(batch.image, uv), out.rgb)}

        loss = ((query(batch.occ_points)["alpha"] - batch.occ_alpha) ** 2).mean()
        loss = loss + (query(batch.color_points)["rgb"] - batch.color_rgb).abs().mean()
        rendered = render_rays(query, batch.ray_origins, batch.ray_directions, batch.ray_near, batch.ray_far,
                               config=VolumeRendererConfig.demo(), values=("rgb",))
        loss = loss + (rendered.values["rgb"] - batch.ray_rgb).abs().mean()
        loss = loss + ((rendered.acc - batch.ray_mask) ** 2).mean()
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()

    step()  # warm-up
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        step()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def verdict(assembly: float, step: float) -> str:
    ratio = assembly / step
    word = "is NOT" if ratio < 1.0 else "IS"
    return f"sample assembly {word} the bottleneck (assembly / step = {ratio:.2f})"


def report(preset: str, args) -> None:
    cfg = {"demo": SampleConfig.demo(), "paper": SampleConfig.paper()}[preset]
    views = max(1, -(-args.samples // 8))
    ds = RefuDataset(args.data, split=args.split, config=cfg, views_per_subject=views, cache_size=args.cache_size)
    print(f"\n== preset {preset}: {cfg.stage} stage, {cfg.image_size}^2 {cfg.camera.model} views, "
          f"{cfg.body_resolution}^3 body volume, {cfg.n_occupancy} + {cfg.n_color} points, {cfg.n_rays} rays; "
          f"{len(ds.subjects)} subjects ({args.data}, split {args.split!r}), torch threads {torch.get_num_threads()}")
    cold, cold_parts, warm, parts = measure_in_process(ds, args.samples)
    print(f"cold (a subject's first sample in a process): {cold:.2f} s  [load + scene {cold_parts['load']:.2f} s, "
          f"body posing + voxelisation {cold_parts['body']:.2f} s]")
    print(f"warm (subject cached), workers 0: {1 / warm:.2f} samples/s ({1000 * warm:.0f} ms per sample, median; "
          f"parts are medians too)")
    for k in PARTS:
        if k in parts:
            print(f"    {PART_NAMES[k]:<30} {1000 * parts[k]:7.1f} ms  {100 * parts[k] / warm:5.1f} %")
    if args.workers > 0:
        rate = measure_loader(ds, args.workers, args.batch_size)
        print(f"DataLoader, {args.workers} workers, batch {args.batch_size}, warm caches: {rate:.2f} samples/s")
        per_sample = 1.0 / rate
    else:
        per_sample = warm
    print(f"more subjects than cache_size ({args.cache_size}) per worker: every sample pays the cold cost, "
          f"{1 / cold:.2f} samples/s per worker")
    if preset == "demo":
        if args.step_time is not None:
            step, how = args.step_time, "given"
        else:
            batch = collate([ds[i] for i in range(args.step_batch)])
            step, how = demo_step_seconds(batch), "measured here"
        assembly = per_sample * args.step_batch
        print(f"demo initial-stage training step, batch {args.step_batch} ({how}): {step:.2f} s; assembling its "
              f"batch takes {assembly:.2f} s -> {verdict(assembly, step)}")
        if args.step_time is None and args.step_batch == 1:
            print(f"against the {REFERENCE_DEMO_STEP} s demo step measured earlier on this kind of machine: "
                  f"{verdict(assembly, REFERENCE_DEMO_STEP)}")
    else:
        if args.paper_step_time is not None:
            assembly = per_sample * 3
            print(f"paper step, batch 3 (given): {args.paper_step_time:.3f} s; assembling 3 samples takes "
                  f"{assembly:.2f} s with {max(args.workers, 1)} worker(s) -> "
                  f"{verdict(assembly, args.paper_step_time)}")
        else:
            print(f"paper step (batch 3, a GPU step: not timed here): one worker keeps up with steps longer "
                  f"than {3 * warm:.2f} s; a step of T s needs about {3 * warm:.2f} / T workers (pass "
                  f"--paper-step-time for a verdict)")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", required=True, help="refu-layout data folder (refu-synth output)")
    parser.add_argument("--split", default="train", help="split of index.json (default train)")
    parser.add_argument("--preset", choices=("demo", "paper", "both"), default="both")
    parser.add_argument("--workers", type=int, default=0, help="DataLoader worker processes to time (0: skip)")
    parser.add_argument("--samples", type=int, default=24, help="warm samples timed in process per preset")
    parser.add_argument("--batch-size", type=int, default=1, help="DataLoader batch size")
    parser.add_argument("--cache-size", type=int, default=8, help="subjects cached per process")
    parser.add_argument("--step-batch", type=int, default=1, help="batch size of the demo training step")
    parser.add_argument("--step-time", type=float, default=None,
                        help="demo step seconds to compare with instead of timing one (a colleague measured ~1.4)")
    parser.add_argument("--paper-step-time", type=float, default=None, help="paper step seconds (batch 3, GPU)")
    args = parser.parse_args()
    for preset in (("demo", "paper") if args.preset == "both" else (args.preset,)):
        report(preset, args)


if __name__ == "__main__":
    main()
