"""The refiner trained on side views too (``refu-train refine --targets back+sides``, the 4-view variant):
each cached view's target drawn among back, left and right, rendered from that view; the cache and the
settings keyed on it, so the default's caches and resumes are untouched."""

import json

import pytest
import torch

from refu.configs import preset
from refu.refine.warp import TARGET_VIEWS, render_back_view
from refu.scripts.train import main
from refu.training.refine import RefineRunConfig, RefineSettings, RefineTrainer, load_initial_field, train_refine
from refu.training.state import fill_added_settings, plain_settings, settings_differences

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _run(data, out, ckpt, **kw):
    return RefineRunConfig(data=data, out=out, preset=preset("test"), init_from=ckpt, checkpoint_every=2,
                           preview_every=0, log_every=1, **{"views_per_subject": 3, **kw})


def test_side_targets_are_cached_from_their_own_view_and_train(initial, tmp_path):
    data, ckpt = initial
    trainer = RefineTrainer(_run(data, tmp_path / "r", ckpt, targets="back+sides", steps=2))
    names = [trainer.dataset.parts[0].target_names_for(i) for i in range(len(trainer.dataset))]
    assert all(len(n) == 1 for n in names) and {n[0] for n in names} - {"back"}, names
    manifest = json.loads((tmp_path / "r" / "cache" / "manifest.json").read_text())
    assert manifest["targets"] == "back+sides"
    # A side view's cached inputs: its ground truth is that view's render, its coarse view the initial field
    # rendered from that view's camera.
    index = next(i for i, n in enumerate(names) if n[0] != "back")
    trainer.dataset.set_epoch(0)
    sample = trainer.dataset.assemble(index)
    cached = trainer.cache.read(index)
    assert torch.allclose(cached.target, sample.target_images[0], atol=1e-3)
    assert not torch.allclose(cached.target, sample.back_image, atol=1e-2)
    field, _ = load_initial_field(ckpt, preset("test"), torch.device("cpu"))
    query = field.query_fn(field.encode(sample.image[None], sample.body_volume[None], [sample.source_camera]))
    with torch.no_grad():
        view = render_back_view(query, sample.source_camera, target=TARGET_VIEWS[names[index][0]],
                                config=preset("test").renderer.deterministic())
    inside = sample.target_masks[0] > 0.5
    assert (cached.coarse - view.coarse_back[0]).abs()[inside.expand(3, -1, -1)].mean() < 0.02
    terms = trainer.step()
    assert all(torch.isfinite(torch.tensor(v)) for v in terms.values())
    assert trainer.settings().targets == "back+sides"


def test_the_cache_and_the_cli_are_keyed_on_the_targets(initial, tmp_path, capsys):
    data, ckpt = initial
    out = tmp_path / "cli"
    assert main(["refine", "--data", str(data), "--out", str(out), "--preset", "test", "--from", str(ckpt), "--steps",
                 "1", "--views-per-subject", "1", "--targets", "back+sides", "--preview-every", "0"]) == 0
    # The default's cache has no "targets" entry (caches of older runs stay valid); another choice is refused.
    with pytest.raises(ValueError, match="targets"):
        RefineTrainer(RefineRunConfig(data=data, out=out, preset=preset("test"), init_from=ckpt, views_per_subject=1))
    default = tmp_path / "default"
    train_refine(_run(data, default, ckpt, steps=1, views_per_subject=1), progress=False)
    assert "targets" not in json.loads((default / "cache" / "manifest.json").read_text())


def test_refine_settings_saved_before_the_option_resume_as_back_targets():
    from refu.training.recipes import recipe

    now = RefineSettings(preset="test", seed=0, views_per_subject=2, perceptual=False, extra_data=0,
                         preset_config=preset("test"), recipe=recipe("test").refine)
    saved = plain_settings(now)
    del saved["targets"], saved["preset_config"]["field"]["target_views"]
    assert settings_differences(saved, now)
    assert settings_differences(fill_added_settings(saved, RefineSettings.ADDED_SINCE), now) == []


def test_target_views_are_the_canonical_cameras_views_of_the_turned_subject(initial):
    """At any source yaw, each target view is what its canonical camera (yaw + 180 / + 90 / + 270) sees of the
    subject turned into the source-canonical frame, as the dataset's back view is."""
    import dataclasses

    from refu.data.dataset import sample_config, source_canonical_rotation
    from refu.data.render import MeshRenderer
    from refu.data.scans import load_scan
    from refu.training.target_views import TargetViewDataset

    data, _ = initial
    config = dataclasses.replace(sample_config(preset("test"), "refine"), source_yaws=(37.0,))
    views = TargetViewDataset(data, split="train", config=config, seed=0)
    sample = views.assemble(0)
    scan = load_scan(views.subjects[0])
    turned = dataclasses.replace(scan.mesh, vertices=scan.mesh.vertices @ source_canonical_rotation(37.0).T)
    renderer = MeshRenderer(turned)
    for camera, mask in zip(sample.target_cameras, sample.target_masks):
        seen = renderer.render(camera, background=(1.0, 1.0, 1.0)).mask > 0.5
        truth = mask[0].numpy() > 0.5
        assert (seen & truth).sum() / (seen | truth).sum() > 0.99
