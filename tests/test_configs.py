"""Presets and recipes: the paper preset's tensor shapes (on the meta device: a real 512^2 hourglass forward
takes ~17 s here), consistency between the components of every preset, the asdict/JSON round trip, the
training numbers of each recipe, and the older flat presets that checkpoints (the bundled one) still hold."""

from __future__ import annotations

import dataclasses
import json

import pytest
import torch

from refu import configs
from refu.configs import LEGACY_TRAINING_KEYS, PRESET_NAMES, Preset, preset
from refu.data.dataset import sample_config
from refu.fields import ImplicitField
from refu.training.field_config import FieldTrainingConfig
from refu.training.recipes import Recipe, recipe


@pytest.mark.parametrize("stage", ["initial", "fusion"])
def test_paper_preset_shapes_on_the_meta_device(stage):
    p = configs.paper()
    cfg = p.field_config(stage)
    with torch.device("meta"):
        field = ImplicitField(cfg)
    meta = dict(device="meta")
    image = torch.empty(3, 3, 512, 512, **meta)
    volume = torch.empty(3, 1, 128, 128, 128, **meta)
    back = dict(back_image=image, back_camera=p.camera.with_yaw(180.0)) if stage == "fusion" else {}
    cond = field.encode(image, volume, p.camera, **back)
    assert [tuple(f.shape) for f in cond.image_features] == [(3, 256, 128, 128)] * 4
    assert tuple(cond.volume_features.shape) == (3, 32, 32, 32, 32)
    out = field.query(cond, torch.empty(3, 1000, 3, **meta))  # G checks its in_features on the condition
    width = (256 if stage == "initial" else 512) + 32 + 63
    assert field.mlp.config.in_features == width and field.mlp.config.hidden == (1024, 512, 256, 128)
    assert field.mlp.config.out_features == (5 if stage == "initial" else 7)
    assert field.mlp.hidden[0].in_features == width
    assert tuple(out.alpha.shape) == (3, 1000) and tuple(out.rgb_composited.shape) == (3, 1000, 3)
    assert tuple(out.gamma.shape) == (3, 1000, 1 if stage == "initial" else 3)
    assert p.renderer.n_samples == 48 and recipe("paper").initial.batch_size == 3
    print(f"paper {stage} field parameters: {sum(t.numel() for t in field.parameters()):,}")


def test_paper_training_numbers():
    t = recipe("paper").initial
    assert (t.n_occupancy, t.n_color, t.n_rays, t.iterations) == (5000, 5000, 1000, 200_000)
    assert t.lr == 2e-4 and t.betas == (0.9, 0.999)
    assert all(getattr(t, f.name) == 1.0 for f in dataclasses.fields(t) if f.name.startswith("weight_"))
    assert recipe("paper").fusion == dataclasses.replace(t, batch_size=2)


def test_every_recipes_numbers():
    """The numbers of each preset, as they stood when they moved out of the presets (issue 18)."""
    demo, test = recipe("demo"), recipe("test")
    assert demo.initial == FieldTrainingConfig(batch_size=1, iterations=3000, lr=2e-3, lr_schedule="cosine",
                                               lr_final=0.05)
    assert demo.fusion == demo.initial  # issue 16: the fusion stage trains as long as the initial one
    assert test.initial == test.fusion == FieldTrainingConfig(batch_size=2, n_occupancy=512, n_color=256, n_rays=128,
                                                              iterations=4)
    r = recipe("paper").refine
    assert (r.batch_size, r.lr, r.iterations, r.views_per_subject, r.mirror) == (1, 2e-3, 100_000, 8, False)
    assert (r.losses.l1, r.losses.adv, r.losses.adv_warmup) == (1.0, 1.0, 0)
    r = demo.refine
    assert (r.iterations, r.views_per_subject, r.mirror, r.losses.l1, r.losses.adv, r.losses.feature_match) == (
        30000, 4, True, 10.0, 0.0, 0.0)
    assert (test.refine.iterations, test.refine.views_per_subject) == (4, 2)
    b = recipe("paper").body
    assert (b.batch_size, b.lr, b.iterations, b.cache_views) == (32, 5e-4, 100_000, 0)
    assert [(x.batch_size, x.lr, x.iterations, x.cache_views) for x in (demo.body, test.body)] == [
        (8, 1e-3, 2500, 16), (2, 1e-3, 4, 2)]
    assert demo.field("fusion") is demo.fusion
    with pytest.raises(ValueError, match="stage"):
        demo.field("refine")
    with pytest.raises(ValueError, match="preset name"):
        recipe("large")


@pytest.mark.parametrize("name", PRESET_NAMES)
def test_recipes_round_trip_through_asdict_and_json(name):
    r = recipe(name)
    assert r.name == name
    assert Recipe.from_dict(json.loads(json.dumps(dataclasses.asdict(r)))) == r


@pytest.mark.parametrize("name", PRESET_NAMES)
def test_presets_round_trip_through_asdict_and_json(name):
    p = preset(name)
    assert p.name == name
    data = dataclasses.asdict(p)
    assert Preset.from_dict(data) == p
    assert Preset.from_dict(json.loads(json.dumps(data))) == p


def test_from_dict_rejects_unknown_keys_and_bad_values():
    data = json.loads(json.dumps(dataclasses.asdict(configs.test())))
    with pytest.raises(ValueError, match="unknown key"):
        Preset.from_dict({**data, "extra": 1})
    bad = json.loads(json.dumps(data))
    bad["field"]["stage"] = "middle"
    with pytest.raises(ValueError, match="Preset.field.stage"):
        Preset.from_dict(bad)
    bad = json.loads(json.dumps(data))
    bad["body"]["image_size"] = 128
    with pytest.raises(ValueError, match="body.image_size 128 must equal image_size 64"):
        Preset.from_dict(bad)
    bad = json.loads(json.dumps(dataclasses.asdict(recipe("test"))))
    bad["initial"]["betas"] = [0.9]
    with pytest.raises(ValueError, match="Recipe.initial.betas"):
        Recipe.from_dict(bad)


@pytest.mark.parametrize("name", PRESET_NAMES)
def test_an_older_flat_preset_loads_without_its_training_numbers(name):
    """Checkpoints written before the split store the preset with every stage's training numbers and no
    body estimator: those keys are dropped, ``body`` is None (the body stage records its own)."""
    r = recipe(name)
    flat = {k: v for k, v in dataclasses.asdict(preset(name)).items() if k != "body"}
    flat.update(initial=dataclasses.asdict(r.initial), fusion=dataclasses.asdict(r.fusion),
                refine_training=dataclasses.asdict(r.refine))
    assert set(LEGACY_TRAINING_KEYS) <= set(flat)
    assert Preset.from_dict(json.loads(json.dumps(flat))) == dataclasses.replace(preset(name), body=None)


def test_the_bundled_checkpoint_meta_loads_as_a_preset():
    """``assets/demo.safetensors`` holds the architecture alone (its meta came with its 3000-step fusion stage,
    issue 16; the older flat preset with training numbers is read by the test above); it reads as the demo
    architecture, and its body stage records the estimator."""
    from pathlib import Path

    from refu.checkpoint import config_from_dict, load_checkpoint
    from refu.inputs.body_estimator import BodyEstimatorConfig

    ckpt = load_checkpoint(Path(__file__).resolve().parents[1] / "assets" / "demo.safetensors")
    stored = ckpt.meta["preset_config"]
    assert not {"initial", "fusion", "refine_training"} & set(stored)  # no training numbers in it
    assert Preset.from_dict(stored) == preset("demo")
    assert config_from_dict(BodyEstimatorConfig, ckpt.stages["body"].config) == preset("demo").body


@pytest.mark.parametrize("name", PRESET_NAMES)
def test_components_agree_with_each_other(name):
    p = preset(name)
    assert p.field.hourglass.input_size == p.image_size == p.camera.resolution
    assert p.field.volume.input_size == p.body_resolution
    r = recipe(name)
    s = sample_config(p, "fusion", r.fusion)
    assert s.stage == "fusion"
    assert (s.image_size, s.body_resolution, s.camera) == (p.image_size, p.body_resolution, p.camera)
    assert (s.n_occupancy, s.n_color, s.n_rays) == (r.fusion.n_occupancy, r.fusion.n_color, r.fusion.n_rays)
    assert sample_config(p).stage == "refine" and sample_config(p).image_size == p.image_size
    with pytest.raises(ValueError, match="training recipe"):
        sample_config(p, "initial")
    assert p.body.image_size == p.image_size
    assert p.field_config("fusion").stage == "fusion" and p.field_config("fusion").hourglass == p.field.hourglass


def test_demo_uses_the_nets_demo_sizes():
    p = configs.demo()
    assert (p.image_size, p.body_resolution) == (256, 64)
    assert p.field.hourglass.num_stacks == 1 and p.field.hourglass.out_channels == 64
    assert p.field.volume.out_channels == 16 and p.field.mlp.in_features == 64 + 16 + 39


def test_inconsistent_presets_are_refused():
    p = configs.test()
    with pytest.raises(ValueError, match="image_size"):
        dataclasses.replace(p, image_size=128)
    with pytest.raises(ValueError, match="body_resolution"):
        dataclasses.replace(p, body_resolution=64)
    with pytest.raises(ValueError, match="camera"):
        dataclasses.replace(p, camera=p.camera.with_yaw(180.0))
    with pytest.raises(ValueError, match="initial-stage"):
        dataclasses.replace(p, field=p.field_config("fusion"))
    with pytest.raises(ValueError, match="preset name"):
        preset("large")
    with pytest.raises(ValueError, match="betas"):
        FieldTrainingConfig(betas=(0.9, 1.5))


def test_cosine_schedule_runs_from_lr_to_lr_final_and_constant_stays():
    cfg = FieldTrainingConfig(lr=2e-3, lr_schedule="cosine", lr_final=0.05)
    lrs = [cfg.lr_at(s, 100) for s in range(100)]
    assert lrs[0] == pytest.approx(2e-3) and lrs[-1] == pytest.approx(1e-4)
    assert all(a >= b for a, b in zip(lrs, lrs[1:]))
    assert FieldTrainingConfig(lr=3e-4).lr_at(57, 100) == 3e-4
    with pytest.raises(ValueError, match="lr_schedule"):
        FieldTrainingConfig(lr_schedule="step")


@pytest.mark.parametrize("field,value", [("image_size", 100_000), ("body_resolution", 100_000)])
def test_a_preset_asking_for_absurd_sizes_is_refused(field, value):
    import dataclasses

    from refu.configs import Preset, preset

    data = dataclasses.asdict(preset("test"))
    data[field] = value
    with pytest.raises(ValueError, match=f"{field} must lie in"):
        Preset.from_dict(data)


def test_the_presets_stand_apart_from_training_and_data():
    """``refu.configs`` is what inference reads: it imports neither the trainers nor the data side."""
    import ast
    from pathlib import Path

    tree = ast.parse(Path(configs.__file__).read_text())
    imported = {n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)}
    imported |= {a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
    assert not [m for m in imported if m and m.startswith(("refu.training", "refu.data"))]
