"""Vertex colours read from images: the "refined" mesh of the pipeline (paper 4.2's texture comparison),
initial-stage geometry coloured from the source image where the source camera sees it and from the
refined back view where the back camera sees it, so the refinement's effect on texture shows before
fusion.

Visibility is a depth test of each vertex against the mesh itself, and its normal must face the camera. Two
twins answer it (``method`` of :func:`colours_from_views`):

- **zbuffer** (default; :func:`zbuffer_visibility`): the mesh is splatted into a depth buffer through the
  camera (its vertices and face centroids, so the buffer has no holes at a pixel size
  chosen from the mesh's edge lengths; ``torch.scatter_reduce`` keeps the nearest depth per pixel), and a
  vertex is seen when its camera depth is within ``tolerance`` plus a slope term of the buffer at its pixel
  (the surface itself spans a depth range of up to ``sqrt(2) * pixel * tan(angle)`` inside one pixel, the
  shadow-map bias). No scene to build: the refined mesh's colouring from two views of a 95k-face mesh
  takes 45-64 ms in all where the ray-cast twin takes 133-233 ms, ~126 ms of it constructing the Embree
  scene (embreex copies the buffers in element by element): what the viewer's threshold slider pays for
  the refined mesh at every threshold (``benchmarks/bench_still.py``).
- **raycast** (:func:`visibility`, the reference): a ray from the camera to each vertex (Embree,
  ``refu.data.render``); seen when its first hit is within ``tolerance`` of the vertex. The evaluation
  (``refu.evaluation.protocol``) uses it.

The twins differ where a pixel's footprint matters: the buffer keeps the nearest sample anywhere in a
vertex's pixel, so within about a pixel (1-1.3 cm at 128^3-256^3) of an occluder's outline a vertex behind
it is hidden, and vertices at grazing angles may go either way. On the demo checkpoint's reconstructions of
the three bundled samples (128^3 and 256^3, source and back cameras) they agree on 97.4-98.8% of the
vertices, and the refined mesh's colours differ by 0.5-1.3 / 255 on average (1.3-2.9% of the vertices by
more than 8 / 255); ``tests/extraction/test_views.py`` holds them to >= 96% (>= 97% of the vertices either
sees squarely) on a body-like mesh. Where both cameras see a vertex (silhouette
sides) the two colours blend by how squarely each camera sees it (|cos| of the normal to the view ray);
where neither does, the fallback colour (the field's c') stays. Images are ``(3, H, W)`` sRGB in [0, 1],
row 0 at the top, sampled bilinearly at ``Camera.project`` (``align_corners=False``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch
import torch.nn.functional as F

from refu.cameras import Camera


@dataclass(frozen=True, eq=False)
class ViewColours:
    """Per-vertex colours from views and which view each came from."""

    colors: np.ndarray
    """(V, 3) float32 sRGB in [0, 1]."""
    weights: np.ndarray
    """(V, K) float32 visibility weight of each of the K views (0 = not seen); rows sum to <= 1 after
    normalisation where any view sees the vertex, 0 where none does (fallback colour)."""


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(V, 3) unit area-weighted vertex normals of an outward mesh."""
    v = torch.from_numpy(np.ascontiguousarray(vertices, dtype=np.float32))
    f = torch.from_numpy(np.ascontiguousarray(faces, dtype=np.int64)).reshape(-1, 3)
    tri = v[f]
    fn = torch.linalg.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])  # twice the area, outwards
    vn = torch.zeros_like(v)
    for corner in range(3):  # a scatter-add per corner (numpy's bincount per axis took twice as long)
        vn.index_add_(0, f[:, corner], fn)
    return F.normalize(vn, dim=1, eps=1e-12).numpy()


def visibility(vertices: np.ndarray, faces: np.ndarray, normals: np.ndarray, camera: Camera, *,
               tolerance: float = 0.01, caster=None) -> np.ndarray:
    """(V,) float32 in [0, 1]: |cos| between normal and view ray where ``camera`` sees the vertex, else 0.
    ``caster``: a ``refu.data.render.RayCaster`` of this mesh, to share between views (built if None)."""
    from refu.data.render import RayCaster

    v = vertices.astype(np.float64)
    if camera.model == "orthographic":
        directions = np.broadcast_to(camera.R_world_cam[:, 2], v.shape).copy()
        origins = v - directions * (camera.world_to_camera(v)[:, 2:3] + 1.0)  # start in front of the box
    else:
        origins = np.broadcast_to(camera.centre, v.shape).copy()
        directions = v - origins
        directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    hits = (caster or RayCaster(vertices, faces)).cast(origins, directions)
    to_vertex = np.linalg.norm(v - origins, axis=1)
    seen = hits.hit & (np.abs(hits.t - to_vertex) < tolerance)
    facing = -(normals * directions).sum(1)
    return np.where(seen & (facing > 0), facing, 0.0).astype(np.float32)


def sample_colours(image: torch.Tensor, camera: Camera, vertices: np.ndarray) -> np.ndarray:
    """(V, 3) bilinear samples of ``image (3, H, W)`` at the vertices' projections."""
    pts = torch.as_tensor(vertices, dtype=torch.float32)
    uv = torch.as_tensor(np.asarray(camera.project(pts.numpy())[0]), dtype=torch.float32)
    grid = uv.reshape(1, 1, -1, 2).to(image)
    out = F.grid_sample(image[None].float(), grid, mode="bilinear", padding_mode="border", align_corners=False)
    return out[0, :, 0].T.clamp(0, 1).cpu().numpy()


@dataclass(frozen=True, eq=False)
class Splats:
    """The points a mesh is splatted as (its vertices and face centroids), shared by the
    views of :func:`zbuffer_visibility`."""

    points: torch.Tensor
    """(N, 3) float32 world points, the mesh's vertices first."""
    spacing: float
    """World distance between neighbouring samples (half the 99th percentile edge length)."""

    @classmethod
    def of(cls, vertices: np.ndarray, faces: np.ndarray) -> Splats:
        v = torch.from_numpy(np.ascontiguousarray(vertices, dtype=np.float32))
        tri = v[torch.from_numpy(np.ascontiguousarray(faces, dtype=np.int64))]  # (F, 3, 3)
        edges = (tri[::7] - tri[::7].roll(-1, dims=1)).reshape(-1, 3)  # every 7th face's: enough for the 99th percentile
        lengths = edges.norm(dim=1)
        spacing = 0.5 * float(lengths.kthvalue(max(1, int(0.99 * len(lengths)))).values) if len(lengths) else 0.0
        return cls(points=torch.cat([v, tri.mean(1)]), spacing=spacing)


def zbuffer_visibility(vertices: np.ndarray, faces: np.ndarray, normals: np.ndarray, camera: Camera, *,
                       tolerance: float = 0.01, splats: Splats | None = None) -> np.ndarray:
    """(V,) float32 in [0, 1]: |cos| between normal and view ray where ``camera`` sees the vertex, else 0,
    from a splatted depth buffer of the mesh (module docstring; the twin of :func:`visibility`).
    ``splats``: :meth:`Splats.of` the mesh, to share between views (made if None)."""
    if len(faces) == 0:
        return np.zeros(len(vertices), np.float32)
    splats = splats or Splats.of(vertices, faces)
    pixel, size = _buffer_pixel(camera, splats.spacing)
    uv, z = camera.project(splats.points)
    index, inside = _pixel_index(uv, size)
    buffer = torch.full((size * size,), float("inf"))
    buffer.scatter_reduce_(0, index[inside], z[inside], reduce="amin")
    nv = len(vertices)  # the vertices are the first samples
    v, z_v, index_v, inside_v = splats.points[:nv], z[:nv], index[:nv], inside[:nv]
    n = torch.from_numpy(np.ascontiguousarray(normals, dtype=np.float32))
    if camera.model == "orthographic":
        directions = torch.from_numpy(camera.R_world_cam[:, 2].astype(np.float32)).expand_as(v)
    else:
        directions = v - torch.from_numpy(camera.centre.astype(np.float32))
        directions = directions / directions.norm(dim=1, keepdim=True).clamp_min(1e-12)
    facing = -(n * directions).sum(1)
    cos = facing.clamp(0.2, 1.0)
    world_pixel = pixel * (z_v / camera.distance) if camera.model == "perspective" else pixel
    bias = tolerance + math.sqrt(2.0) * world_pixel * (1.0 - cos ** 2).sqrt() / cos
    seen = inside_v & (z_v <= buffer[index_v.clamp(0, size * size - 1)] + bias)
    return torch.where(seen & (facing > 0), facing, torch.zeros_like(facing)).numpy()


def _buffer_pixel(camera: Camera, spacing: float) -> tuple[float, int]:
    """(world size of a buffer pixel on the plane through the origin, buffer size in pixels) for samples
    ``spacing`` apart: a pixel of 1.2 spacings, 64-2048 pixels across the camera's image."""
    size = int(np.clip(round(2.0 * camera.half_extent / (1.2 * max(spacing, 1e-6))), 64, 2048))
    return 2.0 * camera.half_extent / size, size


def _pixel_index(uv: torch.Tensor, size: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Flat buffer index of normalised image coordinates ``uv (N, 2)`` and whether they fall inside."""
    px = torch.floor((uv.float() + 1.0) * (0.5 * size)).long()
    inside = (px >= 0).all(1) & (px < size).all(1)
    return px[:, 1] * size + px[:, 0], inside


Visibility = Literal["zbuffer", "raycast"]


def colours_from_views(vertices: np.ndarray, faces: np.ndarray, views: Sequence[tuple[torch.Tensor, Camera]],
                       fallback: np.ndarray, *, tolerance: float = 0.01,
                       method: Visibility = "zbuffer") -> ViewColours:
    """Colour each vertex from the views that see it (blended by |cos|), else ``fallback (V, 3)``;
    ``method``: the visibility twin (module docstring)."""
    if vertices.ndim != 2 or vertices.shape[1] != 3 or fallback.shape != vertices.shape:
        raise ValueError(f"vertices and fallback must both be (V, 3), got {vertices.shape} and {fallback.shape}")
    if method not in ("zbuffer", "raycast"):
        raise ValueError(f"method must be 'zbuffer' or 'raycast', got {method!r}")
    if len(vertices) == 0:
        return ViewColours(colors=fallback.astype(np.float32), weights=np.zeros((0, len(views)), np.float32))
    normals = vertex_normals(vertices, faces)
    if method == "zbuffer":
        splats = Splats.of(vertices, faces) if len(faces) else None  # one set of samples for every view
        weights = np.stack([zbuffer_visibility(vertices, faces, normals, cam, tolerance=tolerance, splats=splats)
                            for _, cam in views], 1)
    else:
        from refu.data.render import RayCaster

        caster = RayCaster(vertices, faces) if len(faces) else None  # one scene for every view
        weights = np.stack([visibility(vertices, faces, normals, cam, tolerance=tolerance, caster=caster)
                            for _, cam in views], 1)
    samples = np.stack([sample_colours(img, cam, vertices) for img, cam in views], 1)  # (V, K, 3)
    total = weights.sum(1, keepdims=True)
    blended = (weights[..., None] * samples).sum(1) / np.maximum(total, 1e-12)
    colors = np.where(total > 0, blended, fallback).astype(np.float32)
    return ViewColours(colors=colors, weights=(weights / np.maximum(total, 1e-12)).astype(np.float32))


def render_vertex_colours(vertices: np.ndarray, faces: np.ndarray, colors: np.ndarray, camera: Camera, *,
                          background: Sequence[float] = (1.0, 1.0, 1.0)) -> np.ndarray:
    """(H, W, 3) float32 unlit picture of a mesh with per-vertex colours (barycentric interpolation of the
    first hit at each pixel centre), e.g. gamma colours for display."""
    from refu.data.render import RayCaster

    H = W = camera.resolution
    bg = np.broadcast_to(np.asarray(background, np.float32), (H * W, 3)).copy()
    if len(faces) == 0:
        return bg.reshape(H, W, 3)
    o, d = camera.rays()
    hits = RayCaster(vertices, faces).cast(o.reshape(-1, 3), d.reshape(-1, 3))
    hit = hits.hit
    corners = colors[faces[hits.face_ids[hit]]]  # (n, 3, 3)
    bg[hit] = (hits.barycentrics[hit][..., None] * corners).sum(1)
    return bg.reshape(H, W, 3).clip(0, 1)
