"""Tests of the scan-folder reader: layout detection, units/axes, normalisation, colours, safe pickles, errors.

Every subject is built on the fly in ``tmp_path``: a box "person" with a nose marker on its front, a
texture whose left half is red (front faces) and right half blue (the rest), written in the frame a
test asks for (units, up axis, facing); refu-layout subjects written with ``save_ply``; a fake
THUman2.0 tree with a numpy-only pickle.
"""

from __future__ import annotations

import json
import os
import pickle

import cv2
import numpy as np
import pytest
import trimesh

from refu.body.frames import R_world_anny, TARGET_HEIGHT, fit_normalisation
from refu.data.mesh import TexturedMesh
from refu.data.meshio import read_texture
from refu.data.scans import (ScanFrame, list_scan_folder, load_scan, load_smplx_pickle, read_body_params,
                             read_scan_folder, validate_body_params)

RED, BLUE = (1.0, 0.0, 0.0), (0.0, 0.0, 1.0)
HEIGHT_M = 1.7


def _person_metric() -> trimesh.Trimesh:
    """A 1.7 m tall box (metres, our axes: Y up, facing +Z) with a nose pyramid on its front at y = 1.5."""
    body = trimesh.creation.box(extents=(0.4, HEIGHT_M, 0.2))
    body.apply_translation((0.0, HEIGHT_M / 2, 0.0))
    nose = trimesh.creation.cone(radius=0.03, height=0.1, sections=4)  # apex along +Z
    nose.apply_translation((0.0, 1.5, 0.1))
    return trimesh.util.concatenate([body, nose])


def _texture_png(path, *, bits: int = 8) -> None:
    """8x8 texture: left half red, right half blue (sRGB)."""
    image = np.zeros((8, 8, 3), np.float32)
    image[:, :4] = RED
    image[:, 4:] = BLUE
    top = 255 if bits == 8 else 65535
    bgr = np.round(image[:, :, ::-1] * top).astype(np.uint8 if bits == 8 else np.uint16)
    assert cv2.imwrite(str(path), bgr)


def _write_person_obj(folder, name: str, *, frame: ScanFrame, texture: str = "tex.png",
                      mtl: str = "skin.mtl", write_texture: bool = True) -> trimesh.Trimesh:
    """Write ``folder/name`` as an OBJ in ``frame``; front faces (normal +Z in our axes) get red UVs.
    Returns the metric mesh in our axes."""
    folder.mkdir(parents=True, exist_ok=True)
    person = _person_metric()
    file_vertices = person.vertices @ frame.R_world_file / {"m": 1.0, "cm": 0.01, "mm": 0.001}[frame.units]
    front = person.face_normals[:, 2] > 0.5
    lines = [f"mtllib {mtl}"] + [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in file_vertices]
    lines += ["vt 0.25 0.5", "vt 0.2 0.4", "vt 0.3 0.6", "vt 0.75 0.5", "vt 0.7 0.4", "vt 0.8 0.6", "usemtl skin"]
    for face, is_front in zip(person.faces + 1, front):
        t = 1 if is_front else 4
        lines.append("f " + " ".join(f"{v}/{t + k}" for k, v in enumerate(face)))
    (folder / name).write_text("\n".join(lines) + "\n")
    (folder / mtl).write_text(f"newmtl skin\nKd 1 1 1\nmap_Kd {texture}\n")
    if write_texture:
        _texture_png(folder / texture)
    return person


def _write_refu_subject(root, sid: str, *, body: bool = True) -> TexturedMesh:
    person = _person_metric()
    norm = fit_normalisation(person.vertices)
    colors = np.where(person.vertices[:, 2:3] > 0.05, RED, BLUE).astype(np.float32)
    mesh = TexturedMesh(norm.apply(person.vertices), person.faces, vertex_colors=colors)
    (root / sid).mkdir(parents=True)
    mesh.save_ply(root / sid / "mesh.ply")
    meta = {"id": sid, "height_cm": 170.0, "cm_per_unit": norm.cm_per_unit, "normalisation": norm.to_dict(),
            "garments": ["shirt"], "seed": 3, "source": "refu-synth"}
    (root / sid / "meta.json").write_text(json.dumps(meta))
    if body:
        params = {"format": "refu.body/1", "backend": "anny", "shape": {"height": 0.5, "w": [0.1, 0.2]},
                  "pose": {"root": [0.0, 0.1, 0.0]}, "global_rotation": [0.0, 0.0, 0.0],
                  "translation_m": [0.0, 0.9, 0.0]}
        (root / sid / "body.json").write_text(json.dumps(params))
    return mesh


def _smplx_fit() -> dict:
    rng = np.random.default_rng(0)
    return {"betas": rng.normal(size=(1, 10)).astype(np.float32), "global_orient": np.zeros((1, 3), np.float32),
            "body_pose": rng.normal(size=(1, 63)).astype(np.float32) * 0.1,
            "left_hand_pose": np.zeros((1, 12), np.float32), "right_hand_pose": np.zeros((1, 12), np.float32),
            "jaw_pose": np.zeros((1, 3), np.float32), "expression": np.zeros((1, 10), np.float32),
            "scale": np.array([0.95], np.float32), "translation": np.array([[0.01, 0.9, -0.02]], np.float32)}


def _write_thuman2(tmp_path):
    release = tmp_path / "THuman2.0_Release"
    for sid in ("0000", "0001"):
        _write_person_obj(release / sid, f"{sid}.obj", frame=ScanFrame(), texture="material0.jpeg",
                          mtl="material0.mtl")
    (release / "readme_extra").mkdir()
    fits = tmp_path / "THuman2.0_smplx" / "0000"
    fits.mkdir(parents=True)
    (fits / "smplx_param.pkl").write_bytes(pickle.dumps(_smplx_fit(), protocol=4))
    return release


def _front_and_back(mesh: TexturedMesh):
    normals = mesh.face_normals
    front = np.flatnonzero(normals[:, 2] > 0.99)
    back = np.flatnonzero(normals[:, 2] < -0.99)
    third = np.full((1, 3), 1.0 / 3.0)
    return (mesh.colors_at(front, np.repeat(third, len(front), 0)),
            mesh.colors_at(back, np.repeat(third, len(back), 0)))


# ------------------------------------------------------------------------------------ frames
def test_scan_frame_rotations_are_proper_and_match_anny():
    np.testing.assert_allclose(ScanFrame(up_axis="z", facing="-y").R_world_file, R_world_anny)
    np.testing.assert_allclose(ScanFrame().R_world_file, np.eye(3))
    for up in ("y", "z"):
        for facing in ("+x", "-x", "+y", "-y", "+z", "-z"):
            if facing[1] == up:
                with pytest.raises(ValueError, match="facing"):
                    ScanFrame(up_axis=up, facing=facing)
                continue
            R = ScanFrame(up_axis=up, facing=facing).R_world_file
            np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
            assert np.isclose(np.linalg.det(R), 1.0)
            assert np.allclose(R @ np.eye(3)["xyz".index(up)], (0, 1, 0))


# --------------------------------------------------------------------------- generic layout
@pytest.mark.parametrize("units,up_axis,facing", [("cm", "z", None), ("mm", "y", "-x"), ("m", "y", "+z")])
def test_generic_obj_units_axes_normalisation_and_texture(tmp_path, units, up_axis, facing):
    frame = ScanFrame(units, up_axis, facing or ("+z" if up_axis == "y" else "-y"))
    _write_person_obj(tmp_path / "alice", "scan.obj", frame=frame)
    listing = list_scan_folder(tmp_path, units=units, up_axis=up_axis, facing=facing)
    assert listing.layout == "generic" and "generic" in listing.reason
    (info,) = listing.subjects
    assert info.frame == frame and info.body_path is None
    subject = load_scan(info)
    v = subject.mesh.vertices
    lo, hi = v.min(0), v.max(0)
    assert np.isclose(hi[1] - lo[1], TARGET_HEIGHT)
    np.testing.assert_allclose(0.5 * (lo + hi), 0.0, atol=1e-9)
    assert np.isclose(subject.cm_per_unit, 100 * HEIGHT_M / TARGET_HEIGHT)
    assert np.isclose(subject.meta["height_cm"], 170.0)
    nose_tip = v[np.argmax(v[:, 2])]  # facing preserved: the nose is the frontmost point, at +Z
    assert nose_tip[2] > 0 and abs(nose_tip[0]) < 1e-6 and nose_tip[1] > 0.5
    assert subject.meta["colour"] == "texture" and subject.mesh.texture.shape == (8, 8, 3)
    front, back = _front_and_back(subject.mesh)
    np.testing.assert_allclose(front, np.tile(RED, (len(front), 1)), atol=1e-6)
    np.testing.assert_allclose(back, np.tile(BLUE, (len(back), 1)), atol=1e-6)


def test_generic_body_json_gets_the_scan_normalisation(tmp_path):
    _write_person_obj(tmp_path / "bob", "bob.obj", frame=ScanFrame())
    params = {"format": "refu.body/1", "backend": "smpl", "shape": {"betas": [0.0] * 10},
              "pose": {"body_pose": [0.0] * 69}, "global_rotation": [0, 0, 0], "translation_m": [0, 0.9, 0],
              "normalisation": {"scale": 2.0, "translation": [0.0, 0.1, 0.0]}}
    (tmp_path / "bob" / "body.json").write_text(json.dumps(params))
    (info,) = read_scan_folder(tmp_path)
    subject = load_scan(info)
    p = np.array([[0.1, 0.2, 0.3]])
    n = subject.body["normalisation"]
    expected = subject.normalisation.apply(2.0 * p + [0.0, 0.1, 0.0])
    np.testing.assert_allclose(n["scale"] * p + np.asarray(n["translation"]), expected)
    assert subject.body["pose"] == params["pose"] and load_scan(info, with_body=False).body is None


def test_obj_vertex_colours_quads_negative_indices_and_baked_materials(tmp_path):
    quad = "v 0 0 0 1 0 0\nv 1 0 0 1 0 0\nv 1 2 0 0 1 0\nv 0 2 0 0 1 0\nf -4 -3 -2 -1\n"
    (tmp_path / "a").mkdir()
    (tmp_path / "a" / "a.obj").write_text(quad)
    two = ("mtllib two.mtl\nv 0 0 0\nv 1 0 0\nv 0 2 0\nv 3 0 0\nv 4 0 0\nv 3 2 0\n"
           "usemtl red\nf 1 2 3\nusemtl green\nf 4 5 6\n")
    (tmp_path / "b").mkdir()
    (tmp_path / "b" / "b.obj").write_text(two)
    (tmp_path / "b" / "two.mtl").write_text("newmtl red\nKd 1 0 0\nnewmtl green\nKd 0 1 0\n")
    a, b = (load_scan(i) for i in read_scan_folder(tmp_path))
    assert a.meta["colour"] == "vertex" and len(a.mesh.faces) == 2
    np.testing.assert_allclose(a.mesh.vertex_colors[[0, 2]], [[1, 0, 0], [0, 1, 0]])
    assert b.meta["colour"] == "baked" and any("baked" in n for n in b.meta["notes"])
    np.testing.assert_allclose(b.mesh.vertex_colors[:3], np.tile([1, 0, 0], (3, 1)))
    np.testing.assert_allclose(b.mesh.vertex_colors[3:], np.tile([0, 1, 0], (3, 1)))


def test_generic_ply_with_vertex_colours_in_mm_z_up(tmp_path):
    frame = ScanFrame("mm", "z", "-y")
    person = _person_metric()
    colors = np.where(person.vertices[:, 2:3] > 0.05, RED, BLUE).astype(np.float32)
    (tmp_path / "p").mkdir()
    TexturedMesh(person.vertices @ frame.R_world_file * 1000.0, person.faces, vertex_colors=colors).save_ply(
        tmp_path / "p" / "scan.ply")
    subject = load_scan(read_scan_folder(tmp_path, units="mm", up_axis="z")[0])
    assert subject.meta["colour"] == "vertex" and np.isclose(subject.meta["height_cm"], 170.0)
    np.testing.assert_allclose(subject.mesh.vertices, subject.normalisation.apply(person.vertices), atol=1e-6)
    np.testing.assert_allclose(subject.mesh.vertex_colors, colors)


def test_read_texture_16_bit_and_grey(tmp_path):
    _texture_png(tmp_path / "t16.png", bits=16)
    image = read_texture(tmp_path / "t16.png")
    assert image.dtype == np.float32 and image.shape == (8, 8, 3)
    np.testing.assert_allclose(image[0, 0], RED) and np.testing.assert_allclose(image[0, 7], BLUE)
    cv2.imwrite(str(tmp_path / "g.png"), np.full((2, 3), 51, np.uint8))
    np.testing.assert_allclose(read_texture(tmp_path / "g.png"), np.full((2, 3, 3), 0.2), atol=1e-6)


# ------------------------------------------------------------------------------ refu layout
def test_refu_layout_kept_as_is_with_splits(tmp_path):
    mesh = _write_refu_subject(tmp_path, "s000")
    _write_refu_subject(tmp_path, "s001", body=False)
    index = {"subjects": ["s000", "s001", "s002"], "splits": {"train": ["s000"], "test": ["s001", "s002"]}}
    (tmp_path / "index.json").write_text(json.dumps(index))
    listing = list_scan_folder(tmp_path)
    assert listing.layout == "refu" and "index.json" in listing.reason
    assert [s.id for s in listing.subjects] == ["s000", "s001"] and [s.split for s in listing.subjects] == \
        ["train", "test"]
    assert [s.path.name for s in listing.skipped] == ["s002"] and listing.splits["test"] == ("s001", "s002")
    subject = load_scan(listing.subjects[0])
    np.testing.assert_allclose(subject.mesh.vertices, mesh.vertices, atol=1e-6)
    np.testing.assert_allclose(subject.mesh.vertex_colors, mesh.vertex_colors, atol=1 / 255)
    assert np.isclose(subject.cm_per_unit, 100 * HEIGHT_M / TARGET_HEIGHT)
    assert subject.body["backend"] == "anny"
    assert subject.body["normalisation"]["scale"] == subject.normalisation.scale
    assert load_scan(listing.subjects[1]).body is None


def test_refu_layout_detected_without_index_and_bad_mesh_named(tmp_path):
    _write_refu_subject(tmp_path, "s000")
    _write_refu_subject(tmp_path, "s001")
    ply = tmp_path / "s001" / "mesh.ply"
    ply.write_bytes(ply.read_bytes()[: len(ply.read_bytes()) // 2])
    infos = read_scan_folder(tmp_path)
    assert [i.layout for i in infos] == ["refu", "refu"]
    load_scan(infos[0])
    with pytest.raises(ValueError, match=r"s001.*mesh\.ply.*truncated"):
        load_scan(infos[1])


# -------------------------------------------------------------------------------- THUman2.0
def test_thuman2_tree_with_numpy_only_pickle(tmp_path):
    release = _write_thuman2(tmp_path)
    listing = list_scan_folder(release)
    assert listing.layout == "thuman2" and "NNNN" in listing.reason
    assert listing.body_root == tmp_path / "THuman2.0_smplx"
    assert [s.id for s in listing.subjects] == ["0000", "0001"]
    assert [s.path.name for s in listing.skipped] == ["readme_extra"]
    with_fit, without_fit = (load_scan(s) for s in listing.subjects)
    fit = _smplx_fit()
    body = with_fit.body
    assert body["backend"] == "smplx" and len(body["shape"]["betas"]) == 10 and len(body["pose"]["body_pose"]) == 63
    p = np.array([[0.1, -0.3, 0.05]])
    n = body["normalisation"]
    scan_point = p * fit["scale"][0] + fit["translation"][0]  # ICON's convention: smplx * scale + translation
    np.testing.assert_allclose(n["scale"] * p + np.asarray(n["translation"]),
                               with_fit.normalisation.apply(scan_point), atol=1e-6)
    assert any("licensed" in note for note in with_fit.meta["notes"]) and without_fit.body is None
    front, back = _front_and_back(with_fit.mesh)  # JPEG: colours close, not exact
    np.testing.assert_allclose(front, np.tile(RED, (len(front), 1)), atol=0.08)
    np.testing.assert_allclose(back, np.tile(BLUE, (len(back), 1)), atol=0.08)
    with pytest.raises(ValueError, match="Y-up"):
        load_scan(list_scan_folder(release, up_axis="z").subjects[0])


@pytest.mark.parametrize("protocol", [0, 2, 5])
def test_restricted_unpickler_reads_numpy_dicts(tmp_path, protocol):
    path = tmp_path / "fit.pkl"
    path.write_bytes(pickle.dumps({**_smplx_fit(), "gender": "male", "n": np.float32(2.5)}, protocol=protocol))
    data = load_smplx_pickle(path)
    np.testing.assert_allclose(data["betas"], _smplx_fit()["betas"].astype(np.float64))
    assert data["gender"] == "male" and data["n"] == 2.5


class _Evil:
    def __init__(self, command: str) -> None:
        self.command = command

    def __reduce__(self):
        return os.system, (self.command,)


def test_restricted_unpickler_refuses_os_system(tmp_path):
    marker = tmp_path / "pwned"
    path = tmp_path / "smplx_param.pkl"
    path.write_bytes(pickle.dumps({"betas": np.zeros(10), "x": _Evil(f"touch {marker}")}))
    with pytest.raises(ValueError, match=r"refusing to load (posix|os|nt)\.system"):
        load_smplx_pickle(path)
    assert not marker.exists()
    path.write_bytes(pickle.dumps({"f": eval}))
    with pytest.raises(ValueError, match="refusing to load builtins.eval"):
        load_smplx_pickle(path)


# -------------------------------------------------------------------------------- bad input
def test_missing_or_empty_folders(tmp_path):
    with pytest.raises(FileNotFoundError, match="does not exist"):
        list_scan_folder(tmp_path / "nope")
    with pytest.raises(ValueError, match="no subjects.*no sub-folders"):
        list_scan_folder(tmp_path)
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match="no subjects.*empty: no .obj or .ply"):
        list_scan_folder(tmp_path)
    with pytest.raises(ValueError, match="no subjects.*no mesh.ply"):
        list_scan_folder(tmp_path, layout="refu")


def test_one_bad_subject_does_not_stop_listing(tmp_path):
    _write_person_obj(tmp_path / "good", "good.obj", frame=ScanFrame())
    (tmp_path / "nomesh").mkdir()
    (tmp_path / "nomesh" / "notes.txt").write_text("hi")
    (tmp_path / "two").mkdir()
    (tmp_path / "two" / "a.obj").write_text("v 0 0 0\n")
    (tmp_path / "two" / "b.obj").write_text("v 0 0 0\n")
    with pytest.warns(UserWarning, match="2 entries .* skipped.*nomesh: no .obj.*two: several meshes"):
        infos = read_scan_folder(tmp_path)
    assert [i.id for i in infos] == ["good"]


def _good_obj_text(tmp_path) -> str:
    _write_person_obj(tmp_path / "s", "s.obj", frame=ScanFrame())
    return (tmp_path / "s" / "s.obj").read_text()


def test_truncated_and_corrupt_obj_name_the_file(tmp_path):
    text = _good_obj_text(tmp_path)
    path = tmp_path / "s" / "s.obj"
    (info,) = read_scan_folder(tmp_path)
    cut = text.rindex("f ") + 6  # mid-way through the last face line
    path.write_text(text[:cut])
    with pytest.raises(ValueError, match=r"s\.obj.*truncated or corrupt"):
        load_scan(info)
    path.write_text(text[: text.index("vt ")])  # vertices only
    with pytest.raises(ValueError, match=r"s\.obj: no faces found; the file is truncated"):
        load_scan(info)
    lines = text.splitlines()
    path.write_text("\n".join(line for line in lines if line != lines[3]))  # one vertex line lost
    with pytest.raises(ValueError, match=r"s\.obj: face on line \d+ refers to a vertex that does not exist"):
        load_scan(info)
    path.write_text(text.replace(lines[2], "v nan 0 0", 1))
    with pytest.raises(ValueError, match=r"s\.obj: vertex 2 is NaN"):
        load_scan(info)


def test_missing_texture_and_mtl_name_the_file(tmp_path):
    _write_person_obj(tmp_path / "s", "s.obj", frame=ScanFrame(), write_texture=False)
    (info,) = read_scan_folder(tmp_path)
    with pytest.raises(FileNotFoundError, match=r"texture .*tex\.png is missing .*skin\.mtl"):
        load_scan(info)
    (tmp_path / "s" / "skin.mtl").unlink()
    with pytest.raises(FileNotFoundError, match=r"skin\.mtl is missing .*mtllib"):
        load_scan(info)
    (tmp_path / "s" / "skin.mtl").write_text("newmtl skin\nmap_Kd -s 1 1 1 -clamp on tex.png\n")
    (tmp_path / "s" / "tex.png").write_bytes(b"\x89PNG not really")
    with pytest.raises(ValueError, match=r"tex\.png: OpenCV could not read"):
        load_scan(info)


def test_body_params_validation(tmp_path):
    good = {"format": "refu.body/1", "backend": "anny", "shape": {"h": 0.5}, "pose": {"root": [0.0, 0.0, 0.0]},
            "global_rotation": [0, 0, 0], "translation_m": [0, 1, 0],
            "normalisation": {"scale": 1.2, "translation": [0, 0, 0]}}
    assert validate_body_params(good) == good and validate_body_params(good) is not good
    for bad, message in [({k: v for k, v in good.items() if k != "format"}, "'format' must be"),
                         ({**good, "backend": "mano"}, "'backend' must be"),
                         ({**good, "pose": {"root": [0.0, float("nan"), 0.0]}}, r"pose\.root\[1\] is nan"),
                         ({**good, "pose": {"root": 0.5}}, "pose.root must be a list"),
                         ({**good, "global_rotation": [0, 0]}, "'global_rotation' must be 3 numbers"),
                         ({**good, "normalisation": {"scale": -1, "translation": [0, 0, 0]}}, "'normalisation'")]:
        with pytest.raises(ValueError, match=message):
            validate_body_params(bad, source="x.json")
    path = tmp_path / "body.json"
    path.write_text(json.dumps(good)[:-5])
    with pytest.raises(ValueError, match=r"body\.json: not valid JSON"):
        read_body_params(path)
