"""The textured triangle mesh every data-side module passes around (subjects, scans, bodies).

Colour comes either from per-vertex sRGB colours or from a UV texture (as real scans have); the one
function :meth:`TexturedMesh.colors_at` hides which, so the renderer and the point samplers never ask.
Vertices are in whatever frame the caller says (metres in our axes before normalisation, world box
after); faces are counter-clockwise seen from outside (outward normals).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np


@dataclass(frozen=True, eq=False)
class TexturedMesh:
    """Triangle mesh with vertex colours or a UV texture (sRGB, [0, 1])."""

    vertices: np.ndarray
    """(V, 3) float64 positions."""
    faces: np.ndarray
    """(F, 3) int64 vertex indices, counter-clockwise seen from outside."""
    vertex_colors: np.ndarray | None = None
    """(V, 3) float32 sRGB in [0, 1], or None when the mesh has a texture."""
    face_uvs: np.ndarray | None = None
    """(F, 3, 2) float32 texture coordinates per face corner (u right, v up, OBJ convention)."""
    texture: np.ndarray | None = None
    """(H, W, 3) float32 sRGB texture image in [0, 1], row 0 at the top."""

    def __post_init__(self) -> None:
        v = np.asarray(self.vertices, dtype=np.float64)
        f = np.asarray(self.faces, dtype=np.int64)
        if v.ndim != 2 or v.shape[1] != 3:
            raise ValueError(f"vertices must be (V, 3), got {v.shape}")
        if f.ndim != 2 or f.shape[1] != 3:
            raise ValueError(f"faces must be (F, 3), got {f.shape}")
        if len(f) and (f.min() < 0 or f.max() >= len(v)):
            raise ValueError("faces index vertices that do not exist")
        if not np.isfinite(v).all():
            raise ValueError("vertices contain NaN or inf")
        object.__setattr__(self, "vertices", v)
        object.__setattr__(self, "faces", f)
        if self.vertex_colors is not None:
            c = np.asarray(self.vertex_colors, dtype=np.float32)
            if c.shape != v.shape:
                raise ValueError(f"vertex_colors must be (V, 3) = {v.shape}, got {c.shape}")
            object.__setattr__(self, "vertex_colors", np.clip(c, 0.0, 1.0))
        elif self.texture is None or self.face_uvs is None:
            raise ValueError("a TexturedMesh needs vertex_colors, or face_uvs together with a texture")
        else:
            uv = np.asarray(self.face_uvs, dtype=np.float32)
            if uv.shape != (len(f), 3, 2):
                raise ValueError(f"face_uvs must be (F, 3, 2) = ({len(f)}, 3, 2), got {uv.shape}")
            tex = np.asarray(self.texture, dtype=np.float32)
            if tex.ndim != 3 or tex.shape[2] != 3:
                raise ValueError(f"texture must be (H, W, 3), got {tex.shape}")
            object.__setattr__(self, "face_uvs", uv)
            object.__setattr__(self, "texture", tex)

    # ---------------------------------------------------------------------------- geometry
    @property
    def face_normals(self) -> np.ndarray:
        """(F, 3) unit outward normals (zero for degenerate faces)."""
        tri = self.vertices[self.faces]
        n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        length = np.linalg.norm(n, axis=1, keepdims=True)
        return np.divide(n, length, out=np.zeros_like(n), where=length > 0)

    @property
    def face_areas(self) -> np.ndarray:
        """(F,) triangle areas."""
        tri = self.vertices[self.faces]
        return 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)

    def transformed(self, scale: float, translation) -> TexturedMesh:
        """A copy with vertices ``scale * v + translation`` (colours and UVs unchanged)."""
        return replace(self, vertices=self.vertices * scale + np.asarray(translation, dtype=np.float64))

    # ------------------------------------------------------------------------------ colour
    def colors_at(self, face_ids: np.ndarray, barycentrics: np.ndarray) -> np.ndarray:
        """sRGB ``(N, 3)`` at surface points given by ``face_ids (N,)`` and ``barycentrics (N, 3)``
        (weights of the face's three corners)."""
        face_ids = np.asarray(face_ids, dtype=np.int64)
        w = np.asarray(barycentrics, dtype=np.float32)
        if w.shape != (len(face_ids), 3):
            raise ValueError(f"barycentrics must be (N, 3) with N = {len(face_ids)}, got {w.shape}")
        if self.vertex_colors is not None:
            corner = self.vertex_colors[self.faces[face_ids]]  # (N, 3 corners, 3 rgb)
            return np.einsum("nk,nkc->nc", w, corner)
        uv = np.einsum("nk,nkc->nc", w, self.face_uvs[face_ids])
        return sample_texture(self.texture, uv)

    # --------------------------------------------------------------------------------- I/O
    def save_ply(self, path: str | Path) -> None:
        """Binary PLY with 8-bit vertex colours (texture meshes are baked to vertex colours)."""
        import trimesh

        colors = self.vertex_colors if self.vertex_colors is not None else self.baked_vertex_colors()
        rgba = np.concatenate([np.round(colors * 255), np.full((len(colors), 1), 255)], axis=1)
        mesh = trimesh.Trimesh(self.vertices, self.faces, vertex_colors=rgba.astype(np.uint8), process=False)
        Path(path).write_bytes(mesh.export(file_type="ply"))

    def baked_vertex_colors(self) -> np.ndarray:
        """(V, 3) vertex colours: given ones, or the texture averaged over each vertex's corners."""
        if self.vertex_colors is not None:
            return self.vertex_colors
        corner_colors = sample_texture(self.texture, self.face_uvs.reshape(-1, 2))
        sums = np.zeros((len(self.vertices), 3), dtype=np.float64)
        counts = np.zeros(len(self.vertices), dtype=np.float64)
        np.add.at(sums, self.faces.reshape(-1), corner_colors)
        np.add.at(counts, self.faces.reshape(-1), 1.0)
        return (sums / np.maximum(counts, 1.0)[:, None]).astype(np.float32)


def sample_texture(texture: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Bilinear lookup of ``texture (H, W, 3)`` at OBJ-convention ``uv (N, 2)`` (v up, wraps)."""
    h, w = texture.shape[:2]
    x = (np.mod(uv[:, 0], 1.0)) * w - 0.5
    y = (1.0 - np.mod(uv[:, 1], 1.0)) * h - 0.5
    x0 = np.floor(x).astype(np.int64)
    y0 = np.floor(y).astype(np.int64)
    fx = (x - x0)[:, None].astype(np.float32)
    fy = (y - y0)[:, None].astype(np.float32)
    x0c, x1c = np.clip(x0, 0, w - 1), np.clip(x0 + 1, 0, w - 1)
    y0c, y1c = np.clip(y0, 0, h - 1), np.clip(y0 + 1, 0, h - 1)
    top = texture[y0c, x0c] * (1 - fx) + texture[y0c, x1c] * fx
    bottom = texture[y1c, x0c] * (1 - fx) + texture[y1c, x1c] * fx
    return (top * (1 - fy) + bottom * fy).astype(np.float32)


def load_ply(path: str | Path) -> TexturedMesh:
    """Read a PLY written by :meth:`TexturedMesh.save_ply` (or any PLY with vertex colours)."""
    import trimesh

    mesh = trimesh.load(str(path), process=False, force="mesh")
    colors = getattr(mesh.visual, "vertex_colors", None)
    if colors is None or len(colors) != len(mesh.vertices):
        raise ValueError(f"{path}: PLY has no per-vertex colours")
    return TexturedMesh(np.asarray(mesh.vertices), np.asarray(mesh.faces),
                        vertex_colors=np.asarray(colors)[:, :3].astype(np.float32) / 255.0)
