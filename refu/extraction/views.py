"""Vertex colours read from images: the "refined" mesh of the pipeline (paper 4.2's texture comparison),
initial-stage geometry coloured from the source image where the source camera sees it and from the
refined back view where the back camera sees it, so the refinement's effect on texture shows before
fusion.

Visibility is a depth test against a ray-cast depth map of the mesh itself (Embree, ``refu.data.render``):
a vertex is seen by a camera when its camera-frame depth is within ``tolerance`` (world units) of the
first hit at its pixel, and its normal faces the camera. Where both cameras see a vertex (silhouette
sides) the two colours blend by how squarely each camera sees it (|cos| of the normal to the view ray);
where neither does, the fallback colour (the field's c') stays. Images are ``(3, H, W)`` sRGB in [0, 1],
row 0 at the top, sampled bilinearly at ``Camera.project`` (``align_corners=False``).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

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
    tri = vertices[faces].astype(np.float64)
    fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    # Scatter-add per axis with bincount (numpy's add.at is ~10x slower on 100k faces).
    index = faces.reshape(-1)
    vn = np.stack([np.bincount(index, weights=np.repeat(fn[:, a], 3), minlength=len(vertices)) for a in range(3)], 1)
    return (vn / np.maximum(np.linalg.norm(vn, axis=1, keepdims=True), 1e-12)).astype(np.float32)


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


def colours_from_views(vertices: np.ndarray, faces: np.ndarray, views: Sequence[tuple[torch.Tensor, Camera]],
                       fallback: np.ndarray, *, tolerance: float = 0.01) -> ViewColours:
    """Colour each vertex from the views that see it (blended by |cos|), else ``fallback (V, 3)``."""
    if vertices.ndim != 2 or vertices.shape[1] != 3 or fallback.shape != vertices.shape:
        raise ValueError(f"vertices and fallback must both be (V, 3), got {vertices.shape} and {fallback.shape}")
    if len(vertices) == 0:
        return ViewColours(colors=fallback.astype(np.float32), weights=np.zeros((0, len(views)), np.float32))
    from refu.data.render import RayCaster

    normals = vertex_normals(vertices, faces)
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
