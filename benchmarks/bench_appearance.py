"""The photo-like source appearance (``refu.data.appearance``): a contact sheet of held-out views, flat against
photo-like, and the augmentation's cost per image.

    python benchmarks/bench_appearance.py --data /tmp/i15-heldout [--split test] [--subjects 3] [--views 2]
                                          [--size 256] [--out /tmp/bench_appearance.png] [--repeats 20]

Each row is one source view of a ``--split`` subject, drawn by the dataset as training draws it (demo preset
sizes and camera, ``refine`` stage): the flat albedo render over white (what every stage trained on before issue
15), the training appearance (``AppearanceConfig.photo()``: shaded, over viser's packaged HDRI photographs,
jittered, blurred, JPEG'd) and the evaluation appearance (``AppearanceConfig.photo("heldout")``: the same over
scikit-image's photographs, which training never sees). The sheet is written to ``--out`` and its path printed.

Cost: milliseconds per image of :func:`apply_appearance` alone (the photographs already read, the render and the
face normals given), over ``--repeats`` draws per view, for the training mix and for each step forced on (every
probability 1 for that step alone); the render of the view is timed beside it for scale.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace
from pathlib import Path

import numpy as np


def _label(tile: np.ndarray, text: str) -> np.ndarray:
    import cv2

    strip = np.full((20, tile.shape[1], 3), 255, np.uint8)
    cv2.putText(strip, text[:60], (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (40, 40, 40), 1, cv2.LINE_AA)
    return np.concatenate([tile, strip], axis=0)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", type=Path, required=True, help="refu-synth folder of held-out subjects")
    p.add_argument("--split", default="test")
    p.add_argument("--subjects", type=int, default=3, help="first N subjects of the split")
    p.add_argument("--views", type=int, default=2, help="source views per subject")
    p.add_argument("--size", type=int, default=256, help="image side (demo 256)")
    p.add_argument("--seed", type=int, default=7, help="seeds the views and their appearance")
    p.add_argument("--repeats", type=int, default=20, help="timed draws per view")
    p.add_argument("--out", type=Path, default=Path("/tmp/bench_appearance.png"))
    args = p.parse_args(argv)

    from refu.cameras import Camera
    from refu.configs import preset
    from refu.data.appearance import AppearanceConfig, PhotoBank, apply_appearance, face_normals
    from refu.data.contact_sheet import contact_sheet, save_rgb
    from refu.data.dataset import RefuDataset, sample_config

    base = replace(sample_config(preset("demo"), "refine"), image_size=args.size)
    looks = {"flat": AppearanceConfig(), "photo (train)": AppearanceConfig.photo(),
             "photo (held-out)": AppearanceConfig.photo("heldout")}
    t0 = time.perf_counter()
    banks = {"train": PhotoBank("train"), "heldout": PhotoBank("heldout")}
    load_ms = (time.perf_counter() - t0) * 1e3
    datasets = {name: RefuDataset(args.data, split=args.split, config=replace(base, appearance=look), seed=args.seed,
                                  views_per_subject=args.views) for name, look in looks.items()}
    first = next(iter(datasets.values()))
    n = min(args.subjects, len(first.subjects))
    tiles, render_ms = [], []
    costs: dict[str, list[float]] = {}
    forced = {"shading": dict(shading_probability=1.0), "background": dict(background_probability=1.0),
              "jitter": dict(jitter_probability=1.0), "blur": dict(blur_probability=1.0),
              "jpeg": dict(jpeg_probability=1.0)}
    timed = {"training mix": AppearanceConfig.photo(), **{k: replace(AppearanceConfig(), **v) for k, v in forced.items()}}
    for i in range(n):
        for k in range(args.views):
            item = i * args.views + k
            for name, dataset in datasets.items():
                sample = dataset.assemble(item)
                image = (sample.image.permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)
                tiles.append(_label(image, f"{first.subjects[i].id} yaw {float(sample.source_yaw):.0f}: {name}"))
            # Timing: the same view rendered once, the augmentation drawn --repeats times.
            entry = first._subject(i)
            camera = replace(base.camera, pitch=float(sample.pitch)).with_yaw(float(sample.source_yaw))
            t0 = time.perf_counter()
            view = entry.renderer.render(camera)
            render_ms.append((time.perf_counter() - t0) * 1e3)
            normals = face_normals(entry.scan.mesh.vertices, entry.scan.mesh.faces) @ camera.R_world_cam.astype(
                np.float32)
            for label, cfg in timed.items():
                for r in range(args.repeats):
                    rng = np.random.default_rng([args.seed, item, r])
                    t0 = time.perf_counter()
                    apply_appearance(view, normals, cfg, rng, photos=banks[cfg.backgrounds])
                    costs.setdefault(label, []).append((time.perf_counter() - t0) * 1e3)
    sheet = contact_sheet(tiles, columns=len(looks))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    save_rgb(args.out, sheet)
    print(f"contact sheet ({n} subject(s) x {args.views} views; columns: {', '.join(looks)}): {args.out}")
    print(f"{args.size}^2 images; photographs read once: {len(banks['train'])} train (viser HDRI), "
          f"{len(banks['heldout'])} held-out (skimage) in {load_ms:.0f} ms; camera {Camera().model}")
    print(f"render of the view (for scale): {np.mean(render_ms):.1f} ms (median {np.median(render_ms):.1f})")
    for label, ms in costs.items():
        print(f"apply_appearance, {label:>12}: {np.mean(ms):6.2f} ms per image (median {np.median(ms):.2f}, "
              f"max {np.max(ms):.2f}, {len(ms)} draws)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
