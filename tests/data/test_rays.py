"""Tests of the volume-rendering ray sampler: rays match the pixels of the view they came from."""

from __future__ import annotations

import numpy as np
import pytest

from refu.cameras import Camera
from refu.data.rays import DEFAULT_RAYS, random_view_camera, sample_rays
from refu.data.render import MeshRenderer


def _scene(meshes):
    return meshes.concatenated(
        meshes.sphere(0.5, subdivisions=2, color=lambda v: np.clip(v + 0.5, 0, 1)),
        meshes.box((0.3, 0.3, 0.3), center=(0.6, -0.5, 0.2), color=(0.9, 0.1, 0.3)))


def _pixels(uv: np.ndarray, r: int) -> tuple[np.ndarray, np.ndarray]:
    """Row, column of the pixel whose centre is at normalised ``uv``."""
    col = np.round(((uv[:, 0] + 1.0) * r - 1.0) / 2.0).astype(int)
    row = np.round(((uv[:, 1] + 1.0) * r - 1.0) / 2.0).astype(int)
    return row, col


@pytest.mark.parametrize("model", ["perspective", "orthographic"])
def test_ray_colours_equal_the_rendered_pixels(model, meshes):
    camera = Camera(model=model, yaw=140.0, pitch=10.0, resolution=48)
    renderer = MeshRenderer(_scene(meshes))
    view = renderer.render(camera, background=(0.0, 0.5, 1.0))
    rays = sample_rays(camera, view, 300, np.random.default_rng(0), foreground_fraction=0.3)
    for name in ("origins", "directions", "colors", "uv"):
        assert getattr(rays, name).dtype == np.float32, name
    assert rays.origins.shape == (300, 3) and rays.near.shape == (300,) and rays.mask.shape == (300,)
    row, col = _pixels(rays.uv.astype(np.float64), 48)
    np.testing.assert_allclose(camera.pixel_centres()[row, col], rays.uv, atol=1e-6)
    np.testing.assert_array_equal(rays.colors, view.rgb[row, col])
    np.testing.assert_array_equal(rays.mask, view.mask[row, col])
    assert len(set(zip(row.tolist(), col.tolist()))) == 300  # distinct pixels
    assert rays.mask.sum() == 90  # the asked-for share of foreground rays
    np.testing.assert_allclose(rays.colors[rays.mask == 0], np.broadcast_to([0.0, 0.5, 1.0], (210, 3)))
    # Re-casting the sampled rays hits the mesh exactly where the mask says, at the rendered depth.
    hits = renderer.cast(rays.origins, rays.directions)
    np.testing.assert_array_equal(hits.hit, rays.mask > 0)
    # The rays are the camera's, and the box interval brackets every hit.
    origins, directions = camera.rays(rays.uv.astype(np.float64))
    np.testing.assert_allclose(rays.origins, origins, atol=1e-5)
    np.testing.assert_allclose(rays.directions, directions, atol=1e-6)
    assert (rays.far > rays.near).all()
    t, hit = hits.t, hits.hit
    assert ((t[hit] >= rays.near[hit] - 1e-4) & (t[hit] <= rays.far[hit] + 1e-4)).all()
    entry = rays.origins + rays.near[:, None] * rays.directions
    np.testing.assert_allclose(np.abs(entry).max(axis=1), 1.0, atol=1e-4)


def test_few_foreground_pixels_fill_up_with_background(meshes):
    camera = Camera(model="orthographic", resolution=32)
    tiny = meshes.box((0.1, 0.1, 0.1))  # covers 4 pixel centres
    view = MeshRenderer(tiny).render(camera)
    n_fg = int(view.mask.sum())
    assert 0 < n_fg < 10
    rays = sample_rays(camera, view, DEFAULT_RAYS, np.random.default_rng(1))
    assert len(rays.mask) == DEFAULT_RAYS and rays.mask.sum() == n_fg
    row, col = _pixels(rays.uv.astype(np.float64), 32)
    assert len(set(zip(row.tolist(), col.tolist()))) == DEFAULT_RAYS


def test_more_rays_than_pixels_covers_every_pixel(meshes):
    camera = Camera(resolution=4)
    view = MeshRenderer(meshes.sphere(0.5, subdivisions=1)).render(camera)
    rays = sample_rays(camera, view, 40, np.random.default_rng(2))
    row, col = _pixels(rays.uv.astype(np.float64), 4)
    assert len(rays.uv) == 40 and len(set(zip(row.tolist(), col.tolist()))) == 16
    np.testing.assert_array_equal(rays.mask, view.mask[row, col])


def test_random_view_camera_draws_yaws_uniformly():
    base = Camera(model="orthographic", pitch=5.0, resolution=64)
    rng = np.random.default_rng(3)
    cameras = [random_view_camera(base, rng) for _ in range(2000)]
    yaws = np.array([c.yaw for c in cameras])
    assert (yaws >= 0).all() and (yaws < 360).all()
    np.testing.assert_allclose(np.histogram(yaws, bins=4, range=(0, 360))[0] / 2000, 0.25, atol=0.04)
    assert all(c.pitch == 5.0 and c.model == "orthographic" and c.resolution == 64 for c in cameras)


def test_bad_inputs_are_named(meshes):
    camera = Camera(resolution=8)
    view = MeshRenderer(meshes.sphere(0.5, subdivisions=1)).render(camera)
    rng = np.random.default_rng(0)
    with pytest.raises(ValueError, match="resolution"):
        sample_rays(camera.with_resolution(16), view, 10, rng)
    with pytest.raises(ValueError, match="foreground_fraction"):
        sample_rays(camera, view, 10, rng, foreground_fraction=2.0)
    with pytest.raises(TypeError, match="view"):
        sample_rays(camera, view.rgb, 10, rng)
    with pytest.raises(TypeError, match="rng"):
        random_view_camera(camera, 3)
