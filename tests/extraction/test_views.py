"""Vertex visibility and colours from views: the z-buffer twin against the ray-cast reference."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh
from skimage.measure import marching_cubes

from refu.cameras import Camera
from refu.extraction.views import Splats, colours_from_views, vertex_normals, visibility, zbuffer_visibility


def _two_spheres() -> tuple[np.ndarray, np.ndarray, int]:
    """A small sphere (radius 0.2 at z = +0.5, towards the yaw-0 camera) in front of a large one (radius
    0.5 at the origin); returns vertices, faces and the number of the small sphere's vertices (first)."""
    small = trimesh.creation.icosphere(subdivisions=4, radius=0.2)
    small.apply_translation([0.0, 0.0, 0.75])
    large = trimesh.creation.icosphere(subdivisions=5, radius=0.5)
    both = trimesh.util.concatenate([small, large])
    return both.vertices.astype(np.float32), both.faces.astype(np.int64), len(small.vertices)


def _body_like() -> tuple[np.ndarray, np.ndarray]:
    """A marching-cubes mesh (a reconstruction's kind of mesh, 128^3) of a torso with an arm crossed in
    front of it and a head."""
    n = 128
    c = (np.arange(n) + 0.5) / n * 2 - 1
    z, y, x = np.meshgrid(c, c, c, indexing="ij")
    torso = ((x / 0.3) ** 2 + (y / 0.6) ** 2 + (z / 0.18) ** 2) - 1
    head = np.sqrt(x ** 2 + (y - 0.75) ** 2 + z ** 2) / 0.15 - 1
    # A capsule across the front of the torso (the crossed arm), 6 cm in front of it.
    t = np.clip(x, -0.35, 0.35)
    arm = np.sqrt((x - t) ** 2 + (y + 0.1) ** 2 + (z - 0.3) ** 2) / 0.07 - 1
    occupancy = 1.0 / (1.0 + np.exp(30.0 * np.minimum(np.minimum(torso, head), arm)))  # smooth, as a field's
    zyx, faces, _, _ = marching_cubes(occupancy, 0.5)
    vertices = ((zyx[:, ::-1] + 0.5) / n * 2 - 1).astype(np.float32)  # index (z, y, x) -> world (x, y, z)
    faces = faces.astype(np.int64)
    tri = vertices[faces].astype(np.float64)
    if np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])).sum() < 0:  # orient outwards
        faces = faces[:, ::-1].copy()
    return vertices, faces


@pytest.mark.parametrize("model", ["perspective", "orthographic"])
def test_both_twins_hide_what_the_front_sphere_covers(model):
    vertices, faces, n_small = _two_spheres()
    normals = vertex_normals(vertices, faces)
    camera = Camera(model=model, resolution=256)
    z = zbuffer_visibility(vertices, faces, normals, camera)
    r = visibility(vertices, faces, normals, camera)
    large = vertices[n_small:]
    behind = (np.hypot(large[:, 0], large[:, 1]) < 0.12) & (large[:, 2] > 0)  # in the small sphere's shadow
    assert behind.sum() > 20
    for weights in (z, r):
        assert (weights[n_small:][behind] == 0).all()  # covered by the small sphere
        front = vertices[:n_small, 2] > 0.75 + 0.15
        assert (weights[:n_small][front] > 0.5).all()  # the small sphere's front faces the camera
        assert (weights[n_small:][large[:, 2] < -0.05] == 0).all()  # the far side faces away
    assert ((z > 0) == (r > 0)).mean() > 0.98


def test_the_twins_agree_on_a_reconstruction_like_mesh():
    vertices, faces = _body_like()
    normals = vertex_normals(vertices, faces)
    splats = Splats.of(vertices, faces)
    for yaw in (0.0, 180.0, 60.0):
        camera = Camera(yaw=yaw, resolution=256)
        z = zbuffer_visibility(vertices, faces, normals, camera, splats=splats)
        r = visibility(vertices, faces, normals, camera)
        agree = ((z > 0) == (r > 0)).mean()
        squarely = np.maximum(z, r) > 0.4  # seen squarely by either (grazing vertices may go either way)
        agree_squarely = ((z > 0) == (r > 0))[squarely].mean()
        assert agree > 0.96 and agree_squarely > 0.97, (yaw, agree, agree_squarely)
        both = (z > 0) & (r > 0)
        np.testing.assert_allclose(z[both], r[both], atol=1e-5)  # the same |cos| where both see the vertex
    # The torso behind the arm is hidden from the front camera.
    camera = Camera(resolution=256)
    z = zbuffer_visibility(vertices, faces, normals, camera)
    behind_arm = (np.abs(vertices[:, 0]) < 0.2) & (np.abs(vertices[:, 1] + 0.1) < 0.03) & \
        (np.abs(vertices[:, 2] - 0.18) < 0.03)
    assert behind_arm.sum() > 5 and (z[behind_arm] == 0).all()


def test_colours_come_from_the_views_that_see_the_vertex_else_the_fallback():
    vertices, faces, n_small = _two_spheres()
    red = torch.zeros(3, 64, 64)
    red[0] = 1.0
    fallback = np.full(vertices.shape, 0.5, np.float32)
    for method in ("zbuffer", "raycast"):
        out = colours_from_views(vertices, faces, [(red, Camera(resolution=64))], fallback, method=method)
        seen = out.weights[:, 0] > 0
        np.testing.assert_allclose(out.colors[seen], np.array([[1.0, 0.0, 0.0]] * int(seen.sum())), atol=1e-6)
        np.testing.assert_array_equal(out.colors[~seen], fallback[~seen])
        assert 0.2 < seen.mean() < 0.6
    with pytest.raises(ValueError, match="zbuffer"):
        colours_from_views(vertices, faces, [(red, Camera())], fallback, method="splat")


def test_a_mesh_without_faces_is_seen_nowhere():
    vertices = np.zeros((4, 3), np.float32)
    faces = np.zeros((0, 3), np.int64)
    assert (zbuffer_visibility(vertices, faces, np.zeros_like(vertices), Camera()) == 0).all()
