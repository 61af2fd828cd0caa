"""The person's foreground mask: from a mask the user gives, the image's alpha, or an automatic segmentation.

:func:`foreground_mask` tries, in order (``method="auto"``): an explicit mask (a file in any format
:func:`~refu.inputs.image.load_image` takes, its bytes, or an array; white / luminance > 0.5 is the
person, or its alpha channel when it has transparency), then the image's own alpha channel when it is
not fully opaque, then :func:`~refu.inputs.segmentation.segment_person`, which needs no downloaded weights:

* the colour models of :mod:`refu.inputs.segmentation`: ``plain`` (a smooth background colour field
  fitted to the border) and ``grabcut`` (see there for the rules and measured IoU).

With the ``photo`` extra installed (the README's set-up command installs it), ``segmentation`` picks between
these colour models and MediaPipe Pose (:mod:`refu.inputs.photo`, with its padded and cropped retries and its
plausibility check of every detection), which also says whether there is a person at all: ``"colour"`` never
uses MediaPipe; ``"mediapipe"`` makes the mask with it; ``"auto"`` (the pipeline's default) runs MediaPipe on
every image it segments and **refuses** one in which MediaPipe finds nobody (a :class:`NoPersonError` that says
to give ``--mask``: a photo of a cat used to be reconstructed as a person), then keeps the colour model's mask
when the border is a clean backdrop (plain, and at least :data:`CLEAN_BORDER_FIT` of it fits the smooth field:
the colour model measured 0.98-0.99 IoU there, MediaPipe 0.5-0.98 on the same renders) and MediaPipe's otherwise
(a real photo's border: the colour model measured 0.0-0.7 IoU on renders over photos, where MediaPipe, when it
finds the person, gives 0.8-0.96).
MediaPipe found all of 3 synthetic subjects x 4 yaws (0, 90, 180, 270) on white at 256^2 and at 64^2, the
bundled samples, and no one on scikit-image's cat, coffee and rocket photos. Without the extra, ``"auto"`` falls
back to the colour model, saying so in the note, with no check that the foreground is a person (the core
install has no person detector). MediaPipe's soft mask is thresholded at 0.5 and its specks (components under
2% of the largest) dropped; the :class:`MaskResult` keeps the person MediaPipe found (its landmarks feed the
body fit and the partial-body check of :func:`~refu.inputs.photo.missing_parts`).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import cv2
import numpy as np

from refu.inputs.image import InputError, LoadedImage, from_array, load_image
from refu.inputs.photo import INSTALL_HINT, detect_person, mediapipe_available, missing_parts, partial_body_note
from refu.inputs.segmentation import (MIN_FOREGROUND_FRACTION, Segmentation, Segmenter, grabcut_segmentation,
                                      keep_components, mask_iou, plain_background_segmentation, segment_person)

MaskMethod = Literal["auto", "file", "alpha", "segment"]
SegmentationChoice = Literal["auto", "mediapipe", "colour"]
SEGMENTATION_CHOICES: tuple[str, ...] = ("auto", "mediapipe", "colour")

CLEAN_BORDER_FIT = 0.95
"""``segmentation="auto"`` keeps the colour model when the border is plain and at least this fraction of it
fits the smooth background field (a backdrop, not a photo); a photo's sky and ground fit ~86%."""


class NoPersonError(InputError):
    """MediaPipe looked at an image that came with no mask and no transparency and found no person in it."""


@dataclass(frozen=True, eq=False)
class MaskResult:
    """The foreground mask of one image and where it came from."""

    mask: np.ndarray
    """(H, W) float32, 1 = person, 0 = background (the soft matte thresholded at 0.5)."""
    matte: np.ndarray
    """(H, W) float32 soft coverage in [0, 1] (alpha or a soft mask file; equals ``mask`` otherwise)."""
    source: str
    """``file``, ``array``, ``alpha`` or ``segmentation:plain`` / ``segmentation:grabcut``."""
    note: str
    """One sentence on what was done (resizing, thresholds, fallbacks) for logs and the viewer."""
    background: tuple[float, float, float] | None = None
    """sRGB background colour estimated by the segmentation (median of the border), else None."""
    person: Any = None
    """The :class:`refu.inputs.photo.PhotoPerson` MediaPipe found when it segmented the image (its keypoints
    feed the body fit), else None."""
    mediapipe_tried: bool = False
    """Whether MediaPipe was run for this mask (found someone or not)."""

    @property
    def fraction(self) -> float:
        """Fraction of the image's pixels in the mask."""
        return float(self.mask.mean())


# ---------------------------------------------------------------------------------- entry point
def foreground_mask(image: LoadedImage, *, mask: str | Path | bytes | np.ndarray | None = None,
                    method: MaskMethod = "auto", segmenter: Segmenter = "auto",
                    segmentation: SegmentationChoice = "colour",
                    min_fraction: float = MIN_FOREGROUND_FRACTION) -> MaskResult:
    """The person's mask for ``image`` (same (H, W) as ``image.rgb``).

    ``mask``: an explicit mask (path, bytes or (H', W') / (H', W', C) array; resized when its aspect
    matches the image's). ``method``: ``auto`` (explicit mask, else alpha, else segmentation), or force
    one of ``file`` / ``alpha`` / ``segment``. ``segmenter``: which colour model (see module doc).
    ``segmentation``: ``colour``, ``mediapipe`` or ``auto`` (see module doc; the default keeps MediaPipe out).
    Raises :class:`InputError` for a missing, empty (< ``min_fraction``), fully transparent or
    mis-shaped mask, and :class:`NoPersonError` when MediaPipe ran (``auto`` or ``mediapipe``) and found nobody."""
    if not isinstance(image, LoadedImage):
        raise TypeError(f"image must be a LoadedImage (see refu.inputs.load_image), got {type(image).__name__}")
    if method not in ("auto", "file", "alpha", "segment"):
        raise ValueError(f"method must be 'auto', 'file', 'alpha' or 'segment', got {method!r}")
    if segmentation not in SEGMENTATION_CHOICES:
        raise ValueError(f"segmentation must be one of {SEGMENTATION_CHOICES}, got {segmentation!r}")
    name = image.source
    if method == "file" or (method == "auto" and mask is not None):
        if mask is None:
            raise InputError(f"{name}: method='file' needs a mask (--mask)")
        result = _explicit_mask(mask, image.size)
    elif method == "alpha" or (method == "auto" and image.alpha is not None and image.has_transparency):
        result = _alpha_mask(image)
    else:
        result = _segment(image, segmenter, segmentation, min_fraction)
    if result.fraction < min_fraction:
        raise InputError(
            f"no person found in the image {name}: the mask from {result.source} covers {result.fraction:.2%} of "
            f"the image, less than {min_fraction:.1%} ({result.note}). Supply a mask with --mask (white = person, "
            "same aspect as the image) or an RGBA image whose background is transparent.")
    return result


def _segment(image: LoadedImage, segmenter: Segmenter, segmentation: SegmentationChoice,
             min_fraction: float) -> MaskResult:
    """The automatic branch of :func:`foreground_mask`: MediaPipe and/or a colour model (module doc)."""
    rgb = image.composited()
    if segmentation == "colour":
        seg = segment_person(rgb, segmenter=segmenter)
        return MaskResult(mask=seg.mask, matte=seg.mask, source=f"segmentation:{seg.method}", note=seg.note,
                          background=seg.background)
    if not mediapipe_available():
        if segmentation == "mediapipe":
            raise InputError(f"{image.source}: segmentation='mediapipe' needs MediaPipe: {INSTALL_HINT}")
        seg = segment_person(rgb, segmenter=segmenter)
        return MaskResult(mask=seg.mask, matte=seg.mask, source=f"segmentation:{seg.method}",
                          note="MediaPipe not installed (photo extra): colour model, and no check that the "
                          f"foreground is a person; {seg.note}", background=seg.background)
    person = detect_person(rgb)
    if person is None:
        raise NoPersonError(
            f"no person found in {image.source}: MediaPipe found nobody in it (full image, padded and cropped "
            "retries). Give the person's mask with --mask (white = person, same aspect as the image) or an RGBA "
            "image whose background is transparent; --segmentation colour reconstructs the colour model's foreground "
            "anyway")
    colour = None
    if segmentation == "auto":
        colour = segment_person(rgb, segmenter=segmenter)
        if colour.plain_border and colour.border_fit >= CLEAN_BORDER_FIT:
            return MaskResult(mask=colour.mask, matte=colour.mask, source=f"segmentation:{colour.method}",
                              note=f"clean plain backdrop, colour model kept; MediaPipe's person check: "
                              f"{person.note}; {colour.note}", background=colour.background, person=person,
                              mediapipe_tried=True)
    fg = keep_components((person.mask > 0.5).astype(np.uint8)).astype(np.float32)
    if fg.mean() >= min_fraction or colour is None:  # "mediapipe": too small a mask is foreground_mask's error
        return MaskResult(mask=fg, matte=np.clip(person.mask, 0.0, 1.0) * fg, source="segmentation:mediapipe",
                          note=f"MediaPipe Pose segmentation (model complexity 1), {person.note}", person=person,
                          mediapipe_tried=True)
    # MediaPipe placed the landmarks but its mask is (nearly) empty: the person is there, the colour model cuts.
    return MaskResult(mask=colour.mask, matte=colour.mask, source=f"segmentation:{colour.method}",
                      note=f"MediaPipe found the person ({person.note}) but its mask covers {fg.mean():.2%} of the "
                      f"image, colour model; {colour.note}", background=colour.background, person=person,
                      mediapipe_tried=True)


def partial_body(found: MaskResult, *, edge_fraction: float = 0.02) -> str | None:
    """A note when ``found``'s person looks cut off, else None: from MediaPipe's landmarks when it looked
    (:func:`~refu.inputs.photo.missing_parts`), otherwise (a mask or alpha given, the colour model, no photo
    extra) when the mask covers more than ``edge_fraction`` of the image's top or bottom row."""
    if found.person is not None:
        missing = missing_parts(found.person)
        return partial_body_note(missing) if missing else None
    edges = [name for name, row in (("top", found.mask[0]), ("bottom", found.mask[-1])) if row.mean() > edge_fraction]
    if not edges:
        return None
    return (f"partial body?: the mask runs off the image's {' and '.join(edges)} edge, so the person may be cut off "
            "there; ReFu is trained on whole bodies: a cut-off one is stretched to a whole body's height and comes "
            "out distorted")


def _alpha_mask(image: LoadedImage) -> MaskResult:
    name = image.source
    if image.alpha is None:
        raise InputError(f"{name}: method='alpha' but the image has no alpha channel ({image.layout})")
    if not image.has_transparency:
        raise InputError(f"{name}: method='alpha' but its alpha channel is fully opaque, so it does not "
                         "separate the person; use --mask or automatic segmentation")
    if float(image.alpha.max()) < 0.5 / 255.0:
        raise InputError(f"{name}: the image is fully transparent (alpha is 0 everywhere), so there is no person "
                         "to see; export it with the person opaque and the background transparent, or give an "
                         "opaque image (with --mask if its background is not plain)")
    matte = image.alpha
    return MaskResult(mask=(matte > 0.5).astype(np.float32), matte=matte, source="alpha",
                      note=f"alpha channel of the {image.layout} image, thresholded at 0.5")


def _explicit_mask(mask, size: tuple[int, int]) -> MaskResult:
    if isinstance(mask, np.ndarray):
        source, name = "array", "mask array"
        arr = mask.astype(np.uint8) * 255 if mask.dtype == bool else mask
        loaded = from_array(arr, name=name, max_side=max(arr.shape[:2] or (1,)))  # no downscaling
    else:
        source = "file"
        name = "<mask bytes>" if isinstance(mask, (bytes, bytearray, memoryview)) else f"mask {mask}"
        loaded = load_image(mask, name=name)
    if loaded.has_transparency:
        matte, how = loaded.alpha, "its alpha channel"
    else:
        r, g, b = loaded.rgb[..., 0], loaded.rgb[..., 1], loaded.rgb[..., 2]
        matte, how = (0.2126 * r + 0.7152 * g + 0.0722 * b).astype(np.float32), "luminance"
    note = f"{name}: {how} > 0.5"
    h, w = matte.shape
    H, W = size
    if (h, w) != (H, W):
        if abs(h * W / w - H) > max(1.0, 0.01 * H):
            raise InputError(f"{name} is {w}x{h} but the image is {W}x{H}: the aspect ratios differ, so the mask "
                             "cannot belong to this image; give a mask of the same size (or same aspect)")
        interpolation = cv2.INTER_AREA if h > H else cv2.INTER_LINEAR
        matte = cv2.resize(matte, (W, H), interpolation=interpolation)
        note += f", resized from {w}x{h} to {W}x{H}"
    matte = np.clip(matte, 0.0, 1.0).astype(np.float32)
    return MaskResult(mask=(matte > 0.5).astype(np.float32), matte=matte, source=source, note=note)


__all__ = ["CLEAN_BORDER_FIT", "MIN_FOREGROUND_FRACTION", "SEGMENTATION_CHOICES", "MaskResult", "NoPersonError",
           "Segmentation", "foreground_mask", "partial_body", "grabcut_segmentation", "mask_iou", "plain_background_segmentation", "segment_person"]
