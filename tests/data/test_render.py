"""Tests of the Embree renderer: barycentric convention, colour, exact depth, silhouettes, mirroring."""

from __future__ import annotations

import math

import numpy as np
import pytest

from refu.cameras import Camera
from refu.data.mesh import TexturedMesh
from refu.data.render import MeshRenderer, RayCaster, load_view, render_views, save_view

MODELS = ("perspective", "orthographic")


def _triangle() -> TexturedMesh:
    vertices = np.array([[-0.5, -0.4, 0.1], [0.6, -0.3, 0.1], [0.0, 0.7, 0.1]])
    colors = np.eye(3, dtype=np.float32)  # corner 0 red, 1 green, 2 blue
    return TexturedMesh(vertices, np.array([[0, 1, 2]]), vertex_colors=colors)


def test_barycentric_convention_recovers_known_weights():
    mesh = _triangle()
    renderer = MeshRenderer(mesh)
    rng = np.random.default_rng(0)
    w = rng.dirichlet([1.0, 1.0, 1.0], size=50)
    points = w @ mesh.vertices
    origins = points + np.array([0.0, 0.0, 2.0])
    hits = renderer.cast(origins, np.tile([0.0, 0.0, -1.0], (50, 1)))
    assert (hits.face_ids == 0).all()
    np.testing.assert_allclose(hits.barycentrics, w, atol=1e-5)
    np.testing.assert_allclose(hits.t, 2.0, atol=1e-5)
    # Corner colours are the identity, so the colour at a hit is its barycentric weights.
    np.testing.assert_allclose(mesh.colors_at(hits.face_ids, hits.barycentrics), w, atol=1e-5)


def test_render_of_triangle_interpolates_corner_colours():
    view = MeshRenderer(_triangle()).render(Camera(model="orthographic", resolution=64))
    # The pixel containing the point with corner weights (0.5, 0.35, 0.15); orthographic yaw 0 maps
    # world (x, y) to uv (x, -y), and pixel i of W covers uv in [-1 + 2 i / W, -1 + 2 (i + 1) / W).
    target = np.array([0.5, 0.35, 0.15]) @ _triangle().vertices
    col = int((target[0] + 1) / 2 * 64)
    row = int((-target[1] + 1) / 2 * 64)
    np.testing.assert_allclose(view.rgb[row, col], [0.5, 0.35, 0.15], atol=0.03)
    assert view.mask[row, col] == 1.0


def test_misses_are_marked():
    hits = RayCaster(_triangle().vertices, _triangle().faces).cast(
        np.array([[3.0, 3.0, 1.0], [0.0, 0.0, 1.0]]), np.array([[0.0, 0.0, -1.0], [0.0, 0.0, 1.0]]))
    assert (hits.face_ids == -1).all() and not hits.hit.any()
    assert np.isinf(hits.t).all()
    assert (hits.barycentrics == 0).all()


@pytest.mark.parametrize("model", MODELS)
def test_cube_front_face_colour_depth_and_silhouette(model, meshes):
    cube = meshes.box((1.0, 1.0, 1.0), color=(0.2, 0.4, 0.6))
    camera = Camera(model=model, distance=10.0, resolution=32)
    view = MeshRenderer(cube).render(camera, background=(0.0, 1.0, 0.0))
    uv = camera.pixel_centres()
    # Front face z = 0.5 seen from +Z: camera depth 9.5 everywhere on it; its silhouette is a square
    # of half-size 0.5 (orthographic) or 0.5 * 10 / 9.5 (perspective) in normalised coordinates.
    half = 0.5 if model == "orthographic" else 0.5 * 10.0 / 9.5
    expected = (np.abs(uv) < half).all(axis=-1)
    np.testing.assert_array_equal(view.mask, expected.astype(np.float32))
    np.testing.assert_allclose(view.depth[expected], 9.5, atol=1e-5)
    assert (view.depth[~expected] == 0).all()
    np.testing.assert_allclose(view.rgb[expected], np.broadcast_to([0.2, 0.4, 0.6], (expected.sum(), 3)),
                               atol=1e-6)
    np.testing.assert_array_equal(view.rgb[~expected],
                                  np.broadcast_to([0.0, 1.0, 0.0], ((~expected).sum(), 3)))
    assert view.rgb.dtype == np.float32 and view.depth.dtype == np.float32 and view.mask.dtype == np.float32
    assert (view.face_ids[expected] >= 0).all() and (view.face_ids[~expected] == -1).all()


@pytest.mark.parametrize("model", MODELS)
@pytest.mark.parametrize("yaw, pitch", [(0.0, 0.0), (90.0, 0.0), (180.0, 0.0), (37.0, 0.0), (251.0, 0.0),
                                        (0.0, 90.0), (0.0, -90.0), (30.0, 20.0)])
def test_centre_ray_depth_at_any_yaw_and_pitch(model, yaw, pitch, meshes):
    cube = meshes.box((1.0, 1.0, 1.0))
    camera = Camera(model=model, yaw=yaw, pitch=pitch, distance=6.0, half_extent=0.8, resolution=2)
    view = MeshRenderer(cube).render(camera)
    # The four pixel centres of a 2x2 image are at uv = +-0.5 (0.4 world units off the axis, well
    # inside the cube's outline): check each depth against the analytic ray-cube intersection.
    origins, directions = camera.rays()
    near, _ = camera.box_interval(origins, directions, bound=0.5)
    hit_point = origins + near[..., None] * directions
    _, expected_depth = camera.project(hit_point)
    np.testing.assert_array_equal(view.mask, np.ones((2, 2), np.float32))
    np.testing.assert_allclose(view.depth, expected_depth, atol=2e-5)


@pytest.mark.parametrize("model", MODELS)
def test_sphere_mask_matches_analytic_silhouette_within_a_pixel(model, meshes):
    radius, distance, res = 0.7, 3.0, 64
    ball = meshes.sphere(radius, subdivisions=4)
    camera = Camera(model=model, distance=distance, resolution=res, yaw=23.0, pitch=11.0)
    view = MeshRenderer(ball).render(camera)
    r_uv = radius if model == "orthographic" else radius / math.sqrt(1 - (radius / distance) ** 2)
    dist = np.linalg.norm(camera.pixel_centres(), axis=-1)
    pixel = 2.0 / res
    clearly_in, clearly_out = dist < r_uv - pixel, dist > r_uv + pixel
    assert (view.mask[clearly_in] == 1).all() and (view.mask[clearly_out] == 0).all()
    # The mask's area agrees with the disc's to within the boundary band.
    area = view.mask.sum() * pixel**2
    assert abs(area - math.pi * r_uv**2) < 2 * math.pi * r_uv * pixel


@pytest.mark.parametrize("model", MODELS)
def test_yaw_180_of_asymmetric_object_is_the_mirror_image(model, meshes):
    # Asymmetric in x and y, symmetric in z: the back view is exactly the left-right mirror.
    red = meshes.box((0.37, 0.53, 0.41), center=(0.43, 0.21, 0.0), color=(1.0, 0.0, 0.0))
    blue = meshes.box((0.29, 0.71, 0.33), center=(-0.39, -0.17, 0.0), color=(0.0, 0.0, 1.0))
    renderer = MeshRenderer(meshes.concatenated(red, blue))
    camera = Camera(model=model, resolution=48)
    front, back = renderer.render(camera), renderer.render(camera.with_yaw(180.0))
    # +X is the viewer's right in the source view: red sits in the right half at yaw 0, left at 180.
    red_pixels = (front.rgb[..., 0] > 0.5) & (front.mask > 0)
    assert red_pixels[:, 24:].sum() > 0 and red_pixels[:, :24].sum() == 0
    np.testing.assert_array_equal(back.mask, front.mask[:, ::-1])
    np.testing.assert_allclose(back.rgb, front.rgb[:, ::-1], atol=1e-6)
    np.testing.assert_allclose(back.depth, front.depth[:, ::-1], atol=1e-5)


def test_uv_texture_mesh_renders_its_texture():
    # A quad facing +Z whose texture is red on the left half and green on the right.
    vertices = np.array([[-0.8, -0.8, 0.0], [0.8, -0.8, 0.0], [0.8, 0.8, 0.0], [-0.8, 0.8, 0.0]])
    faces = np.array([[0, 1, 2], [0, 2, 3]])
    corner_uv = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]], np.float32)
    texture = np.zeros((4, 4, 3), np.float32)
    texture[:, :2, 0] = 1.0
    texture[:, 2:, 1] = 1.0
    quad = TexturedMesh(vertices, faces, face_uvs=corner_uv[faces], texture=texture)
    view = MeshRenderer(quad).render(Camera(model="orthographic", resolution=20))
    np.testing.assert_allclose(view.rgb[10, 3], [1.0, 0.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(view.rgb[10, 16], [0.0, 1.0, 0.0], atol=1e-6)


def test_render_views_equals_single_renders_and_files_round_trip(tmp_path, meshes):
    mesh = meshes.sphere(0.6, subdivisions=2, color=lambda v: v * 0.5 + 0.5)
    camera = Camera(resolution=24)
    views = render_views(mesh, camera, [0.0, 120.0])
    single = MeshRenderer(mesh).render(camera.with_yaw(120.0))
    np.testing.assert_array_equal(views[1].rgb, single.rgb)
    np.testing.assert_array_equal(views[1].depth, single.depth)
    save_view(views[1], tmp_path, "yaw120")
    loaded = load_view(tmp_path, "yaw120")
    assert loaded.face_ids is None
    np.testing.assert_array_equal(loaded.mask, single.mask)
    np.testing.assert_allclose(loaded.rgb, single.rgb, atol=0.5 / 255 + 1e-6)
    np.testing.assert_allclose(loaded.depth, single.depth, atol=0.5 / 4096 + 1e-6)


def test_bad_inputs_are_named(meshes):
    renderer = MeshRenderer(meshes.box((1.0, 1.0, 1.0)))
    with pytest.raises(ValueError, match="origins"):
        renderer.cast(np.zeros((4, 2)), np.zeros((4, 2)))
    with pytest.raises(ValueError, match="directions"):
        renderer.cast(np.zeros((4, 3)), np.zeros((3, 3)))
    with pytest.raises(ValueError, match="background"):
        renderer.render(Camera(resolution=4), background=(1.0, 1.0))
    with pytest.raises(TypeError, match="mesh"):
        MeshRenderer((np.zeros((3, 3)), np.zeros((1, 3))))
