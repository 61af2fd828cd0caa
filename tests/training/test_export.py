"""``refu-ckpt export``: a run's training state alone gives back the stage its checkpoint held."""

import torch

from refu.checkpoint import load_checkpoint, load_training_state, save_training_state
from refu.scripts.ckpt import main as ckpt_main
from refu.training.export import export_training_state
from refu.training.refine import RefineRunConfig, train_refine
from refu.configs import preset


def _same_stage(a, b):
    assert a.config == b.config
    assert set(a.state_dict) == set(b.state_dict)
    assert all(torch.equal(a.state_dict[k], b.state_dict[k]) for k in a.state_dict)


def test_the_exported_stage_is_the_runs_own_for_the_field_and_the_refiner(initial, tmp_path):
    data, ckpt = initial
    got = export_training_state(ckpt.with_name("initial.training.safetensors"), tmp_path / "initial.safetensors")
    _same_stage(load_checkpoint(got).stages["initial"], load_checkpoint(ckpt).stages["initial"])

    run = RefineRunConfig(data=data, out=tmp_path / "r", preset=preset("test"), init_from=ckpt, steps=3,
                          checkpoint_every=3, preview_every=0, log_every=1)
    written = load_checkpoint(train_refine(run, progress=False))
    exported = load_checkpoint(export_training_state(tmp_path / "r" / "refine.training.safetensors",
                                                     tmp_path / "refine.safetensors"))
    assert set(exported.stages) == {"refine"} and exported.meta["preset"] == "test"
    _same_stage(exported.stages["refine"], written.stages["refine"])  # the running average, not the generator
    assert exported.stages["refine"].info["steps"] == 3
    live = load_training_state(tmp_path / "r" / "refine.training.safetensors").models["generator"]
    assert any(not torch.equal(live[k], exported.stages["refine"].state_dict[k]) for k in live)

    out = tmp_path / "merged.safetensors"
    take = f"refine={tmp_path / 'refine.safetensors'}"
    assert ckpt_main(["merge", "--out", str(out), "--take", take, str(ckpt)]) == 0
    _same_stage(load_checkpoint(out).stages["refine"], written.stages["refine"])


def test_export_refuses_what_is_not_a_runs_state_and_never_overwrites(initial, tmp_path, capsys):
    _, ckpt = initial
    state = ckpt.with_name("initial.training.safetensors")
    assert ckpt_main(["export", str(ckpt), "--out", str(tmp_path / "a.safetensors")]) == 2
    assert "<stage>.training.safetensors" in capsys.readouterr().err
    out = tmp_path / "b.safetensors"
    out.write_bytes(b"mine")
    assert ckpt_main(["export", str(state), "--out", str(out)]) == 2
    assert "--overwrite" in capsys.readouterr().err and out.read_bytes() == b"mine"
    assert ckpt_main(["export", str(state), "--out", str(out), "--overwrite"]) == 0
    assert "initial: 1 steps" in capsys.readouterr().out.replace(",", "")

    bare = tmp_path / "old" / "initial.training.safetensors"  # a state without a settings record
    bare.parent.mkdir()
    save_training_state(bare, step=1, optimizers={}, models={"initial": {"w": torch.zeros(2)}})
    assert ckpt_main(["export", str(bare), "--out", str(tmp_path / "c.safetensors")]) == 2
    assert "settings record" in capsys.readouterr().err and not (tmp_path / "c.safetensors").exists()
