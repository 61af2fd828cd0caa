"""Does the pipeline find the person in photo-like renders, and only there? The detection before and after issue
15's padded passes and plausibility checks (:func:`refu.inputs.photo.detect_person`), in one run.

    python benchmarks/bench_detect.py --data data/demo/test [--seeds 7] [--yaws 0,30,330,90,270,180]
                                      [--negatives 60] [--sheet /tmp/bench_detect_missed.png]

Views: every subject of ``--split`` x ``--yaws``, drawn by the dataset as ``bench_appearance.py --masks`` draws
them (demo preset, ``refine`` stage, 256^2, one appearance draw per ``--seeds`` seed), with
``AppearanceConfig.photo()`` (shaded, over viser's HDRI photographs: the training backgrounds) and
``AppearanceConfig.photo("heldout")`` (over scikit-image's photographs, which training never sees). Each view
goes through the pipeline's automatic mask (``foreground_mask(segmentation="auto")``, as ``refu-recon`` does
without ``--mask``): "found" unless it raises :class:`~refu.inputs.mask.NoPersonError`, and the mask's IoU with
the render's own mask. Ways: ``before`` (``detect_person(pads=(), check=False)``: the full image, then the
plain-background box and the centred crop, any detection taken) and ``after`` (the defaults).

Pictures with no person: the 5 whole scikit-image photographs of the held-out bank (rocket, coffee, chelsea the
cat, the motorcycle, immunohistochemistry) and ``--negatives`` random 256^2 crops of each bank (side 35-100% of
the photo's height, seeded): the count each way calls a person (a false "person found" is worse than a miss).
Also the two scikit-image photographs of real people (the astronaut, a half-body portrait; the cameraman) and the
README's photo when given (``--photo``), found or not. Time: seconds per picture of ``foreground_mask`` (MediaPipe
opened per call, as the pipeline does; the colour model included) and of ``detect_person`` alone, the two ways
taking turns picture by picture.

``--sheet``: a contact sheet of the views the ``after`` way misses or masks with IoU below 0.5 (picture and the
true outline), to look at.
"""

from __future__ import annotations

import argparse
import time
from contextlib import contextmanager
from dataclasses import replace
from functools import partial
from pathlib import Path

import numpy as np

WAYS = ("before", "after")


@contextmanager
def detection(way: str):
    """The pipeline's mask with ``way``'s detection: ``refu.inputs.mask`` calls ``detect_person`` by name, so the
    ``before`` way swaps in ``detect_person(pads=(), check=False)`` for the block."""
    import refu.inputs.mask as mask_module
    from refu.inputs.photo import detect_person

    saved = mask_module.detect_person
    mask_module.detect_person = partial(detect_person, pads=(), check=False) if way == "before" else detect_person
    try:
        yield partial(detect_person, pads=(), check=False) if way == "before" else detect_person
    finally:
        mask_module.detect_person = saved


def views(data: Path, split: str, seeds: list[int], yaws: list[float], backgrounds: str):
    """(pictures (N, 256, 256, 3) uint8, true masks (N, 256, 256) bool, labels) of every subject x yaw x seed."""
    from refu.configs import preset
    from refu.data.appearance import AppearanceConfig
    from refu.data.dataset import RefuDataset, sample_config

    base = sample_config(preset("demo"), "refine")
    pictures, masks, labels = [], [], []
    for seed in seeds:
        for yaw in yaws:
            dataset = RefuDataset(data, split=split, seed=seed, config=replace(
                base, source_yaws=(yaw,), appearance=AppearanceConfig.photo(backgrounds)))
            for i in range(len(dataset.subjects)):
                sample = dataset.assemble(i)
                pictures.append(np.round(sample.image.permute(1, 2, 0).numpy() * 255).astype(np.uint8))
                masks.append(sample.mask[0].numpy() > 0.5)
                labels.append(f"{dataset.subjects[i].id} yaw {yaw:.0f} seed {seed}")
    return np.stack(pictures), np.stack(masks), labels


def negatives(count: int, seed: int) -> tuple[list[np.ndarray], list[str]]:
    """The held-out bank's whole photographs and ``count`` random 256^2 crops of each bank."""
    from refu.data.appearance import PhotoBank

    pictures, labels = [], []
    heldout = PhotoBank("heldout")
    pictures += heldout.photos
    labels += [f"whole {n}" for n in heldout.names]
    for source in ("train", "heldout"):
        bank = heldout if source == "heldout" else PhotoBank("train")
        for j in range(count):
            rng = np.random.default_rng([seed, j, 0 if source == "train" else 1])
            pictures.append(np.round(bank.crop(256, rng, (0.35, 1.0)) * 255).astype(np.uint8))
            labels.append(f"{source} crop {j}")
    return pictures, labels


def masks_found(pictures: np.ndarray, truth: np.ndarray) -> dict[str, tuple[np.ndarray, float]]:
    """Per way: (IoU per view, NaN where nobody was found; seconds per view) of the pipeline's automatic mask. The
    ways take turns view by view (alternating which goes first), so a change in the machine's load hits both."""
    from refu.inputs.image import from_array
    from refu.inputs.mask import NoPersonError, foreground_mask, mask_iou

    ious = {way: np.full(len(pictures), np.nan) for way in WAYS}
    seconds = {way: 0.0 for way in WAYS}
    for k, picture in enumerate(pictures):
        for way in (WAYS if k % 2 == 0 else WAYS[::-1]):
            t0 = time.perf_counter()
            with detection(way):
                try:
                    found = foreground_mask(from_array(picture), segmentation="auto")
                except NoPersonError:
                    found = None
            seconds[way] += time.perf_counter() - t0
            if found is not None:
                ious[way][k] = mask_iou(found.mask, truth[k].astype(np.float32))
    return {way: (ious[way], seconds[way] / len(pictures)) for way in WAYS}


def people_called(pictures: list[np.ndarray]) -> dict[str, tuple[list[bool], float]]:
    """Per way: whether its ``detect_person`` calls a person in each picture, and seconds per picture (the ways
    taking turns as in :func:`masks_found`)."""
    called: dict[str, list[bool]] = {way: [] for way in WAYS}
    seconds = {way: 0.0 for way in WAYS}
    for k, picture in enumerate(pictures):
        for way in (WAYS if k % 2 == 0 else WAYS[::-1]):
            with detection(way) as detect:
                t0 = time.perf_counter()
                called[way].append(detect(picture) is not None)
                seconds[way] += time.perf_counter() - t0
    return {way: (called[way], seconds[way] / len(pictures)) for way in WAYS}


def save_sheet(path: Path, pictures: np.ndarray, truth: np.ndarray, ious: np.ndarray, labels: list[str]) -> int:
    """Write the missed / badly masked views (IoU < 0.5) with their true outline; returns how many."""
    import cv2

    from refu.data.contact_sheet import contact_sheet, save_rgb

    tiles = []
    for k in np.nonzero(~(ious >= 0.5))[0]:
        edge = cv2.morphologyEx(truth[k].astype(np.uint8), cv2.MORPH_GRADIENT, np.ones((3, 3), np.uint8)) > 0
        outlined = pictures[k].copy()
        outlined[edge] = (255, 0, 0)
        tile = np.concatenate([pictures[k], outlined], axis=1)
        text = f"{labels[k]}: {'miss' if np.isnan(ious[k]) else f'IoU {ious[k]:.2f}'}"
        cv2.putText(tile, text, (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 0), 1, cv2.LINE_AA)
        tiles.append(tile)
    if tiles:
        path.parent.mkdir(parents=True, exist_ok=True)
        save_rgb(path, contact_sheet(tiles, columns=2))
    return len(tiles)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", type=Path, required=True, help="refu-synth folder of held-out subjects")
    p.add_argument("--split", default="test")
    p.add_argument("--seeds", default="7", help="appearance seeds, comma-separated (7: bench_appearance's)")
    p.add_argument("--yaws", default="0,30,330,90,270,180", help="source yaws (degrees), comma-separated")
    p.add_argument("--negatives", type=int, default=60, help="random person-less crops per photo bank")
    p.add_argument("--photo", type=Path, default=None, help="also: a real photograph of a person (e.g. the README's)")
    p.add_argument("--sheet", type=Path, default=None, help="contact sheet of the views 'after' misses")
    args = p.parse_args(argv)
    import cv2
    import skimage.data

    seeds = [int(s) for s in args.seeds.split(",") if s.strip()]
    yaws = [float(y) for y in args.yaws.split(",") if y.strip()]
    print(f"views: {args.data} ({args.split}) x yaws {yaws} x appearance seeds {seeds}, 256^2; "
          "the pipeline's automatic mask (segmentation='auto')")
    for backgrounds, name in (("train", "training HDRIs"), ("heldout", "scikit-image (held out)")):
        pictures, truth, labels = views(args.data, args.split, seeds, yaws, backgrounds)
        for way, (ious, seconds) in masks_found(pictures, truth).items():
            found = ious[~np.isnan(ious)]
            print(f"  {name:>24} {way:>6}: person found in {found.size} of {len(ious)} views "
                  f"({100 * found.size / len(ious):.0f}%), mask IoU median {np.median(found):.3f}, mean "
                  f"{found.mean():.3f}, below 0.5 in {int((found < 0.5).sum())}; {seconds:.2f} s per view", flush=True)
            if way == "after" and args.sheet is not None:
                sheet = args.sheet.with_name(f"{args.sheet.stem}-{backgrounds}{args.sheet.suffix}")
                if save_sheet(sheet, pictures, truth, ious, labels):
                    print(f"    missed or IoU < 0.5: {sheet}")
        for way, (called, seconds) in people_called(list(pictures)).items():
            print(f"  {name:>24} {way:>6}: detect_person alone: {seconds:.2f} s per view, a person in {sum(called)}")
    pictures, labels = negatives(args.negatives, seed=99)
    print(f"no person: {len(pictures)} pictures (5 whole scikit-image photographs, {args.negatives} random crops of "
          "each bank); detect_person alone")
    for way, (called, seconds) in people_called(pictures).items():
        false = [label for label, c in zip(labels, called) if c]
        print(f"  {way:>6}: a person called in {len(false)} of {len(pictures)} ({', '.join(false) or 'none'}); "
              f"{seconds:.2f} s per picture", flush=True)
    people = {"astronaut (half body)": skimage.data.astronaut(),
              "cameraman": np.repeat(skimage.data.camera()[..., None], 3, axis=2)}
    if args.photo is not None:
        people[args.photo.name] = cv2.imread(str(args.photo), cv2.IMREAD_COLOR)[..., ::-1].copy()
    for way, (called, seconds) in people_called(list(people.values())).items():
        print(f"  real people, {way:>6}: " + ", ".join(f"{n} {'found' if c else 'MISSED'}" for n, c in
                                                     zip(people, called)) + f"; {seconds:.2f} s per picture")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
