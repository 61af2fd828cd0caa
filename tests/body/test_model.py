import json

import numpy as np
import pytest
import torch

from refu.body.frames import fit_normalisation
from refu.body.model import BodyModel, BodyParams
from refu.body.sampling import POSES, pose_by_name, sample_body, sample_pose, sample_shape


def test_params_json_round_trip(tmp_path):
    rng = np.random.default_rng(3)
    _, p = sample_body(rng)
    p = p.with_normalisation(fit_normalisation(np.array([[0, 0, 0], [0.3, 1.7, 0.2]])))
    p.save(tmp_path / "b.json")
    q = BodyParams.load(tmp_path / "b.json")
    assert q == p


@pytest.mark.parametrize("text", ["{}", "not json", json.dumps({"format": "refu.body/1"}),
                                  json.dumps({"format": "refu.body/1", "backend": "anny", "pose": {"a": [1, 2]}})])
def test_malformed_files_are_refused(tmp_path, text):
    (tmp_path / "b.json").write_text(text)
    with pytest.raises(ValueError):
        BodyParams.load(tmp_path / "b.json")


def test_nan_is_refused():
    with pytest.raises(ValueError):
        BodyParams(shape={"age": float("nan")})


def test_samplers_are_seeded():
    a = sample_body(np.random.default_rng(11))
    b = sample_body(np.random.default_rng(11))
    c = sample_body(np.random.default_rng(12))
    assert a == b and a != c
    shape = sample_shape(np.random.default_rng(0))
    assert all(0.0 <= v <= 1.0 for v in shape.values())
    names = {sample_pose(np.random.default_rng(s))[0] for s in range(60)}
    assert len(names) >= 10  # the library is really used


def test_anny_backend_is_a_body_model_in_our_frame(anny_body):
    assert isinstance(anny_body, BodyModel)
    m = anny_body.pose(BodyParams())
    kp = dict(zip(m.keypoint_names, m.keypoints))
    assert kp["nose"][1] > kp["left_hip"][1] > kp["left_ankle"][1]  # +Y up
    assert kp["nose"][2] > m.joint("head")[2]  # faces +Z
    assert kp["left_wrist"][0] > 0 > kp["right_wrist"][0]  # +X is the body's left
    assert 1.5 < np.ptp(m.vertices[:, 1]) < 1.9  # metres


def test_normalised_pose_and_global_placement(anny_body):
    p = BodyParams(pose=pose_by_name("walking_l"), global_rotation=(0.0, np.pi / 2, 0.0))
    m = anny_body.pose(p)
    kp = dict(zip(m.keypoint_names, m.keypoints))
    assert kp["nose"][0] > m.joint("head")[0]  # turned 90 degrees about +Y: now faces +X
    n = fit_normalisation(m.vertices)
    w = anny_body.pose(p.with_normalisation(n)).vertices
    assert np.allclose(w, n.apply(m.vertices), atol=1e-6)


def test_every_pose_in_the_library_is_valid(anny_body):
    for name in POSES:
        v = anny_body.pose(BodyParams(pose=pose_by_name(name))).vertices
        assert np.isfinite(v).all() and np.ptp(v[:, 1]) > 0.9, name


def test_forward_is_differentiable_and_skinning_transforms_reproduce_vertices(anny_body):
    shape = torch.full((2, 6), 0.5, requires_grad=True)
    pose = torch.zeros(2, len(anny_body.joint_names), 3, requires_grad=True)
    out = anny_body.forward(shape, pose, torch.zeros(2, 3), torch.zeros(2, 3))
    out.vertices.sum().backward()
    assert shape.grad is not None and pose.grad is not None
    rest_h = torch.cat([out.rest_vertices, torch.ones_like(out.rest_vertices[..., :1])], -1)
    rec = (out.vertex_transforms @ rest_h[..., None])[..., :3, 0]
    assert torch.allclose(rec, out.vertices, atol=1e-5)


def test_unknown_names_are_refused(anny_body):
    with pytest.raises(ValueError, match="unknown Anny bone"):
        anny_body.pose(BodyParams(pose={"tail": (0.0, 0.0, 0.0)}))
    with pytest.raises(ValueError, match="phenotypes"):
        anny_body.pose(BodyParams(shape={"eye_colour": 0.5}))
    with pytest.raises(ValueError, match="backend"):
        anny_body.pose(BodyParams(backend="smplx"))
