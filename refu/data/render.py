"""Ground-truth views of a :class:`~refu.data.mesh.TexturedMesh`: Embree ray casting, unlit albedo renders.

Training needs the subject seen from the source camera (the input image), from the back (the
refinement target) and from random yaws (targets of the volume-rendering loss). All of them are unlit
sRGB albedo ("without a light condition", as the paper evaluates), with a mask and the camera-frame
depth of the first hit. Rays come from :meth:`refu.cameras.Camera.rays`, so the renders follow the
project's camera conventions exactly; Embree (through ``embreex``, called directly because trimesh's
wrapper costs several times the cast itself) finds the first hit, and
:meth:`TexturedMesh.colors_at` gives its colour. :class:`RayCaster` is the geometry-only part, shared
with the parity inside test of :mod:`refu.data.inside`. Views can also be pre-rendered to PNG files
(:func:`save_view`, :func:`load_view`); ``benchmarks/bench_render.py`` measures whether that pays.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from refu.cameras import Camera
from refu.data.mesh import TexturedMesh

_MISS_T = 1e37
"""Embree's 'no hit yet' ray length (embreex initialises ``tfar`` with it)."""


@dataclass(frozen=True, eq=False)
class Hits:
    """First hits of ``N`` rays ``origin + t * direction``."""

    t: np.ndarray
    """(N,) float32 ray parameter of the hit (in units of the direction's length); inf for misses."""
    face_ids: np.ndarray
    """(N,) int64 index of the face hit, -1 for misses."""
    barycentrics: np.ndarray
    """(N, 3) float32 weights of the hit face's three corners (zeros for misses)."""

    @property
    def hit(self) -> np.ndarray:
        """(N,) bool, True where the ray hit the mesh."""
        return self.face_ids >= 0


@dataclass(frozen=True, eq=False)
class RenderOutput:
    """One rendered (or loaded) view; images are row 0 at the top, column 0 at the left."""

    rgb: np.ndarray
    """(H, W, 3) float32 sRGB unlit albedo in [0, 1]; the background colour where empty."""
    mask: np.ndarray
    """(H, W) float32, 1 where a pixel centre's ray hits the mesh, else 0."""
    depth: np.ndarray
    """(H, W) float32 camera-frame z (world units) of the first hit, 0 where empty."""
    face_ids: np.ndarray | None = None
    """(H, W) int64 face hit by each pixel centre's ray, -1 where empty; None for views loaded from disk."""


class RayCaster:
    """An Embree scene over a triangle mesh (geometry only), built once and cast many times."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray) -> None:
        """``vertices (V, 3)`` and ``faces (F, 3)`` in any frame; rays are cast in the same frame."""
        from embreex.mesh_construction import TriangleMesh
        from embreex.rtcore_scene import EmbreeScene

        vertices = np.asarray(vertices)
        faces = np.asarray(faces)
        if vertices.ndim != 2 or vertices.shape[1] != 3:
            raise ValueError(f"vertices must be (V, 3), got {vertices.shape}")
        if faces.ndim != 2 or faces.shape[1] != 3 or len(faces) == 0:
            raise ValueError(f"faces must be (F, 3) with F > 0, got {faces.shape}")
        self.num_faces = len(faces)
        # Embree wants float32 vertices and int32 indices, C-contiguous; robust mode makes shared edges
        # watertight, which the parity count of refu.data.inside relies on.
        self._scene = EmbreeScene(robust=True)
        self._geometry = TriangleMesh(self._scene, np.ascontiguousarray(vertices, dtype=np.float32),
                                      np.ascontiguousarray(faces, dtype=np.int32))

    def cast(self, origins: np.ndarray, directions: np.ndarray) -> Hits:
        """First hits of rays ``origins (N, 3)`` + t ``directions (N, 3)`` (t > 0; directions need not
        be unit). Faces are hit from either side."""
        origins = np.asarray(origins)
        directions = np.asarray(directions)
        if origins.ndim != 2 or origins.shape[1] != 3:
            raise ValueError(f"origins must be (N, 3), got {origins.shape}")
        if directions.shape != origins.shape:
            raise ValueError(f"directions must be {origins.shape} like origins, got {directions.shape}")
        n = len(origins)
        if n == 0:
            return Hits(np.zeros(0, np.float32), np.zeros(0, np.int64), np.zeros((0, 3), np.float32))
        out = self._scene.run(np.ascontiguousarray(origins, dtype=np.float32),
                              np.ascontiguousarray(directions, dtype=np.float32), output=1)
        face_ids = out["primID"].astype(np.int64)
        miss = face_ids < 0
        # Embree's (u, v) weight the face's 2nd and 3rd corners: p = (1 - u - v) v0 + u v1 + v v2.
        barycentrics = np.empty((n, 3), dtype=np.float32)
        barycentrics[:, 1] = out["u"]
        barycentrics[:, 2] = out["v"]
        barycentrics[:, 0] = 1.0 - barycentrics[:, 1] - barycentrics[:, 2]
        barycentrics[miss] = 0.0
        t = out["tfar"]
        t[miss | (t >= _MISS_T)] = np.inf
        return Hits(t=t, face_ids=face_ids, barycentrics=barycentrics)


class MeshRenderer:
    """Unlit renders of one textured mesh: the Embree scene is built once, views are cast on demand."""

    def __init__(self, mesh: TexturedMesh) -> None:
        """``mesh`` in the world frame of :mod:`refu.cameras` (the box [-1, 1]^3)."""
        if not isinstance(mesh, TexturedMesh):
            raise TypeError(f"mesh must be a TexturedMesh, got {type(mesh).__name__}")
        self.mesh = mesh
        self.caster = RayCaster(mesh.vertices, mesh.faces)

    def cast(self, origins: np.ndarray, directions: np.ndarray) -> Hits:
        """First hits of world rays ``origins (N, 3)``, ``directions (N, 3)``; see :meth:`RayCaster.cast`."""
        return self.caster.cast(origins, directions)

    def render(self, camera: Camera, *, background: Sequence[float] = (1.0, 1.0, 1.0)) -> RenderOutput:
        """The view from ``camera`` (one ray per pixel centre, no anti-aliasing), on a ``background``
        sRGB colour (3 floats in [0, 1])."""
        bg = np.asarray(background, dtype=np.float32)
        if bg.shape != (3,):
            raise ValueError(f"background must be 3 floats, got shape {bg.shape}")
        r = camera.resolution
        # Flat (N, 2) float32 pixel centres: the camera then builds float32 rays with 2D matmuls.
        uv = np.ascontiguousarray(camera.pixel_centres().reshape(-1, 2), dtype=np.float32)
        origins, directions = camera.rays(uv)
        hits = self.caster.cast(origins, directions)
        hit = hits.hit
        idx = np.flatnonzero(hit)

        rgb = np.empty((r * r, 3), dtype=np.float32)
        rgb[:] = bg
        rgb[idx] = self.mesh.colors_at(hits.face_ids[idx], hits.barycentrics[idx])
        # Camera-frame z of o + t d is (o - c).f + t (d.f); the first term is 0 for both camera models
        # but is kept so this does not depend on where a model puts its ray origins. Written as
        # per-axis products: a (N, 3) @ (3,) product goes through BLAS, slow for an inner size of 3.
        f = camera.R_world_cam[:, 2]
        c = camera.centre
        o_hit, d_hit = origins[idx].astype(np.float64), directions[idx].astype(np.float64)
        along = sum((o_hit[:, k] - c[k]) * f[k] for k in range(3))
        slope = sum(d_hit[:, k] * f[k] for k in range(3))
        depth = np.zeros(r * r, dtype=np.float32)
        depth[idx] = along + hits.t[idx] * slope
        return RenderOutput(rgb=rgb.reshape(r, r, 3), mask=hit.astype(np.float32).reshape(r, r),
                            depth=depth.reshape(r, r), face_ids=hits.face_ids.reshape(r, r))


def render_views(mesh: TexturedMesh, camera: Camera, yaws: Sequence[float], *,
                 background: Sequence[float] = (1.0, 1.0, 1.0)) -> list[RenderOutput]:
    """Views of ``mesh`` from ``camera`` moved to each of ``yaws`` (degrees; pitch, model and
    resolution kept), e.g. ``range(360)`` for a pre-rendered turntable. One scene build for all."""
    renderer = MeshRenderer(mesh)
    return [renderer.render(camera.with_yaw(float(yaw)), background=background) for yaw in yaws]


# ------------------------------------------------------------------------------ view files
DEPTH_SCALE = 4096.0
"""Default 16-bit depth PNG fixed point: stored value = depth * DEPTH_SCALE (max depth 16 units,
step 0.00024 units, i.e. ~0.02 cm on a 1.8-unit-tall subject)."""


def save_view(view: RenderOutput, directory: str | Path, name: str, *,
              depth_scale: float = DEPTH_SCALE) -> None:
    """Write ``name_rgb.png`` (8-bit sRGB), ``name_mask.png`` (8-bit, 255 inside) and
    ``name_depth.png`` (16-bit, depth * depth_scale) into ``directory`` (created if needed)."""
    import cv2

    if view.depth.size and float(view.depth.max()) * depth_scale > 65535:
        raise ValueError(f"depth up to {float(view.depth.max()):.3f} does not fit 16 bits at "
                         f"depth_scale={depth_scale}; pass a smaller depth_scale")
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    rgb8 = np.round(np.clip(view.rgb, 0.0, 1.0) * 255).astype(np.uint8)
    _write(cv2, directory / f"{name}_rgb.png", cv2.cvtColor(rgb8, cv2.COLOR_RGB2BGR))
    _write(cv2, directory / f"{name}_mask.png", np.where(view.mask > 0.5, 255, 0).astype(np.uint8))
    _write(cv2, directory / f"{name}_depth.png", np.round(view.depth * depth_scale).astype(np.uint16))


def load_view(directory: str | Path, name: str, *, depth_scale: float = DEPTH_SCALE) -> RenderOutput:
    """Read a view written by :func:`save_view` (``face_ids`` is None; colours are 8-bit quantised)."""
    import cv2

    directory = Path(directory)
    bgr = _read(cv2, directory / f"{name}_rgb.png", cv2.IMREAD_COLOR)
    mask = _read(cv2, directory / f"{name}_mask.png", cv2.IMREAD_GRAYSCALE)
    depth = _read(cv2, directory / f"{name}_depth.png", cv2.IMREAD_UNCHANGED)
    rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB).astype(np.float32) / 255.0
    return RenderOutput(rgb=rgb, mask=(mask > 127).astype(np.float32),
                        depth=depth.astype(np.float32) / np.float32(depth_scale), face_ids=None)


def _write(cv2, path: Path, image: np.ndarray) -> None:
    if not cv2.imwrite(str(path), image):
        raise OSError(f"could not write {path}")


def _read(cv2, path: Path, flags: int) -> np.ndarray:
    image = cv2.imread(str(path), flags)
    if image is None:
        raise FileNotFoundError(f"could not read {path}")
    return image
