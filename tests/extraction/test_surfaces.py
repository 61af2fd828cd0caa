"""The surfaces owner: "mesh at tau" by the exact route (field query) or the cached one (no query), the
colouring rule of each mesh, grids widened when tau leaves the band; and the cached route's pieces
(region marching cubes, cached lookups) against their reference twins."""

import numpy as np
import pytest
import torch

from refu.cameras import Camera
from refu.extraction.grid import evaluate_coarse_to_fine, evaluate_dense
from refu.extraction.mesh import crossing_block, extract_mesh, extract_region
from refu.extraction.surfaces import MESH_FIELDS, MESH_NAMES, MeshRule, Surfaces, reconstruction_rules
from refu.rendering.cached import cache_field, cached_values

RADIUS = 0.5


class Sphere:
    """A soft sphere, colour (p + 1) / 2, gamma 0.75; counts its queried points."""

    def __init__(self, radius: float = RADIUS):
        self.radius, self.count = radius, 0

    def __call__(self, points: torch.Tensor) -> dict[str, torch.Tensor]:
        self.count += points.shape[1]
        alpha = torch.sigmoid((self.radius - points.norm(dim=-1)) / 0.02)
        rgb = ((points + 1) / 2).clamp(0, 1)
        return {"alpha": alpha, "rgb": rgb, "rgb_composited": rgb, "gamma": torch.full_like(alpha[..., None], 0.75),
                "uv_source": points[..., :2]}


def surfaces(views=None) -> tuple[Surfaces, dict]:
    fields = {"initial": Sphere(), "fusion": Sphere(0.4)}
    return Surfaces.build(fields, reconstruction_rules(fusion=True, views=views), resolution=32), fields


def test_the_region_marching_cubes_is_extract_mesh_and_lookups_read_the_cache():
    grid = evaluate_dense(Sphere(), 40)
    alpha = grid.alpha.numpy()
    block = crossing_block(alpha, 0.5)
    assert block is not None and all(s.stop - s.start < 41 for s in block)  # smaller than the grid
    assert crossing_block(np.zeros((4, 4, 4), np.float32), 0.5) is None
    for tau in (0.3, 0.5, 0.8):
        v, f = extract_region(grid, tau, alpha=alpha)
        ref = extract_mesh(grid, tau)
        assert len(f) == len(ref.faces)
        assert np.allclose(np.sort(v, axis=0), np.sort(ref.vertices, axis=0), atol=1e-5)
        n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])  # outward winding kept
        assert (np.einsum("ij,ij->i", n, v[f].mean(1)) > 0).mean() > 0.99
    volume = cache_field(Sphere(), resolution=32)
    v, _ = extract_region(grid, 0.5)
    got = cached_values(volume, "rgb", torch.from_numpy(v)).numpy()
    assert got.shape == (len(v), 3) and np.allclose(got, (v + 1) / 2, atol=0.03)
    assert np.allclose(cached_values(volume, "gamma", torch.from_numpy(v)).numpy(), 0.75, atol=1e-4)


def test_the_exact_route_is_extract_mesh_with_the_field_and_the_band_widens_on_demand():
    owner, fields = surfaces()
    assert owner.names == MESH_NAMES[:1] + ("fused",) and MESH_FIELDS["fused"] == "fusion"
    assert owner.field_for("fused") is fields["fusion"] and owner.route("initial", 0.5) == "field query"
    mesh = owner.mesh("initial", 0.5)
    ref = extract_mesh(evaluate_coarse_to_fine(Sphere(), resolution=32), 0.5, query=Sphere(), attributes=("gamma",))
    assert np.array_equal(mesh.vertices, ref.vertices) and np.array_equal(mesh.vertex_colors, ref.vertex_colors)
    assert np.allclose(mesh.attributes["gamma"], 0.75)
    fused = owner.mesh("fused", 0.5)
    assert np.linalg.norm(fused.vertices, axis=1).max() < 0.45  # the fusion field's own (smaller) surface
    before = owner.grids["initial"]
    wide = owner.mesh("initial", 0.9)
    assert wide.threshold == 0.9 and owner.grids["initial"] is not before and owner.grids["initial"].covers(0.9)
    with pytest.raises(KeyError, match="there are: initial, fused"):
        owner.mesh("refined", 0.5)


def test_the_cached_route_asks_no_query_and_matches_the_exact_one():
    owner, fields = surfaces()
    owner.build_cache("initial", resolution=32)
    assert owner.route("initial", 0.5) == "cached" and owner.route("fused", 0.5) == "field query"
    counted = fields["initial"].count
    fast = owner.mesh("initial", 0.4)
    assert fields["initial"].count == counted  # no query
    exact = extract_mesh(owner.grids["initial"], 0.4, query=Sphere(), attributes=("gamma",))
    assert len(fast.faces) == len(exact.faces)
    assert np.allclose(np.sort(fast.vertices, 0), np.sort(exact.vertices, 0), atol=1e-5)
    assert np.allclose(np.sort(fast.vertex_colors, 0), np.sort(exact.vertex_colors, 0), atol=0.03)
    assert owner.route("initial", 0.95) == "field query"  # outside the band: the exact route
    with pytest.raises(ValueError, match="rgb_composited"):
        owner.attach_cache("fusion", cache_field(Sphere(), resolution=8, keys=("rgb",)))


def test_the_refined_rule_colours_from_the_views_on_the_initial_geometry():
    red = torch.zeros(3, 16, 16)
    red[0] = 1.0
    owner, _ = surfaces(views=[(red, Camera(resolution=16))])
    assert owner.rule("refined") == owner.rule("refined") and owner.rule("refined").field == "initial"
    meshes = owner.meshes(0.5)
    assert list(meshes) == ["initial", "refined", "fused"]
    initial, refined = meshes["initial"], meshes["refined"]
    assert np.array_equal(initial.vertices, refined.vertices)
    front = initial.vertices[:, 2] > 0.3  # seen by the source camera (on +Z)
    red_there = np.isclose(refined.vertex_colors[front], (1, 0, 0), atol=1e-3).all(1)
    assert red_there.mean() > 0.9 and not np.isclose(initial.vertex_colors[front], (1, 0, 0), atol=1e-3).all(1).any()
    back = initial.vertices[:, 2] < -0.3
    assert np.array_equal(refined.vertex_colors[back], initial.vertex_colors[back])


def test_fields_grids_and_rules_must_agree():
    grid = evaluate_dense(Sphere(), 4)
    with pytest.raises(ValueError, match="fusion"):
        Surfaces({"initial": Sphere()}, {"initial": grid}, {"fused": MeshRule(field="fusion")})
