"""The unobserved view (issue 16): does the refined back view show a back, rather than a copy of the front?

    python benchmarks/bench_back_view.py --ckpt assets/demo.safetensors --data data/demo/test
                                         [--split test] [--views 4] [--target back|left|right]
                                         [--sheet runs/TARGET_view_sheet.png] [--no-mirror-average]

For each held-out subject of the split and ``--views`` source yaws, the checkpoint renders the coarse back
view and refines it as at inference (``bench_refine.back_views``: by default the generator's output averaged
with its output for the mirrored subject, as ``refu-recon`` does; the single pass, the paper's, is scored
beside it), and every back view (coarse, refined,
and the ground truth itself as a reference) is measured three ways (below). ``--target left`` or ``right``
measures a side view of the 4-view variant (supplementary C.2) instead (``back_views(target=...)``): the coarse
view is the initial field rendered from that target's camera (``refu.refine.warp.TARGET_VIEWS``: source yaw
+ 90 for the left, + 270 for the right, as ``refu.pipeline`` renders them for ``views=4``; footprint from a
quarter-resolution render, rendered mask), refined by the checkpoint's generator with that view's warp and
mask, and the truth is the ground-truth render from that camera (``TargetViewDataset``, as
``benchmarks/bench_fourview.py``). Fidelity and faces are measured as for the back; the front leak is
defined for the back view only (the mirror below maps the source onto the back camera, not a side one).

- **Fidelity**: masked L1 and PSNR against the ground-truth back render over the ground-truth back mask
  (``bench_refine.masked_scores``); the means, and refined / coarse (L1 ratio, PSNR difference in dB). Beside
  them, a perfect refiner's scores: the true view where the rendered mask is on and the coarse view elsewhere,
  composited as the refined view is (``BackViews.perfect``). No refiner can pass them, since it only paints
  inside the rendered silhouette; the gap from the coarse view is what refinement can gain at most.
- **Front leak**: with the mirrored source ``flip(I)`` (the source image flipped left-right) and the mask
  ``M = (M_back > 0.5) and (flip(M_src) > 0.5)``, ``leak(V) = L1_M(V, I_back) - L1_M(V, flip(I))``, both
  L1s the mean absolute difference over M's pixels and the 3 channels. Why the mirror: the back camera sits
  at yaw 180 on the same axis (``refu.cameras``: yaw 0 looks along -Z from +Z, +X is the subject's left and
  the source image's right), so a surface point's back-view column is its source column mirrored about
  the image centre, the row the same; the mirror is exact for the orthographic camera and within the
  perspective one's depth parallax for the demo's far camera. ``flip(I)`` is therefore where a copy of the
  front lands in the back view (what the warp's source-colour blend and a front-copying refiner show).
  Positive leak: ``V`` is closer to a copy of the front than to the true back. The range is set by
  ``d = L1_M(I_back, flip(I))``, how much the subject's back differs from its mirrored front (the dataset
  renders both as unlit albedo over the same background, ``refu.data.render``, so the source at yaw 180
  gives the same d as at yaw 0): the true back scores ``-d`` (the floor), the mirrored source itself ``+d``.
  The means of ``leak`` for coarse, refined and the
  truth are printed, with the mean of ``leak / d`` (-1 = the true back, +1 = the mirrored front).
- **Faces on the back**: with the photo extra installed (``import mediapipe``), MediaPipe's face detector
  (``mp.solutions.face_detection``, the full-range model ``model_selection=1`` that mediapipe 0.10.14 ships
  in its wheel: nothing is downloaded) runs on the source image and on the coarse, refined and true back
  views (8-bit RGB), in the whole image and in the silhouette's head box enlarged to 192 px
  (:func:`head_crop`; the faces of 256-px full-body renders are ~20 px wide); it prints how many source
  views show a face, and on how many back views a face is found (all views, and those whose source shows
  one). A true back should show none: its count is the detector's false-positive rate on these renders.

A contact sheet (one row per source view; columns: source | coarse | refined | ground truth of the target,
as ``bench_refine``) is saved, by default to ``runs/back_view_sheet.png`` (``runs/left_view_sheet.png`` ...).
"""

from __future__ import annotations

import argparse
import json
import math
from collections.abc import Callable, Iterator
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from bench_refine import BackViews, back_views, masked_scores, save_sheet, sheet_row  # noqa: E402  (sibling script)

KINDS = ("coarse", "refined", "truth")
"""The back views measured: the initial field's, the generator's, the ground truth's."""
TARGETS = ("back", "left", "right")
"""The target views ``--target`` takes (``refu.refine.warp.TARGET_NAMES``); the front leak is the back's only."""


def front_leak(view: torch.Tensor, truth: torch.Tensor, truth_mask: torch.Tensor, source: torch.Tensor,
               source_mask: torch.Tensor) -> tuple[float, float]:
    """``(leak, d)`` of back view ``view`` (module docstring): ``leak = L1_M(view, truth) - L1_M(view,
    flip(source))`` and ``d = L1_M(truth, flip(source))`` over ``M = truth_mask > 0.5 and flip(source_mask)
    > 0.5``. Images ``(3, S, S)`` in [0, 1], masks ``(1, S, S)``; an empty M gives ``(nan, nan)``."""
    mirrored, mirrored_mask = source.flip(-1), source_mask.flip(-1)
    m = ((truth_mask > 0.5) & (mirrored_mask > 0.5)).expand_as(truth)
    if not bool(m.any()):
        return math.nan, math.nan

    def l1(a: torch.Tensor, b: torch.Tensor) -> float:
        return float((a - b)[m].abs().mean())

    return l1(view, truth) - l1(view, mirrored), l1(truth, mirrored)


def head_crop(image: torch.Tensor, mask: torch.Tensor, *, size: int = 192) -> torch.Tensor:
    """``image (3, S, S)``'s head box, resized to ``(3, size, size)``: a square of side a quarter of the
    silhouette's height (``mask (1, S, S) > 0.5``), its top an eighth of a side above the silhouette's top
    row, centred on the mean column of the silhouette's top quarter (a fixed rule, not a head detector:
    raised arms move it off the head). An empty mask gives the whole image, resized."""
    m = mask[0] > 0.5
    if not bool(m.any()):
        return F.interpolate(image[None], size=size, mode="bilinear", align_corners=False)[0]
    rows = torch.nonzero(m.any(dim=1))[:, 0]
    top, height = int(rows.min()), int(rows.max() - rows.min()) + 1
    side = max(8, height // 4)
    centre = int(torch.nonzero(m[top:top + side])[:, 1].float().mean().round())
    y0 = min(max(0, top - side // 8), image.shape[1] - side)
    x0 = min(max(0, centre - side // 2), image.shape[2] - side)
    crop = image[:, y0:y0 + side, x0:x0 + side]
    return F.interpolate(crop[None], size=size, mode="bilinear", align_corners=False)[0]


def to_uint8(image: torch.Tensor) -> np.ndarray:
    """``(3, S, S)`` sRGB in [0, 1] -> contiguous ``(S, S, 3)`` uint8 RGB (what MediaPipe takes)."""
    return np.ascontiguousarray((image.clamp(0, 1).permute(1, 2, 0).numpy() * 255).round().astype(np.uint8))


@contextmanager
def face_detector(*, model_selection: int = 1,
                  min_confidence: float = 0.5) -> Iterator[Callable[[torch.Tensor], int]]:
    """MediaPipe's face detector from the installed wheel: yields ``image (3, S, S) in [0, 1] -> number of
    faces found`` (closed on exit). Raises ImportError when mediapipe or its legacy ``solutions`` is missing."""
    from refu.inputs.photo import _mediapipe_chatter_dropped

    with _mediapipe_chatter_dropped():
        import mediapipe as mp

        solutions = getattr(mp, "solutions", None)
        if solutions is None or not hasattr(solutions, "face_detection"):
            raise ImportError(f"mediapipe {getattr(mp, '__version__', '?')} ships no legacy face_detection solution")
        detector = solutions.face_detection.FaceDetection(model_selection=model_selection,
                                                          min_detection_confidence=min_confidence)
        try:
            yield lambda image: len(detector.process(to_uint8(image)).detections or ())
        finally:
            detector.close()


@dataclass(frozen=True)
class ViewScores:
    """The measures of one source view (module docstring); per back view kind, keyed by :data:`KINDS`."""

    subject_id: str
    yaw: float
    scores: dict[str, tuple[float, float]]
    """(L1, PSNR dB) against the true target view (the truth's own: (0, inf))."""
    leak: dict[str, float]
    """Front leak (the back only; empty for a side view)."""
    spread: float
    """d = L1_M(true back, mirrored source) (nan for a side view)."""
    faces: dict[str, dict[str, int]] | None
    """Faces found per image (``source`` and the kinds), in the whole image (``image``) and in the head box
    (``head``); None without mediapipe."""
    target: str = "back"
    """The target view measured (:data:`TARGETS`)."""


def measure(v: BackViews, detect: Callable[[torch.Tensor], int] | None, *, target: str = "back") -> ViewScores:
    """Every measure of one source view's ``target`` views (the front leak for the back only). Faces are
    looked for in the whole image and in :func:`head_crop` (the source's from its mask, every target view's
    from the true target mask, so the three views are searched in the same box)."""
    images = {"coarse": v.coarse, "refined": v.refined, "truth": v.truth}
    leak, spread = {}, math.nan
    for kind, image in images.items() if target == "back" else ():
        leak[kind], spread = front_leak(image, v.truth, v.truth_mask, v.source, v.source_mask)
    faces = None
    if detect is not None:
        heads = {"source": head_crop(v.source, v.source_mask)} | {k: head_crop(im, v.truth_mask)
                                                                  for k, im in images.items()}
        faces = {"image": {k: detect(im) for k, im in {"source": v.source, **images}.items()},
                 "head": {k: detect(im) for k, im in heads.items()}}
    scores = {k: masked_scores(im, v.truth, v.truth_mask) for k, im in images.items()}
    if v.perfect is not None:
        scores["perfect"] = masked_scores(v.perfect, v.truth, v.truth_mask)
    if v.refined_once is not None:
        scores["once"] = masked_scores(v.refined_once, v.truth, v.truth_mask)
    return ViewScores(subject_id=v.subject_id, yaw=v.yaw, leak=leak, spread=spread, faces=faces, target=target,
                      scores=scores)


def view_line(r: ViewScores) -> str:
    """One source view's measures, one line."""
    if r.target != "back":
        line = f"{r.subject_id} yaw {r.yaw:5.1f} {r.target} view: " + " | ".join(
            f"{k} L1 {r.scores[k][0]:.4f} PSNR {r.scores[k][1]:.2f} dB" for k in ("coarse", "refined"))
        line += " | front leak: back view only"
    else:
        line = f"{r.subject_id} yaw {r.yaw:5.1f}: " + " | ".join(
            f"{k} L1 {r.scores[k][0]:.4f} PSNR {r.scores[k][1]:.2f} dB leak {r.leak[k]:+.4f}"
            for k in ("coarse", "refined"))
        line += f" | truth leak {r.leak['truth']:+.4f} (d {r.spread:.4f})"
    for mode, found in (r.faces or {}).items():
        line += f" | faces ({mode}) " + " ".join(f"{k} {n}" for k, n in found.items())
    return line


def fidelity_line(rows: list[ViewScores], where: str) -> str:
    """Mean L1 and PSNR of the coarse and refined views over ``rows``, and the refined/coarse change."""
    n, target = len(rows), rows[0].target
    mean = {k: (float(np.mean([r.scores[k][0] for r in rows])), float(np.mean([r.scores[k][1] for r in rows])))
            for k in ("coarse", "refined")}
    (cl1, cpsnr), (rl1, rpsnr) = mean["coarse"], mean["refined"]
    change = f"{abs(100 * (1 - rl1 / cl1)):.1f}% {'lower' if rl1 <= cl1 else 'higher'}"
    what = "fidelity" if target == "back" else f"fidelity of the {target} view"
    line = (f"{what}, mean over {n} views {where}: coarse L1 {cl1:.4f} PSNR {cpsnr:.2f} dB; refined L1 "
            f"{rl1:.4f} PSNR {rpsnr:.2f} dB; refined/coarse L1 {rl1 / cl1:.3f} ({change}), "
            f"PSNR {rpsnr - cpsnr:+.2f} dB")
    if all("once" in r.scores for r in rows):
        ol1, opsnr = (float(np.mean([r.scores["once"][i] for r in rows])) for i in (0, 1))
        line += (f"; refined once (no mirror average, as the paper) L1 {ol1:.4f} "
                 f"({abs(100 * (1 - ol1 / cl1)):.1f}% {'lower' if ol1 <= cl1 else 'higher'}) PSNR {opsnr:.2f} dB "
                 f"({opsnr - cpsnr:+.2f})")
    if all("perfect" in r.scores for r in rows):
        tl1, tpsnr = (float(np.mean([r.scores["perfect"][i] for r in rows])) for i in (0, 1))
        line += (f"; a perfect refiner (the true view inside the rendered mask, the coarse one outside) "
                 f"L1 {tl1:.4f} ({tl1 / cl1:.3f} of coarse) PSNR {tpsnr:.2f} dB ({tpsnr - cpsnr:+.2f})")
    return line


def report_accessories(rows: list[ViewScores], data: Path) -> None:
    """For a folder made with ``refu-synth --accessories``: the fidelity of the views of the subjects with
    each set of accessories (their ``meta.json``), e.g. with a backpack and without."""
    groups: dict[str, list[ViewScores]] = {}
    for r in rows:
        meta_path = data / r.subject_id / "meta.json"
        meta = json.loads(meta_path.read_text()) if meta_path.is_file() else {}
        if "accessories" not in meta:
            return  # made without the option: nothing to split by
        key = "with " + " and ".join(meta["accessories"]) if meta["accessories"] else "without accessories"
        groups.setdefault(key, []).append(r)
    for key in sorted(groups):
        print(fidelity_line(groups[key], f"of subjects {key}"))


def report(rows: list[ViewScores], split: str) -> None:
    """Print the means over ``rows`` (module docstring): fidelity, front leak (the back only), faces."""
    target = rows[0].target
    print(fidelity_line(rows, f"of split {split!r}"))
    if target == "back":
        report_leak(rows)
    else:
        print("front leak: back view only")
    report_faces(rows)


def report_leak(rows: list[ViewScores]) -> None:
    """Print the means of the front leak and of leak / d over back-view ``rows``."""
    n = len(rows)
    spread = np.array([r.spread for r in rows])
    leaks = {k: np.array([r.leak[k] for r in rows]) for k in KINDS}
    print(f"front leak (L1 to the true back - L1 to the mirrored source, mean over {n} views; + = closer to the "
          f"front): coarse {np.nanmean(leaks['coarse']):+.4f}, refined {np.nanmean(leaks['refined']):+.4f}; "
          f"floor (the true back) {np.nanmean(leaks['truth']):+.4f}, ceiling (the mirrored source) "
          f"{np.nanmean(spread):+.4f}")
    print(f"front leak / d (-1 = the true back, +1 = the mirrored front): coarse "
          f"{np.nanmean(leaks['coarse'] / spread):+.3f}, refined {np.nanmean(leaks['refined'] / spread):+.3f}; "
          f"refined lower than coarse on {int((leaks['refined'] < leaks['coarse']).sum())} of {n} views")


def report_faces(rows: list[ViewScores]) -> None:
    """Print on how many source views and target views (coarse, refined, true) a face was found."""
    n, target = len(rows), rows[0].target
    if rows[0].faces is None:
        print("faces: not measured (mediapipe is not installed: pip install 'refu[photo]')")
        return
    for mode, where in (("image", "in the whole image"), ("head", "in the head box")):
        with_face = [r for r in rows if r.faces[mode]["source"] > 0]
        found = {k: sum(r.faces[mode][k] > 0 for r in rows) for k in KINDS}
        found_w = {k: sum(r.faces[mode][k] > 0 for r in with_face) for k in KINDS}
        print(f"faces (MediaPipe face detection, full-range model, {where}): source views with a face "
              f"{len(with_face)} of {n}; {target} views with a face: coarse {found['coarse']}, refined "
              f"{found['refined']}, truth {found['truth']} of {n}; among the {len(with_face)} whose source shows one: "
              f"coarse {found_w['coarse']}, refined {found_w['refined']}, truth {found_w['truth']}")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--ckpt", type=Path, required=True, help="checkpoint with initial and refine stages")
    p.add_argument("--data", type=Path, required=True, help="refu-layout folder of held-out subjects")
    p.add_argument("--split", default="test")
    p.add_argument("--views", type=int, default=4, help="source yaws per subject (evenly spaced from 0)")
    p.add_argument("--target", choices=TARGETS, default="back",
                   help="the view measured: the back (default) or a side view of the 4-view variant")
    p.add_argument("--sheet", type=Path, default=None, help="contact sheet (default runs/TARGET_view_sheet.png)")
    p.add_argument("--no-mirror-average", dest="mirror_average", action="store_false",
                   help="the refined view is the generator's single pass, as the paper (default: averaged with its "
                        "pass on the mirrored subject, as refu-recon; the single pass is then scored beside it)")
    args = p.parse_args()
    sheet_path = args.sheet or Path(f"runs/{args.target}_view_sheet.png")
    rows, sheet = [], []
    with ExitStack() as stack:
        try:
            detect = stack.enter_context(face_detector())
        except ImportError as e:
            print(f"faces: not measured ({e})")
            detect = None
        for v in back_views(args.ckpt, args.data, target=args.target, split=args.split, views=args.views,
                              mirror_average=args.mirror_average):
            r = measure(v, detect, target=args.target)
            rows.append(r)
            sheet.append(sheet_row(v))
            print(view_line(r), flush=True)
    if not rows:
        raise SystemExit(f"no source views in split {args.split!r} of {args.data}")
    report(rows, args.split)
    report_accessories(rows, args.data)
    save_sheet(sheet, sheet_path)
    columns = ("source | coarse | refined | ground truth" if args.target == "back" else
               f"source | coarse {args.target} | refined {args.target} | true {args.target}")
    print(f"sheet: {sheet_path} ({columns})")


if __name__ == "__main__":
    main()
