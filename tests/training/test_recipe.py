"""The demo recipe end to end at the test preset: data, four stages, merge, evaluation, assets; resume and skip."""

import dataclasses
import json

import pytest

from refu.checkpoint import load_checkpoint
from refu.configs import preset
from refu.training.recipes import recipe
from refu.training.field import FieldRunConfig, train_field
from refu.training.recipe import RecipeConfig, run_recipe


@pytest.fixture(scope="module")
def recipe_run(tmp_path_factory):
    root = tmp_path_factory.mktemp("recipe")
    config = RecipeConfig(out=root / "run", data=root / "data", preset="test", train_subjects=1, test_subjects=1,
                          refine_subjects=1, synth_workers=1, voxel_size=0.012, eval_views=1, eval_resolution=32, assets=root / "assets",
                          samples=1)
    # An interrupted initial stage (2 of the preset's 4 steps) that the recipe must continue, not restart.
    run_recipe(config, only=["data"], progress=False)
    train_field(FieldRunConfig(data=config.train_data, out=config.out / "initial", preset=preset("test"), steps=2,
                               preview_every=0, checkpoint_every=1), progress=False)
    run_recipe(config, progress=False)
    return config


def test_recipe_makes_a_split_by_subject(recipe_run):
    train = json.loads((recipe_run.train_data / "index.json").read_text())
    test = json.loads((recipe_run.test_data / "index.json").read_text())
    # Subjects are rebuilt from (seed, index): another seed makes other people, all of them held out.
    assert test["seed"] == train["seed"] + 1
    assert test["splits"] == {"train": [], "test": test["subjects"]} and len(test["subjects"]) == 1
    assert train["splits"]["train"] == train["subjects"]
    # The refiner's own subjects: a third seed, all in the training split, and they joined its cache.
    extra = json.loads((recipe_run.refine_data / "index.json").read_text())
    assert extra["seed"] == train["seed"] + 2 and extra["splits"]["train"] == extra["subjects"]
    assert extra["accessory_rate"] == 0.6 and train["accessory_rate"] == test["accessory_rate"] == 0.0
    manifest = json.loads((recipe_run.out / "refine" / "cache" / "manifest.json").read_text())
    assert manifest["extra_data"] == [str(recipe_run.refine_data.resolve())]
    assert len(manifest["subjects"]) == len(train["subjects"]) + len(extra["subjects"])


def test_recipe_checkpoint_holds_every_stage_at_the_preset_steps(recipe_run):
    ckpt = load_checkpoint(recipe_run.checkpoint)
    assert set(ckpt.stages) == {"initial", "refine", "fusion", "body"}
    p = recipe("test")
    assert ckpt.stages["initial"].info["steps"] == p.initial.iterations  # resumed from step 2 to 4
    assert ckpt.stages["refine"].info["steps"] == p.refine.iterations
    assert ckpt.stages["fusion"].info["steps"] == p.fusion.iterations
    log = (recipe_run.out / "initial" / "log.csv").read_text().splitlines()
    assert [int(r.split(",")[0]) for r in log[1:]][-1] == p.initial.iterations
    # The preset is the architecture alone; each stage's entry records the numbers that trained it.
    assert ckpt.meta["preset_config"] == json.loads(json.dumps(dataclasses.asdict(preset("test"))))
    recorded = {name: ckpt.stages[name].info["recipe"] for name in ("initial", "refine", "fusion", "body")}
    assert recorded == json.loads(json.dumps({name: dataclasses.asdict(getattr(p, name)) for name in recorded}))


def test_recipe_evaluates_and_writes_assets(recipe_run):
    for folder in ("eval", "eval_estimated"):
        summary = (recipe_run.out / folder / "summary.md").read_text()
        assert "initial" in summary and "fused" in summary
    assets = recipe_run.assets
    assert (assets / "demo.safetensors").stat().st_size == recipe_run.checkpoint.stat().st_size
    (sample,) = sorted((assets / "samples").iterdir())
    assert {p.name for p in sample.iterdir()} == {"image.png", "mask.png", "body.json"}
    from PIL import Image

    assert Image.open(sample / "image.png").size == (preset("test").image_size,) * 2


def test_recipe_run_again_skips_finished_steps(recipe_run, capsys):
    before = recipe_run.checkpoint.stat().st_mtime_ns
    run_recipe(recipe_run, only=["initial", "refine", "fusion", "body", "eval"], progress=False)
    said = capsys.readouterr().out
    assert said.count("skipped") == 6, said
    assert recipe_run.checkpoint.stat().st_mtime_ns == before


def test_recipe_rejects_unknown_steps(tmp_path):
    with pytest.raises(ValueError, match="unknown recipe steps"):
        run_recipe(RecipeConfig(out=tmp_path / "run", data=tmp_path / "data"), only=["nope"])


@pytest.mark.parametrize("force", [False, True])
def test_recipe_passes_force_resume_to_every_stage(tmp_path, monkeypatch, force):
    import refu.training.body
    import refu.training.field
    import refu.training.refine

    seen = {}

    class Stop(Exception):
        pass

    def fake(name):
        def train(run, *, resume, progress):
            seen[name] = run.force_resume
            raise Stop

        return train

    for module, name in ((refu.training.field, "train_field"), (refu.training.refine, "train_refine"),
                         (refu.training.body, "train_body")):
        monkeypatch.setattr(module, name, fake(name))
    config = RecipeConfig(out=tmp_path / "run", data=tmp_path / "data", preset="test", force_resume=force)
    for step in ("initial", "refine", "fusion", "body"):
        with pytest.raises(Stop):
            run_recipe(config, only=[step], progress=False)
    assert seen == {"train_field": force, "train_refine": force, "train_body": force}


def test_a_refine_folder_made_at_another_accessory_rate_is_refused_with_the_option_to_pass(tmp_path, monkeypatch):
    import types

    import refu.data.synth.folder as folder

    config = RecipeConfig(out=tmp_path / "run", data=tmp_path / "data", preset="test", refine_subjects=2)
    config.refine_data.mkdir(parents=True)
    index = {"format": folder.INDEX_FORMAT, "seed": 2, "accessory_rate": 0.0, "subjects": []}
    (config.refine_data / "index.json").write_text(json.dumps(index))
    real = folder.synthesise
    monkeypatch.setattr(folder, "synthesise", lambda out, **kw: real(out, **kw) if out == config.refine_data
                        else types.SimpleNamespace(failed={}))
    with pytest.raises(ValueError, match="--accessories 0.*--refine-accessories"):
        run_recipe(config, only=["data"], progress=False)
    assert json.loads((config.refine_data / "index.json").read_text())["accessory_rate"] == 0.0  # left as it was
    run_recipe(dataclasses.replace(config, refine_accessories=0.0, refine_subjects=0), only=["data"], progress=False)


def test_train_all_has_force_resume():
    from refu.scripts.train import build_parser

    args = build_parser().parse_args(["all", "--force-resume"])
    assert args.force_resume


def test_recipe_views_4_trains_side_targets_and_a_4_view_fusion_field(tmp_path, monkeypatch):
    import refu.training.field
    import refu.training.refine

    seen = {}

    class Stop(Exception):
        pass

    def fake(name):
        def train(run, *, resume, progress):
            seen[name] = run
            raise Stop

        return train

    monkeypatch.setattr(refu.training.field, "train_field", fake("field"))
    monkeypatch.setattr(refu.training.refine, "train_refine", fake("refine"))
    for views, targets, target_views in ((4, "back+sides", 3), (2, "back", 1)):
        config = RecipeConfig(out=tmp_path / f"run{views}", data=tmp_path / "data", preset="test", views=views)
        for step in ("refine", "fusion"):
            with pytest.raises(Stop):
                run_recipe(config, only=[step], progress=False)
        assert seen["refine"].targets == targets
        assert seen["field"].stage == "fusion" and seen["field"].preset.field.target_views == target_views
    with pytest.raises(ValueError, match="views"):
        run_recipe(RecipeConfig(out=tmp_path / "bad", data=tmp_path / "data", preset="test", views=3),
                   only=["fusion"], progress=False)
