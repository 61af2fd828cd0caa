"""Tests of the surface, occupancy and colour point samplers."""

from __future__ import annotations

import numpy as np
import pytest

from refu.data.points import (DEFAULT_POINTS, sample_color_points, sample_occupancy_points,
                              sample_surface)


def test_surface_samples_lie_on_faces_area_weighted(meshes):
    extents = np.array([2.0, 1.0, 0.5])
    cuboid = meshes.box(extents)
    s = sample_surface(cuboid, 20000, np.random.default_rng(0))
    assert s.points.shape == (20000, 3) and s.points.dtype == np.float32
    assert s.normals.dtype == np.float32 and s.barycentrics.dtype == np.float32
    # On the surface: the largest |coordinate / half-extent| is 1 for every point.
    np.testing.assert_allclose(np.abs(s.points / (extents / 2)).max(axis=1), 1.0, atol=1e-6)
    # Each point is its barycentric combination of its face, with weights in the triangle.
    corners = cuboid.vertices[cuboid.faces[s.face_ids]]
    np.testing.assert_allclose(np.einsum("nk,nkc->nc", s.barycentrics, corners), s.points, atol=1e-6)
    assert (s.barycentrics >= -1e-7).all()
    np.testing.assert_allclose(s.barycentrics.sum(axis=1), 1.0, atol=1e-6)
    np.testing.assert_allclose(s.normals, cuboid.face_normals[s.face_ids], atol=1e-6)
    # Area weighting: the share of points on each pair of opposite faces follows its area.
    axis = np.abs(s.normals).argmax(axis=1)
    areas = np.array([extents[1] * extents[2], extents[0] * extents[2], extents[0] * extents[1]])
    share = np.bincount(axis, minlength=3) / len(axis)
    np.testing.assert_allclose(share, areas / areas.sum(), atol=0.015)
    # Uniform within a face: the mean over the +Z face is its centre.
    top = s.normals[:, 2] > 0.5
    np.testing.assert_allclose(s.points[top, :2].mean(axis=0), [0.0, 0.0], atol=0.03)


def test_zero_area_faces_are_never_sampled(meshes):
    cuboid = meshes.box((1.0, 1.0, 1.0))
    degenerate = np.array([[0, 0, 1], [2, 2, 2]])  # zero-area faces, first and last
    mesh = type(cuboid)(cuboid.vertices, np.concatenate([degenerate[:1], cuboid.faces, degenerate[1:]]),
                        vertex_colors=cuboid.vertex_colors)
    s = sample_surface(mesh, 5000, np.random.default_rng(5))
    assert s.face_ids.min() >= 1 and s.face_ids.max() <= len(cuboid.faces)
    assert np.isfinite(s.normals).all()


def test_samplers_are_seeded_by_the_generator(meshes):
    ball = meshes.sphere(0.6, subdivisions=2)
    a = sample_occupancy_points(ball, 300, np.random.default_rng(7))
    b = sample_occupancy_points(ball, 300, np.random.default_rng(7))
    c = sample_occupancy_points(ball, 300, np.random.default_rng(8))
    np.testing.assert_array_equal(a.points, b.points)
    np.testing.assert_array_equal(a.alpha, b.alpha)
    assert not np.array_equal(a.points, c.points)
    d = sample_color_points(ball, 300, np.random.default_rng(7))
    e = sample_color_points(ball, 300, np.random.default_rng(7))
    np.testing.assert_array_equal(d.points, e.points)


@pytest.mark.parametrize("method", ["winding", "parity"])
def test_occupancy_points_labels_and_distribution(method, meshes):
    radius = 0.6
    ball = meshes.sphere(radius, subdivisions=3)
    n, fraction = DEFAULT_POINTS, 0.1
    occ = sample_occupancy_points(ball, n, np.random.default_rng(1), sigma=(0.05,),
                                  uniform_fraction=fraction, method=method)
    assert occ.points.shape == (n, 3) and occ.points.dtype == np.float32
    assert occ.alpha.shape == (n,) and occ.alpha.dtype == np.float32
    assert set(np.unique(occ.alpha)) <= {0.0, 1.0}
    r = np.linalg.norm(occ.points.astype(np.float64), axis=1)
    away = np.abs(r - radius) > 0.01
    np.testing.assert_array_equal(occ.alpha[away], (r[away] < radius).astype(np.float32))
    # Near-surface part: radial offsets of an isotropic Gaussian have the standard deviation sigma.
    n_uniform = int(round(n * fraction))
    offset = r[: n - n_uniform] - radius
    # (the mean is biased outwards by |tangential offset|^2 / 2r = sigma^2 / r on a sphere)
    assert abs(offset.std() - 0.05) < 0.005 and abs(offset.mean() - 0.05**2 / radius) < 0.003
    # Uniform part: fills the box.
    uniform = occ.points[n - n_uniform:]
    assert np.abs(uniform).max() <= 1.0 and np.abs(uniform).max(axis=0).min() > 0.9


def test_occupancy_sigma_mixture_shows_both_bands(meshes):
    ball = meshes.sphere(0.6, subdivisions=3)
    occ = sample_occupancy_points(ball, 4000, np.random.default_rng(2), sigma=(0.1, 0.01),
                                  uniform_fraction=0.0)
    offset = np.abs(np.linalg.norm(occ.points.astype(np.float64), axis=1) - 0.6)
    # Half the points come from the 0.01 band: far more within 0.02 than a single 0.1 band gives.
    within = (offset < 0.02).mean()
    assert 0.5 < within < 0.62  # ~0.5 * 0.95 (narrow band) + 0.5 * 0.16 (wide band)


def test_colour_points_carry_the_colour_of_their_surface(meshes):
    red = meshes.box((0.5, 0.8, 0.5), center=(-0.5, 0.0, 0.0), color=(1.0, 0.0, 0.0))
    blue = meshes.box((0.4, 0.6, 0.4), center=(0.5, 0.1, 0.0), color=(0.0, 0.0, 1.0))
    mesh = meshes.concatenated(red, blue)
    samples = sample_color_points(mesh, 2000, np.random.default_rng(3), sigma_normal=0.01)
    assert samples.points.shape == (2000, 3) and samples.colors.shape == (2000, 3)
    assert samples.points.dtype == np.float32 and samples.colors.dtype == np.float32
    left = samples.points[:, 0] < 0
    np.testing.assert_allclose(samples.colors[left], np.broadcast_to([1, 0, 0], (left.sum(), 3)), atol=1e-6)
    np.testing.assert_allclose(samples.colors[~left], np.broadcast_to([0, 0, 1], ((~left).sum(), 3)),
                               atol=1e-6)
    # Area weighting across the two shells.
    area_red, area_blue = red.face_areas.sum(), blue.face_areas.sum()
    assert abs(left.mean() - area_red / (area_red + area_blue)) < 0.04


def test_colour_points_follow_normals_and_interpolate_vertex_colours(meshes):
    ball = meshes.sphere(0.5, subdivisions=3, color=lambda v: v + 0.5)  # colour = position + 0.5
    on = sample_color_points(ball, 1000, np.random.default_rng(4), sigma_normal=0.0)
    np.testing.assert_allclose(on.colors, on.points + 0.5, atol=1e-5)  # linear in the face
    off = sample_color_points(ball, 3000, np.random.default_rng(4), sigma_normal=0.02)
    offset = np.linalg.norm(off.points.astype(np.float64), axis=1) - 0.5
    assert abs(offset.std() - 0.02) < 0.003
    # The colour is that of the surface point it came from (colour - 0.5 recovers it), and the point
    # sits off it along that face's normal, which is nearly radial on an icosphere.
    origin = off.colors.astype(np.float64) - 0.5
    assert np.all(np.abs(np.linalg.norm(origin, axis=1) - 0.5) < 0.005)
    moved = off.points - origin
    radial = origin / np.linalg.norm(origin, axis=1, keepdims=True)
    sine = np.linalg.norm(np.cross(moved, radial), axis=1) / np.maximum(np.linalg.norm(moved, axis=1), 1e-9)
    assert np.all(sine[np.linalg.norm(moved, axis=1) > 1e-3] < 0.1)


def test_bad_inputs_are_named(meshes):
    ball = meshes.sphere(0.5, subdivisions=1)
    rng = np.random.default_rng(0)
    with pytest.raises(ValueError, match="sigma"):
        sample_occupancy_points(ball, 10, rng, sigma=())
    with pytest.raises(ValueError, match="uniform_fraction"):
        sample_occupancy_points(ball, 10, rng, uniform_fraction=1.5)
    with pytest.raises(TypeError, match="rng"):
        sample_surface(ball, 10, 0)
    with pytest.raises(ValueError, match="n must"):
        sample_color_points(ball, -1, rng)
    with pytest.raises(TypeError, match="mesh"):
        sample_surface((ball.vertices, ball.faces), 10, rng)
