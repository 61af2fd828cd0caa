"""Body reference optimisation: from a perturbed ground-truth body, an analytic occupancy of the true body
and its silhouette pull the body back; the helpers (distance transform, volume occupancy, vertex subset)."""

import types
from dataclasses import replace

import numpy as np
import pytest
import torch

from refu.body.frames import Normalisation, fit_normalisation
from refu.body.sampling import sample_body
from refu.cameras import Camera
from refu.data.mesh import TexturedMesh
from refu.data.render import MeshRenderer
from refu.inputs.body_fit import (BodyFitWeights, VolumeOccupancy, optimise_body, outside_distance,
                                  skin_vertex_subset)


pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def scene(anny_body):
    """A true body in the box, its silhouette at the demo size (256^2) and its blurred 128^3 inside."""
    _, params = sample_body(np.random.default_rng(6))
    truth = params.with_normalisation(fit_normalisation(anny_body.pose(params).vertices))
    vertices = anny_body.pose(truth).vertices
    camera = Camera(resolution=256)
    mesh = TexturedMesh(vertices, anny_body.faces, vertex_colors=np.full(vertices.shape, 0.5, np.float32))
    mask = torch.from_numpy(MeshRenderer(mesh).render(camera).mask.astype(np.float32))
    occupancy = VolumeOccupancy.from_mesh(vertices, anny_body.faces, resolution=128)
    return types.SimpleNamespace(truth=truth, vertices=vertices, camera=camera, mask=mask, occupancy=occupancy)


def _perturbed(truth):
    shape = dict(truth.shape, weight=min(1.0, truth.shape["weight"] + 0.15),
                 height=max(0.0, truth.shape["height"] - 0.15))
    pose = dict(truth.pose)
    for joint, delta in (("upperarm01.L", (0.0, 0.25, 0.0)), ("lowerleg01.R", (0.2, 0.0, 0.0)),
                         ("spine03", (0.1, 0.0, 0.05))):
        pose[joint] = tuple(np.add(pose[joint], delta))
    n = truth.normalisation
    return replace(truth, shape=shape, pose=pose,
                   normalisation=Normalisation(n.scale, tuple(np.add(n.translation, (0.03, -0.02, 0.03)))))


def test_fit_recovers_most_of_a_perturbation(anny_body, scene):
    initial = _perturbed(scene.truth)
    error = lambda p: np.linalg.norm(anny_body.pose(p).vertices - scene.vertices, axis=1).mean()  # noqa: E731
    result = optimise_body(anny_body, initial, occupancy=scene.occupancy, mask=scene.mask, camera=scene.camera,
                           steps=50)
    assert result.before == initial and len(result.losses) == 51
    assert error(result.after) < 0.5 * error(initial)
    assert result.losses[result.best_step]["total"] == min(step["total"] for step in result.losses)
    assert result.losses[result.best_step]["total"] < 0.5 * result.losses[0]["total"]
    assert set(result.after.pose) >= set(initial.pose) and all(0 <= v <= 1 for v in result.after.shape.values())


def test_zero_steps_and_field_like_occupancy_keep_the_body(anny_body, scene):
    field_like = lambda points: types.SimpleNamespace(alpha=scene.occupancy(points)[..., None])  # noqa: E731
    result = optimise_body(anny_body, scene.truth, occupancy=field_like, mask=scene.mask, camera=scene.camera, steps=0)
    assert len(result.losses) == 1 and result.best_step == 0
    np.testing.assert_allclose(anny_body.pose(result.after).vertices, scene.vertices, atol=1e-4)


def test_inputs_are_checked(anny_body, scene):
    with pytest.raises(ValueError, match="normalised"):
        optimise_body(anny_body, scene.truth.with_normalisation(None), occupancy=scene.occupancy, mask=scene.mask,
                      camera=scene.camera)
    with pytest.raises(ValueError, match="mask"):
        optimise_body(anny_body, scene.truth, occupancy=scene.occupancy, mask=scene.mask[None], camera=scene.camera)
    with pytest.raises(ValueError, match="alpha"):
        optimise_body(anny_body, scene.truth, occupancy=lambda p: p, mask=scene.mask, camera=scene.camera, steps=0)
    with pytest.raises(ValueError, match="inside"):
        BodyFitWeights(inside=-1.0)


def test_outside_distance_is_in_image_units():
    mask = torch.zeros(8, 8)
    mask[2:4, 2:4] = 1
    dt = outside_distance(mask)
    assert float(dt[2:4, 2:4].abs().max()) == 0.0
    assert float(dt[2, 6]) == pytest.approx(3 * 2 / 8)  # three pixels right of the square
    with pytest.raises(ValueError, match="empty"):
        outside_distance(torch.zeros(4, 4))


def test_volume_occupancy_of_a_box():
    import trimesh

    box = trimesh.creation.box(extents=(1.0, 1.0, 1.0))
    occ = VolumeOccupancy.from_mesh(box.vertices, box.faces, resolution=32, blur_voxels=1.0)
    alpha = occ(torch.tensor([[[0.0, 0.0, 0.0], [0.5, 0.0, 0.0], [0.9, 0.0, 0.0], [0.0, 1.5, 0.0]]]))
    assert alpha.shape == (1, 4)
    assert alpha[0, 0] > 0.99 and abs(float(alpha[0, 1]) - 0.5) < 0.1 and alpha[0, 2] < 0.01 and alpha[0, 3] == 0


def test_skin_subset_is_on_the_main_surface_and_deterministic(anny_body):
    a, b = skin_vertex_subset(anny_body, 500, seed=3), skin_vertex_subset(anny_body, 500, seed=3)
    assert np.array_equal(a, b) and len(np.unique(a)) == 500
    eyes = np.zeros(len(anny_body.model.template_vertices), bool)
    faces = anny_body.faces
    # The eyes are two closed 72-vertex parts: none of their vertices may be drawn.
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    edges = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]]])
    _, labels = connected_components(coo_matrix((np.ones(len(edges)), tuple(edges.T)), shape=(len(eyes),) * 2),
                                     directed=False)
    small = np.isin(labels, np.flatnonzero(np.bincount(labels) < 1000))
    assert small.sum() > 0 and not small[a].any()
