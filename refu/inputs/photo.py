"""The optional real-photo path: MediaPipe Pose for a person's mask, 2D keypoints and 3D landmarks.

Synthetic inputs on plain backgrounds need nothing of this (:mod:`refu.inputs.mask` segments them);
real photos on busy backgrounds do. MediaPipe is an optional extra (``pip install 'refu[photo]'``,
mediapipe 0.10.14: the last release that both ships the legacy ``solutions`` models and runs on
numpy 2) and is imported lazily inside the functions, so the core install never needs it.
:func:`detect_person` runs ``mediapipe.solutions.pose.Pose(static_image_mode=True,
model_complexity=1, enable_segmentation=True)`` (complexity 1 is the only model shipped in the wheel;
0 and 2 would be downloaded at run time, so it is forced) on a sequence of pictures and keeps the first
plausible person (:func:`implausible_person`): the full image; then the image padded on every side by
:data:`PAD_FRACTIONS` of its long side (border pixels replicated), because the detector misses a person who
fills the whole height of a small picture (the 256^2 renders: a person 90% of the picture tall, touching
its edges); then a crop around the plain-background mask of :func:`~refu.inputs.segmentation.
plain_background_segmentation` (when that mask is plausible) and a centred crop, because it also misses
people who fill little of a cluttered picture. Every detection must pass :func:`implausible_person` (both
shoulders in the picture, the torso within :data:`MAX_TORSO_TILT_DEG` of upright, legs in the picture seen, the
landmarks it sees on its own mask): MediaPipe alone also "finds" people in photographs of a motorcycle, a cat's
face or a coffee cup. Measured by ``benchmarks/bench_detect.py`` (the pipeline's automatic mask on the held-out
subjects' photo-like renders, 6 subjects x 6 yaws, 256^2, appearance seed 7; before = the full image and the two
crops, any detection taken): over the training HDRIs a person found in 35 -> 36 of 36 views, mask IoU median
0.962 -> 0.962 (mean 0.942 -> 0.947); over scikit-image's photographs 29 -> 29 of 36, median 0.959 -> 0.960, mean
0.817 -> 0.919 (before, 3 of the 29 "found" were another thing in the photo, IoU below 0.5; after, none); in 125
person-less photographs (5 whole scikit-image photos, 60 random 256^2 crops of each bank) a person called in
15 -> 2; the astronaut, the cameraman and the README's photograph found either way. With appearance seeds 8-10
(108 views per set): HDRIs 101 -> 108, median 0.951 -> 0.951; scikit-image 78 -> 88 (13 -> 0 of them another
thing), median 0.941 -> 0.945, mean 0.792 -> 0.921. ``detect_person`` took
0.27 -> 0.27 s per view (HDRIs), 0.33 -> 0.38 s (scikit-image) and 0.35 -> 0.47 s per person-less picture (more
pictures tried before giving up). The misses left are one subject over the immunohistochemistry slide (brown
skin on brown tissue) and one with raised arms over the coffee cup. Results are mapped back to the full image's
pixels (OpenCV convention: pixel (row i, column j) centred at (x, y) = (j, i)).
:func:`keypoint_targets` turns a detection into the body fit's :class:`~refu.inputs.body_fit.
KeypointTargets`: only the landmarks with a clear counterpart among the body model's COCO keypoints
(:data:`CORRESPONDENCES`: nose, eyes, ears, shoulders, elbows, wrists, hips, knees, ankles, heels, and the
foot tip as the big toe), weighted by MediaPipe's visibility (those below ``min_visibility`` dropped) times
a per-landmark weight (face and foot points count half: small, and the foot tip is only roughly a toe).
:func:`missing_parts` names the body parts (:data:`BODY_PARTS`) a detection shows no landmark of, which is how
a partial body (a half-body portrait) is noticed.
"""

from __future__ import annotations

import importlib.util
import re
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING

import numpy as np

from refu.inputs.segmentation import MIN_FOREGROUND_FRACTION, plain_background_segmentation

if TYPE_CHECKING:  # torch comes with the body fit; this module stays light to import
    from refu.inputs.body_fit import KeypointTargets

LANDMARK_NAMES = (
    "nose", "left_eye_inner", "left_eye", "left_eye_outer", "right_eye_inner", "right_eye", "right_eye_outer",
    "left_ear", "right_ear", "mouth_left", "mouth_right", "left_shoulder", "right_shoulder", "left_elbow",
    "right_elbow", "left_wrist", "right_wrist", "left_pinky", "right_pinky", "left_index", "right_index",
    "left_thumb", "right_thumb", "left_hip", "right_hip", "left_knee", "right_knee", "left_ankle",
    "right_ankle", "left_heel", "right_heel", "left_foot_index", "right_foot_index")
"""MediaPipe Pose's 33 landmarks in index order; left/right are the person's own."""
CORRESPONDENCES: tuple[tuple[str, str, float], ...] = (
    ("nose", "nose", 0.5), ("left_eye", "left_eye", 0.5), ("right_eye", "right_eye", 0.5),
    ("left_ear", "left_ear", 0.5), ("right_ear", "right_ear", 0.5),
    ("left_shoulder", "left_shoulder", 1.0), ("right_shoulder", "right_shoulder", 1.0),
    ("left_elbow", "left_elbow", 1.0), ("right_elbow", "right_elbow", 1.0),
    ("left_wrist", "left_wrist", 1.0), ("right_wrist", "right_wrist", 1.0),
    ("left_hip", "left_hip", 1.0), ("right_hip", "right_hip", 1.0),
    ("left_knee", "left_knee", 1.0), ("right_knee", "right_knee", 1.0),
    ("left_ankle", "left_ankle", 1.0), ("right_ankle", "right_ankle", 1.0),
    ("left_heel", "left_heel", 0.5), ("right_heel", "right_heel", 0.5),
    ("left_foot_index", "left_big_toe", 0.5), ("right_foot_index", "right_big_toe", 0.5))
"""(MediaPipe landmark, body-model keypoint, weight) pairs that correspond; MediaPipe's hands (pinky,
index, thumb), inner/outer eye corners and mouth corners have no counterpart and are not used."""
INSTALL_HINT = ("install the photo extra: pip install 'refu[photo]' (mediapipe==0.10.14; it installs "
                "opencv-contrib-python, which replaces opencv-python-headless's cv2 module)")
BODY_PARTS: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("head", ("nose", "left_eye", "right_eye", "left_ear", "right_ear")),
    ("shoulders", ("left_shoulder", "right_shoulder")),
    ("hips", ("left_hip", "right_hip")),
    ("knees", ("left_knee", "right_knee")),
    ("feet", ("left_ankle", "right_ankle", "left_heel", "right_heel", "left_foot_index", "right_foot_index")))
"""The parts a whole body shows, each with the landmarks that show it (:func:`missing_parts`)."""
PAD_FRACTIONS: tuple[float, ...] = (0.25, 0.5)
"""Padded retries: each side grown by this fraction of the image's long side, border pixels replicated (on the 36
held-out skimage-background views of seed 7, unchecked, a constant grey border found 25 people, a replicated one
27). MediaPipe's landmarks gathered once per picture on 288 held-out 256^2 views (seeds 7-10, training and
skimage backgrounds), with the checks of :func:`implausible_person` and without the retry crops: the full image
alone found 209 people, with the 25% pass 253, with the 50% pass too 258; a mirrored pass after them added 1
person and 2 false ones among the 125 person-less photographs (0 before the padded passes, 1 after them)."""
MAX_TORSO_TILT_DEG = 40.0
"""A person's torso (hip midpoint to shoulder midpoint) leans at most this far from the picture's up direction.
Renders of standing people: 98% within 14 degrees; scikit-image's cameraman (leaning) 19-29; false people found in
photographs: half beyond 80 (a motorcycle's tank read as a lying torso). A detection whose body is clearly seen may
lean further (:data:`LEANING_TILT_DEG`)."""
LEANING_TILT_DEG = 65.0
"""The torso may lean this far from up when the mean visibility of the body's 12 limb and torso landmarks (shoulders,
elbows, wrists, hips, knees, ankles) is at least :data:`LEANING_MIN_VISIBILITY`. Real people bend further than
renders do: in Pose2Sim's four-camera demo (``benchmarks/bench_real_multiview.py``; a man side-bending on a force
plate, 10 frames x 4 cameras) 13 of 40 crops lean 40-63 degrees, each with mean visibility 0.88-0.99, and 40 degrees
refused 12 of them as nobody; the false people among ``benchmarks/bench_detect.py``'s 125 person-less pictures that
lean 40-75 degrees had mean visibility 0.62-0.81. Both sets chose these values; there is no third to confirm them."""
LEANING_MIN_VISIBILITY = 0.85
"""See :data:`LEANING_TILT_DEG`."""
BODY_LANDMARKS = ("left_shoulder", "right_shoulder", "left_elbow", "right_elbow", "left_wrist", "right_wrist",
                  "left_hip", "right_hip", "left_knee", "right_knee", "left_ankle", "right_ankle")
"""The landmarks whose mean visibility lets a torso lean up to :data:`LEANING_TILT_DEG`."""
SEEN_VISIBILITY = 0.5
"""A landmark is *seen* when its visibility is at least this and it lies inside the picture."""
MIN_SEEN_ON_MASK = 0.8
"""At least this share of the seen landmarks lies on MediaPipe's own person mask (dilated by 2 px): on renders the
worst real detection had 0.58 and 98% had 0.85 or more; detections whose skeleton floats beside its mask were
false ones or a mask on the wrong thing."""
PART_VISIBILITY = 0.5
"""A landmark shows its part when MediaPipe's visibility is at least this and it lies inside the image. On the
bundled samples (whole bodies on white) every part had a landmark at 0.83 or more; on scikit-image's astronaut
(a half-body portrait) the hips scored 0.22 and the knees and feet lay below the picture."""


@dataclass(frozen=True, eq=False)
class PoseResult:
    """One detector pass on one (h, w) image, in the detector's own conventions."""

    landmarks: np.ndarray
    """(33, 4) x, y normalised to [0, 1] by the image width/height (0 = left/top edge), z, visibility."""
    world_landmarks: np.ndarray
    """(33, 3) metres, MediaPipe's world frame (origin between the hips, x image-right, y image-down,
    z away from the camera)."""
    mask: np.ndarray
    """(h, w) float32 person probability in [0, 1]."""


@dataclass(frozen=True, eq=False)
class PhotoPerson:
    """The person MediaPipe found in a photo, in the full image's pixels."""

    mask: np.ndarray
    """(H, W) float32 soft person mask in [0, 1] (0 outside the crop when found on a crop)."""
    keypoints: np.ndarray
    """(33, 2) float64 pixel coordinates (x right, y down) of :data:`LANDMARK_NAMES`."""
    visibility: np.ndarray
    """(33,) float64 in [0, 1], MediaPipe's visibility score per landmark."""
    world_landmarks: np.ndarray
    """(33, 3) float64 metres in MediaPipe's world frame (see :class:`PoseResult`; canonical body scale)."""
    crop: tuple[int, int, int, int] | None
    """(x0, y0, x1, y1) exclusive box, in the full image's pixels, of the picture the person was found on (a retry
    crop, or a padded picture reaching beyond the image), None for the full image."""
    note: str
    """How it was found (full image, padded, or which retry crop; detections refused on the way)."""

    @property
    def world_landmarks_ours(self) -> np.ndarray:
        """(33, 3) world landmarks turned into refu's axes (+Y up, facing +Z towards the camera, +X the
        person's left), still metres and hip-centred: ``(x, -y, -z)`` of MediaPipe's."""
        return self.world_landmarks * np.array([1.0, -1.0, -1.0])


def keypoint_targets(person: PhotoPerson, *, to_uv: Callable[[np.ndarray], np.ndarray],
                     min_visibility: float = 0.3, world: bool = True) -> KeypointTargets:
    """The body fit's targets from ``person``: the :data:`CORRESPONDENCES` landmarks' pixels mapped by
    ``to_uv`` (``(N, 2)`` pixels of the image MediaPipe ran on -> ``(N, 2)`` normalised image coordinates
    of the fit camera, e.g. through the framing), weight = visibility x the correspondence weight (0 below
    ``min_visibility``), and with ``world`` the 3D landmarks in our axes (:attr:`PhotoPerson.
    world_landmarks_ours`)."""
    from refu.inputs.body_fit import KeypointTargets

    if not 0.0 <= min_visibility <= 1.0:
        raise ValueError(f"min_visibility must lie in [0, 1], got {min_visibility!r}")
    rows = [LANDMARK_NAMES.index(ours) for ours, _, _ in CORRESPONDENCES]
    uv = np.asarray(to_uv(person.keypoints[rows]), dtype=np.float64)
    if uv.shape != (len(rows), 2):
        raise ValueError(f"to_uv must map ({len(rows)}, 2) pixels to ({len(rows)}, 2), got {uv.shape}")
    visibility = person.visibility[rows]
    weight = np.where(visibility >= min_visibility, visibility, 0.0) * np.array([w for _, _, w in CORRESPONDENCES])
    return KeypointTargets(names=tuple(theirs for _, theirs, _ in CORRESPONDENCES), uv=uv, weight=weight,
                           world=person.world_landmarks_ours[rows] if world else None,
                           source=f"MediaPipe Pose ({person.note})")


def missing_parts(person: PhotoPerson, *, min_visibility: float = PART_VISIBILITY) -> tuple[str, ...]:
    """The :data:`BODY_PARTS` of which MediaPipe sees no landmark in ``person``'s image (visibility at least
    ``min_visibility`` and inside the picture; MediaPipe also places landmarks beyond the image's edges, with low
    visibility): empty for a whole body, e.g. ``("knees", "feet")`` for a half-body portrait."""
    h, w = person.mask.shape
    x, y = person.keypoints[:, 0], person.keypoints[:, 1]
    seen = (person.visibility >= min_visibility) & (x >= -0.5) & (x < w - 0.5) & (y >= -0.5) & (y < h - 0.5)
    return tuple(part for part, names in BODY_PARTS if not any(seen[LANDMARK_NAMES.index(n)] for n in names))


def partial_body_note(missing: tuple[str, ...]) -> str:
    """The note for a partial body (``missing``: :func:`missing_parts`, not empty): what is missing and what it
    does to the reconstruction."""
    return (f"partial body: MediaPipe sees no {_listed(missing)} in the image; ReFu is trained on whole bodies, so "
            "the framing scales what is visible to a whole body's height and the body prior and the meshes guess "
            "the rest: expect a distorted reconstruction (a picture of the whole person gives a better one)")


def _listed(words: tuple[str, ...]) -> str:
    return words[0] if len(words) == 1 else f"{', '.join(words[:-1])} or {words[-1]}"


def implausible_person(person: PhotoPerson) -> str | None:
    """Why ``person`` is not a plausible detection of a person (None when it is): both shoulders must lie inside the
    picture, the torso (hip midpoint to shoulder midpoint, in pixels) must lean at most :data:`MAX_TORSO_TILT_DEG`
    from up (:data:`LEANING_TILT_DEG` when its body is clearly seen), a hip and a knee must be seen
    (:data:`SEEN_VISIBILITY`) unless both lie outside the picture (a half-body portrait's legs lie below it; a
    motorcycle's mirror read as a head and shoulders has its "knees" in the picture, unseen), and at least
    :data:`MIN_SEEN_ON_MASK` of the seen landmarks must lie on the person mask dilated by 2 px. The hip and knee
    rule refused 21 of 1847 single-pass detections of people in the held-out renders (each then found on another
    picture) and 7 of the 18 in person-less photographs that passed the other rules; in ``bench_detect.py`` it left
    the found counts and the false persons as they were and raised the mask IoU on the training backgrounds (median
    0.956 to 0.962: a full-image detection with the legs unseen gave way to a padded one with a better mask)."""
    import cv2

    h, w = person.mask.shape
    x, y = person.keypoints[:, 0], person.keypoints[:, 1]
    inside = (x >= -0.5) & (x < w - 0.5) & (y >= -0.5) & (y < h - 0.5)
    shoulders = [LANDMARK_NAMES.index("left_shoulder"), LANDMARK_NAMES.index("right_shoulder")]
    hips = [LANDMARK_NAMES.index("left_hip"), LANDMARK_NAMES.index("right_hip")]
    if not inside[shoulders].all():
        return "a shoulder lies outside the picture"
    axis = person.keypoints[shoulders].mean(axis=0) - person.keypoints[hips].mean(axis=0)
    if not np.hypot(*axis) > 0.0:
        return "no torso (shoulders and hips at one point)"
    tilt = float(np.degrees(np.arctan2(abs(axis[0]), -axis[1])))
    body_seen = float(person.visibility[[LANDMARK_NAMES.index(n) for n in BODY_LANDMARKS]].mean())
    if tilt > (LEANING_TILT_DEG if body_seen >= LEANING_MIN_VISIBILITY else MAX_TORSO_TILT_DEG):
        return f"torso {tilt:.0f} deg from upright"
    seen = inside & (person.visibility >= SEEN_VISIBILITY)
    if not seen.any():
        return "no landmark seen"
    for part in ("hip", "knee"):
        pair = [LANDMARK_NAMES.index(f"left_{part}"), LANDMARK_NAMES.index(f"right_{part}")]
        if inside[pair].all() and not seen[pair].any():
            return f"both {part}s lie in the picture unseen"
    on = cv2.dilate((person.mask > 0.5).astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
    cols = np.clip(np.round(x[seen]).astype(int), 0, w - 1)
    rows = np.clip(np.round(y[seen]).astype(int), 0, h - 1)
    share = float(on[rows, cols].mean())
    if share < MIN_SEEN_ON_MASK:
        return f"{share:.0%} of the seen landmarks on its mask"
    return None


def mediapipe_available() -> bool:
    """Whether the ``mediapipe`` package can be imported here (it is not imported to find out)."""
    return importlib.util.find_spec("mediapipe") is not None


def detect_person(rgb: np.ndarray, *, retry_on_crop: bool = True,
                  runner: Callable[[np.ndarray], PoseResult | None] | None = None,
                  pads: tuple[float, ...] = PAD_FRACTIONS, check: bool = True) -> PhotoPerson | None:
    """Find one person in ``rgb (H, W, 3)`` (uint8, or float sRGB in [0, 1]); None when there is none.

    The first plausible detection (``check``: :func:`implausible_person`; else the first detection) on the full
    image, else (``retry_on_crop``) on the image padded by each of ``pads`` (fractions of the long side added on
    every side), on the plain-background mask's box (grown by 15%) and on a centred crop (middle half of the
    width, 90% of the height). ``pads=(), check=False`` is the detection before issue 15's padded passes and
    checks (``benchmarks/bench_detect.py`` compares them). ``runner``: the detector, ``uint8 (h, w, 3) RGB ->
    PoseResult | None``; default MediaPipe Pose (raises ImportError with the install command when mediapipe is
    missing)."""
    if any(not 0.0 < f <= 2.0 for f in pads):
        raise ValueError(f"pads must be fractions in (0, 2], got {pads!r}")
    image = _as_uint8(rgb)
    if runner is not None:
        return _detect(image, runner, _attempts(image, retry_on_crop, pads), check)
    with mediapipe_pose() as run:
        return _detect(image, run, _attempts(image, retry_on_crop, pads), check)


@contextmanager
def mediapipe_pose() -> Iterator[Callable[[np.ndarray], PoseResult | None]]:
    """Context manager yielding a MediaPipe Pose runner (static images, model complexity 1, with
    segmentation), closed on exit; raises ImportError with the install command without mediapipe. While it is
    open, MediaPipe's own status lines are kept off the terminal (:func:`_mediapipe_chatter_dropped`)."""
    with _mediapipe_chatter_dropped():
        try:
            import mediapipe as mp
        except ImportError as e:
            raise ImportError(f"the real-photo path needs mediapipe: {INSTALL_HINT}") from e
        solutions = getattr(mp, "solutions", None)
        if solutions is None or not hasattr(solutions, "pose"):
            version = getattr(mp, "__version__", "?")
            raise ImportError(f"mediapipe {version} ships no legacy 'solutions' pose model; {INSTALL_HINT}")
        pose = solutions.pose.Pose(static_image_mode=True, model_complexity=1, enable_segmentation=True)

        def run(image: np.ndarray) -> PoseResult | None:
            result = pose.process(image)
            if result.pose_landmarks is None:
                return None
            lm = np.array([[p.x, p.y, p.z, p.visibility] for p in result.pose_landmarks.landmark], dtype=np.float64)
            world = np.array([[p.x, p.y, p.z] for p in result.pose_world_landmarks.landmark], dtype=np.float64)
            h, w = image.shape[:2]
            mask = np.zeros((h, w), np.float32) if result.segmentation_mask is None else \
                np.asarray(result.segmentation_mask, dtype=np.float32)
            return PoseResult(landmarks=lm, world_landmarks=world, mask=mask)

        try:
            yield run
        finally:
            pose.close()


_CHATTER = re.compile(r"^(INFO: Created TensorFlow Lite|WARNING: All log messages before absl::InitializeLog|"
                      r"[IW]\d{4} .*\.cc:\d+\] )")
"""MediaPipe's native status lines (TFLite's delegate, absl's info and warnings); its errors (E, F) pass."""


@contextmanager
def _mediapipe_chatter_dropped() -> Iterator[None]:
    """Drop MediaPipe's status lines (:data:`_CHATTER`) and protobuf's deprecation warning, which would surround
    refu's own messages (a refusal is one line): its C++ side writes them to file descriptor 2 directly, so that
    descriptor goes to a temporary file while MediaPipe runs and every other line is passed on afterwards (a
    traceback or another thread's output is delayed, not lost). Only on the main thread (refu-recon): the
    descriptor is the process's, and two threads swapping it at once (the viewer's workers) could leave it
    pointing at a closed temporary file; elsewhere the lines stay."""
    import os
    import sys
    import tempfile
    import threading
    import warnings

    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=r"SymbolDatabase\.GetPrototype\(\) is deprecated")
        try:
            fd = sys.stderr.fileno() if threading.current_thread() is threading.main_thread() else None
        except (AttributeError, OSError, ValueError):  # no descriptor behind sys.stderr: nothing to redirect
            fd = None
        if fd is None:
            yield
            return
        sys.stderr.flush()
        saved = os.dup(fd)
        with tempfile.TemporaryFile() as captured:
            os.dup2(captured.fileno(), fd)
            try:
                yield
            finally:
                sys.stderr.flush()
                os.dup2(saved, fd)
                os.close(saved)
                captured.seek(0)
                lines = captured.read().decode(errors="replace").splitlines(keepends=True)
                kept = "".join(line for line in lines if not _CHATTER.match(line))
                if kept:
                    sys.stderr.write(kept)
                    sys.stderr.flush()


# -------------------------------------------------------------------------------------- helpers
def _detect(image: np.ndarray, run: Callable[[np.ndarray], PoseResult | None],
            attempts: Iterator[tuple[tuple[int, int, int, int], str]], check: bool) -> PhotoPerson | None:
    """The first (``check``: plausible) person over the ``attempts`` (:func:`_attempts`), its note naming the
    detections refused."""
    H, W = image.shape[:2]
    refused: list[str] = []
    for box, why in attempts:
        found = run(_picture(image, box))
        if found is None:
            continue
        full = box == (0, 0, W, H)
        person = _to_person(found, box, (H, W), crop=None if full else box, note="")
        reason = implausible_person(person) if check else None
        if reason is not None:
            refused.append(f"{why}: {reason}")
            continue
        note = "found on the full image" if full else f"no person on the full image; found on {why}"
        if refused:
            note += f" (refused as implausible: {'; '.join(refused)})"
        return replace(person, note=note)
    return None


def _attempts(image: np.ndarray, retry: bool,
              pads: tuple[float, ...]) -> Iterator[tuple[tuple[int, int, int, int], str]]:
    """The pictures to look at, in order, as full-image boxes (x0, y0, x1, y1; beyond the image = padding) with
    what they are: the full image, then (``retry``) the image padded by each of ``pads`` and :func:`_retry_crops`
    (computed only when reached)."""
    H, W = image.shape[:2]
    yield (0, 0, W, H), "the full image"
    if not retry:
        return
    for fraction in pads:
        p = max(1, round(fraction * max(H, W)))
        yield (-p, -p, W + p, H + p), f"the image padded by {fraction:.0%} (replicated border)"
    for (x0, y0, x1, y1), why in _retry_crops(image):
        yield (x0, y0, x1, y1), f"a retry crop ({why}) {x0},{y0}-{x1},{y1}"


def _picture(image: np.ndarray, box: tuple[int, int, int, int]) -> np.ndarray:
    """The (y1 - y0, x1 - x0, 3) picture of ``box``: a crop of ``image``, its border replicated beyond it."""
    import cv2

    H, W = image.shape[:2]
    x0, y0, x1, y1 = box
    cut = image[max(0, y0):min(H, y1), max(0, x0):min(W, x1)]
    pads = (max(0, -y0), max(0, y1 - H), max(0, -x0), max(0, x1 - W))
    if any(pads):
        cut = cv2.copyMakeBorder(cut, *pads, cv2.BORDER_REPLICATE)
    return np.ascontiguousarray(cut)


def _retry_crops(image: np.ndarray) -> list[tuple[tuple[int, int, int, int], str]]:
    """Crops to retry on, in order: the plain-background mask's box grown by 15%, a centred crop."""
    H, W = image.shape[:2]
    crops = []
    seg = plain_background_segmentation(image.astype(np.float32) / 255.0)
    fraction = float(seg.mask.mean())
    if MIN_FOREGROUND_FRACTION <= fraction <= 0.8:
        ys, xs = np.nonzero(seg.mask > 0.5)
        gx, gy = 0.15 * (xs.max() + 1 - xs.min()), 0.15 * (ys.max() + 1 - ys.min())
        box = (max(0, int(xs.min() - gx)), max(0, int(ys.min() - gy)),
               min(W, int(np.ceil(xs.max() + 1 + gx))), min(H, int(np.ceil(ys.max() + 1 + gy))))
        if (box[2] - box[0]) * (box[3] - box[1]) < 0.9 * W * H:
            crops.append((box, "plain-background mask box"))
    crops.append(((W // 4, round(0.05 * H), W - W // 4, H - round(0.05 * H)), "centred crop"))
    return crops


def _to_person(found: PoseResult, box: tuple[int, int, int, int], size: tuple[int, int], *,
               crop: tuple[int, int, int, int] | None, note: str) -> PhotoPerson:
    """Detector output on the picture of ``box`` (a crop, or padded beyond the image) -> full-image pixels
    (OpenCV pixel-centre convention)."""
    x0, y0, x1, y1 = box
    lm = np.asarray(found.landmarks, dtype=np.float64)
    if lm.shape != (33, 4) or np.asarray(found.world_landmarks).shape != (33, 3):
        raise ValueError(f"detector returned landmarks {lm.shape} / {np.asarray(found.world_landmarks).shape}, "
                         "expected (33, 4) / (33, 3)")
    keypoints = np.stack([x0 + lm[:, 0] * (x1 - x0) - 0.5, y0 + lm[:, 1] * (y1 - y0) - 0.5], axis=1)
    mask = np.zeros(size, np.float32)
    crop_mask = np.asarray(found.mask, dtype=np.float32)
    if crop_mask.shape != (y1 - y0, x1 - x0):
        raise ValueError(f"detector mask is {crop_mask.shape}, expected {(y1 - y0, x1 - x0)}")
    H, W = size
    ya, yb, xa, xb = max(0, y0), min(H, y1), max(0, x0), min(W, x1)  # the part of the box inside the image
    mask[ya:yb, xa:xb] = np.clip(crop_mask[ya - y0:yb - y0, xa - x0:xb - x0], 0.0, 1.0)
    return PhotoPerson(mask=mask, keypoints=keypoints, visibility=np.clip(lm[:, 3], 0.0, 1.0),
                       world_landmarks=np.asarray(found.world_landmarks, dtype=np.float64), crop=crop, note=note)


def _as_uint8(rgb: np.ndarray) -> np.ndarray:
    if not isinstance(rgb, np.ndarray) or rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ValueError(f"rgb must be an (H, W, 3) array, got {getattr(rgb, 'shape', type(rgb).__name__)}")
    if rgb.dtype == np.uint8:
        return np.ascontiguousarray(rgb)
    if rgb.dtype.kind != "f":
        raise ValueError(f"rgb must be uint8 or float in [0, 1], got {rgb.dtype}")
    if not np.isfinite(rgb).all():
        raise ValueError("rgb contains NaN or inf")
    return np.ascontiguousarray(np.round(np.clip(rgb, 0.0, 1.0) * 255.0).astype(np.uint8))
