"""Mesh colours from the values a grid recorded: the same mesh as the queried twin, colours within the
field's variation along one voxel edge, no colour query at all, vertices the recording lacks queried, the
recording carried through a refined grid, and removed floaters keeping their rows."""

import numpy as np
import pytest
import torch

from refu.extraction.grid import evaluate_coarse_to_fine
from refu.extraction.mesh import extract_mesh


class Blob:
    """A soft ball with a smooth colour and a 1-channel gamma; counts the points it is asked about."""

    def __init__(self):
        self.count = 0

    def __call__(self, points: torch.Tensor) -> dict[str, torch.Tensor]:
        self.count += points.shape[0] * points.shape[1]
        r = (points - points.new_tensor([0.1, -0.05, 0.0])).norm(dim=-1)
        return {"alpha": torch.sigmoid((0.5 - r) / 0.03), "rgb_composited": 0.5 + 0.4 * torch.sin(3.0 * points),
                "gamma": torch.sigmoid(4.0 * points[..., 2:3])}


def test_colours_from_the_recording_match_the_queried_ones_without_a_query():
    field = Blob()
    grid = evaluate_coarse_to_fine(field, resolution=64, coarse=16, record=("rgb_composited", "gamma"))
    assert grid.recorded is not None and grid.recorded.flat.numel() == grid.num_queries
    plain = evaluate_coarse_to_fine(Blob(), resolution=64, coarse=16)
    queried = extract_mesh(plain, 0.5, query=Blob())
    before = field.count
    recorded = extract_mesh(grid, 0.5, query=field)
    assert field.count == before  # no query: every vertex's edge ends were recorded
    assert np.array_equal(recorded.vertices, queried.vertices) and np.array_equal(recorded.faces, queried.faces)
    diff = np.abs(recorded.vertex_colors - queried.vertex_colors)
    assert diff.mean() < 2e-3 and diff.max() < 0.02  # sin(3p) over a 1/32 edge: curvature ~0.4 * 9 * h^2 / 8
    assert np.abs(recorded.attributes["gamma"] - queried.attributes["gamma"]).max() < 0.02


def test_vertices_the_recording_lacks_are_queried():
    field = Blob()
    grid = evaluate_coarse_to_fine(field, resolution=64, coarse=16, record=("rgb_composited", "gamma"))
    recorded = grid.recorded
    keep = torch.rand(recorded.flat.numel(), generator=torch.Generator().manual_seed(0)) > 0.3
    from dataclasses import replace

    from refu.extraction.recorded import VertexValues
    thinned = replace(grid, recorded=VertexValues(flat=recorded.flat[keep],
                                                  values={k: v[keep] for k, v in recorded.values.items()},
                                                  resolution=recorded.resolution))
    reference = extract_mesh(evaluate_coarse_to_fine(Blob(), resolution=64, coarse=16), 0.5, query=Blob())
    before = field.count
    mesh = extract_mesh(thinned, 0.5, query=field)
    assert 0 < field.count - before < len(mesh.vertices)  # only the vertices with a lost end
    assert np.abs(mesh.vertex_colors - reference.vertex_colors).max() < 0.02


def test_a_refined_grid_keeps_recording():
    field = Blob()
    grid = evaluate_coarse_to_fine(field, resolution=64, coarse=16, record=("rgb_composited", "gamma"))
    wider = grid.refine(field, (0.1, 0.9))
    assert wider.recorded is not None
    assert wider.recorded.flat.numel() == grid.recorded.flat.numel() + wider.num_queries  # old ones kept
    before = field.count
    mesh = extract_mesh(wider, 0.12, query=field)
    assert field.count == before and len(mesh.vertices) > 0


@pytest.mark.parametrize("remove_floaters", [False, True])
def test_floater_removal_keeps_each_vertex_its_own_values(remove_floaters):
    def two(points):
        a = (points - points.new_tensor([-0.4, 0.0, 0.0])).norm(dim=-1)
        b = (points - points.new_tensor([0.5, 0.0, 0.0])).norm(dim=-1)
        alpha = torch.maximum(torch.sigmoid((0.35 - a) / 0.03), torch.sigmoid((0.08 - b) / 0.03))
        return {"alpha": alpha, "rgb_composited": (points + 1) / 2, "gamma": points[..., :1] * 0 + 0.5}

    grid = evaluate_coarse_to_fine(two, resolution=64, coarse=16, record=("rgb_composited", "gamma"))
    mesh = extract_mesh(grid, 0.5, query=two, remove_floaters=remove_floaters)
    # The colour encodes the position: each vertex's recorded colour is its own (within an edge's lerp).
    assert np.abs(mesh.vertex_colors - np.clip((mesh.vertices + 1) / 2, 0, 1)).max() < 1e-4
