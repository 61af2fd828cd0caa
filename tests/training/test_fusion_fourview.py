"""The 4-view variant's training (supplementary C.2): ground-truth side views rendered as the back view is,
a fusion field with T = 3 trained a few steps, saved, resumed and loaded; the refiner trained on side views
too (``--targets back+sides``), its cache keyed on it; and the 2-view settings of older runs still resume."""

import dataclasses
import json

import numpy as np
import pytest
import torch

from refu.checkpoint import load_checkpoint
from refu.configs import preset
from refu.data.dataset import RefuDataset, sample_config
from refu.scripts.train import main
from refu.training.field import FieldRunConfig, FieldSettings, FieldTrainer, train_field
from refu.training.state import fill_added_settings, plain_settings, settings_differences
from refu.training.target_views import TargetViewDataset, collate_targets, preset_with_views

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def test_side_views_are_rendered_like_the_back_view(initial):
    data, _ = initial
    p = preset("test")
    config = sample_config(p, "refine")
    plain = RefuDataset(data, split="train", config=config, seed=4)
    views = TargetViewDataset(data, split="train", config=config, seed=4)
    s, t = plain.assemble(1), views.assemble(1)
    # The parent's item, bit for bit, plus the targets; the back target is the back view itself.
    assert torch.equal(s.image, t.image) and torch.equal(s.back_image, t.back_image)
    assert t.target_names == ("back", "left", "right") and t.target_images.shape == (3, 3, 64, 64)
    assert torch.equal(t.target_images[0], s.back_image) and t.target_cameras[0] == s.back_camera
    assert [c.yaw for c in t.target_cameras] == [180.0, 90.0, 270.0]
    assert all(c.pitch == pytest.approx(float(s.pitch)) for c in t.target_cameras)
    # Left and right are pictures of the subject, different from the back view and from each other.
    for k in (1, 2):
        assert t.target_masks[k].sum() > 20 and not torch.equal(t.target_images[k], t.target_images[0])
    assert not torch.equal(t.target_images[1], t.target_images[2])
    # The left view at source yaw theta is the world render at theta + 90, as the back view is the one at theta + 180.
    entry = views._subject(int(t.subject_index))
    world = views._view(entry, float(t.source_yaw) + 90.0, float(t.pitch))
    assert np.allclose(world.rgb.transpose(2, 0, 1), t.target_images[1].numpy())
    batch = collate_targets([t, views.assemble(0)])
    assert batch.target_images.shape == (2, 3, 3, 64, 64) and len(batch.target_cameras) == 3
    assert all(len(c) == 2 for c in batch.target_cameras) and batch.to("cpu").target_masks.shape == (2, 3, 1, 64, 64)


def test_drawn_targets_are_one_per_item_seeded_and_cover_the_sides(initial):
    data, _ = initial
    config = sample_config(preset("test"), "refine")
    views = TargetViewDataset(data, split="train", config=config, seed=0, draw=True, views_per_subject=12)
    names = [views.target_names_for(i) for i in range(len(views))]
    assert all(len(n) == 1 for n in names) and {n[0] for n in names} == {"back", "left", "right"}
    again = TargetViewDataset(data, split="train", config=config, seed=0, draw=True, views_per_subject=12)
    assert names == [again.target_names_for(i) for i in range(len(views))]
    with pytest.raises(ValueError, match="distinct names"):
        TargetViewDataset(data, split="train", config=config, targets=("back", "up"))


def _run(data, out, **kw):
    return FieldRunConfig(data=data, out=out, preset=preset_with_views(preset("test"), 4), stage="fusion",
                          checkpoint_every=2, preview_every=2, log_every=1, **kw)


def test_four_view_fusion_trains_saves_resumes_and_loads(initial, tmp_path):
    data, init = initial
    trainer = FieldTrainer(_run(data, tmp_path / "a", steps=2, init_from=init))
    assert trainer.target_views == 3 and trainer.field.config.mlp.out_features == 9
    enc = load_checkpoint(init).stages["initial"].state_dict
    own = trainer.field.state_dict()
    assert all(torch.equal(own["back_" + k], v) for k, v in enc.items() if k.startswith("image_encoder."))
    terms = trainer.step()
    assert np.isfinite(terms["total"]) and terms["volume"] > 0
    # Two steps in one go against one and a resumed one: the same weights.
    path = train_field(_run(data, tmp_path / "b", steps=2, init_from=init), progress=False)
    train_field(_run(data, tmp_path / "c", steps=1, init_from=init), progress=False)
    resumed = train_field(_run(data, tmp_path / "c", steps=2, init_from=init), resume=True, progress=False)
    a, b = (load_checkpoint(p).stages["fusion"].state_dict for p in (path, resumed))
    assert all(torch.equal(a[k], b[k]) for k in a)
    ckpt = load_checkpoint(path)
    assert ckpt.meta["preset_config"]["field"]["target_views"] == 3
    assert ckpt.stages["fusion"].config["target_views"] == 3 and ckpt.has("initial")
    assert (tmp_path / "b" / "previews").is_dir()
    # Resuming a 4-view run as a 2-view one is refused, naming the setting.
    with pytest.raises(ValueError, match="target_views"):
        FieldTrainer(dataclasses.replace(_run(data, tmp_path / "c", steps=3), preset=preset("test")), resume=True)


def test_cli_views_4_and_the_2_view_default(initial, tmp_path):
    data, init = initial
    out = tmp_path / "four"
    assert main(["fusion", "--data", str(data), "--out", str(out), "--preset", "test", "--steps", "1", "--views",
                 "4", "--from", str(init), "--preview-every", "0"]) == 0
    assert load_checkpoint(out / "fusion.safetensors").stages["fusion"].config["target_views"] == 3
    with pytest.raises(SystemExit):
        main(["fusion", "--data", str(data), "--out", str(tmp_path / "x"), "--views", "3"])
    assert preset_with_views(preset("test"), 2) == preset("test")


def test_settings_saved_before_target_views_resume_as_2_view():
    """A run saved before ``field.target_views`` existed (no such key) compares equal to today's 2-view one."""
    p = preset("test")
    from refu.training.recipes import recipe

    now = FieldSettings(stage="fusion", preset="test", seed=0, volume_loss=True, source_yaws=None, preset_config=p,
                        recipe=recipe("test").field("fusion"))
    saved = plain_settings(now)
    del saved["preset_config"]["field"]["target_views"]
    assert settings_differences(saved, now)  # without the upgrade it would be refused
    assert settings_differences(fill_added_settings(saved, FieldSettings.ADDED_SINCE), now) == []
    json.dumps(saved)


def test_a_4_view_run_from_a_2_view_fusion_checkpoint_starts_from_its_answers(initial, tmp_path):
    data, init = initial
    two = train_field(FieldRunConfig(data=data, out=tmp_path / "two", preset=preset("test"), stage="fusion", steps=1,
                                     preview_every=0, init_from=init), progress=False)
    trainer = FieldTrainer(_run(data, tmp_path / "four", steps=1, init_from=two))
    assert trainer.initialised_from[0] == trainer.initialised_from[1]
    from refu.fields import ImplicitField

    field2 = ImplicitField(preset("test").field_config("fusion")).eval()
    field2.load_state_dict(load_checkpoint(two).stages["fusion"].state_dict)
    sample = trainer.dataset.assemble(0)
    points = torch.rand(1, 200, 3) * 1.6 - 0.8
    with torch.no_grad():
        o2 = field2.query(field2.encode(sample.image[None], sample.body_volume[None], [sample.source_camera],
                                        back_image=sample.back_image[None], back_camera=[sample.back_camera]), points)
        four = trainer.field.eval()
        o4 = four.query(four.encode(sample.image[None], sample.body_volume[None], [sample.source_camera],
                                    back_image=sample.target_images[None],
                                    back_camera=[[c] for c in sample.target_cameras]), points)
    assert torch.allclose(o2.alpha, o4.alpha, atol=1e-5) and torch.allclose(o2.rgb_composited, o4.rgb_composited,
                                                                           atol=1e-5)
