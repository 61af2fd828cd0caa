import numpy as np
import trimesh

from refu.body.voxelize import voxel_centres, voxelize, voxelize_reference, winding_volume


def test_agrees_with_winding_number_twin_on_a_torus_and_a_box():
    torus = trimesh.creation.torus(0.5, 0.2, major_sections=48, minor_sections=24)
    box = trimesh.creation.box((0.7, 0.3, 0.5))
    box.apply_translation((0.05, 0.31, -0.12))
    for m in (torus, box):
        assert np.array_equal(voxelize(m.vertices, m.faces, resolution=40),
                              voxelize_reference(m.vertices, m.faces, resolution=40))


def test_index_order_is_z_y_x_and_y_is_world_up():
    box = trimesh.creation.box((0.2, 0.2, 0.2))
    box.apply_translation((0.6, 0.3, -0.5))  # +x, +y, -z corner region
    v = voxelize(box.vertices, box.faces, resolution=20)
    c = voxel_centres(20)
    iz, iy, ix = (a.mean() for a in np.nonzero(v))
    assert np.isclose(np.interp(ix, np.arange(20), c), 0.6, atol=0.06)
    assert np.isclose(np.interp(iy, np.arange(20), c), 0.3, atol=0.06)
    assert np.isclose(np.interp(iz, np.arange(20), c), -0.5, atol=0.06)


def test_overlapping_parts_are_a_union():
    a = trimesh.creation.icosphere(3, radius=0.4)
    b = trimesh.creation.icosphere(3, radius=0.4)
    b.apply_translation((0.3, 0, 0))
    both = trimesh.util.concatenate([a, b])
    w = winding_volume(both.vertices, both.faces, resolution=32)
    assert w.max() == 2  # overlap counted twice ...
    union = voxelize(both.vertices, both.faces, resolution=32)
    expected = np.maximum(voxelize(a.vertices, a.faces, resolution=32), voxelize(b.vertices, b.faces, resolution=32))
    assert np.array_equal(union, expected)  # ... and occupied once


def test_sphere_volume():
    s = trimesh.creation.icosphere(5, radius=0.6)
    v = voxelize(s.vertices, s.faces, resolution=64)
    assert abs(v.sum() * (2 / 64) ** 3 - s.volume) / s.volume < 0.02


def test_body_volume_matches_twin(anny_body):
    from refu.body.frames import fit_normalisation
    from refu.body.model import BodyParams

    m = anny_body.pose(BodyParams())
    v = fit_normalisation(m.vertices).apply(m.vertices)
    fast = voxelize(v, anny_body.faces, resolution=48)
    slow = voxelize_reference(v, anny_body.faces, resolution=48)
    assert fast.sum() > 100
    assert (fast != slow).sum() <= 2  # a voxel centre within float error of the skin may differ
