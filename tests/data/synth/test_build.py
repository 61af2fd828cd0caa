import json

import numpy as np
import pytest
import trimesh

from refu.data.synth.build import build_subject


@pytest.fixture(scope="module")
def subject(anny_body):
    return build_subject(anny_body, 7, voxel_size=0.01)


def test_subject_is_a_closed_outward_mesh_in_the_box(subject):
    m = trimesh.Trimesh(subject.mesh.vertices, subject.mesh.faces, process=False)
    assert m.is_watertight
    assert m.volume > 0  # outward normals
    v = subject.mesh.vertices
    assert np.abs(v).max() < 1.0
    assert np.isclose(np.ptp(v[:, 1]), 1.8, atol=1e-6)


def test_clothes_hair_shoes_and_skin_all_show(subject):
    counts = subject.meta["layer_vertex_counts"]
    garments = [g for g in subject.meta["garments"] if ":" not in g]
    assert counts["skin"] > 0 and counts["hair"] > 0 and counts["shoes"] > 0
    assert sum(counts[g] for g in garments) > 0.3 * sum(counts.values())  # clothed, not painted skin
    assert len(set(map(tuple, np.round(subject.mesh.vertex_colors, 2)))) > 50


def test_body_params_sit_under_the_clothes(subject, anny_body):
    from refu.data.inside import inside

    from refu.data.synth.distance import near_surface_distance

    body = anny_body.pose(subject.body)  # normalised like the mesh
    pts = body.vertices[::5]
    outside = ~inside(subject.mesh, pts, method="winding")
    # Bare skin lies on the clothed surface (either side of it by less than a voxel); nothing pokes out.
    voxel = subject.meta["voxel_size_m"] * subject.body.normalisation.scale
    gap, _ = near_surface_distance(subject.mesh.vertices, subject.mesh.faces, pts[outside])
    assert outside.mean() < 0.5 and np.percentile(gap, 99) < 1.5 * voxel  # fingers thinner than a voxel
    assert subject.meta["cm_per_unit"] == pytest.approx(subject.body.normalisation.cm_per_unit)
    assert 100 < subject.meta["height_cm"] < 210


def test_same_seed_same_subject(anny_body, subject):
    again = build_subject(anny_body, 7, voxel_size=0.01)
    assert np.array_equal(again.mesh.faces, subject.mesh.faces)
    assert np.allclose(again.mesh.vertex_colors, subject.mesh.vertex_colors)
    assert json.dumps(again.meta, sort_keys=True) == json.dumps(subject.meta, sort_keys=True)


def test_front_and_back_differ_but_share_the_garment(subject):
    from refu.cameras import Camera
    from refu.data.render import MeshRenderer

    r = MeshRenderer(subject.mesh)
    front, back = (r.render(Camera(yaw=y, resolution=128)) for y in (0.0, 180.0))
    assert 0.1 < front.mask.mean() < 0.6
    # The silhouettes mirror each other (same solid), the colours do not (faces, logos, pockets...).
    assert (front.mask != back.mask[:, ::-1]).mean() < 0.02
    both = (front.mask > 0) & (back.mask[:, ::-1] > 0)
    assert np.abs(front.rgb - back.rgb[:, ::-1])[both].mean() > 0.03
