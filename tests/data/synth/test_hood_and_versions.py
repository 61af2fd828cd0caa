"""Synth version 2 (textures laid out on the rest mesh they are drawn for) and the opt-in hood."""

import json

import numpy as np
import pytest
import trimesh

from refu.body.sampling import sample_body
from refu.data.synth import build as B
from refu.data.synth.accessories import check_kinds, hood_layer, sample_accessories
from refu.data.synth.build import build_subject
from refu.data.synth.regions import body_regions

SEED, VOXEL = 7, 0.012


def _regions(anny_body, seed=SEED):
    _, params = sample_body(np.random.default_rng(seed))
    rest = anny_body.rest(params)
    bone_index, bone_weight = anny_body.vertex_bone_weights
    return params, rest, body_regions(rest.vertices, dict(zip(rest.joint_names, rest.joints)), rest.joint_names,
                                      bone_index, bone_weight, dict(zip(rest.keypoint_names, rest.keypoints)))


def test_version_2_maps_the_posed_body_onto_the_rest_mesh_its_textures_are_drawn_on(anny_body):
    params, rest, _ = _regions(anny_body)
    old, new = B._pose_body(anny_body, params), B._pose_body(anny_body, params, rest.vertices)
    assert np.array_equal(old.vertices, new.vertices)
    back_old, back_new = (B._apply(p.inv_vertex_T, p.vertices) for p in (old, new))
    assert np.abs(back_new - rest.vertices).max() < 1e-9
    # version 1: Anny's blended transforms are ~21 cm off the rest mesh (kept to remake earlier folders)
    assert 0.15 < float(np.mean(back_old[:, 1] - rest.vertices[:, 1])) < 0.3
    # a point off the body keeps its offset from its vertex, turned by the vertex's own transform
    i = int(np.argmin(new.vertices[:, 2]))
    off = new.vertices[i] + np.array([0.0, 0.0, -0.03])
    moved = np.linalg.norm(B._apply(new.inv_vertex_T[i], off[None])[0] - rest.vertices[i])
    assert moved == pytest.approx(0.03, abs=0.01)


def test_a_subject_records_its_version_and_2_is_the_default(anny_body):
    v1 = build_subject(anny_body, SEED, voxel_size=VOXEL, synth_version=1)
    v2 = build_subject(anny_body, SEED, voxel_size=VOXEL)
    assert v1.meta["synth_version"] == 1 and v2.meta["synth_version"] == 2 == B.SYNTH_VERSION
    # the same subject: its wrinkles' noise is sampled elsewhere, its textures moved
    assert len(v2.mesh.vertices) == pytest.approx(len(v1.mesh.vertices), rel=0.01)
    assert np.allclose(np.ptp(v1.mesh.vertices, 0), np.ptp(v2.mesh.vertices, 0), atol=0.01)
    assert v1.meta["garments"] == v2.meta["garments"] and v1.meta["looks"] == v2.meta["looks"]
    with pytest.raises(ValueError, match="synth version"):
        build_subject(anny_body, SEED, voxel_size=VOXEL, synth_version=3)


def test_a_folder_keeps_its_version_and_refuses_another(tmp_path):
    from refu.data.synth.folder import INDEX_FORMAT, synthesise

    out = tmp_path / "old"
    out.mkdir()  # a folder from before versions were recorded: version 1
    (out / "index.json").write_text(json.dumps({"format": INDEX_FORMAT, "seed": 3, "accessory_rate": 0.0,
                                                "subjects": [], "splits": {"train": [], "test": []}}))
    with pytest.raises(FileExistsError, match="--synth-version 1"):
        synthesise(out, subjects=1, seed=3, synth_version=2)
    with pytest.raises(ValueError, match="--synth-version must be"):
        synthesise(tmp_path / "x", subjects=1, seed=3, synth_version=0)
    with pytest.raises(ValueError, match="no hoods"):
        synthesise(tmp_path / "new", subjects=1, seed=3, accessory_rate=0.5, accessory_kinds=("hood",), synth_version=1)


def test_accessory_kinds_are_checked_and_the_backpack_does_not_depend_on_them(anny_body):
    assert check_kinds(["hood", "backpack", "hood"]) == ("backpack", "hood")
    with pytest.raises(ValueError, match="unknown accessory kind"):
        check_kinds(["cape"])
    with pytest.raises(ValueError, match="at least one"):
        check_kinds([])
    _, _, regions = _regions(anny_body)
    top = (0.2, 0.3, 0.6)
    both = sample_accessories(SEED, regions, top, rate=1.0, kinds=("backpack", "hood"))
    assert both.backpack == sample_accessories(SEED, regions, top, rate=1.0).backpack
    assert both.hood is not None and both.names == ["backpack", "hood"]
    assert sample_accessories(SEED, regions, None, rate=1.0, kinds=("hood",)).hood is None  # no top, no hood


def test_the_hood_lies_on_the_back_and_its_rim_and_strings_show_on_the_front(anny_body):
    _, _, regions = _regions(anny_body)
    hood = sample_accessories(SEED, regions, (0.2, 0.3, 0.6), rate=1.0, kinds=("hood",)).hood
    cov, _ = hood_layer(hood, regions, 0.01)
    z = regions.rest[:, 2]
    assert ((cov > 0.5) & (z > hood.front_z)).sum() > 10  # the rim and the strings on the front
    assert ((cov > 0.5) & (z < hood.front_z)).sum() > 10  # the rim round the back of the neck

    plain = build_subject(anny_body, SEED, voxel_size=VOXEL)
    hooded = build_subject(anny_body, SEED, voxel_size=VOXEL, accessory_rate=1.0, accessory_kinds=("hood",))
    assert hooded.meta["accessories"] == ["hood"] and hooded.meta["accessory_kinds"] == ["hood"]
    assert hooded.meta["garments"] == plain.meta["garments"] and hooded.meta["pose"] == plain.meta["pose"]
    assert hooded.meta["layer_vertex_counts"]["hood"] > 300
    m = trimesh.Trimesh(hooded.mesh.vertices, hooded.mesh.faces, process=False)
    assert m.is_watertight and m.volume > 0
    # it stands off the back: new surface over 1 cm from the plain subject's, behind it (the back is -z)
    from scipy.spatial import cKDTree

    d, _ = cKDTree(plain.mesh.vertices).query(hooded.mesh.vertices)
    far = d > 1.0 / hooded.meta["cm_per_unit"]
    assert far.sum() > 200 and np.median(hooded.mesh.vertices[far, 2]) < np.median(plain.mesh.vertices[:, 2])
    with pytest.raises(ValueError, match="version 2"):
        build_subject(anny_body, SEED, voxel_size=VOXEL, accessory_rate=1.0, accessory_kinds=("hood",),
                      synth_version=1)


def test_refu_synth_refuses_an_unknown_kind_and_another_version_in_one_line(tmp_path, capsys):
    from refu.scripts.synth import main

    assert main(["--out", str(tmp_path / "a"), "--subjects", "1", "--accessories", "0.5",
                 "--accessory-kinds", "backpack,cape"]) == 2
    assert "unknown accessory kind(s) cape" in capsys.readouterr().err
    assert main(["--out", str(tmp_path / "b"), "--subjects", "1", "--accessories", "0.5",
                 "--accessory-kinds", "hood", "--synth-version", "1"]) == 2
    assert "no hoods" in capsys.readouterr().err
