"""The SMPL / SMPL-X backend and its parameter files, on synthetic model files in the official layout (the
licensed models are not available): a "box man" with the official vertex and joint counts, rigidly skinned
boxes, written as .npz and as a chumpy-and-scipy .pkl like the official SMPL files."""

import dataclasses
import json
import pickle
import sys
import types

import numpy as np
import pytest
import torch
import trimesh

smplx = pytest.importorskip("smplx", reason="the SMPL/SMPL-X backend needs the smplx package "
                                            "(pip install 'refu[smpl]')")

from refu.body.anny_backend import COCO_NAMES  # noqa: E402
from refu.body.frames import Normalisation, fit_normalisation  # noqa: E402
from refu.body.model import BodyParams  # noqa: E402
from refu.body.smpl_backend import (SMPL_JOINT_NAMES, SMPLX_JOINT_NAMES, SMPLBody, SMPLModelFilesMissing,  # noqa: E402
                                    find_model_file, load_model_arrays)
from refu.body.smpl_params import (is_smpl_body, prepare_smpl_body, read_smpl_file, read_smpl_params,  # noqa: E402
                                   save_smpl_params, smpl_file_from_mapping)

pytestmark = pytest.mark.usefixtures("one_torch_thread")

_PARENTS = (-1, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 12, 13, 14, 16, 17, 18, 19)
PARENTS = {"smpl": _PARENTS + (20, 21),
           "smplx": _PARENTS + (15, 15, 15) + tuple(p for w, s in ((20, 25), (21, 40)) for f in range(5)
                                                   for p in (w, s + 3 * f, s + 3 * f + 1))}
JOINTS = {"pelvis": (0, -0.30, 0.02), "left_hip": (0.09, -0.40, 0), "spine1": (0, -0.18, 0),
          "left_knee": (0.10, -0.78, 0.01), "spine2": (0, -0.05, 0), "left_ankle": (0.10, -1.15, -0.02),
          "spine3": (0, 0.05, 0), "left_foot": (0.11, -1.20, 0.10), "neck": (0, 0.25, 0),
          "left_collar": (0.07, 0.18, 0), "head": (0, 0.35, 0.02), "left_shoulder": (0.17, 0.20, 0),
          "left_elbow": (0.45, 0.20, 0), "left_wrist": (0.70, 0.20, 0), "left_hand": (0.78, 0.20, 0),
          "jaw": (0, 0.33, 0.06), "left_eye": (0.03, 0.42, 0.08)}
BOXES = {"pelvis": ((-0.15, -0.45, -0.1), (0.15, -0.18, 0.1)), "spine3": ((-0.16, -0.18, -0.1), (0.16, 0.25, 0.1)),
         "head": ((-0.09, 0.25, -0.1), (0.09, 0.5, 0.1)),
         "left_shoulder": ((0.16, 0.15, -0.05), (0.45, 0.25, 0.05)),
         "left_elbow": ((0.45, 0.16, -0.04), (0.70, 0.24, 0.04)), "left_wrist": ((0.70, 0.17, -0.03), (0.85, 0.23, 0.03)),
         "left_hip": ((0.03, -0.78, -0.07), (0.16, -0.40, 0.07)), "left_knee": ((0.04, -1.15, -0.06), (0.15, -0.78, 0.06)),
         "left_ankle": ((0.04, -1.22, -0.06), (0.16, -1.15, 0.18))}
MARKS = {"nose": ("head", (0, 0.40, 0.1)), "leye": ("head", (0.03, 0.43, 0.1)), "lear": ("head", (0.09, 0.40, 0)),
         "LBigToe": ("left_ankle", (0.07, -1.22, 0.18)), "LSmallToe": ("left_ankle", (0.14, -1.22, 0.17)),
         "LHeel": ("left_ankle", (0.10, -1.22, -0.06)),
         **{f"l{f}": ("left_wrist", (0.85, 0.2, z)) for f, z in zip(("thumb", "index", "middle", "ring", "pinky"),
                                                                    (0.03, 0.015, 0, -0.015, -0.03))}}


def _mirror(name, point):
    """The right-side twin of a left-side name and point (x negated)."""
    swap = {"left": "right", "leye": "reye", "lear": "rear", "LBigToe": "RBigToe", "LSmallToe": "RSmallToe",
            "LHeel": "RHeel"}
    other = next((name.replace(a, b, 1) for a, b in swap.items() if name.startswith(a)), None)
    if other is None and name[0] == "l" and name[1:] in ("thumb", "index", "middle", "ring", "pinky"):
        other = "r" + name[1:]
    return other, tuple(-x if i == 0 else x for i, x in enumerate(point))


def box_man(backend, *, seed=0, posedirs=0.0, shapedirs=0.0):
    """Model arrays in the official layout. Every box is skinned to one joint; ``posedirs`` / ``shapedirs``
    scale random pose / shape correctives (0: the template moves rigidly; beta0 then scales about the origin)."""
    rng = np.random.default_rng(seed)
    V, names = (6890, SMPL_JOINT_NAMES) if backend == "smpl" else (10475, SMPLX_JOINT_NAMES)
    J = len(names)
    ids = smplx.vertex_ids.vertex_ids["smplh" if backend == "smpl" else "smplx"]
    joints = dict(JOINTS)
    for name, p in list(JOINTS.items()):
        if name.startswith("left"):
            joints[_mirror(name, p)[0]] = _mirror(name, p)[1]
    for side, sx in (("left", 1), ("right", -1)):
        for k, f in enumerate(("index", "middle", "pinky", "ring", "thumb")):
            for i in (1, 2, 3):
                joints[f"{side}_{f}{i}"] = (sx * (0.74 + 0.03 * i), 0.2, 0.02 - 0.01 * k)
    marks = dict(MARKS)
    for key, (joint, p) in MARKS.items():
        other, q = _mirror(key, p)
        if other is not None:
            marks[other] = (_mirror(joint, p)[0] if joint.startswith("left") else joint, q)
    boxes = dict(BOXES)
    for name, (lo, hi) in BOXES.items():
        if name.startswith("left"):
            boxes[_mirror(name, lo)[0]] = ((-hi[0], lo[1], lo[2]), (-lo[0], hi[1], hi[2]))
    reserved = {ids[k] for k in marks}
    free = iter(i for i in range(V) if i not in reserved)
    v = np.tile(np.asarray(JOINTS["pelvis"]), (V, 1)).astype(np.float64)
    owner = np.full(V, names.index("pelvis"))
    faces = []
    for name, (lo, hi) in boxes.items():
        box = trimesh.creation.box(bounds=[lo, hi])
        idx = np.array([next(free) for _ in box.vertices])
        v[idx], owner[idx] = box.vertices, names.index(name)
        faces.append(idx[box.faces])
    for key, (joint, p) in marks.items():
        v[ids[key]], owner[ids[key]] = p, names.index(joint)
    J_regressor = np.zeros((J, V))
    for j, name in enumerate(names):
        i = next(free)
        v[i], owner[i] = joints[name], j
        J_regressor[j, i] = 1.0
    weights = np.zeros((V, J))
    weights[np.arange(V), owner] = 1.0
    S = 10 if backend == "smpl" else 20
    sd = shapedirs * rng.normal(size=(V, 3, S))
    sd[:, :, 0] += 0.1 * v
    pd = np.zeros((V, 3, 9 * (J - 1)))
    pd[:400] = posedirs * rng.normal(size=(400, 3, 9 * (J - 1)))
    kintree = np.stack([np.array(PARENTS[backend]) % 2**32, np.arange(J)]).astype(np.uint32)
    out = {"v_template": v, "f": np.concatenate(faces).astype(np.uint32), "J_regressor": J_regressor,
           "weights": weights, "posedirs": pd, "shapedirs": sd, "kintree_table": kintree}
    if backend == "smplx":
        for side in "lr":
            out[f"hands_components{side}"] = np.linalg.qr(rng.normal(size=(45, 45)))[0]
            out[f"hands_mean{side}"] = 0.1 * rng.normal(size=45)
        out["lmk_faces_idx"] = np.zeros(51, np.int64)
        out["lmk_bary_coords"] = np.full((51, 3), 1 / 3)
    return {k: (a.astype(np.float32) if a.dtype == np.float64 else a) for k, a in out.items()}


def write_chumpy_pickle(path, arrays):
    """An SMPL .pkl laid out like the official files: chumpy ``Ch`` arrays (from a stand-in module named like
    chumpy's, removed again before anything reads the file), a scipy CSC J_regressor, Python-2-style protocol."""
    import scipy.sparse

    module = types.ModuleType("chumpy.ch")

    class Ch:
        def __init__(self, x):
            self.x = np.asarray(x, np.float64)

        def __getstate__(self):  # what chumpy pickles for a leaf: its value and bookkeeping
            return {"x": self.x, "_dirty_vars": set(), "_itr": None, "_depends_on_deps": {}, "_make_dense": False,
                    "_make_sparse": False}

    Ch.__module__, Ch.__qualname__ = "chumpy.ch", "Ch"
    module.Ch = Ch
    package = types.ModuleType("chumpy")
    package.ch = module
    sys.modules["chumpy"], sys.modules["chumpy.ch"] = package, module
    try:
        data = {**arrays, "shapedirs": Ch(arrays["shapedirs"]), "v_template": Ch(arrays["v_template"]),
                "J_regressor": scipy.sparse.csc_matrix(arrays["J_regressor"].astype(np.float64)),
                "bs_style": "lbs", "bs_type": "lrotmin", "J": arrays["J_regressor"] @ arrays["v_template"]}
        path.write_bytes(pickle.dumps(data, protocol=2))
    finally:
        del sys.modules["chumpy"], sys.modules["chumpy.ch"]


@pytest.fixture(scope="module")
def model_dir(tmp_path_factory):
    root = tmp_path_factory.mktemp("smpl_models")
    (root / "smplx").mkdir()
    (root / "smpl").mkdir()
    np.savez_compressed(root / "smplx" / "SMPLX_NEUTRAL.npz", **box_man("smplx"))
    write_chumpy_pickle(root / "smpl" / "SMPL_NEUTRAL.pkl", box_man("smpl"))
    return root


@pytest.fixture(scope="module")
def bodies(model_dir):
    return {"smplx": SMPLBody("smplx", model_dir=model_dir), "smpl": SMPLBody("smpl", model_dir=model_dir)}


def test_joint_names_follow_smplx_model_order():
    from smplx.joint_names import JOINT_NAMES

    theirs = [n.replace("_smplhf", "") for n in JOINT_NAMES[:55]]
    assert list(SMPLX_JOINT_NAMES) == theirs and SMPL_JOINT_NAMES[:22] == SMPLX_JOINT_NAMES[:22]


@pytest.mark.parametrize("backend", ["smpl", "smplx"])
def test_zero_pose_is_the_template_facing_plus_z_and_rest_has_the_root_at_the_origin(bodies, backend):
    body = bodies[backend]
    template = box_man(backend)["v_template"].astype(np.float64)
    posed = body.pose(BodyParams(backend=backend))
    assert np.allclose(posed.vertices, template, atol=1e-6)
    assert posed.keypoint_names[:17] == COCO_NAMES and len(posed.keypoints) == len(posed.keypoint_names)
    kp = dict(zip(posed.keypoint_names, posed.keypoints))
    assert kp["nose"][2] > posed.joint("head")[2] + 0.05  # the face looks along +Z
    assert kp["left_shoulder"][0] > 0.1 > -0.1 > kp["right_shoulder"][0]  # +X is the body's left
    assert np.allclose(kp["left_knee"], JOINTS["left_knee"], atol=1e-6)
    rest = body.rest(BodyParams(backend=backend, pose={"left_knee": (1.0, 0.0, 0.0)}, translation_m=(1.0, 2.0, 3.0)))
    assert np.allclose(rest.joints[0], 0) and np.allclose(rest.vertices, template - JOINTS["pelvis"], atol=1e-6)


def test_global_rotation_turns_the_body_about_its_root(bodies):
    body = bodies["smplx"]
    rest = body.pose(BodyParams(backend="smplx"))
    turned = body.pose(BodyParams(backend="smplx", global_rotation=(0.0, np.pi / 2, 0.0)))
    R = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])  # +90 degrees about +Y: +Z -> +X
    root = rest.joints[0]
    assert np.allclose(turned.vertices, (rest.vertices - root) @ R.T + root, atol=1e-5)
    nose = turned.keypoints[turned.keypoint_names.index("nose")]
    assert nose[0] - root[0] > 0.05 and abs(nose[2] - root[2]) < 0.02  # now facing +X
    # The global rotation applies after (on top of) pose["pelvis"].
    leaning = body.pose(BodyParams(backend="smplx", pose={"pelvis": (0.3, 0.0, 0.0)}))
    both = body.pose(BodyParams(backend="smplx", pose={"pelvis": (0.3, 0.0, 0.0)},
                                global_rotation=(0.0, np.pi / 2, 0.0)))
    assert np.allclose(both.vertices, (leaning.vertices - root) @ R.T + root, atol=1e-5)


@pytest.mark.parametrize("joint,axis", [("left_knee", (1.0, 0.0, 0.0)), ("right_elbow", (0.0, 1.0, 0.0))])
def test_a_joint_rotation_moves_only_its_descendants(bodies, joint, axis):
    body = bodies["smpl"]
    subtree = {SMPL_JOINT_NAMES.index(joint)}
    for j, parent in enumerate(PARENTS["smpl"]):
        if parent in subtree:
            subtree.add(j)
    assert len(subtree) == 3  # knee, ankle, foot / elbow, wrist, hand
    descendants = np.isin(box_man("smpl")["weights"].argmax(1), sorted(subtree))
    rest = body.pose(BodyParams(backend="smpl"))
    bent = body.pose(BodyParams(backend="smpl", pose={joint: tuple(np.pi / 2 * np.array(axis))}))
    assert np.allclose(bent.vertices[~descendants], rest.vertices[~descendants], atol=1e-6)
    centre, a = rest.joint(joint), np.array(axis)
    offset = lambda m: m.vertices[descendants] - centre  # noqa: E731
    radial = offset(rest) - (offset(rest) @ a)[:, None] * a  # away from the rotation axis
    off_axis = np.linalg.norm(radial, axis=1) > 0.01
    assert off_axis.sum() > 16
    assert np.abs(bent.vertices[descendants] - rest.vertices[descendants])[off_axis].max(1).min() > 1e-3
    assert np.allclose(np.linalg.norm(offset(bent), axis=1), np.linalg.norm(offset(rest), axis=1), atol=1e-5)
    if joint == "left_knee":  # +90 degrees about +X swings the shin backwards (-Z): a knee bend
        ankle = bent.joint("left_ankle")
        assert ankle[2] < centre[2] - 0.3 and abs(ankle[1] - centre[1]) < 0.05


def test_translation_shape_expression_and_normalisation(bodies):
    body = bodies["smplx"]
    rest = body.pose(BodyParams(backend="smplx"))
    moved = body.pose(BodyParams(backend="smplx", translation_m=(0.5, -0.2, 1.0)))
    assert np.allclose(moved.vertices, rest.vertices + (0.5, -0.2, 1.0), atol=1e-6)
    grown = body.pose(BodyParams(backend="smplx", shape={"beta0": 1.0}))  # beta0 = +10 % about the origin
    assert np.allclose(grown.vertices, 1.1 * rest.vertices, atol=1e-5)
    assert np.allclose(grown.joints, 1.1 * rest.joints, atol=1e-5)
    norm = fit_normalisation(rest.vertices)
    boxed = body.pose(BodyParams(backend="smplx", normalisation=norm))
    assert np.allclose(boxed.vertices, norm.apply(rest.vertices)) and np.abs(boxed.vertices).max() <= 0.95 + 1e-9
    height = boxed.vertices[:, 1].max() - boxed.vertices[:, 1].min()
    assert height == pytest.approx(min(1.8, height)) and height > 1.0
    for bad in ({"beta10": 1.0}, {"expr10": 1.0}, {"height": 1.0}):
        with pytest.raises(ValueError, match="beta0..beta9"):
            body.pose(BodyParams(backend="smplx", shape=bad))
    with pytest.raises(ValueError, match="unknown SMPL joint 'jaw'"):
        bodies["smpl"].pose(BodyParams(backend="smpl", pose={"jaw": (0.1, 0, 0)}))
    with pytest.raises(ValueError, match="backend 'anny'"):
        body.pose(BodyParams())


def test_the_backend_matches_smplx_own_model_classes(tmp_path):
    """Reference twin: smplx's SMPL and SMPL-X modules on the same (now non-rigid) arrays."""
    from smplx.utils import Struct

    rng = np.random.default_rng(3)
    arrays = box_man("smpl", seed=1, posedirs=0.02, shapedirs=0.01)
    np.savez(tmp_path / "SMPL_NEUTRAL.npz", **arrays)
    ours = SMPLBody("smpl", model_file=tmp_path / "SMPL_NEUTRAL.npz")
    theirs = smplx.SMPL("", data_struct=Struct(**arrays), num_betas=10)
    betas, pose, glob, transl = (rng.normal(scale=s, size=n) for s, n in ((1, 10), (0.3, 69), (0.5, 3), (0.2, 3)))
    out = theirs(betas=torch.tensor(betas[None], dtype=torch.float32), body_pose=torch.tensor(pose[None]).float(),
                 global_orient=torch.tensor(glob[None]).float(), transl=torch.tensor(transl[None]).float())
    params = smpl_file_from_mapping({"betas": betas, "body_pose": pose, "global_orient": glob, "transl": transl}) \
        .to_params(ours)
    mine = ours.pose(params.with_normalisation(None))
    assert np.allclose(mine.vertices, out.vertices[0].numpy(), atol=1e-4)
    assert np.allclose(mine.joints, out.joints[0, :24].numpy(), atol=1e-4)

    arrays = box_man("smplx", seed=2, posedirs=0.02, shapedirs=0.01)
    np.savez(tmp_path / "SMPLX_NEUTRAL.npz", **arrays)
    ours = SMPLBody("smplx", model_file=tmp_path / "SMPLX_NEUTRAL.npz")
    theirs = smplx.SMPLX(str(tmp_path / "SMPLX_NEUTRAL.npz"), ext="npz", use_pca=True, num_pca_comps=12,
                         flat_hand_mean=False, num_betas=10, num_expression_coeffs=10)
    fit = {"betas": rng.normal(size=10), "expression": rng.normal(size=10), "global_orient": rng.normal(0, 0.5, 3),
           "body_pose": rng.normal(0, 0.3, 63), "left_hand_pose": rng.normal(0, 0.5, 12),
           "right_hand_pose": rng.normal(0, 0.5, 12), "jaw_pose": rng.normal(0, 0.2, 3),
           "leye_pose": rng.normal(0, 0.2, 3), "reye_pose": rng.normal(0, 0.2, 3), "transl": rng.normal(0, 0.2, 3)}
    out = theirs(**{k: torch.tensor(v[None], dtype=torch.float32) for k, v in fit.items()})
    mine = ours.pose(smpl_file_from_mapping(fit).to_params(ours).with_normalisation(None))
    assert np.allclose(mine.vertices, out.vertices[0].detach().numpy(), atol=1e-4)
    assert np.allclose(mine.joints, out.joints[0, :55].detach().numpy(), atol=1e-4)


def test_official_pickle_with_chumpy_and_sparse_loads_without_chumpy(model_dir, bodies, monkeypatch):
    monkeypatch.setitem(sys.modules, "chumpy", None)  # importing chumpy now fails
    arrays = load_model_arrays(model_dir / "smpl" / "SMPL_NEUTRAL.pkl", "smpl")
    expected = box_man("smpl")
    for key in ("v_template", "shapedirs", "J_regressor", "weights", "posedirs"):
        assert np.allclose(arrays[key], expected[key]), key
    assert arrays["parents"][0] == -1 and list(arrays["parents"][1:]) == list(PARENTS["smpl"][1:])
    params = BodyParams(backend="smpl", shape={"beta0": 0.3}, pose={"left_elbow": (0.2, 0.5, 0.1)})
    np.savez(model_dir / "SMPL_NEUTRAL.npz", **expected)
    same = SMPLBody("smpl", model_file=model_dir / "SMPL_NEUTRAL.npz")
    assert np.allclose(bodies["smpl"].pose(params).vertices, same.pose(params).vertices, atol=1e-6)


class _Evil:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        import os

        return os.system, (f"touch {self.marker}",)


def test_pickles_that_run_code_are_refused(tmp_path):
    marker = tmp_path / "ran"
    model = {**box_man("smpl"), "extra": _Evil(marker)}
    (tmp_path / "SMPL_NEUTRAL.pkl").write_bytes(pickle.dumps(model, protocol=2))
    with pytest.raises(ValueError, match="refusing to load (os|posix).system"):
        SMPLBody("smpl", model_dir=tmp_path)
    (tmp_path / "fit.pkl").write_bytes(pickle.dumps({"betas": np.zeros(10), "x": _Evil(marker)}))
    with pytest.raises(ValueError, match="refusing"):
        read_smpl_file(tmp_path / "fit.pkl")
    # A chumpy class is a model object, not a parameter: parameter pickles refuse it too.
    (tmp_path / "chumpy.pkl").write_bytes(b"\x80\x02cchumpy.ch\nCh\nq\x00)\x81q\x01}q\x02b.")
    with pytest.raises(ValueError, match="chumpy.ch.Ch"):
        read_smpl_file(tmp_path / "chumpy.pkl")
    assert not marker.exists()


def test_missing_model_files_say_which_file_where_and_where_to_get_it(tmp_path, monkeypatch):
    with pytest.raises(SMPLModelFilesMissing) as err:
        SMPLBody("smplx", gender="female", model_dir=tmp_path)
    text = str(err.value)
    assert "SMPLX_FEMALE.npz" in text and str(tmp_path / "smplx") in text and "smpl-x.is.tue.mpg.de" in text
    assert "licen" in text and isinstance(err.value, FileNotFoundError)
    monkeypatch.setenv("REFU_SMPL_DIR", str(tmp_path / "env"))
    with pytest.raises(FileNotFoundError, match=r"SMPL_NEUTRAL\.pkl.*REFU_SMPL_DIR.*smpl\.is\.tue\.mpg\.de"):
        find_model_file("smpl")
    # The official layouts are found, whatever the file name's case.
    (tmp_path / "env" / "smpl" / "models").mkdir(parents=True)
    (tmp_path / "env" / "smpl" / "models" / "basicModel_f_lbs_10_207_0_v1.0.0.pkl").write_bytes(b"")
    assert find_model_file("smpl", "female").name == "basicModel_f_lbs_10_207_0_v1.0.0.pkl"
    (tmp_path / "env" / "models" / "smplx").mkdir(parents=True)
    (tmp_path / "env" / "models" / "smplx" / "SMPLX_MALE.pkl").write_bytes(b"")
    assert find_model_file("smplx", "male").parent == tmp_path / "env" / "models" / "smplx"


FIT = {"betas": [[0.5, -0.2, 0.1, 0, 0, 0, 0, 0, 0, 0]], "global_orient": [[0.1, 0.2, -0.1]],
       "body_pose": [list(np.linspace(-0.3, 0.3, 63))], "left_hand_pose": [list(np.linspace(0.2, -0.2, 12))],
       "right_hand_pose": [[0.1] * 12], "jaw_pose": [[0.2, 0, 0]], "expression": [[0.3] * 10],
       "transl": [[0.1, 0.3, 2.0]], "scale": [0.9], "camera_translation": [[0, 0, 5.0]]}


def test_parameter_files_npz_pkl_json_and_refu_json_give_the_same_body(bodies, model_dir, tmp_path):
    body = bodies["smplx"]
    np.savez(tmp_path / "fit.npz", **{k: np.asarray(v) for k, v in FIT.items()}, gender=np.array("female"))
    (tmp_path / "fit.pkl").write_bytes(pickle.dumps({**{k: np.asarray(v) for k, v in FIT.items()}, "gender": "female"},
                                                    protocol=2))
    (tmp_path / "fit.json").write_text(json.dumps({**FIT, "gender": "female"}))
    files = [read_smpl_file(tmp_path / f"fit.{ext}") for ext in ("npz", "pkl", "json")]
    params = [f.to_params(body) for f in files]
    assert all(f.backend == "smplx" and f.gender == "female" for f in files)
    assert all(any("ignored scale, camera_translation" in n for n in f.notes) for f in files)
    first = params[0]
    assert first.global_rotation == pytest.approx((0.1, 0.2, -0.1)) and first.shape["beta0"] == 0.5
    assert first.shape["expr3"] == pytest.approx(0.3) and first.pose["jaw"] == pytest.approx((0.2, 0, 0))
    hand = body.hand_rotations("left", np.linspace(0.2, -0.2, 12))
    assert first.pose["left_index1"] == pytest.approx(tuple(hand[0]))
    for other in params[1:]:
        assert other.shape == pytest.approx(first.shape) and other.normalisation == first.normalisation
        assert other.pose.keys() == first.pose.keys()
        assert all(other.pose[k] == pytest.approx(v) for k, v in first.pose.items())
    # A raw fit is framed alone: the posed body centred in the box, 1.8 units tall unless too wide for it.
    v = body.pose(first).vertices
    assert np.abs(v).max() < 1.0 and np.allclose(v.min(0) + v.max(0), 0, atol=1e-6)
    assert max(np.ptp(v[:, 1]) / 1.8, np.ptp(v, axis=0).max() / 1.9) == pytest.approx(1.0)
    assert np.allclose(v, fit_normalisation(body.pose(first.with_normalisation(None)).vertices).apply(
        body.pose(first.with_normalisation(None)).vertices))
    # refu.body/1 round trip keeps the normalisation and the gender.
    save_smpl_params(tmp_path / "body.json", first, gender="female")
    again = read_smpl_file(tmp_path / "body.json")
    assert again.gender == "female" and again.to_params(body) == first
    one_call, model = read_smpl_params(tmp_path / "fit.json", model_dir=model_dir, gender="neutral")
    assert one_call == first and model.gender == "neutral" and model.name == "smplx"
    assert is_smpl_body(tmp_path / "body.json") and is_smpl_body(tmp_path / "fit.json") and is_smpl_body(first)
    assert not is_smpl_body(BodyParams()) and not is_smpl_body(tmp_path / "missing.json")


def test_thuman_fits_as_the_scan_reader_writes_them_pose_into_the_scan_box(bodies, tmp_path):
    from refu.data.scans import ScanFrame, _smplx_fit_to_body, load_smplx_pickle

    body = bodies["smplx"]
    (tmp_path / "smplx_param.pkl").write_bytes(pickle.dumps({k: np.asarray(v) for k, v in FIT.items()}))
    fit = load_smplx_pickle(tmp_path / "smplx_param.pkl")
    fit["translation"] = np.array([0.01, -0.02, 0.03])
    scan_norm = Normalisation(scale=1.1, translation=(0.0, 0.1, -0.05))
    d = _smplx_fit_to_body(fit, tmp_path / "smplx_param.pkl", ScanFrame(), scan_norm)
    (tmp_path / "body.json").write_text(json.dumps(d))
    params = read_smpl_file(tmp_path / "body.json").to_params(body)
    raw = smpl_file_from_mapping({k: v for k, v in fit.items() if k not in ("scale", "translation")}).to_params(body)
    expected = scan_norm.apply(body.pose(raw.with_normalisation(None)).vertices * 0.9 + fit["translation"])
    assert np.allclose(body.pose(params).vertices, expected, atol=1e-5)


def test_opencv_fits_are_turned_upright_and_bad_sizes_are_named(bodies):
    body = bodies["smplx"]
    upright = smpl_file_from_mapping({"body_pose": np.full(63, 0.1), "global_orient": [0.0, 0.0, 0.0]}).to_params(body)
    camera = smpl_file_from_mapping({"body_pose": np.full(63, 0.1), "global_orient": [np.pi, 0.0, 0.0],
                                     "transl": [0.1, 0.4, 3.0]})
    turned = camera.to_params(body, axes="opencv")
    assert np.allclose(body.pose(turned).vertices, body.pose(upright).vertices, atol=1e-5)
    metric = lambda p: body.pose(p.with_normalisation(None)).vertices  # noqa: E731
    assert np.allclose(metric(turned), metric(camera.to_params(body)) * (1, -1, -1), atol=1e-5)  # every point turned
    upside_down = body.pose(camera.to_params(body)).keypoints
    assert upside_down[0, 1] < upside_down[COCO_NAMES.index("left_ankle"), 1]  # read as given: head down
    with pytest.raises(ValueError, match="VPoser"):
        smpl_file_from_mapping({"body_pose": np.zeros(32), "model_type": "smplx"}).to_params(body)
    with pytest.raises(ValueError, match="body_pose has 60 values; expected 63"):
        smpl_file_from_mapping({"body_pose": np.zeros(60), "jaw_pose": np.zeros(3)}).to_params(body)
    with pytest.raises(ValueError, match="cannot tell SMPL from SMPL-X"):
        smpl_file_from_mapping({"betas": np.zeros(10)})
    with pytest.raises(ValueError, match="belong to SMPL-X"):
        smpl_file_from_mapping({"jaw_pose": np.zeros(3)}, backend="smpl").to_params(bodies["smpl"])
    rotmats = smpl_file_from_mapping({"body_pose": np.tile(np.eye(3), (21, 1, 1)), "global_pose": np.eye(3)[None]})
    assert all(r == (0.0, 0.0, 0.0) for r in rotmats.to_params(body).pose.values())


def test_the_files_gender_picks_the_model_unless_overridden_and_models_are_reused(model_dir, tmp_path):
    (tmp_path / "fit.json").write_text(json.dumps({**FIT, "gender": "female"}))
    with pytest.raises(SMPLModelFilesMissing, match="SMPLX_FEMALE"):
        prepare_smpl_body(tmp_path / "fit.json", model_dir=model_dir)
    models = {}
    params, model, notes = prepare_smpl_body(tmp_path / "fit.json", model_dir=model_dir, gender="neutral",
                                             models=models)
    assert model.gender == "neutral" and any("the file says female" in n for n in notes)
    again, same, _ = prepare_smpl_body(params, model_dir=model_dir, gender="neutral", models=models)
    assert same is model and again == params and len(models) == 1


# ------------------------------------------------------------------------------------------ pipeline
@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    """An untrained test-preset checkpoint (initial stage only): the plumbing does not depend on training."""
    from refu.checkpoint import StageState, save_checkpoint
    from refu.configs import preset
    from refu.fields import ImplicitField

    torch.manual_seed(0)
    p = preset("test")
    net = ImplicitField(p.field_config("initial"))
    meta = {"preset": p.name, "preset_config": dataclasses.asdict(p), "provenance": {"data": "untrained"}}
    return save_checkpoint(tmp_path_factory.mktemp("smpl_ckpt") / "c.safetensors",
                           stages={"initial": StageState.from_module(net, config=net.config, info={"steps": 0})},
                           meta=meta)


def _framed_person(size=64):
    yy, xx = torch.meshgrid(torch.linspace(-1, 1, size), torch.linspace(-1, 1, size), indexing="ij")
    mask = ((xx / 0.3) ** 2 + (yy / 0.85) ** 2 < 1).float()[None]
    return torch.stack([(xx + 1) / 2, (yy + 1) / 2, torch.full_like(xx, 0.4)]) * mask + (1 - mask), mask


def test_reconstructor_poses_smplx_bodies_and_says_what_is_missing(checkpoint, model_dir, tmp_path, monkeypatch):
    from refu.body.voxelize import voxelize
    from refu.pipeline import ReconstructionError, Reconstructor, ReconstructOptions

    np.savez(tmp_path / "fit.npz", **{k: np.asarray(v) for k, v in FIT.items()})
    rec = Reconstructor.from_checkpoint(checkpoint)
    image, mask = _framed_person()
    options = ReconstructOptions(resolution=32, smpl_dir=model_dir)
    out = rec.reconstruct(image, mask, tmp_path / "fit.npz", options=options)
    body = out.posed.params
    assert body.backend == "smplx" and body.normalisation is not None and "initial" in out.meshes
    model = SMPLBody("smplx", model_dir=model_dir)
    expected = model.pose(out.posed.params)
    assert np.allclose(out.posed.mesh.vertices, expected.vertices)
    voxels = voxelize(expected.vertices, expected.faces, resolution=32)
    assert torch.equal(out.posed.volume[0], torch.from_numpy(voxels))
    assert out.posed.volume.sum() > 50 and any("SMPL-X, neutral model" in n for n in out.notes)
    again = rec.reconstruct(image, mask, out.posed.params, options=options)  # BodyParams, cached model
    assert np.array_equal(again.posed.mesh.vertices, out.posed.mesh.vertices)
    with pytest.raises(ReconstructionError, match="SMPLX_NEUTRAL.npz"):
        rec.reconstruct(image, mask, tmp_path / "fit.npz", options=ReconstructOptions(resolution=32, smpl_dir=tmp_path))
    monkeypatch.setitem(sys.modules, "smplx", None)
    with pytest.raises(ReconstructionError, match=r"pip install 'refu\[smpl\]'"):
        Reconstructor.from_checkpoint(checkpoint).reconstruct(image, mask, tmp_path / "fit.npz", options=options)


def test_refu_recon_reads_an_smplx_fit_with_smpl_dir(checkpoint, model_dir, tmp_path, capsys):
    import cv2

    from refu.scripts.recon import main

    image, mask = _framed_person()
    rgba = np.concatenate([image.permute(1, 2, 0).numpy(), mask.permute(1, 2, 0).numpy()], axis=2)
    cv2.imwrite(str(tmp_path / "person.png"), cv2.cvtColor((rgba * 255).round().astype(np.uint8), cv2.COLOR_RGBA2BGRA))
    (tmp_path / "fit.json").write_text(json.dumps({**FIT, "gender": "neutral"}))
    args = [str(tmp_path / "person.png"), "--body", str(tmp_path / "fit.json"), "--ckpt", str(checkpoint),
            "--out", str(tmp_path / "out"), "--resolution", "32"]
    assert main(args + ["--smpl-dir", str(model_dir)]) == 0
    doc = json.loads((tmp_path / "out" / "recon.json").read_text())
    assert doc["body"]["backend"] == "smplx" and doc["settings"]["smpl_dir"] == str(model_dir)
    assert main(args + ["--overwrite", "--smpl-dir", str(tmp_path / "nowhere")]) == 2
    assert "--smpl-dir" in capsys.readouterr().err
    assert main(args + ["--overwrite", "--smpl-dir", str(tmp_path)]) == 2
    assert "SMPLX_NEUTRAL.npz" in capsys.readouterr().err


@pytest.mark.parametrize("content", [b"PK\x03\x04 not really a zip archive", b"\x80\x04K\x01.", b"garbage bytes"],
                         ids=["damaged-zip", "pickle", "garbage"])
def test_unreadable_npz_files_are_one_line_naming_the_file(tmp_path, content):
    from refu.body.smpl_params import read_smpl_file

    path = tmp_path / "fit.npz"
    path.write_bytes(content)
    with pytest.raises(ValueError, match=r"fit\.npz: not a readable \.npz file") as err:
        read_smpl_file(path)
    assert "\n" not in str(err.value)


def test_a_single_npy_array_under_an_npz_name_is_refused(tmp_path):
    import io

    from refu.body.smpl_params import read_smpl_file

    buf = io.BytesIO()
    np.save(buf, np.zeros(3))
    path = tmp_path / "fit.npz"
    path.write_bytes(buf.getvalue())
    with pytest.raises(ValueError, match=r"fit\.npz: a single \.npy array"):
        read_smpl_file(path)
