import numpy as np
import trimesh

from refu.data.synth.distance import closest_points_bruteforce, grid_band_distance, near_surface_distance, vertex_rings
from refu.data.synth.noise import fractal_noise, value_noise


def test_one_ring_distance_matches_brute_force_near_a_sphere():
    s = trimesh.creation.icosphere(3, radius=0.5)
    rng = np.random.default_rng(0)
    d = rng.normal(size=(400, 3))
    p = d / np.linalg.norm(d, axis=1, keepdims=True) * rng.uniform(0.45, 0.56, (400, 1))
    fast, nearest = near_surface_distance(s.vertices, s.faces, p)
    assert np.allclose(fast, closest_points_bruteforce(s.vertices, s.faces, p), atol=1e-9)
    assert nearest.shape == (400,)


def test_grid_band_distance_is_close_to_exact():
    s = trimesh.creation.icosphere(3, radius=0.5)
    h, lo = 0.02, np.full(3, -0.7)
    c = lo + 0.5 * h + h * np.indices((70, 70, 70)).reshape(3, -1).T  # (iz, iy, ix) order
    r = np.linalg.norm(c[:, ::-1], axis=1)
    band = np.indices((70, 70, 70)).reshape(3, -1).T[(r > 0.45) & (r < 0.58)]
    occ = (r < 0.5).reshape(70, 70, 70)  # the icosphere is inside the sphere: signs near it may differ
    d, _ = grid_band_distance(s.vertices, s.faces, band, occ, lower=lo, voxel_size=h)
    pts = lo + 0.5 * h + h * band[:, ::-1]
    sel = np.random.default_rng(1).choice(len(band), 300, replace=False)
    exact = closest_points_bruteforce(s.vertices, s.faces, pts[sel])
    assert np.abs(np.abs(d[sel]) - exact).max() < h / 8  # interpolation error, h^2-small


def test_vertex_rings_list_every_incident_face():
    s = trimesh.creation.icosphere(1)
    rings = vertex_rings(s.faces, len(s.vertices))
    for v in range(len(s.vertices)):
        expected = set(np.nonzero((s.faces == v).any(1))[0])
        assert set(rings[v][rings[v] >= 0]) == expected


def test_noise_is_smooth_seeded_and_bounded():
    p = np.random.default_rng(0).uniform(-1, 1, (5000, 3))
    a = value_noise(p, period=0.1, seed=3)
    assert np.array_equal(a, value_noise(p, period=0.1, seed=3))
    assert not np.allclose(a, value_noise(p, period=0.1, seed=4))
    assert a.min() >= -1 and a.max() <= 1 and a.std() > 0.1
    step = value_noise(p + 1e-4, period=0.1, seed=3)
    assert np.abs(step - a).max() < 0.05  # continuous
    f = fractal_noise(p, period=0.1, seed=2**40 + 5, octaves=3)  # huge seeds are fine
    assert np.isfinite(f).all()
