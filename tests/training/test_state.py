"""Resume bookkeeping (refu.training.state) through the field trainer and refu-train: changed settings are
refused with what differs and how to override, log.csv is cut back to the resumed step, damaged or
non-finite state is a clear error, divergence stops training before a save, orphan temporaries go."""

import csv
import dataclasses

import pytest
import torch

from refu.checkpoint import CheckpointError, load_checkpoint, load_training_state, save_training_state
from refu.configs import preset
from refu.scripts.train import main
from refu.training.field import FieldRunConfig, FieldSettings, FieldTrainer, train_field
from refu.training.recipes import recipe
from refu.training.state import NonFiniteError, plain_settings, settings_differences, start_log, upgrade_settings

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    from refu.data.synth.folder import synthesise

    out = tmp_path_factory.mktemp("state") / "data"
    synthesise(out, subjects=2, seed=1, workers=1, voxel_size=0.012, test_fraction=0.0)
    return out


@pytest.fixture(scope="module")
def two_steps(data, tmp_path_factory):
    """A run folder saved at step 2 (copied per test: tests damage it)."""
    out = tmp_path_factory.mktemp("two") / "run"
    train_field(_run(data, out, steps=2), progress=False)
    return out


def _run(data, out, **kw):
    return FieldRunConfig(data=data, out=out, preset=preset("test"), checkpoint_every=2, preview_every=0,
                          log_every=1, **kw)


def _copy(two_steps, tmp_path):
    import shutil

    return shutil.copytree(two_steps, tmp_path / "run")


def _steps(out):
    return [r["step"] for r in csv.DictReader(open(out / "log.csv"))]


def _state_path(out):
    return out / "initial.training.safetensors"


def _rewrite_state(out, change):
    """Load the training state, let ``change`` edit it, save it back (a damaged or edited file)."""
    s = load_training_state(_state_path(out))
    value = {"step": s.step, "optimizers": s.optimizers, "schedulers": s.schedulers, "models": s.models,
             "rng": s.rng, "extra": s.extra}
    change(value)
    save_training_state(_state_path(out), **value)


def _corrupt_tensor_bytes(path, name):
    import json

    raw = bytearray(path.read_bytes())
    n = int.from_bytes(raw[:8], "little")
    start, end = json.loads(raw[8:8 + n])[name]["data_offsets"]
    raw[8 + n + start:8 + n + end] = torch.randint(0, 256, (end - start,), generator=torch.Generator().manual_seed(0),
                                                   dtype=torch.uint8).numpy().tobytes()
    path.write_bytes(bytes(raw))


def test_log_is_cut_back_to_the_resumed_step(data, two_steps, tmp_path):
    out = _copy(two_steps, tmp_path)
    with open(out / "log.csv", "a") as f:  # a run killed after logging steps 3 and 4 but before saving them
        f.write("3,1.0,0,0,0,0,0,0\n4,1.0,0,0,0,0,0,0\n")
    train_field(_run(data, out, steps=4), resume=True, progress=False)
    assert _steps(out) == ["1", "2", "3", "4"]


def test_start_log_keeps_the_header_and_rows_up_to_the_step(tmp_path):
    path = tmp_path / "log.csv"
    path.write_text("step,seconds,total\n1,0.1,1\n2,0.2,1\n3,0.3,1\n")
    assert start_log(path, ("step", "seconds", "total"), resume=True, step=2) == 0.2  # where the clock goes on
    assert path.read_text().splitlines() == ["step,seconds,total", "1,0.1,1", "2,0.2,1"]
    assert start_log(path, ("step", "seconds", "total"), resume=False, step=0) == 0.0
    assert path.read_text().splitlines() == ["step,seconds,total"]
    path.write_text("step,seconds,total\n1,nan,1\n")
    assert start_log(path, ("step", "seconds", "total"), resume=True, step=1) == 0.0


def test_a_resumed_run_goes_on_counting_its_training_seconds(data, two_steps, tmp_path):
    out = _copy(two_steps, tmp_path)
    with open(out / "log.csv") as f:
        rows = list(csv.reader(f))
    rows[-1][1] = "1000.00"  # the earlier session trained for 1000 s (far more than these steps take)
    with open(out / "log.csv", "w", newline="") as f:
        csv.writer(f).writerows(rows)
    train_field(_run(data, out, steps=4), resume=True, progress=False)
    with open(out / "log.csv") as f:
        seconds = [float(r[1]) for r in list(csv.reader(f))[1:]]
    assert seconds[1] == 1000.0 and 1000.0 < seconds[2] < seconds[3] < 1000.0 + 600  # not counted from 0 again


@pytest.mark.parametrize("change,expect", [
    ({"seed": 3}, "seed: saved 0, now 3"), ({"volume_loss": False}, "volume_loss: saved True, now False"),
    ({"training": dataclasses.replace(recipe("test").initial, lr=1e-3)}, "recipe.lr: saved 0.0002, now 0.001")])
def test_changed_settings_are_refused_with_what_differs_and_the_override(data, two_steps, tmp_path, change, expect):
    out = _copy(two_steps, tmp_path)
    with pytest.raises(CheckpointError, match="--force-resume") as err:
        FieldTrainer(_run(data, out, steps=4, **change), resume=True)
    assert expect in str(err.value) and "\n" not in str(err.value)
    trainer = FieldTrainer(_run(data, out, steps=4, force_resume=True, **change), resume=True)
    assert trainer.step_index == 2


def test_cli_refuses_another_preset_in_one_line(data, two_steps, tmp_path, capsys):
    out = _copy(two_steps, tmp_path)
    assert main(["initial", "--data", str(data), "--out", str(out), "--preset", "demo", "--steps", "4",
                 "--resume"]) == 2
    err = capsys.readouterr().err
    assert "preset: saved 'test', now 'demo'" in err and "--force-resume" in err and "Traceback" not in err
    assert "preset_config" not in err and "recipe." not in err  # the name says it; every difference would drown it
    assert main(["initial", "--data", str(data), "--out", str(out), "--preset", "test", "--force-resume"]) == 2
    assert "--force-resume goes with --resume" in capsys.readouterr().err


def test_cli_resumes_a_folder_holding_only_the_training_state_and_log(data, two_steps, tmp_path, capsys):
    # What a run carried between sessions keeps (checkpoints/refine-long): no stage checkpoint beside the state.
    out = _copy(two_steps, tmp_path)
    (out / "initial.safetensors").unlink()
    assert main(["initial", "--data", str(data), "--out", str(out), "--preset", "test", "--steps", "2"]) == 2
    assert "already holds a run" in capsys.readouterr().err
    assert main(["initial", "--data", str(data), "--out", str(out), "--preset", "test", "--steps", "3",
                 "--checkpoint-every", "1", "--preview-every", "0", "--resume"]) == 0
    assert load_checkpoint(out / "initial.safetensors").stages["initial"].info["steps"] == 3
    assert _steps(out)[-1] == "3"


def test_cli_recipe_options_reach_the_run_and_a_changed_one_is_refused(data, two_steps, tmp_path, capsys):
    out = _copy(two_steps, tmp_path)
    assert main(["initial", "--data", str(data), "--out", str(out), "--preset", "test", "--steps", "4",
                 "--lr", "1e-3", "--resume"]) == 2
    err = capsys.readouterr().err
    assert "recipe.lr: saved 0.0002, now 0.001" in err and "Traceback" not in err


def test_settings_differences_name_nested_keys():
    saved = {"preset": "test", "recipe": {"initial": {"lr": 0.001, "betas": [0.9, 0.999]}}}
    now = {"preset": "test", "recipe": {"initial": {"lr": 0.002, "betas": (0.9, 0.999)}}}
    assert settings_differences(saved, now) == ["recipe.initial.lr: saved 0.001, now 0.002"]


def _field_settings(**kw) -> FieldSettings:
    fields = dict(stage="initial", preset="test", seed=0, volume_loss=True, source_yaws=None,
                  preset_config=preset("test"), recipe=recipe("test").initial)
    return FieldSettings(**{**fields, **kw})


def test_settings_records_are_compared_field_by_field_against_their_saved_form():
    saved = plain_settings(_field_settings())  # as the training state holds it (JSON-ready)
    assert settings_differences(saved, _field_settings()) == []
    p = preset("test")
    now = _field_settings(recipe=dataclasses.replace(recipe("test").initial, lr=1e-3, betas=(0.5, 0.999)),
                          preset_config=dataclasses.replace(p, renderer=dataclasses.replace(p.renderer, n_coarse=9)),
                          source_yaws=(0, 90))
    assert settings_differences(saved, now) == [
        "source_yaws: saved None, now [0, 90]", f"preset_config.renderer.n_coarse: saved {p.renderer.n_coarse}, now 9",
        "recipe.lr: saved 0.0002, now 0.001", "recipe.betas: saved [0.9, 0.999], now [0.5, 0.999]"]
    # Another preset: its name says it all.
    assert settings_differences(saved, dataclasses.replace(now, preset="demo")) == [
        "preset: saved 'test', now 'demo'", "source_yaws: saved None, now [0, 90]"]


def _legacy_field_settings(**initial) -> dict:
    """A field run's settings as refu saved them before the architecture/recipe split: the flat preset
    with every stage's training numbers and no body estimator."""
    r = recipe("test")
    flat = {k: v for k, v in plain_settings(preset("test")).items() if k != "body"}
    flat.update(initial={**plain_settings(r.initial), **initial}, fusion=plain_settings(r.fusion),
                refine_training=plain_settings(r.refine))
    return {"stage": "initial", "preset": "test", "seed": 0, "volume_loss": True, "source_yaws": None,
            "preset_config": flat}


def test_older_settings_are_brought_to_todays_layout():
    now = _field_settings()
    upgraded = upgrade_settings(_legacy_field_settings(), now, legacy_recipe="initial")
    assert upgraded == plain_settings(now)
    assert settings_differences(upgrade_settings(_legacy_field_settings(lr=1e-3), now, legacy_recipe="initial"),
                                now) == ["recipe.lr: saved 0.001, now 0.0002"]
    # Fusion's numbers are this stage's only in a fusion run.
    fusion = dataclasses.replace(now, stage="fusion", recipe=recipe("test").fusion)
    legacy = {**_legacy_field_settings(lr=1e-3), "stage": "fusion"}
    assert settings_differences(upgrade_settings(legacy, fusion, legacy_recipe="fusion"), fusion) == []
    # A refinement run's were refine_training.
    from refu.training.refine import RefineSettings

    refine = RefineSettings(preset="test", seed=0, views_per_subject=2, perceptual=False, extra_data=0,
                            preset_config=preset("test"), recipe=recipe("test").refine)
    old = {"preset": "test", "seed": 0, "views_per_subject": 2, "perceptual": False, "extra_data": 0,
           "preset_config": _legacy_field_settings()["preset_config"]}
    expected = plain_settings(refine)
    expected.pop("cache_renderer")  # added since (RefineSettings.ADDED_SINCE): filled in by check_settings
    expected.pop("targets")  # likewise
    expected.pop("warm_start")  # likewise
    assert upgrade_settings(old, refine, legacy_recipe="refine_training") == expected
    # A body run kept its numbers (without the step count) as "training" and no preset configuration.
    from refu.training.body import BodySettings

    body = BodySettings(preset="test", seed=0, preset_config=preset("test"), recipe=recipe("test").body)
    old = {"preset": "test", "seed": 0,
           "training": {k: v for k, v in plain_settings(recipe("test").body).items() if k != "iterations"}}
    assert upgrade_settings(old, body, legacy_recipe="training") == plain_settings(body)
    old["training"]["lr"] = 0.5
    assert settings_differences(upgrade_settings(old, body, legacy_recipe="training"), body) == [
        f"recipe.lr: saved 0.5, now {recipe('test').body.lr}"]
    assert upgrade_settings(plain_settings(now), now, legacy_recipe="initial") == plain_settings(now)


def test_a_run_saved_with_the_older_settings_resumes_and_a_changed_one_is_refused(data, two_steps, tmp_path):
    out = _copy(two_steps, tmp_path)

    def legacy(lr):
        def change(value):
            value["extra"]["settings"] = _legacy_field_settings(lr=lr)
        return change

    _rewrite_state(out, legacy(2e-4))
    assert FieldTrainer(_run(data, out, steps=4), resume=True).step_index == 2
    _rewrite_state(out, legacy(1e-3))
    with pytest.raises(CheckpointError, match=r"recipe.lr: saved 0.001, now 0.0002.*--force-resume"):
        FieldTrainer(_run(data, out, steps=4), resume=True)


@pytest.mark.parametrize("damage,expect", [
    ("rng", "random-number state is damaged"), ("rng_bytes", "random-number state is damaged"),
    ("generator", "random-number state is damaged"),
    ("nan", "not finite"), ("optimizer", "optimiser state is damaged"), ("offset", "'offset' is damaged")])
def test_damaged_state_is_a_clear_error(data, two_steps, tmp_path, capsys, damage, expect):
    out = _copy(two_steps, tmp_path)

    def change(value):
        if damage == "rng":
            value["rng"]["torch"] = torch.zeros(7, dtype=torch.uint8)
        elif damage == "generator":
            value["extra"]["render_generator"] = torch.zeros(3, dtype=torch.uint8)
        elif damage == "nan":
            name = next(iter(value["models"]["initial"]))
            value["models"]["initial"][name] = torch.full_like(value["models"]["initial"][name], float("nan"))
        elif damage == "optimizer":
            value["optimizers"]["initial"]["state"].pop(0)
            value["optimizers"]["initial"]["param_groups"][0]["params"] = [0]
        else:
            value["extra"]["offset"] = -1

    if damage == "rng_bytes":  # flip the bytes of the saved torch RNG state in the file itself
        _corrupt_tensor_bytes(_state_path(out), "rng.torch")
    else:
        _rewrite_state(out, change)
    with pytest.raises(CheckpointError, match=expect):
        FieldTrainer(_run(data, out, steps=4), resume=True)
    assert main(["initial", "--data", str(data), "--out", str(out), "--preset", "test", "--steps", "4",
                 "--resume"]) == 2
    err = capsys.readouterr().err
    assert expect in err and "Traceback" not in err


def test_a_non_finite_loss_stops_training_before_it_is_saved(data, two_steps, tmp_path, monkeypatch):
    out = _copy(two_steps, tmp_path)
    real = FieldTrainer.step

    def diverging(self, **kw):
        terms = real(self, **kw)
        return {**terms, "total": float("nan")} if self.step_index == 3 else terms

    monkeypatch.setattr(FieldTrainer, "step", diverging)
    with pytest.raises(NonFiniteError, match="diverged at step 3: total = nan"):
        train_field(_run(data, out, steps=6), resume=True, progress=False)
    assert load_checkpoint(out / "initial.safetensors").stages["initial"].info["steps"] == 2


def test_non_finite_weights_are_never_saved(data, two_steps, tmp_path):
    out = _copy(two_steps, tmp_path)
    before = (out / "initial.safetensors").read_bytes()
    trainer = FieldTrainer(_run(data, out, steps=4), resume=True)
    with torch.no_grad():
        next(trainer.field.parameters()).fill_(float("inf"))
    with pytest.raises(NonFiniteError, match="weights are not finite"):
        trainer.save()
    assert (out / "initial.safetensors").read_bytes() == before


def test_orphan_temporaries_of_killed_runs_are_removed(data, two_steps, tmp_path):
    out = _copy(two_steps, tmp_path)
    (out / "cache").mkdir()
    dead = [out / ".initial.safetensors.999999999.deadbeef.tmp", out / "cache" / "view_00001.tmp999999999"]
    alive = out / ".initial.safetensors.1.deadbeef.tmp"  # pid 1 runs: a writer still at work
    for p in [*dead, alive]:
        p.write_bytes(b"partial")
    train_field(_run(data, out, steps=3), resume=True, progress=False)
    assert not any(p.exists() for p in dead) and alive.exists()
    assert sorted(p.name for p in out.iterdir() if p.name.endswith(".tmp")) == [alive.name]


def test_a_fresh_run_saves_its_settings(two_steps):
    settings = load_training_state(_state_path(two_steps)).extra["settings"]
    assert settings["seed"] == 0 and settings["volume_loss"] is True and settings["preset"] == "test"
    assert settings["preset_config"] == plain_settings(dataclasses.asdict(preset("test")))
    assert settings["recipe"] == plain_settings(dataclasses.asdict(recipe("test").initial))
    assert settings == plain_settings(_field_settings())  # the trainer's settings record, saved as a dict
