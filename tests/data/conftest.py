"""Small test meshes for the data-side tests: trimesh primitives turned into TexturedMesh objects."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from refu.data.mesh import TexturedMesh


def textured(mesh: trimesh.Trimesh, color=(0.2, 0.4, 0.6)) -> TexturedMesh:
    """A TexturedMesh with one vertex colour everywhere, or ``color(vertices (V, 3)) -> (V, 3)``."""
    vertices = np.asarray(mesh.vertices, dtype=np.float64)
    colors = color(vertices) if callable(color) else np.broadcast_to(np.asarray(color, np.float32),
                                                                     vertices.shape)
    return TexturedMesh(vertices, np.asarray(mesh.faces), vertex_colors=np.array(colors, np.float32))


def concatenated(*meshes: TexturedMesh) -> TexturedMesh:
    """The union of vertex-coloured meshes as one TexturedMesh (shells kept separate, not merged)."""
    offsets = np.cumsum([0] + [len(m.vertices) for m in meshes[:-1]])
    return TexturedMesh(np.concatenate([m.vertices for m in meshes]),
                        np.concatenate([m.faces + o for m, o in zip(meshes, offsets)]),
                        vertex_colors=np.concatenate([m.vertex_colors for m in meshes]))


def box(extents, center=(0.0, 0.0, 0.0), color=(0.2, 0.4, 0.6)) -> TexturedMesh:
    """Axis-aligned box with outward faces."""
    mesh = trimesh.creation.box(extents=extents)
    mesh.apply_translation(center)
    return textured(mesh, color)


def sphere(radius: float, subdivisions: int = 3, color=(0.2, 0.4, 0.6)) -> TexturedMesh:
    """Icosphere centred on the origin (vertices on the sphere, faces slightly inside it)."""
    return textured(trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius), color)


@pytest.fixture
def meshes():
    """The helpers above, as a namespace: ``meshes.box(...)``, ``meshes.sphere(...)``, ..."""
    import types

    return types.SimpleNamespace(textured=textured, concatenated=concatenated, box=box, sphere=sphere)
