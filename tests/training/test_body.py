"""Body-estimator training: the ground truth in the canonical frame, a loss that falls on one batch,
checkpoints with carried stages, and an exact resume."""

import csv
from pathlib import Path

import numpy as np
import pytest
import torch

from refu.body.voxelize import voxelize
from refu.checkpoint import StageState, load_checkpoint, save_checkpoint
from refu.inputs.body_estimator import BodyEstimator
from refu.training.body import LOG_FIELDS, BodyRunConfig, BodyTrainer, train_body


pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    from refu.data.synth.folder import synthesise

    out = tmp_path_factory.mktemp("body") / "data"
    synthesise(out, subjects=2, seed=1, workers=1, voxel_size=0.012, test_fraction=0.0)
    return out


def _run(data: Path, out: Path, **kw) -> BodyRunConfig:
    return BodyRunConfig(data=data, out=out, preset="test", checkpoint_every=2, log_every=1, threads=1, **kw)


def test_truth_is_the_body_the_dataset_voxelises(data, tmp_path):
    trainer = BodyTrainer(_run(data, tmp_path / "t"))
    config = trainer.dataset.config
    for index in (0, 3):
        sample = trainer.dataset.assemble(index)
        truth = trainer.truths.canonical(sample.subject_index[None], sample.source_yaw[None])
        volume = voxelize(truth.vertices[0].double().numpy(), trainer.body.faces, resolution=config.body_resolution)
        assert np.array_equal(volume, sample.body_volume[0].numpy())
    # The cached views are the dataset's items (subject-major).
    v = trainer.views
    assert len(v) == 2 * 2 and v.images.dtype == torch.uint8 and v.subject.tolist() == [0, 0, 1, 1]
    sample = trainer.dataset.assemble(1)
    assert float(v.source_yaw[1]) == float(sample.source_yaw)
    assert torch.allclose(v.images[1].float() / 255, sample.image, atol=1 / 255 + 1e-6)


def test_training_reduces_the_vertex_loss_on_one_batch(data, tmp_path):
    trainer = BodyTrainer(_run(data, tmp_path / "o", steps=20, lr=3e-3))
    batch = trainer.batch(0)
    trainer.batch = lambda step: batch  # overfit one batch
    terms = [trainer.step() for _ in range(20)]
    assert terms[-1]["vertex"] < 0.7 * terms[0]["vertex"] and terms[-1]["total"] < terms[0]["total"]
    assert terms[-1]["yaw"] < terms[0]["yaw"]
    assert terms[0]["vertex_cm"] == pytest.approx(terms[0]["vertex"] * float(batch[4].mean()), rel=1e-4)


def test_resume_continues_exactly_and_carries_stages(data, tmp_path):
    other = torch.nn.Linear(2, 3)
    source = save_checkpoint(tmp_path / "initial.safetensors", stages={"initial": StageState.from_module(other)},
                             meta={"preset": "test"})
    straight, split = tmp_path / "a", tmp_path / "b"
    train_body(_run(data, straight, steps=4, init_from=source), progress=False)
    interrupted = BodyTrainer(_run(data, split, steps=4, init_from=source))  # killed after its save at step 2
    interrupted.step(), interrupted.step()
    interrupted.save()
    with open(split / "log.csv", "w") as f:
        f.write(",".join(LOG_FIELDS) + "\n1\n2\n")
    train_body(_run(data, split, steps=4, init_from=source), resume=True, progress=False)
    a, b = (load_checkpoint(p / "body.safetensors") for p in (straight, split))
    assert set(a.available) == {"initial", "body"} and a.stages["body"].info["steps"] == 4
    assert all(torch.equal(a.stages["body"].state_dict[k], b.stages["body"].state_dict[k])
               for k in a.stages["body"].state_dict)
    assert torch.equal(a.stages["initial"].state_dict["weight"], other.weight.detach())
    rows = list(csv.DictReader(open(split / "log.csv")))
    assert [r["step"] for r in rows] == ["1", "2", "3", "4"] and float(rows[-1]["vertex_cm"]) > 0
    rows = list(csv.DictReader(open(straight / "log.csv")))
    assert [r["step"] for r in rows] == ["1", "2", "3", "4"]
    model = BodyEstimator.from_checkpoint(straight / "body.safetensors")
    assert model.config.image_size == 64


def test_a_checkpoint_of_another_preset_is_refused(data, tmp_path):
    from refu.checkpoint import CheckpointError

    stages = {"initial": StageState.from_module(torch.nn.Linear(1, 1))}
    source = save_checkpoint(tmp_path / "x.safetensors", stages=stages, meta={"preset": "demo"})
    with pytest.raises(CheckpointError, match="preset"):
        BodyTrainer(_run(data, tmp_path / "c", init_from=source))


def test_resume_cuts_the_log_back_and_refuses_changed_settings(data, tmp_path):
    from refu.checkpoint import CheckpointError

    out = tmp_path / "r"
    train_body(_run(data, out, steps=2), progress=False)
    with open(out / "log.csv", "a") as f:  # logged after the last save by a run that was then killed
        f.write("3\n4\n")
    with pytest.raises(CheckpointError, match=r"seed: saved 0, now 1.*--force-resume"):
        BodyTrainer(_run(data, out, steps=4, seed=1), resume=True)
    with pytest.raises(CheckpointError, match=r"recipe.lr: saved 0.001, now 0.002"):
        BodyTrainer(_run(data, out, steps=4, lr=2e-3), resume=True)
    train_body(_run(data, out, steps=4), resume=True, progress=False)
    assert [r["step"] for r in csv.DictReader(open(out / "log.csv"))] == ["1", "2", "3", "4"]


def test_demo_recipe_trains_on_photo_like_views_and_records_it(data, tmp_path):
    from refu.checkpoint import CheckpointError, load_training_state, training_state_path
    from refu.data.appearance import AppearanceConfig
    from refu.training.body_config import body_training

    assert body_training("demo").appearance == AppearanceConfig.photo(recomposite=0.5)
    assert body_training("test").appearance.is_flat and body_training("paper").appearance.is_flat
    flat_out, photo_out = tmp_path / "flat", tmp_path / "photo"
    train_body(_run(data, flat_out, steps=2), progress=False)
    train_body(_run(data, photo_out, steps=2, appearance="photo"), progress=False)
    flat_settings, photo_settings = (load_training_state(training_state_path(p / "body.safetensors")).extra["settings"]
                                     for p in (flat_out, photo_out))
    assert "appearance" not in flat_settings["recipe"]  # flat runs save the settings they always did
    assert photo_settings["recipe"]["appearance"]["background_probability"] == 0.8
    assert load_checkpoint(photo_out / "body.safetensors").stages["body"].info["recipe"]["appearance"][
        "backgrounds"] == "train"
    flat, photo = (BodyTrainer(_run(data, p, steps=2, appearance=a)) for p, a in ((flat_out, None),
                                                                                   (photo_out, "photo")))
    assert torch.equal(flat.views.masks, photo.views.masks) and torch.equal(flat.views.source_yaw,
                                                                            photo.views.source_yaw)
    assert not torch.equal(flat.views.images, photo.views.images)  # the cache holds the photo-like views
    with pytest.raises(CheckpointError, match=r"recipe.appearance"):
        BodyTrainer(_run(data, photo_out, steps=4), resume=True)
