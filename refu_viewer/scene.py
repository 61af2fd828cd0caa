"""What the 3D scene shows of a reconstruction: the meshes (colour, gamma code or one gamma channel, each also
as a wireframe), the body meshes, the source camera frustum with its image, and the warp as line
segments; the pure functions computing them and one :class:`SceneView` sending them to Viser.

Every node lives under a fixed name (``/meshes/<name>``, ``/meshes/<name>_wire``, ``/body/<which>``,
``/source_camera``, ``/warp/lines``), is sent once per reconstruction, threshold or colour change, and
toggled through ``visible`` afterwards (a GLB resend costs far more than a visibility flag). Updates are
batched in ``server.atomic()`` so a browser never sees half a change. Colours follow
:func:`refu.pipeline.gamma_rgb` (red = predicted colour, green = source image, blue = back view); a single
gamma channel is shown as that channel's weight in its own colour, black where the weight is 0.
"""

from __future__ import annotations

import io
import tempfile
import threading
import zipfile
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
import trimesh
import viser.transforms as vtf

from refu.extraction.mesh import ExtractedMesh
from refu.pipeline import MESH_NAMES, Reconstruction, gamma_rgb

ColourMode = Literal["colour", "gamma", "predicted", "source", "back"]
COLOUR_MODES: dict[str, str] = {"colour": "vertex colour", "gamma": "gamma (Fig. C code)",
                                "predicted": "gamma: predicted colour only", "source": "gamma: source image only",
                                "back": "gamma: back view only"}
"""Colour mode -> label shown in the panel."""
_CHANNEL = {"predicted": 0, "source": 1, "back": 2}
"""Column of :func:`gamma_rgb`'s code holding each single channel."""
WIRE_COLOURS = {"initial": (230, 120, 40), "refined": (40, 160, 230), "fused": (60, 180, 80)}
BODY_COLOURS = {"optimised": (200, 200, 210), "estimated": (230, 170, 60)}


def mesh_colours(mesh: ExtractedMesh, mesh_name: str, mode: ColourMode) -> np.ndarray:
    """``(V, 3)`` float colours in [0, 1] of ``mesh`` in ``mode``; grey where the mesh has no colour or gamma."""
    if mode not in COLOUR_MODES:
        raise ValueError(f"mode must be one of {sorted(COLOUR_MODES)}, got {mode!r}")
    V = len(mesh.vertices)
    grey = np.full((V, 3), 0.7, dtype=np.float32)
    if mode == "colour":
        return grey if mesh.vertex_colors is None else np.asarray(mesh.vertex_colors, dtype=np.float32)
    gamma = mesh.attributes.get("gamma")
    if gamma is None:
        return grey
    code = gamma_rgb(mesh_name, np.clip(gamma, 0.0, 1.0)).astype(np.float32)
    if mode == "gamma":
        return code
    keep = np.zeros_like(code)
    keep[:, _CHANNEL[mode]] = code[:, _CHANNEL[mode]]
    return keep


def to_trimesh(mesh: ExtractedMesh, colours: np.ndarray) -> trimesh.Trimesh:
    """The mesh with ``colours (V, 3)`` in [0, 1] as uint8 RGBA vertex colours (vertex order kept)."""
    if colours.shape != mesh.vertices.shape:
        raise ValueError(f"colours must be (V, 3) = {mesh.vertices.shape}, got {colours.shape}")
    rgba = np.concatenate([np.round(np.clip(colours, 0, 1) * 255), np.full((len(colours), 1), 255)], axis=1)
    return trimesh.Trimesh(vertices=mesh.vertices, faces=mesh.faces, vertex_colors=rgba.astype(np.uint8),
                           process=False)


def meshes_glb(meshes: Mapping[str, ExtractedMesh], mode: ColourMode) -> bytes:
    """One GLB scene of ``meshes`` (name -> mesh) in colour ``mode`` (the download of the shown meshes)."""
    scene = trimesh.Scene({n: to_trimesh(m, mesh_colours(m, n, mode)) for n, m in meshes.items() if not m.is_empty})
    return scene.export(file_type="glb")


def meshes_ply_zip(meshes: Mapping[str, ExtractedMesh]) -> bytes:
    """A zip of one binary PLY per mesh (vertex colours and gammas, as ``ExtractedMesh.export`` writes them)."""
    buffer = io.BytesIO()
    with tempfile.TemporaryDirectory() as tmp, zipfile.ZipFile(buffer, "w") as archive:
        for name, mesh in meshes.items():
            if not mesh.is_empty:
                path = mesh.export(Path(tmp) / f"{name}.ply")
                archive.write(path, arcname=path.name)
    return buffer.getvalue()


def image_hwc(image: torch.Tensor) -> np.ndarray:
    """``(3, H, W)`` (or ``(1, 3, H, W)``, ``(1, H, W)``) float in [0, 1] -> ``(H, W, 3)`` uint8."""
    x = image.detach().float().cpu()
    if x.ndim == 4:
        x = x[0]
    if x.ndim != 3 or x.shape[0] not in (1, 3):
        raise ValueError(f"image must be (C, H, W) with C = 1 or 3, got {tuple(image.shape)}")
    x = x.expand(3, *x.shape[1:]) if x.shape[0] == 1 else x
    return (x.clamp(0, 1).permute(1, 2, 0).numpy() * 255 + 0.5).astype(np.uint8)


def warp_segments(rec: Reconstruction, mesh: ExtractedMesh, *, count: int, seed: int = 0
                  ) -> tuple[np.ndarray, np.ndarray]:
    """Line segments from back-surface points to the front-surface points whose source-image features the
    warp f gives them: ``(N, 2, 3)`` world end points (back, front) and ``(N, 2, 3)`` uint8 colours (the
    warp image's code at the back point). Back points: ``count`` back-view pixels on the mask, sampled
    without replacement, unprojected at the rendered depth; front points: the first hit of the source
    camera's ray through f on ``mesh`` (pixels whose ray misses the mesh are left out)."""
    back = rec.back_view
    if back is None or mesh.is_empty or count < 1:
        return np.zeros((0, 2, 3), np.float32), np.zeros((0, 2, 3), np.uint8)
    cam = back.camera[0]
    mask = back.mask[0, 0].cpu().numpy() > 0.5
    rows, cols = np.nonzero(mask)
    if len(rows) == 0:
        return np.zeros((0, 2, 3), np.float32), np.zeros((0, 2, 3), np.uint8)
    rng = np.random.default_rng(seed)
    pick = rng.choice(len(rows), size=min(count, len(rows)), replace=False)
    rows, cols = rows[pick], cols[pick]
    H, W = mask.shape
    uv = np.stack([(2.0 * cols + 1.0) / W - 1.0, (2.0 * rows + 1.0) / H - 1.0], axis=-1)
    depth = back.depth[0, 0].cpu().numpy()[rows, cols]
    back_points = cam.unproject(uv, depth)
    flow = back.warp[0].cpu().numpy()[:, rows, cols].T  # (N, 2) source coordinates
    origins, directions = rec.inputs.camera.rays(flow)
    hits, index_ray, _ = mesh_ray_hits(mesh, origins, directions)
    if len(index_ray) == 0:
        return np.zeros((0, 2, 3), np.float32), np.zeros((0, 2, 3), np.uint8)
    segments = np.stack([back_points[index_ray], hits], axis=1).astype(np.float32)
    code = np.concatenate([(flow[index_ray] + 1.0) * 0.5, np.full((len(index_ray), 1), 0.5)], axis=1)
    colours = (np.clip(code, 0, 1) * 255).astype(np.uint8)
    return segments, np.repeat(colours[:, None], 2, axis=1)


def mesh_ray_hits(mesh: ExtractedMesh, origins: np.ndarray, directions: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """First hits of rays ``(N, 3)`` on ``mesh``: ``(M, 3)`` points, ``(M,)`` ray indices, ``(M,)`` faces."""
    tm = trimesh.Trimesh(vertices=mesh.vertices, faces=mesh.faces, process=False)
    locations, index_ray, index_tri = tm.ray.intersects_location(origins, directions, multiple_hits=False)
    return np.asarray(locations), np.asarray(index_ray), np.asarray(index_tri)


@dataclass(frozen=True)
class Visibility:
    """Which scene nodes show."""

    meshes: Mapping[str, bool]
    """Mesh name -> shown (filled)."""
    wireframes: Mapping[str, bool]
    """Mesh name -> its wireframe shown."""
    body_optimised: bool = False
    """The body mesh the reconstruction used."""
    body_estimated: bool = False
    """The estimator's body before optimisation (when there is one)."""
    source_camera: bool = True
    """The source camera frustum with its image."""
    warp_lines: bool = False
    """The warp's line segments."""


class SceneView:
    """The scene nodes of the current reconstruction in one Viser server (shared by every browser)."""

    def __init__(self, server: Any) -> None:
        self.server = server
        self.handles: dict[str, Any] = {}
        self._lock = threading.RLock()

    def names(self) -> list[str]:
        """Names of the nodes sent so far."""
        with self._lock:
            return sorted(self.handles)

    def _replace(self, name: str, make) -> None:
        old = self.handles.pop(name, None)
        if old is not None:
            old.remove()
        handle = make()
        if handle is not None:
            self.handles[name] = handle

    def clear(self) -> None:
        """Remove every node."""
        with self._lock, self.server.atomic():
            for handle in self.handles.values():
                handle.remove()
            self.handles.clear()

    def show_meshes(self, meshes: Mapping[str, ExtractedMesh], mode: ColourMode, visibility: Visibility) -> None:
        """(Re)send the meshes named in ``meshes`` (filled and wireframe) in colour ``mode``."""
        scene = self.server.scene
        with self._lock, self.server.atomic():
            for name, mesh in meshes.items():
                if mesh.is_empty:
                    for key in (f"/meshes/{name}", f"/meshes/{name}_wire"):
                        if key in self.handles:
                            self.handles.pop(key).remove()
                    continue
                tm = to_trimesh(mesh, mesh_colours(mesh, name, mode))
                self._replace(f"/meshes/{name}", lambda: scene.add_mesh_trimesh(
                    f"/meshes/{name}", tm, visible=bool(visibility.meshes.get(name, False))))
                self._replace(f"/meshes/{name}_wire", lambda: scene.add_mesh_simple(
                    f"/meshes/{name}_wire", mesh.vertices, mesh.faces, color=WIRE_COLOURS.get(name, (90, 90, 90)),
                    wireframe=True, visible=bool(visibility.wireframes.get(name, False))))

    def show_reconstruction(self, rec: Reconstruction, *, body_estimated: Any = None, mode: ColourMode,
                            visibility: Visibility, warp_count: int) -> None:
        """Replace the whole scene with ``rec``'s nodes (``body_estimated``: a posed ``BodyMesh`` or None)."""
        scene = self.server.scene
        with self._lock, self.server.atomic():
            for handle in self.handles.values():
                handle.remove()
            self.handles.clear()
            self.show_meshes(rec.meshes, mode, visibility)
            bodies = {"optimised": rec.posed.mesh, "estimated": body_estimated}
            for which, body in bodies.items():
                if body is None:
                    continue
                shown = visibility.body_optimised if which == "optimised" else visibility.body_estimated
                self._replace(f"/body/{which}", lambda: scene.add_mesh_simple(
                    f"/body/{which}", np.asarray(body.vertices, np.float32), np.asarray(body.faces, np.int64),
                    color=BODY_COLOURS[which], opacity=0.45, visible=bool(shown)))
            cam = rec.inputs.camera
            fov = 2.0 * np.arctan(cam.half_extent / cam.distance)
            self._replace("/source_camera", lambda: scene.add_camera_frustum(
                "/source_camera", fov=float(fov), aspect=1.0, scale=0.6, image=image_hwc(rec.inputs.image),
                wxyz=vtf.SO3.from_matrix(cam.R_world_cam).wxyz, position=cam.centre,
                visible=visibility.source_camera))
            self.show_warp_lines(rec, count=warp_count, visible=visibility.warp_lines)

    def show_warp_lines(self, rec: Reconstruction, *, count: int, visible: bool) -> int:
        """(Re)send ``count`` warp segments on the initial mesh; returns how many were drawn."""
        mesh = rec.meshes.get("initial")
        with self._lock:
            if mesh is None:
                return 0
            segments, colours = warp_segments(rec, mesh, count=count)
            if len(segments) == 0:
                if "/warp/lines" in self.handles:
                    self.handles.pop("/warp/lines").remove()
                return 0
            self._replace("/warp/lines", lambda: self.server.scene.add_line_segments(
                "/warp/lines", segments, colours, thickness=2.0, thickness_units="screen", visible=visible))
            return len(segments)

    def set_visibility(self, visibility: Visibility) -> None:
        """Toggle the nodes without resending them."""
        wanted = {f"/meshes/{n}": v for n, v in visibility.meshes.items()}
        wanted |= {f"/meshes/{n}_wire": v for n, v in visibility.wireframes.items()}
        wanted |= {"/body/optimised": visibility.body_optimised, "/body/estimated": visibility.body_estimated,
                   "/source_camera": visibility.source_camera, "/warp/lines": visibility.warp_lines}
        with self._lock, self.server.atomic():
            for name, shown in wanted.items():
                if name in self.handles:
                    self.handles[name].visible = bool(shown)


def default_visibility(rec: Reconstruction | None = None) -> Visibility:
    """The best mesh on (fused, else refined, else initial), the rest off."""
    present = [n for n in MESH_NAMES if rec is not None and n in rec.meshes]
    best = present[-1] if present else "initial"
    return Visibility(meshes={n: n == best for n in MESH_NAMES}, wireframes={n: False for n in MESH_NAMES})


def export_meshes(client: Any, current: Any, visibility: Visibility, mode: str, kind: str) -> None:
    """Send ``client`` the shown meshes of ``current`` (the app's ``Current``) as one GLB or a zip of PLYs."""
    if current is None or client is None:
        return
    meshes = {n: m for n, m in current.meshes.items() if not m.is_empty and visibility.meshes.get(n)}
    if not meshes:
        client.add_notification("Nothing to export", "Show a mesh first.", auto_close_seconds=4.0)
        return
    slug = "".join(c if c.isalnum() or c in "-_" else "_" for c in current.name) or "reconstruction"
    if kind == "glb":
        client.send_file_download(f"{slug}.glb", meshes_glb(meshes, mode))
    else:
        client.send_file_download(f"{slug}_meshes.zip", meshes_ply_zip(meshes))


def export_view(client: Any) -> None:
    """Send ``client`` a 720-row PNG of its current view (rendered by the browser)."""
    if client is None:
        return
    import cv2

    frame = client.get_render(height=720, width=int(720 * client.camera.aspect), transport_format="png")
    ok, png = cv2.imencode(".png", np.ascontiguousarray(frame[..., :3][..., ::-1]))
    if ok:
        client.send_file_download("refu_view.png", png.tobytes())
