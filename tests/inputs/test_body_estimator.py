"""The body estimator: output shapes per preset, valid BodyParams that describe the predicted vertices,
the lean Anny twin, the canonical frame and checkpoints."""

import json

import numpy as np
import pytest
import torch

from refu.body.frames import TARGET_HEIGHT
from refu.body.model import BodyParams
from refu.body.sampling import sample_body, sample_pose
from refu.data.dataset import source_canonical_rotation
from refu.inputs.body_estimator import (POSED_JOINTS, BodyEstimator, BodyEstimatorConfig, box_placement,
                                        canonical_params, posed_vertices, rotation_y)


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _inputs(config, batch=2, seed=0):
    g = torch.Generator().manual_seed(seed)
    size = config.image_size
    return torch.rand(batch, 3, size, size, generator=g), (torch.rand(batch, 1, size, size, generator=g) > 0.5).float()


def test_posed_joints_are_exactly_the_bones_the_sampler_poses():
    rng = np.random.default_rng(0)
    seen = set()
    for _ in range(150):
        seen |= set(sample_pose(rng)[1])
    assert seen == set(POSED_JOINTS)


@pytest.mark.parametrize("name", ["test", "demo", "paper"])
def test_output_shapes_and_valid_rotations(name):
    config = getattr(BodyEstimatorConfig, name)()
    assert config.image_size == {"test": 64, "demo": 256, "paper": 512}[name]
    torch.manual_seed(0)
    model = BodyEstimator(config)
    with torch.no_grad():
        out = model(*_inputs(config, batch=1 if name == "paper" else 2))
    B, J = out.shape.shape[0], len(config.joints)
    assert out.shape.shape == (B, 6) and bool(((out.shape > 0) & (out.shape < 1)).all())
    assert out.joint_rotations.shape == (B, J, 3, 3) and out.global_rotation.shape == (B, 3, 3)
    assert out.log_scale.shape == (B,) and out.offset.shape == (B, 3)
    assert out.yaw_logits.shape == (B, config.yaw_bins) and out.global_residual.shape == (B, 3, 3)
    centre = rotation_y(out.yaw_logits.argmax(-1).float() * (360.0 / config.yaw_bins))
    assert torch.allclose(out.global_rotation, centre @ out.global_residual, atol=1e-6)
    for R in (out.joint_rotations, out.global_rotation):
        eye = torch.eye(3).expand_as(R)
        assert torch.allclose(R @ R.transpose(-1, -2), eye, atol=1e-5)
        assert torch.allclose(torch.linalg.det(R), torch.ones(R.shape[:-2]), atol=1e-5)


def test_forcing_a_yaw_sector_turns_only_the_global_rotation():
    config = BodyEstimatorConfig.test()
    model = BodyEstimator(config)
    with torch.no_grad():
        out = model(*_inputs(config))
        forced = out.with_yaw_bins(torch.tensor([2, 5]))
    turn = rotation_y(torch.tensor([90.0, 225.0]))
    assert torch.allclose(forced.global_rotation, turn @ out.global_residual, atol=1e-6)
    assert torch.equal(forced.joint_rotations, out.joint_rotations) and torch.equal(forced.offset, out.offset)


def test_wrong_inputs_are_named():
    config = BodyEstimatorConfig.test()
    model = BodyEstimator(config)
    image, mask = _inputs(config)
    with pytest.raises(ValueError, match="image"):
        model(image[:, :, :32], mask)
    with pytest.raises(ValueError, match="mask"):
        model(image, mask[:1])
    with pytest.raises(ValueError, match="pooled_size"):
        BodyEstimatorConfig(image_size=64, stage_channels=(8, 8, 8, 8, 8))


def test_predict_gives_params_that_round_trip_and_describe_the_predicted_vertices(anny_body, tmp_path):
    config = BodyEstimatorConfig.test()
    torch.manual_seed(1)
    model = BodyEstimator(config)
    with torch.no_grad():  # a non-trivial pose: the initial head only nudges the rest pose
        model.head.weight.mul_(20.0)
        model.head.bias.normal_(0.0, 0.3)
    image, mask = _inputs(config)
    params = model.predict(image, mask, body=anny_body)
    single = model.predict(image[0], mask[0, 0], body=anny_body)
    assert len(params) == 2 and len(single) == 1
    with torch.no_grad():
        vertices, _, _ = model(image, mask).vertices(anny_body)
    for b, p in enumerate(params):
        assert set(p.pose) == set(POSED_JOINTS) and p.normalisation is not None
        p.save(tmp_path / "body.json")
        again = BodyParams.load(tmp_path / "body.json")
        assert again == BodyParams.from_dict(json.loads(json.dumps(p.to_dict())))
        np.testing.assert_allclose(anny_body.pose(again).vertices, vertices[b].numpy(), atol=2e-4)
    np.testing.assert_allclose(anny_body.pose(single[0]).vertices, anny_body.pose(params[0]).vertices, atol=1e-5)


def test_predict_sectors_lists_the_most_likely_yaws_first(anny_body):
    import roma

    config = BodyEstimatorConfig.test()
    torch.manual_seed(3)
    model = BodyEstimator(config)
    image, mask = _inputs(config)
    candidates = model.predict_sectors(image, mask, body=anny_body, k=3)
    first = model.predict(image, mask, body=anny_body)
    with torch.no_grad():
        order = model(image, mask).yaw_logits.argsort(-1, descending=True)[:, :3]
    assert [len(c) for c in candidates] == [3, 3] and [c[0] for c in candidates] == first
    for b, options in enumerate(candidates):
        G = [roma.rotvec_to_rotmat(torch.tensor(p.global_rotation, dtype=torch.float64)) for p in options]
        for j in (1, 2):  # the same residual turned to another sector's centre: G_j = R_y(delta) G_0
            delta = float((order[b, j] - order[b, 0]) % config.yaw_bins) * 360 / config.yaw_bins
            assert torch.allclose(G[j], rotation_y(torch.tensor(delta, dtype=torch.float64)) @ G[0], atol=1e-5)
        assert options[0].pose == options[1].pose and options[0].shape == options[1].shape
    with pytest.raises(ValueError, match="k must"):
        model.predict_sectors(image, mask, body=anny_body, k=config.yaw_bins + 1)


def test_lean_vertices_match_the_backend_forward(anny_body):
    import roma

    _, params = sample_body(np.random.default_rng(3))
    aa = torch.tensor([params.pose.get(j, (0.0, 0.0, 0.0)) for j in POSED_JOINTS], dtype=torch.float32)
    lean = posed_vertices(anny_body, anny_body.shape_tensor([params]), roma.rotvec_to_rotmat(aa)[None], POSED_JOINTS,
                          roma.rotvec_to_rotmat(torch.tensor([params.global_rotation], dtype=torch.float32)))
    assert torch.allclose(lean, anny_body.forward_params([params]).vertices, atol=1e-5)


@pytest.mark.parametrize("yaw", [0.0, 37.0, 180.0, 301.0])
def test_canonical_params_turn_the_body_like_the_dataset(anny_body, yaw):
    from refu.body.frames import Normalisation

    _, params = sample_body(np.random.default_rng(4))
    params = BodyParams(backend="anny", shape=params.shape, pose=params.pose, global_rotation=params.global_rotation,
                        translation_m=(0.02, -0.01, 0.05), normalisation=Normalisation(1.03, (0.01, 0.02, -0.03)))
    world = anny_body.pose(params).vertices
    canon = anny_body.pose(canonical_params(params, yaw)).vertices
    np.testing.assert_allclose(canon, world @ source_canonical_rotation(yaw).T, atol=1e-5)


def test_box_placement_follows_the_normalisation_rule():
    g = torch.Generator().manual_seed(0)
    metric = torch.rand(2, 50, 3, generator=g) * torch.tensor([0.5, 1.7, 0.3])
    scale, translation = box_placement(metric, torch.zeros(2), torch.tensor([[0.0, 0.0, 0.0], [0.1, -0.05, 0.02]]))
    world = metric * scale[:, None, None] + translation[:, None]
    assert torch.allclose(world[..., 1].amax(1) - world[..., 1].amin(1), torch.full((2,), TARGET_HEIGHT), atol=1e-5)
    centre = 0.5 * (world.amax(1) + world.amin(1))
    assert torch.allclose(centre, torch.tensor([[0.0, 0.0, 0.0], [0.1, -0.05, 0.02]]), atol=1e-5)
    bigger, _ = box_placement(metric, torch.full((2,), 0.1), torch.zeros(2, 3))
    assert torch.allclose(bigger, scale * np.exp(0.1))


def test_checkpoint_round_trip(tmp_path):
    from refu.checkpoint import StageState, save_checkpoint

    config = BodyEstimatorConfig.test()
    torch.manual_seed(2)
    model = BodyEstimator(config)
    path = save_checkpoint(tmp_path / "body.safetensors",
                           stages={"body": StageState.from_module(model, config=config)}, meta={"preset": "test"})
    loaded = BodyEstimator.from_checkpoint(path)
    assert loaded.config == config
    image, mask = _inputs(config)
    with torch.no_grad():
        a, b = model(image, mask), loaded(image, mask)
    assert torch.equal(a.joint_rotations, b.joint_rotations) and torch.equal(a.offset, b.offset)


def test_a_checkpoint_sized_beyond_its_tensors_is_refused_before_allocation(tmp_path):
    import dataclasses

    from refu.checkpoint import CheckpointError, StageState, config_to_dict, save_checkpoint

    config = BodyEstimatorConfig.test()
    wide = config_to_dict(dataclasses.replace(config, hidden=1_000_000))  # a head far beyond the stored tensors
    path = save_checkpoint(tmp_path / "body.safetensors", meta={"preset": "test"},
                           stages={"body": StageState(state_dict=BodyEstimator(config).state_dict(), config=wide)})
    with pytest.raises(CheckpointError, match="does not fit its tensors"):
        BodyEstimator.from_checkpoint(path)
