"""The body fit drawn over the framed source image (the panel's "Body fit" picture) and its energy table.

Each body (the one the reconstruction used, the estimator's before the fit, the hand-edited one not yet
re-run) is projected with the source camera (``rec.inputs.camera``, :meth:`refu.cameras.Camera.project`) and
drawn as its silhouette outline (the projected triangles filled, then the filled region's contour) and its
COCO skeleton (the body model's keypoints joined by :data:`SKELETON`); MediaPipe's landmarks that joined the
fit (``rec.posed.keypoints``, already in the framed view's normalised coordinates) are rings, larger where
their weight is. Pure functions of numpy arrays and records: the app calls them on a worker thread.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from refu.body.model import BodyMesh
from refu.cameras import Camera

OVERLAY_COLOURS: dict[str, tuple[int, int, int]] = {
    "used": (40, 120, 255), "estimated": (230, 150, 30), "edited": (220, 40, 220), "landmarks": (230, 30, 30)}
"""RGB of each drawn thing (``estimated`` matches the scene's estimated body)."""
SKELETON: tuple[tuple[str, str], ...] = (
    ("left_shoulder", "right_shoulder"), ("left_hip", "right_hip"), ("left_shoulder", "left_hip"),
    ("right_shoulder", "right_hip"), ("left_shoulder", "left_elbow"), ("left_elbow", "left_wrist"),
    ("right_shoulder", "right_elbow"), ("right_elbow", "right_wrist"), ("left_hip", "left_knee"),
    ("left_knee", "left_ankle"), ("right_hip", "right_knee"), ("right_knee", "right_ankle"), ("nose", "left_eye"),
    ("nose", "right_eye"), ("left_eye", "left_ear"), ("right_eye", "right_ear"))
"""Keypoint pairs (``BodyMesh.keypoint_names``, COCO names) drawn as bones; pairs a body lacks are skipped."""
_SHIFT = 4  # OpenCV's fixed-point bits: sub-pixel positions for smooth lines


def to_pixels(uv: np.ndarray, size: int) -> np.ndarray:
    """Normalised image coordinates ``(N, 2)`` ([-1, 1], x right, y down, pixel centres at
    ``-1 + (2 i + 1) / size``) -> pixel coordinates ``(N, 2)`` of a ``size``-square image."""
    return (np.asarray(uv, np.float64) + 1.0) * (0.5 * size) - 0.5


def silhouette(camera: Camera, body: BodyMesh, size: int) -> np.ndarray:
    """``(size, size)`` uint8 mask (255 on the body) of ``body`` seen by ``camera``: its projected triangles
    filled (triangles behind the camera are left out)."""
    import cv2

    uv, depth = camera.project(np.asarray(body.vertices, np.float64))
    px = np.round(to_pixels(uv, size) * (1 << _SHIFT)).astype(np.int64)
    faces = np.asarray(body.faces)
    keep = (depth[faces] > 0).all(1)
    tri = px[faces[keep]]
    # Far outside the image the int32 fixed point would overflow: such triangles are cut out, not clipped.
    inside = (np.abs(tri) < (1 << 26)).all((1, 2))
    mask = np.zeros((size, size), np.uint8)
    # One triangle per call: fillPoly given many polygons fills by parity, so where two triangles overlap
    # it would punch a hole (~45 ms for Anny's 27k triangles at 384^2).
    for t in tri[inside].astype(np.int32):
        cv2.fillConvexPoly(mask, t, 255, lineType=cv2.LINE_8, shift=_SHIFT)
    return mask


def draw_body(canvas: np.ndarray, camera: Camera, body: BodyMesh, colour: tuple[int, int, int], *,
              thickness: int = 2) -> None:
    """Draw ``body``'s silhouette outline and skeleton on ``canvas`` ``(S, S, 3)`` uint8 RGB, in place."""
    import cv2

    size = canvas.shape[0]
    contours, _ = cv2.findContours(silhouette(camera, body, size), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    cv2.drawContours(canvas, contours, -1, colour, thickness, lineType=cv2.LINE_AA)
    if len(body.keypoints) == 0:
        return
    uv, depth = camera.project(np.asarray(body.keypoints, np.float64))
    px = np.round(to_pixels(uv, size) * (1 << _SHIFT)).astype(np.int64)
    index = {name: i for i, name in enumerate(body.keypoint_names)}
    for a, b in SKELETON:
        if a in index and b in index and depth[index[a]] > 0 and depth[index[b]] > 0:
            cv2.line(canvas, tuple(int(v) for v in px[index[a]]), tuple(int(v) for v in px[index[b]]), colour,
                     thickness, lineType=cv2.LINE_AA, shift=_SHIFT)
    for i in {i for pair in SKELETON for n in pair if (i := index.get(n)) is not None}:
        cv2.circle(canvas, tuple(int(v) for v in px[i]), (thickness + 1) << _SHIFT, colour, -1,
                   lineType=cv2.LINE_AA, shift=_SHIFT)


def draw_landmarks(canvas: np.ndarray, uv: np.ndarray, weight: np.ndarray, colour: tuple[int, int, int]) -> int:
    """Rings at ``uv`` ``(K, 2)`` (normalised image coordinates) with radius growing with ``weight`` ``(K,)``
    (weight 0: not drawn), a white rim each; returns how many were drawn."""
    import cv2

    size = canvas.shape[0]
    px = np.round(to_pixels(uv, size) * (1 << _SHIFT)).astype(np.int64)
    w = np.asarray(weight, np.float64)
    top = max(float(w.max()) if len(w) else 0.0, 1e-9)
    drawn = 0
    for (x, y), wi in zip(px, w):
        if wi <= 0 or abs(x) > (size << (_SHIFT + 1)) or abs(y) > (size << (_SHIFT + 1)):
            continue
        # Rings, not discs: the body's own joints stay visible under them.
        radius = int(round((2.5 + 2.5 * wi / top) * (1 << _SHIFT)))
        cv2.circle(canvas, (int(x), int(y)), radius, (255, 255, 255), 4, cv2.LINE_AA, _SHIFT)
        cv2.circle(canvas, (int(x), int(y)), radius, colour, 2, cv2.LINE_AA, _SHIFT)
        drawn += 1
    return drawn


def fit_overlay(image: np.ndarray, camera: Camera, *, used: BodyMesh | None = None,
                estimated: BodyMesh | None = None, edited: BodyMesh | None = None, landmarks=None,
                size: int = 384) -> np.ndarray:
    """The fit over the framed source ``image`` ``(S, S, 3)`` uint8 RGB (seen by ``camera``), resized to
    ``size``: ``estimated`` under ``used`` under ``edited`` (each a posed ``BodyMesh`` or None), then
    ``landmarks`` (a ``refu.inputs.body_fit.KeypointTargets`` or None) as dots, and a legend of what is drawn.
    Returns ``(size, size, 3)`` uint8 RGB."""
    import cv2

    if image.ndim != 3 or image.shape[2] != 3 or image.shape[0] != image.shape[1]:
        raise ValueError(f"image must be (S, S, 3), got {image.shape}")
    # Dimmed towards white, so the coloured lines stand out on any photo.
    base = cv2.resize(np.ascontiguousarray(image), (size, size), interpolation=cv2.INTER_LINEAR)
    canvas = (0.6 * base.astype(np.float32) + 0.4 * 255).astype(np.uint8)
    legend = []
    for name, body in (("estimated", estimated), ("used", used), ("edited", edited)):
        if body is not None:
            draw_body(canvas, camera, body, OVERLAY_COLOURS[name])
            legend.append(name)
    if landmarks is not None and draw_landmarks(canvas, landmarks.uv, landmarks.weight, OVERLAY_COLOURS["landmarks"]):
        legend.append("landmarks")
    labels = {"used": "body used", "estimated": "before the fit", "edited": "edited (not re-run)",
              "landmarks": "MediaPipe landmarks"}
    y = 16
    for name in legend:
        cv2.putText(canvas, labels[name], (6, y), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 3, cv2.LINE_AA)
        cv2.putText(canvas, labels[name], (6, y), cv2.FONT_HERSHEY_SIMPLEX, 0.45, OVERLAY_COLOURS[name], 1,
                    cv2.LINE_AA)
        y += 17
    return canvas


ENERGY_TERMS = ("inside", "surface", "silhouette", "coverage", "keypoints", "bones", "pose_prior", "shape_prior",
                "placement_prior")
"""The body fit's terms in the table's order (``refu.inputs.body_fit``'s names)."""


def energy_markdown(energy: Mapping[str, float] | None) -> str:
    """A markdown table of the fit's energy terms (value, weight, weighted) and its total, from
    ``PosedBody.fit_energy``; without one, a line saying no fit ran."""
    if not energy:
        return "No body fit ran for this body (given, or edited and re-run without re-fitting)."
    from refu.inputs.body_fit import BodyFitWeights

    weights = BodyFitWeights()
    rows = ["| term | value | weight | weighted |", "|---|---:|---:|---:|"]
    for term in [*ENERGY_TERMS, *sorted(set(energy) - set(ENERGY_TERMS) - {"total"})]:
        if term in energy:
            w = getattr(weights, term, float("nan"))
            rows.append(f"| {term} | {energy[term]:.4g} | {w:g} | {w * energy[term]:.4g} |")
    if "total" in energy:
        rows.append(f"| **total** | | | **{energy['total']:.4g}** |")
    return "\n".join(rows)
