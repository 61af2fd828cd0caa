"""Tests of inside/outside labels: analytic shapes, agreement of the methods, overlapping shells."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from refu.data.inside import inside, winding_number_bruteforce
from refu.data.render import RayCaster

METHODS = ("winding", "parity")


@pytest.mark.parametrize("method", METHODS)
def test_sphere_labels_exact_away_from_the_surface(method, meshes):
    radius = 0.8
    ball = meshes.sphere(radius, subdivisions=3)  # faces at most ~0.002 inside the sphere
    points = np.random.default_rng(1).uniform(-1.2, 1.2, size=(4000, 3))
    r = np.linalg.norm(points, axis=1)
    points = points[np.abs(r - radius) > 0.01]
    np.testing.assert_array_equal(inside(ball, points, method=method),
                                  np.linalg.norm(points, axis=1) < radius)


@pytest.mark.parametrize("method", METHODS)
def test_box_labels_exact_away_from_the_surface(method, meshes):
    extents = np.array([1.2, 0.8, 1.0])
    cuboid = meshes.box(extents, center=(0.1, -0.2, 0.05))
    rng = np.random.default_rng(2)
    points = rng.uniform(-1.0, 1.0, size=(4000, 3))
    # Lattice points too: they line up with the box's faces and edges, a trap for axis-aligned rays.
    lattice = np.stack(np.meshgrid(*[np.linspace(-0.9, 0.9, 7)] * 3, indexing="ij"), -1).reshape(-1, 3)
    points = np.concatenate([points, lattice])
    local = np.abs(points - [0.1, -0.2, 0.05]) - extents / 2  # < 0 on every axis inside
    away = np.abs(local).min(axis=1) > 1e-3
    expected = (local < 0).all(axis=1)
    np.testing.assert_array_equal(inside(cuboid, points[away], method=method), expected[away])


def test_torus_winding_parity_and_bruteforce_agree():
    major, minor = 0.6, 0.25
    torus = trimesh.creation.torus(major_radius=major, minor_radius=minor, major_sections=32,
                                   minor_sections=16)
    vertices, faces = np.asarray(torus.vertices), np.asarray(torus.faces)
    points = np.random.default_rng(3).uniform(-1.0, 1.0, size=(1000, 3)) * [1.0, 1.0, 0.4]
    # Torus around +Z (trimesh's axis): distance to the core circle in the xy plane.
    core = np.hypot(np.hypot(points[:, 0], points[:, 1]) - major, points[:, 2])
    away = np.abs(core - minor) > 0.02
    exact = winding_number_bruteforce(vertices, faces, points)
    expected = core < minor
    assert expected[away].sum() > 100 and (~expected[away]).sum() > 100
    np.testing.assert_array_equal(exact[away] > 0.5, expected[away])
    # Closed, consistently oriented: the winding number is an integer (0 or 1) everywhere off it.
    np.testing.assert_allclose(exact[away], expected[away].astype(float), atol=1e-6)
    for method in METHODS:
        np.testing.assert_array_equal(inside((vertices, faces), points[away], method=method),
                                      expected[away], err_msg=method)


def test_overlapping_shells_winding_is_union_parity_is_xor(meshes):
    a = meshes.box((0.8, 0.8, 0.8), center=(-0.2, 0.0, 0.0))
    b = meshes.box((0.8, 0.8, 0.8), center=(0.2, 0.05, 0.03))
    both = meshes.concatenated(a, b)
    points = np.random.default_rng(4).uniform(-0.8, 0.8, size=(3000, 3))

    def signed(center):
        return np.abs(points - center).max(axis=1) - 0.4  # < 0 inside an axis-aligned 0.8 cube

    sa, sb = signed([-0.2, 0.0, 0.0]), signed([0.2, 0.05, 0.03])
    # Keep points away from every face of both boxes (the Chebyshev distance is exact enough here,
    # as faces sit on the planes |p - c|_i = 0.4).
    face_dist = np.minimum(np.abs(np.abs(points - [-0.2, 0.0, 0.0]) - 0.4).min(1),
                           np.abs(np.abs(points - [0.2, 0.05, 0.03]) - 0.4).min(1))
    keep = face_dist > 1e-3
    in_a, in_b = (sa < 0)[keep], (sb < 0)[keep]
    pts = points[keep]
    assert (in_a & in_b).sum() > 100 and (in_a ^ in_b).sum() > 100  # the test sees both regions
    w = winding_number_bruteforce(both.vertices, both.faces, pts)
    np.testing.assert_allclose(w, in_a.astype(float) + in_b.astype(float), atol=1e-6)
    np.testing.assert_array_equal(inside(both, pts, method="winding"), in_a | in_b)
    np.testing.assert_array_equal(inside(both, pts, method="parity"), in_a ^ in_b)


def test_bruteforce_solid_angle_of_one_cube_face_and_orientation(meshes):
    cube = meshes.box((2.0, 2.0, 2.0))
    centre = np.zeros((1, 3))
    normals = cube.face_normals
    front = normals[:, 2] > 0.5  # the two triangles of the +Z face
    # A face of a cube subtends a sixth of the sphere from the cube's centre.
    np.testing.assert_allclose(winding_number_bruteforce(cube.vertices, cube.faces[front], centre),
                               1.0 / 6.0, atol=1e-12)
    np.testing.assert_allclose(winding_number_bruteforce(cube.vertices, cube.faces, centre), 1.0,
                               atol=1e-12)
    np.testing.assert_allclose(winding_number_bruteforce(cube.vertices, cube.faces[:, ::-1], centre),
                               -1.0, atol=1e-12)


def test_fast_winding_number_close_to_bruteforce(meshes):
    import igl

    ball = meshes.sphere(0.7, subdivisions=2)
    points = np.random.default_rng(5).uniform(-1.0, 1.0, size=(500, 3))
    exact = winding_number_bruteforce(ball.vertices, ball.faces, points, chunk_elements=10_000)
    fast = igl.fast_winding_number(ball.vertices, ball.faces, points)
    np.testing.assert_allclose(fast, exact, atol=5e-3)


def test_parity_with_a_reused_caster_and_more_rays(meshes):
    ball = meshes.sphere(0.5, subdivisions=2)
    points = np.random.default_rng(6).uniform(-0.8, 0.8, size=(500, 3))
    caster = RayCaster(ball.vertices, ball.faces)
    first = inside(ball, points, method="parity", caster=caster)
    np.testing.assert_array_equal(inside(ball, points, method="parity", caster=caster), first)
    np.testing.assert_array_equal(inside(ball, points, method="parity", parity_rays=5), first)
    np.testing.assert_array_equal(inside(ball, points, method="parity", parity_rays=1), first)


def test_bad_inputs_are_named(meshes):
    ball = meshes.sphere(0.5, subdivisions=1)
    with pytest.raises(ValueError, match="points"):
        inside(ball, np.zeros((4, 2)))
    with pytest.raises(ValueError, match="method"):
        inside(ball, np.zeros((4, 3)), method="voxel")
    with pytest.raises(ValueError, match="parity_rays"):
        inside(ball, np.zeros((4, 3)), method="parity", parity_rays=2)
    with pytest.raises(ValueError, match="caster"):
        inside(ball, np.zeros((4, 3)), method="parity", caster=RayCaster(ball.vertices, ball.faces[:5]))
    with pytest.raises(TypeError, match="mesh"):
        inside("ball.ply", np.zeros((4, 3)))
    assert inside(ball, np.zeros((0, 3))).shape == (0,)
