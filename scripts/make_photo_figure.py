"""The README's real-photograph figure (issue 15): the photo path run on a redistributable photograph, as a user
would run it, and what came out, drawn side by side.

    python scripts/make_photo_figure.py [--photo assets/photos/pose2sim_cam02_f000.jpg]
                                        [--ckpt assets/demo.safetensors] [--resolution 256] [--size 384]
                                        [--out docs/photo_demo.jpg]

Runs :class:`refu.pipeline.Reconstructor` with the checkpoint on the photograph with the default options (no
mask, no body: the default photo path of the ``photo`` extra, MediaPipe's person mask and landmarks, the body
estimated and fitted) and writes one JPEG of five panels, each ``--size`` pixels high:

1. the photograph with MediaPipe's 33 landmarks and its connections (red; landmarks under visibility 0.5 grey)
   and the outline of MediaPipe's person mask (yellow), in the photo's own pixels;
2. the viewer's "Body fit" picture (:func:`refu_viewer.overlay.fit_overlay`, the same drawing ``refu-view``
   shows) over the framed source view: the body used (blue silhouette outline and COCO skeleton), the body
   before the fit (orange), and the MediaPipe landmarks that joined the fit (red rings);
3.-5. the fused mesh seen by the source camera turned to yaw 0 (front), 90 (the person's left side) and 180
   (back), ray cast with :func:`refu_viewer.turntable.mesh_orbit` (the viewer's turntable export), its vertex
   colours times a headlight term ``0.35 + 0.65 * max(0, n . v)`` (``n`` the vertex normal, ``v`` the unit
   vector to the camera) so the geometry reads as well as the colour.

It prints the stage timings (``Reconstruction.timings``; the body stage is ``body``), the total, the notes
and what is missing, the mask's source and the fitted body's facing direction (yaw of its forward axis,
0 = towards the camera). Needs the ``photo`` extra (MediaPipe); without it one line says so.
"""

from __future__ import annotations

import argparse
import math
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
VIEWS = ((0.0, "fused mesh, front"), (90.0, "fused mesh, left side"), (180.0, "fused mesh, back"))
"""(camera yaw in degrees, panel title) of the mesh panels."""
LANDMARK_RGB = (230, 30, 30)
"""RGB of MediaPipe's landmarks (as the viewer's overlay draws them)."""
MASK_RGB = (250, 210, 0)
"""RGB of MediaPipe's mask outline."""


def reconstruct(photo: Path, ckpt: Path, resolution: int, body_start: str = "landmarks"):
    """``(reconstructor, reconstruction, load seconds, reconstruct seconds)`` of ``photo`` with the default options
    at grid ``resolution``."""
    from refu.pipeline import Reconstructor, ReconstructOptions

    t0 = time.perf_counter()
    reconstructor = Reconstructor.from_checkpoint(ckpt)
    t1 = time.perf_counter()
    options = ReconstructOptions(resolution=resolution, body_start=body_start)
    rec = reconstructor.reconstruct(str(photo), options=options)
    return reconstructor, rec, t1 - t0, time.perf_counter() - t1


def facing_deg(global_rotation) -> float:
    """Yaw (degrees) of the forward (+Z) axis of a body with axis-angle ``global_rotation`` in our world axes:
    0 = facing the source camera (+Z), +-180 = facing away."""
    from scipy.spatial.transform import Rotation

    R = Rotation.from_rotvec(np.asarray(global_rotation, np.float64)).as_matrix()
    return math.degrees(math.atan2(R[0, 2], R[2, 2]))


def lean_deg(vertices: np.ndarray, *, band: float = 0.1) -> float:
    """Forward lean (degrees) of a standing mesh ``(V, 3)`` in world axes (+Y up, +Z towards the source camera):
    the angle from vertical, in the Y-Z plane, of the line from the centroid of its lowest ``band`` of height to
    that of its highest; positive = the top leans towards the camera. A rough reading (a stepping foot moves the
    low centroid), for comparing meshes of one person."""
    v = np.asarray(vertices, np.float64)
    if len(v) == 0:
        return math.nan
    y = v[:, 1]
    lo, hi = y.min(), y.max()
    d = v[y >= hi - band * (hi - lo)].mean(0) - v[y <= lo + band * (hi - lo)].mean(0)
    return math.degrees(math.atan2(d[2], d[1]))


def report(rec, load_s: float, total_s: float) -> None:
    """Print what a user should read off the run: timings, notes, missing stages, mask source, body facing and
    the lean of the body and the meshes."""
    print(f"checkpoint load {load_s:.2f} s; reconstruction {total_s:.2f} s in all")
    for stage, seconds in rec.timings.items():
        print(f"  {stage:<10} {seconds:7.2f} s")
    print(f"mask source: {rec.inputs.mask_source}; MediaPipe found a person: {rec.inputs.person is not None}")
    if rec.posed.params is not None:
        print(f"fitted body faces {facing_deg(rec.posed.params.global_rotation):.0f} degrees "
              "(0 = towards the camera)")
    if rec.posed.estimated is not None:
        print(f"body before the fit faces {facing_deg(rec.posed.estimated.global_rotation):.0f} degrees")
    leans = {"fitted body": rec.posed.mesh.vertices, **{f"{n} mesh": m.vertices for n, m in rec.meshes.items()}}
    print("forward lean (top towards the camera): " + ", ".join(f"{name} {lean_deg(np.asarray(v)):.0f} deg"
                                                                 for name, v in leans.items()))
    for note in rec.notes:
        print(f"note: {note}")
    for what in rec.missing:
        print(f"missing: {what}")


def landmarks_panel(photo_rgb: np.ndarray, person, height: int) -> np.ndarray:
    """``photo_rgb`` ``(H, W, 3)`` uint8 with ``person``'s (``refu.inputs.photo.PhotoPerson``, photo pixels)
    mask outline, landmark connections and landmarks, resized to ``height``: ``(height, W', 3)`` uint8."""
    import cv2
    from mediapipe.python.solutions.pose_connections import POSE_CONNECTIONS

    canvas = np.ascontiguousarray(photo_rgb).copy()
    scale = max(canvas.shape[:2]) / 600.0  # line widths that survive the resize
    thick = max(1, round(2 * scale))
    if person is None:
        cv2.putText(canvas, "MediaPipe found nobody", (10, 40), cv2.FONT_HERSHEY_SIMPLEX, scale, LANDMARK_RGB, thick)
    else:
        contours, _ = cv2.findContours((person.mask > 0.5).astype(np.uint8), cv2.RETR_EXTERNAL,
                                       cv2.CHAIN_APPROX_SIMPLE)
        cv2.drawContours(canvas, contours, -1, MASK_RGB, thick, cv2.LINE_AA)
        px = np.round(person.keypoints).astype(int)
        seen = person.visibility >= 0.5
        for a, b in sorted(POSE_CONNECTIONS):
            colour = LANDMARK_RGB if seen[a] and seen[b] else (150, 150, 150)
            cv2.line(canvas, tuple(px[a]), tuple(px[b]), colour, thick, cv2.LINE_AA)
        for (x, y), ok in zip(px, seen):
            cv2.circle(canvas, (int(x), int(y)), thick + 2, (255, 255, 255), -1, cv2.LINE_AA)
            cv2.circle(canvas, (int(x), int(y)), thick + 1, LANDMARK_RGB if ok else (150, 150, 150), -1, cv2.LINE_AA)
    width = round(canvas.shape[1] * height / canvas.shape[0])
    return cv2.resize(canvas, (width, height), interpolation=cv2.INTER_AREA)


def mesh_views(mesh, camera, size: int) -> list[np.ndarray]:
    """The :data:`VIEWS` of ``mesh`` (``refu.extraction.mesh.ExtractedMesh``) from ``camera`` turned to each
    yaw: ``(size, size, 3)`` uint8 each, vertex colours (grey without them) times the headlight term."""
    from refu.extraction.views import vertex_normals
    from refu_viewer.turntable import mesh_orbit

    vertices, faces = mesh.vertices, mesh.faces
    albedo = mesh.vertex_colors if mesh.vertex_colors is not None else np.full_like(vertices, 0.7)
    normals = vertex_normals(vertices, faces) if len(faces) else np.zeros_like(vertices)
    pictures = []
    for yaw, _ in VIEWS:
        cam = camera.with_yaw(camera.yaw + yaw)
        if cam.model == "orthographic":
            to_camera = np.broadcast_to(-cam.R_world_cam[:, 2], vertices.shape)
        else:
            to_camera = cam.centre[None, :] - vertices
            to_camera = to_camera / np.linalg.norm(to_camera, axis=1, keepdims=True)
        light = 0.35 + 0.65 * np.clip((normals * to_camera).sum(1, keepdims=True), 0.0, 1.0)
        colours = np.clip(albedo * light, 0.0, 1.0).astype(np.float32)
        pictures.append(next(mesh_orbit(vertices, faces, colours, cam, frames=1, size=size)))
    return pictures


def titled(panel: np.ndarray, title: str, *, bar: int = 26) -> np.ndarray:
    """``panel`` ``(H, W, 3)`` uint8 under a white bar of ``bar`` pixels holding ``title``."""
    import cv2

    head = np.full((bar, panel.shape[1], 3), 255, np.uint8)
    cv2.putText(head, title, (6, bar - 8), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (20, 20, 20), 1, cv2.LINE_AA)
    return np.concatenate([head, panel], axis=0)


def figure(photo_rgb: np.ndarray, reconstructor, rec, size: int) -> np.ndarray:
    """The five panels side by side (module docstring), ``(size + 26, W, 3)`` uint8 RGB."""
    from refu_viewer.overlay import fit_overlay
    from refu_viewer.scene import image_hwc

    estimated = None
    if rec.posed.estimated is not None:  # as the viewer does: the body before the fit, posed
        estimated = reconstructor.body_model().pose(rec.posed.estimated)
    overlay = fit_overlay(image_hwc(rec.inputs.image), rec.inputs.camera, used=rec.posed.mesh,
                          estimated=estimated, landmarks=rec.posed.keypoints, size=size)
    name = "fused" if "fused" in rec.meshes else "initial"
    panels = [titled(landmarks_panel(photo_rgb, rec.inputs.person, size), "photo, MediaPipe landmarks + mask"),
              titled(overlay, "body fit (viewer overlay)")]
    for picture, (_, title) in zip(mesh_views(rec.meshes[name], rec.inputs.camera, size), VIEWS):
        panels.append(titled(picture, title if name == "fused" else title.replace("fused", name)))
    gap = np.full((size + 26, 6, 3), 255, np.uint8)
    row = [panels[0]]
    for panel in panels[1:]:
        row += [gap, panel]
    return np.concatenate(row, axis=1)


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--photo", type=Path, default=ROOT / "assets" / "photos" / "pose2sim_cam02_f000.jpg")
    p.add_argument("--ckpt", type=Path, default=ROOT / "assets" / "demo.safetensors")
    p.add_argument("--resolution", type=int, default=256, help="occupancy grid of the reconstruction (default 256)")
    p.add_argument("--size", type=int, default=384, help="panel height in pixels (default 384)")
    p.add_argument("--out", type=Path, default=ROOT / "docs" / "photo_demo.jpg")
    p.add_argument("--body-start", choices=("landmarks", "lifter", "estimator"), default="landmarks",
                   help="where the estimated body starts (docs/photo_demo_lifter.jpg: --body-start lifter)")
    args = p.parse_args(argv)

    import cv2

    from refu.inputs.photo import INSTALL_HINT, mediapipe_available

    if not mediapipe_available():
        raise SystemExit(f"this figure shows the photo path: {INSTALL_HINT}")
    photo_bgr = cv2.imread(str(args.photo), cv2.IMREAD_COLOR)
    if photo_bgr is None:
        raise SystemExit(f"could not read {args.photo} (make it with scripts/fetch_sample_photo.py)")
    reconstructor, rec, load_s, total_s = reconstruct(args.photo, args.ckpt, args.resolution, args.body_start)
    report(rec, load_s, total_s)
    picture = figure(cv2.cvtColor(photo_bgr, cv2.COLOR_BGR2RGB), reconstructor, rec, args.size)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(args.out), cv2.cvtColor(picture, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 88]):
        raise SystemExit(f"could not write {args.out}")
    print(f"wrote {args.out} ({picture.shape[1]} x {picture.shape[0]})")


if __name__ == "__main__":
    main()
