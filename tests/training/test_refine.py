import csv

import pytest
import torch

from refu.checkpoint import CheckpointError, load_checkpoint
from refu.configs import preset
from refu.training.recipes import recipe
from refu.training.refine import RefineRunConfig, RefineTrainer, train_refine
from refu.training.refine_data import INPUT_KEYS, RefineInputs, mirror_views


def _run(data, ckpt, out, **kw):
    return RefineRunConfig(data=data, out=out, preset=preset("test"), init_from=ckpt, checkpoint_every=2,
                           preview_every=2, log_every=1, **kw)


def test_cache_holds_the_inputs_and_training_writes_checkpoint_log_preview(initial, tmp_path):
    data, ckpt = initial
    out = tmp_path / "r"
    path = train_refine(_run(data, ckpt, out, steps=2), progress=False)
    views = recipe("test").refine.views_per_subject * 2
    cached = sorted((out / "cache").glob("*.safetensors"))
    assert len(cached) == views
    trainer = RefineTrainer(_run(data, ckpt, tmp_path / "r2", steps=1))
    item = trainer.cache.read(0)
    assert isinstance(item, RefineInputs) and item.coarse.shape == (3, 64, 64) and item.warp.shape == (2, 64, 64)
    assert 0 <= float(item.coarse.min()) and float(item.coarse.max()) <= 1
    got = load_checkpoint(path)
    assert got.has("refine") and got.has("initial")
    info = got.stages["refine"].info
    assert info["steps"] == 2 and info["perceptual"] is False and "no --vgg-weights" in info["perceptual_message"]
    rows = list(csv.DictReader(open(out / "log.csv")))
    assert [r["step"] for r in rows] == ["1", "2"] and float(rows[0]["r1"]) >= 0  # R1 is due on step 0
    assert (out / "previews" / "step_0000002.png").is_file()


def test_resume_continues_exactly(initial, tmp_path):
    data, ckpt = initial
    a, b = tmp_path / "a", tmp_path / "b"
    train_refine(_run(data, ckpt, a, steps=4), progress=False)
    train_refine(_run(data, ckpt, b, steps=2), progress=False)
    train_refine(_run(data, ckpt, b, steps=4), resume=True, progress=False)
    sa = load_checkpoint(a / "refine.safetensors").stages["refine"].state_dict
    sb = load_checkpoint(b / "refine.safetensors").stages["refine"].state_dict
    assert all(torch.equal(sa[k], sb[k]) for k in sa)


def test_generator_learns_one_view(initial, tmp_path):
    import dataclasses

    data, ckpt = initial
    r = recipe("test").refine  # without the adversarial term, so the L1 must fall within a few dozen steps
    r = dataclasses.replace(r, losses=dataclasses.replace(r.losses, adv=0.0))
    trainer = RefineTrainer(dataclasses.replace(_run(data, ckpt, tmp_path / "c", steps=40), training=r))
    batch = trainer._next_batch()
    trainer._next_batch = lambda: batch
    l1 = [trainer.step()["l1"] for _ in range(40)]
    assert sum(l1[-5:]) < 0.6 * sum(l1[:5])


def test_refuses_a_checkpoint_without_initial_stage_or_of_another_preset(initial, tmp_path):
    data, ckpt = initial
    with pytest.raises(CheckpointError, match="same preset"):
        RefineTrainer(RefineRunConfig(data=data, out=tmp_path / "d", preset=preset("demo"), init_from=ckpt))


def test_cli_trains_and_refuses_what_it_cannot_use(initial, tmp_path, capsys):
    from refu.scripts.train import main

    data, ckpt = initial
    out = tmp_path / "cli"
    assert main(["refine", "--data", str(data), "--out", str(out), "--preset", "test", "--from", str(ckpt),
                 "--steps", "1", "--preview-every", "0", "--extra-data", str(data)]) == 0
    assert load_checkpoint(out / "refine.safetensors").stages["refine"].info["steps"] == 1
    import json

    assert json.loads((out / "cache" / "manifest.json").read_text())["extra_data"] == [str(data.resolve())]
    assert "perceptual loss off" in capsys.readouterr().out
    assert main(["refine", "--data", str(data), "--out", str(tmp_path / "x"), "--preset", "test"]) == 2
    assert "--from" in capsys.readouterr().err
    bad = tmp_path / "vgg.pth"
    bad.write_bytes(b"not a state dict")
    assert main(["refine", "--data", str(data), "--out", str(tmp_path / "y"), "--preset", "test", "--from", str(ckpt),
                 "--vgg-weights", str(bad), "--steps", "1"]) == 2
    assert "vgg" in capsys.readouterr().err.lower()


def test_a_cache_rendered_for_other_views_is_refused(initial, tmp_path):
    data, ckpt = initial
    out = tmp_path / "m"
    RefineTrainer(_run(data, ckpt, out, steps=1))
    with pytest.raises(ValueError, match="views_per_subject"):
        RefineTrainer(_run(data, ckpt, out, steps=1, views_per_subject=3))


def test_mirror_views_keeps_the_warp_pointing_at_the_same_mirrored_pixel():
    from refu.refine.warp import OUTSIDE_FLOW, warp

    g = torch.Generator().manual_seed(3)
    parts = {k: torch.rand(2, 3 if k in ("source", "target", "coarse") else 1, 16, 16, generator=g) for k in INPUT_KEYS}
    flow = torch.rand(2, 2, 16, 16, generator=g) * 2 - 1
    flow[:, :, :3] = OUTSIDE_FLOW
    batch = RefineInputs(**{**parts, "warp": flow})
    out = mirror_views(batch, torch.tensor([True, False]))
    # The mirrored item: warping the mirrored source along the mirrored warp is the mirror of the warp.
    want = warp(batch.source, batch.warp)
    got = warp(out.source, out.warp)
    torch.testing.assert_close(got[0], want[0].flip(-1), atol=1e-5, rtol=0)
    torch.testing.assert_close(got[1], want[1])
    assert torch.equal(out.target_mask[0], batch.target_mask[0].flip(-1))
    assert torch.equal(out.coarse[1], batch.coarse[1])
    assert mirror_views(batch, torch.tensor([False, False])) is batch
    with pytest.raises(ValueError, match="flips"):
        mirror_views(batch, torch.tensor([True]))


def test_ema_half_life_ramps_up_then_holds():
    from refu.training.refine_config import RefineTrainingConfig

    cfg = RefineTrainingConfig()  # 10,000 images, ramp-up 0.05
    assert cfg.ema_beta(1000, 1) == pytest.approx(0.5 ** (1 / 50))  # capped at 5 % of the images seen
    assert cfg.ema_beta(10**6, 1) == pytest.approx(0.5 ** (1 / 10_000))
    assert RefineTrainingConfig(ema_rampup=None).ema_beta(1000, 1) == pytest.approx(0.5 ** (1 / 10_000))
    assert RefineTrainingConfig(ema_half_life=0).ema_beta(1000, 1) == 0.0
    with pytest.raises(ValueError, match="ema"):
        RefineTrainingConfig(ema_half_life=-1)


def test_the_exported_generator_is_the_running_average(initial, tmp_path):
    data, ckpt = initial
    trainer = RefineTrainer(_run(data, ckpt, tmp_path / "e", steps=1))
    with torch.no_grad():
        for p in trainer.generator.parameters():
            p.fill_(1.0)
        for p in trainer.generator_ema.parameters():
            p.zero_()
    trainer.step_index = 100
    trainer._update_ema()
    beta = trainer.train.ema_beta(100, 1)
    assert 0 < beta < 1
    for p in trainer.generator_ema.parameters():
        assert torch.allclose(p, torch.full_like(p, 1 - beta))
    trainer.save()
    saved = load_checkpoint(trainer.checkpoint_path).stages["refine"]
    live = dict(trainer.generator.state_dict())
    ema = trainer.generator_ema.state_dict()
    assert all(torch.equal(saved.state_dict[k], ema[k]) for k in ema)
    assert not torch.equal(saved.state_dict["residual_gain"], live["residual_gain"])
    assert "running average" in saved.info["weights"]


def test_extra_data_joins_the_cache_after_the_first_folders_views(initial, tmp_path):
    import json

    from refu.data.synth.folder import synthesise

    data, ckpt = initial
    extra = tmp_path / "extra"
    synthesise(extra, subjects=1, seed=4, workers=1, voxel_size=0.012, test_fraction=0.0)
    plain = RefineTrainer(_run(data, ckpt, tmp_path / "p", steps=1))
    both = RefineTrainer(_run(data, ckpt, tmp_path / "b", steps=1, extra_data=(extra,)))
    per = recipe("test").refine.views_per_subject
    assert len(both.dataset) == len(plain.dataset) + per
    for k in INPUT_KEYS:  # the first folder's views keep their indices
        assert torch.equal(getattr(both.cache.read(0), k), getattr(plain.cache.read(0), k))
    last = both.cache.read(len(both.dataset) - 1)
    assert not torch.equal(last.source, plain.cache.read(len(plain.dataset) - 1).source)
    manifest = json.loads((tmp_path / "b" / "cache" / "manifest.json").read_text())
    assert manifest["extra_data"] == [str(extra.resolve())] and manifest["subjects"][-1].startswith("1/")
    assert "extra_data" not in json.loads((tmp_path / "p" / "cache" / "manifest.json").read_text())
    with pytest.raises(IndexError):
        both.dataset.assemble(len(both.dataset))


def test_resume_refuses_another_modulation_unless_forced(initial, tmp_path):
    import dataclasses

    data, ckpt = initial
    out = tmp_path / "m"
    train_refine(_run(data, ckpt, out, steps=2), progress=False)
    p = preset("test")
    other = dataclasses.replace(p, refine=dataclasses.replace(p.refine, modulation="adain"))
    run = dataclasses.replace(_run(data, ckpt, out, steps=4), preset=other)
    with pytest.raises(CheckpointError, match=r"preset_config.refine.modulation: saved 'warped', now 'adain'"):
        RefineTrainer(run, resume=True)
    with pytest.raises(CheckpointError, match="does not match"):  # forced: the weights themselves differ
        RefineTrainer(dataclasses.replace(run, force_resume=True), resume=True)


def test_a_step_logs_feature_matching_and_a_positive_weight_trains_with_it(initial, tmp_path):
    import dataclasses

    data, ckpt = initial
    out = tmp_path / "fm"
    train_refine(_run(data, ckpt, out, steps=1), progress=False)
    rows = list(csv.DictReader(open(out / "log.csv")))
    assert rows[0]["fm"] not in ("", "nan") and float(rows[0]["fm"]) > 0
    r = recipe("test").refine
    weighted = dataclasses.replace(r, losses=dataclasses.replace(r.losses, feature_match=5.0))
    plain = RefineTrainer(_run(data, ckpt, tmp_path / "p", steps=1))
    with_fm = RefineTrainer(dataclasses.replace(_run(data, ckpt, tmp_path / "w", steps=1), training=weighted))
    a, b = plain.step(), with_fm.step()  # same seed, same batch: the totals differ by 5 * fm
    assert a["fm"] == pytest.approx(b["fm"]) and b["g_total"] == pytest.approx(a["g_total"] + 5.0 * b["fm"], rel=1e-4)


def _save_without_feature_match(monkeypatch, *, also_l2: bool = True):
    """Make the trainer save its settings as a run from before ``feature_match`` (and ``l2``) existed."""
    import refu.training.scaffold as scaffold

    today = scaffold.plain_settings

    def older(settings):
        plain = today(settings)
        del plain["recipe"]["losses"]["feature_match"]
        if also_l2:
            del plain["recipe"]["losses"]["l2"]
        return plain

    monkeypatch.setattr(scaffold, "plain_settings", older)


def test_a_run_saved_before_feature_matching_resumes(initial, tmp_path, monkeypatch):
    import dataclasses

    from refu.checkpoint import load_training_state, training_state_path

    data, ckpt = initial
    out = tmp_path / "old"
    with monkeypatch.context() as m:
        _save_without_feature_match(m)
        train_refine(_run(data, ckpt, out, steps=2), progress=False)
    saved = load_training_state(training_state_path(out / "refine.safetensors")).extra["settings"]
    assert "feature_match" not in saved["recipe"]["losses"] and "l2" not in saved["recipe"]["losses"]
    log = out / "log.csv"  # as an older run logged it: no fm or l2 column
    rows = [r[:-2] for r in csv.reader(open(log))]
    assert rows[0][-1] == "r1"
    log.write_text("".join(",".join(r) + "\n" for r in rows))
    train_refine(_run(data, ckpt, out, steps=3), resume=True, progress=False)
    got = list(csv.DictReader(open(log)))
    assert [r["step"] for r in got] == ["1", "2", "3"] and got[0]["fm"] is None and float(got[2]["fm"]) > 0
    assert got[0]["l2"] is None and float(got[2]["l2"]) > 0
    # The older run trained without feature matching: a recipe with it is another run.
    r = recipe("test").refine
    weighted = dataclasses.replace(r, losses=dataclasses.replace(r.losses, feature_match=1.0))
    with pytest.raises(CheckpointError, match=r"recipe.losses.feature_match: saved 0.0, now 1.0"):
        RefineTrainer(dataclasses.replace(_run(data, ckpt, out, steps=4), training=weighted), resume=True)
    squared = dataclasses.replace(r, losses=dataclasses.replace(r.losses, l2=2.0))
    with pytest.raises(CheckpointError, match=r"recipe.losses.l2: saved 0.0, now 2.0"):
        RefineTrainer(dataclasses.replace(_run(data, ckpt, out, steps=4), training=squared), resume=True)


def test_a_step_logs_the_squared_error_and_a_positive_weight_trains_with_it(initial, tmp_path):
    import dataclasses

    data, ckpt = initial
    r = recipe("test").refine
    for label, losses in (("full", r.losses), ("l1", dataclasses.replace(r.losses, adv=0.0, feature_match=0.0))):
        plain = RefineTrainer(dataclasses.replace(_run(data, ckpt, tmp_path / f"p{label}", steps=1),
                                                  training=dataclasses.replace(r, losses=losses)))
        weighted = RefineTrainer(dataclasses.replace(
            _run(data, ckpt, tmp_path / f"w{label}", steps=1),
            training=dataclasses.replace(r, losses=dataclasses.replace(losses, l2=3.0))))
        a, b = plain.step(), weighted.step()  # same seed, same batch: the totals differ by 3 * l2
        assert 0 < a["l2"] < a["l1"] and a["l2"] == pytest.approx(b["l2"])
        assert b["g_total"] == pytest.approx(a["g_total"] + 3.0 * b["l2"], rel=1e-4)


def test_an_l1_only_recipe_skips_the_discriminator_and_trains_the_same_generator(initial, tmp_path):
    import dataclasses

    data, ckpt = initial
    r = recipe("test").refine
    l1_only = dataclasses.replace(r, losses=dataclasses.replace(r.losses, adv=0.0, feature_match=0.0))
    trainer = RefineTrainer(dataclasses.replace(_run(data, ckpt, tmp_path / "l1", steps=2), training=l1_only))
    assert not trainer.discriminator_used
    d_before = {k: v.clone() for k, v in trainer.discriminator.state_dict().items()}
    terms = trainer.step()
    assert set(terms) == {"g_total", "l1", "l2"} and terms["g_total"] == pytest.approx(terms["l1"])
    assert all(torch.equal(v, trainer.discriminator.state_dict()[k]) for k, v in d_before.items())
    # The generator's update is the one the full step makes with the same zero weights: the discriminator
    # cannot reach it. (The full step draws the noise once more, so both use the stored noise images here.)
    full = RefineTrainer(dataclasses.replace(_run(data, ckpt, tmp_path / "full", steps=2), training=l1_only))
    fast = RefineTrainer(dataclasses.replace(_run(data, ckpt, tmp_path / "fast", steps=2), training=l1_only))
    for t in (full, fast):
        t.refine = lambda batch, mask, t=t, **kw: t.generator(batch.source, batch.coarse, batch.warp, mask,
                                                              noise_mode="const")
    full.__class__ = type("Always", (RefineTrainer,), {"discriminator_used": property(lambda self: True)})
    a, b = full.step(), fast.step()
    assert a["l1"] == pytest.approx(b["l1"]) and set(a) >= {"adv", "d_adv", "fm"}
    ga, gb = full.generator.state_dict(), fast.generator.state_dict()
    assert all(torch.allclose(ga[k], gb[k], atol=1e-6) for k in ga)
    rows_out = tmp_path / "log"
    train_refine(dataclasses.replace(_run(data, ckpt, rows_out, steps=1), training=l1_only), progress=False)
    row = next(csv.DictReader(open(rows_out / "log.csv")))
    assert row["d_adv"] == "nan" and row["fm"] == "nan" and float(row["l1"]) > 0 and float(row["l2"]) > 0


def test_resume_does_not_compare_the_recipes_default_step_count(initial, tmp_path):
    import dataclasses

    data, ckpt = initial
    out = tmp_path / "it"
    train_refine(_run(data, ckpt, out, steps=2), progress=False)
    longer = dataclasses.replace(recipe("test").refine, iterations=40)
    train_refine(dataclasses.replace(_run(data, ckpt, out, steps=3), training=longer), resume=True, progress=False)
    assert load_checkpoint(out / "refine.safetensors").stages["refine"].info["steps"] == 3
    other = dataclasses.replace(longer, lr=1e-3)  # a training number that does change a step is still refused
    with pytest.raises(CheckpointError, match="recipe.lr"):
        train_refine(dataclasses.replace(_run(data, ckpt, out, steps=4), training=other), resume=True, progress=False)


def test_warm_start_begins_from_a_trained_refiner_and_is_compared_on_resume(initial, tmp_path):
    import dataclasses

    data, ckpt = initial
    first = train_refine(_run(data, ckpt, tmp_path / "a", steps=2), progress=False)
    trained = load_checkpoint(first).stages["refine"].state_dict
    run = dataclasses.replace(_run(data, ckpt, tmp_path / "w", steps=2), warm_start=first)
    warm = RefineTrainer(run)
    for module in (warm.generator, warm.generator_ema):
        got = module.state_dict()
        assert all(torch.equal(got[k], trained[k]) for k in trained)
    cold = RefineTrainer(_run(data, ckpt, tmp_path / "c", steps=2))
    assert warm.settings().warm_start and not cold.settings().warm_start
    assert any(not torch.equal(cold.generator.state_dict()[k], trained[k]) for k in trained)
    train_refine(run, progress=False)
    assert load_checkpoint(tmp_path / "w" / "refine.safetensors").stages["refine"].info["warm_start"] == str(first)
    train_refine(dataclasses.replace(run, steps=3), resume=True, progress=False)  # the same start resumes
    with pytest.raises(CheckpointError, match="warm_start"):  # without it, the run is not the same run
        RefineTrainer(dataclasses.replace(run, steps=4, warm_start=None), resume=True)
    with pytest.raises(CheckpointError, match="no refine stage"):
        RefineTrainer(dataclasses.replace(run, out=tmp_path / "x", warm_start=ckpt))
    p = preset("test")
    other = dataclasses.replace(p, refine=dataclasses.replace(p.refine, modulation="adain"))
    with pytest.raises(CheckpointError, match="modulation") as refused:
        RefineTrainer(dataclasses.replace(run, out=tmp_path / "y", preset=other))
    assert "--width-multiplier" not in str(refused.value)  # not a matter of width: no hint
    narrower = dataclasses.replace(p, refine=p.refine.widened(0.5))  # the saved refiner is 2x this run's
    with pytest.raises(CheckpointError, match=r"channel counts are 2x this run's, so --width-multiplier 2 "):
        RefineTrainer(dataclasses.replace(run, out=tmp_path / "z", preset=narrower))


def test_a_wider_generator_trains_is_recorded_and_loads_where_the_checkpoint_is_used(initial, tmp_path, capsys):
    """``--width-multiplier 2``: every channel count doubled, in the saved config and the weights; the
    reconstructor builds the generator from that config (not the preset's); a width that
    is not positive is refused in one line."""
    from refu.pipeline import Reconstructor
    from refu.scripts.train import main

    data, ckpt = initial
    out = tmp_path / "wide"
    assert main(["refine", "--data", str(data), "--out", str(out), "--preset", "test", "--from", str(ckpt),
                 "--steps", "1", "--preview-every", "0", "--width-multiplier", "2"]) == 0
    base = preset("test").refine
    stage = load_checkpoint(out / "refine.safetensors").stages["refine"]
    assert stage.config["widths"] == [2 * w for w in base.widths]
    assert stage.config["fpn_widths"] == [2 * w for w in base.fpn_widths]
    rec = Reconstructor.from_checkpoint(out / "refine.safetensors")
    assert rec.generator.config.widths == tuple(2 * w for w in base.widths)
    narrow = sum(p.numel() for p in type(rec.generator)(base).parameters())
    assert sum(p.numel() for p in rec.generator.parameters()) > 3 * narrow
    assert main(["refine", "--data", str(data), "--out", str(tmp_path / "z"), "--preset", "test", "--from",
                 str(ckpt), "--steps", "1", "--width-multiplier", "0"]) == 2
    assert "--width-multiplier must be positive" in capsys.readouterr().err
