import csv
import os
import subprocess
import sys

import pytest
import torch

from refu.checkpoint import load_checkpoint
from refu.configs import preset
from refu.scripts.train import main
from refu.training.field import FieldRunConfig, FieldTrainer, train_field
from refu.training.recipes import recipe


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    from refu.data.synth.folder import synthesise

    out = tmp_path_factory.mktemp("train") / "data"
    synthesise(out, subjects=2, seed=1, workers=1, voxel_size=0.012, test_fraction=0.0)
    return out


def _run(data, out, **kw):
    return FieldRunConfig(data=data, out=out, preset=preset("test"), checkpoint_every=2, preview_every=2,
                            log_every=1, **kw)


def test_cli_trains_writes_checkpoint_log_and_preview(data, tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["initial", "--data", str(data), "--out", str(out), "--preset", "test", "--steps", "2",
                 "--checkpoint-every", "2", "--preview-every", "2", "--log-every", "1"]) == 0
    ckpt = load_checkpoint(out / "initial.safetensors")
    assert ckpt.has("initial") and ckpt.stages["initial"].info["steps"] == 2
    rows = list(csv.DictReader(open(out / "log.csv")))
    assert [r["step"] for r in rows] == ["1", "2"] and float(rows[-1]["volume"]) > 0
    assert (out / "previews" / "step_0000002.png").is_file()
    # An existing run is never overwritten without --resume.
    assert main(["initial", "--data", str(data), "--out", str(out), "--preset", "test", "--steps", "2"]) == 2
    assert "--resume" in capsys.readouterr().err


def test_resume_continues_exactly(data, tmp_path):
    straight = tmp_path / "a"
    train_field(_run(data, straight, steps=4), progress=False)
    split = tmp_path / "b"
    train_field(_run(data, split, steps=2), progress=False)
    train_field(_run(data, split, steps=4), resume=True, progress=False)
    a = load_checkpoint(straight / "initial.safetensors").stages["initial"].state_dict
    b = load_checkpoint(split / "initial.safetensors").stages["initial"].state_dict
    assert a.keys() == b.keys()
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_no_volume_loss_trains_3d_only(data, tmp_path):
    trainer = FieldTrainer(_run(data, tmp_path / "c", steps=1, volume_loss=False))
    terms = trainer.step()
    assert "volume" not in terms and terms["total"] == pytest.approx(
        terms["occupancy"] + terms["color"] + terms["color_composited"], rel=1e-5)


def test_training_reduces_the_loss_on_one_batch(data, tmp_path):
    import dataclasses

    training = dataclasses.replace(recipe("test").initial, lr=1e-3, batch_size=1)
    trainer = FieldTrainer(FieldRunConfig(data=data, out=tmp_path / "d", preset=preset("test"), training=training,
                                          steps=30))
    batch = trainer._next_batch()
    trainer._next_batch = lambda: batch  # overfit one sample
    terms = [trainer.step() for _ in range(50)]
    first, last = terms[0], terms[-1]
    assert last["color"] + last["color_composited"] < 0.7 * (first["color"] + first["color_composited"])
    assert last["total"] < 0.9 * first["total"] and last["occupancy"] < first["occupancy"]


@pytest.mark.skipif(sys.platform != "linux", reason="torchrun with gloo is exercised on Linux")
def test_two_cpu_processes_stay_in_sync(data, tmp_path):
    out = tmp_path / "ddp"
    env = {**os.environ, "OMP_NUM_THREADS": "1", "REFU_DIST_BACKEND": "gloo"}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "--master_port", "29533",
           "-m", "refu.scripts.train", "initial", "--data", str(data), "--out", str(out), "--preset", "test",
           "--steps", "2", "--checkpoint-every", "1", "--preview-every", "0"]
    r = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    # Every checkpoint asserted that both ranks hold identical weights (refu.training.distributed.assert_in_sync).
    assert load_checkpoint(out / "initial.safetensors").stages["initial"].info["steps"] == 2


def test_fusion_starts_from_the_initial_encoders_and_carries_the_initial_stage(data, tmp_path, capsys):
    init = tmp_path / "init"
    train_field(_run(data, init, steps=2), progress=False)
    initial = load_checkpoint(init / "initial.safetensors").stages["initial"].state_dict
    trainer = FieldTrainer(_run(data, tmp_path / "fuse0", steps=1, stage="fusion",
                                init_from=init / "initial.safetensors"))
    own = trainer.field.state_dict()
    enc = [k for k in initial if k.startswith("image_encoder.")]
    assert enc and all(torch.equal(own[k], initial[k]) for k in enc)
    assert all(torch.equal(own["back_" + k], initial[k]) for k in enc)
    assert trainer.initialised_from[0] >= 2 * len(enc)
    terms = trainer.step()
    assert terms["volume"] > 0 and terms["total"] > 0
    out = tmp_path / "fuse"
    assert main(["fusion", "--data", str(data), "--out", str(out), "--preset", "test", "--steps", "2",
                 "--from", str(init / "initial.safetensors"), "--checkpoint-every", "2", "--preview-every", "2"]) == 0
    ckpt = load_checkpoint(out / "fusion.safetensors")
    assert ckpt.has("fusion") and ckpt.has("initial") and ckpt.stages["fusion"].config["stage"] == "fusion"
    assert all(torch.equal(ckpt.stages["initial"].state_dict[k], initial[k]) for k in initial)
    # A checkpoint of another preset is refused with a message that says so.
    assert main(["fusion", "--data", str(data), "--out", str(tmp_path / "x"), "--preset", "demo", "--steps", "1",
                 "--from", str(init / "initial.safetensors")]) == 2
    assert "same preset" in capsys.readouterr().err
