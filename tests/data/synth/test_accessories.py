import json

import numpy as np
import pytest
import trimesh

from refu.data.synth.accessories import sample_accessories
from refu.data.synth.build import build_subject

SEED, VOXEL = 7, 0.012


@pytest.fixture(scope="module")
def plain(anny_body):
    return build_subject(anny_body, SEED, voxel_size=VOXEL)


@pytest.fixture(scope="module")
def packed(anny_body):
    return build_subject(anny_body, SEED, voxel_size=VOXEL, accessory_rate=1.0)


def test_rate_zero_is_the_subject_without_the_option(anny_body, plain):
    again = build_subject(anny_body, SEED, voxel_size=VOXEL, accessory_rate=0.0)
    assert np.array_equal(again.mesh.faces, plain.mesh.faces)
    assert np.array_equal(again.mesh.vertex_colors, plain.mesh.vertex_colors)
    assert json.dumps(again.meta, sort_keys=True) == json.dumps(plain.meta, sort_keys=True)
    assert "accessories" not in plain.meta and "backpack" not in plain.meta["layer_vertex_counts"]


def test_accessories_come_from_their_own_stream(plain, packed):
    # The outfit, the body and the pose are drawn as without accessories: only the backpack is new.
    assert packed.meta["garments"] == plain.meta["garments"] and packed.meta["pose"] == plain.meta["pose"]
    assert packed.meta["height_cm"] == plain.meta["height_cm"]
    assert packed.meta["accessories"] == ["backpack"] and packed.meta["accessory_rate"] == 1.0


def test_the_backpack_is_part_of_a_closed_mesh_and_stands_off_the_back(plain, packed):
    m = trimesh.Trimesh(packed.mesh.vertices, packed.mesh.faces, process=False)
    assert m.is_watertight and m.volume > 0
    assert packed.meta["layer_vertex_counts"]["backpack"] > 1000
    # The pack stands off the back: the subject gets deeper (both are scaled to the same height), not taller.
    assert np.ptp(packed.mesh.vertices[:, 2]) > np.ptp(plain.mesh.vertices[:, 2]) + 0.02
    assert np.ptp(packed.mesh.vertices[:, 1]) == pytest.approx(np.ptp(plain.mesh.vertices[:, 1]))


def test_the_straps_show_on_the_front_and_the_pack_fills_the_back(anny_body, packed):
    from refu.cameras import Camera
    from refu.data.render import MeshRenderer

    r = MeshRenderer(packed.mesh)
    front, back = (r.render(Camera(yaw=y, resolution=128)) for y in (0.0, 180.0))
    # The pack's colour: the median colour of the rearmost 2 cm (the pack's outer face).
    colours = packed.mesh.vertex_colors
    behind = packed.mesh.vertices[:, 2] < packed.mesh.vertices[:, 2].min() + 0.02
    pack = np.median(colours[behind], axis=0)

    def share(view):
        near = np.linalg.norm(view.rgb - pack, axis=-1) < 0.12
        inside = view.mask > 0.5
        return float((near & inside).sum() / inside.sum())

    assert share(back) > 0.08  # the pack covers much of the back (of a whole-body silhouette)
    assert 0.01 < share(front) < 0.5 * share(back)  # the straps show on the front, in the pack's colour


def test_rates_outside_zero_to_one_are_refused(plain):
    with pytest.raises(ValueError, match="rate"):
        sample_accessories(SEED, None, (0.5, 0.5, 0.5), rate=1.5)


def test_a_folder_is_extended_only_with_its_own_rate(tmp_path):
    from refu.data.synth.folder import INDEX_FORMAT, synthesise

    out = tmp_path / "data"
    out.mkdir()
    (out / "index.json").write_text(json.dumps({"format": INDEX_FORMAT, "seed": 3, "accessory_rate": 0.5,
                                                "subjects": [], "splits": {"train": [], "test": []}}))
    with pytest.raises(FileExistsError, match="--accessories 0.5"):
        synthesise(out, subjects=1, seed=3, accessory_rate=0.0)
    with pytest.raises(ValueError, match="--accessories"):
        synthesise(tmp_path / "other", subjects=1, seed=3, accessory_rate=-0.1)
