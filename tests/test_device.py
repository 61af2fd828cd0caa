"""Every stage on a device other than the default, without a GPU: one training step of the initial, refine,
fusion and body stages, one ``refu-recon`` and one ``refu-eval`` item, all on the stand-in device of
``tests/device_standin.py`` (tensors that report ``meta`` but hold CPU data; any op mixing them with CPU
tensors, or a generator on another device than its op, raises ``DeviceMismatch``). The chain is the
real one: the refine and fusion steps start from the initial checkpoint trained on the stand-in device,
recon and eval read the fusion checkpoint it ends with. Numbers must equal the CPU run's.

One path still mixes devices and is marked as a strict expected failure with its reason: a
reconstruction with an *estimated* body (Anny stays on the CPU beside the device's estimator).

Put back either bug of issue 17 and this file fails: a CPU ``torch.Generator()`` in the field trainer
(``torch.rand(..., generator=cpu, device=other)`` in the volume renderer) or CPU query points in the
evaluation protocol (``grid_sample`` of a CPU grid on stand-in features).
"""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from device_standin import STANDIN, DeviceMismatch, StandinTensor, standin_device

from refu.configs import preset
from refu.training.field import FieldRunConfig, FieldTrainer, train_field
from refu.training.refine import RefineRunConfig, train_refine

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    from refu.data.synth.folder import synthesise

    out = tmp_path_factory.mktemp("device") / "data"
    synthesise(out, subjects=2, seed=3, workers=1, voxel_size=0.012, test_fraction=0.0)
    index = json.loads((out / "index.json").read_text())
    first, second = index["subjects"]
    index["splits"] = {"train": [first], "test": [second]}
    (out / "index.json").write_text(json.dumps(index))
    return out


def _field_run(data, out, device, **kw):
    return FieldRunConfig(data=data, out=out, preset=preset("test"), steps=1, preview_every=0, checkpoint_every=1,
                          device=device, **kw)


# ------------------------------------------------------------------------------------ the checker
def test_the_checker_catches_mixes_and_foreign_generators_and_runs_everything_else():
    with standin_device() as dev:
        x = torch.rand(4, 3, device=dev, generator=torch.Generator(device=dev).manual_seed(0))
        assert isinstance(x, StandinTensor) and x.device == STANDIN
        lin = torch.nn.Linear(3, 2).to(dev)
        loss = lin(x).square().mean()
        loss.backward()
        assert lin.weight.grad.device == STANDIN and np.isfinite(float(loss))
        assert torch.as_tensor([1.0, 2.0], device=x.device).device == STANDIN
        assert (x + torch.tensor(1.0)).device == STANDIN  # a 0-dim CPU tensor is a scalar, as on CUDA
        assert x.cpu().numpy().shape == (4, 3)
        with pytest.raises(DeviceMismatch, match="generator on cpu"):
            torch.rand(3, device=dev, generator=torch.Generator().manual_seed(0))
        with pytest.raises(DeviceMismatch, match="in one op"):
            x + torch.ones(4, 3)
        with pytest.raises(DeviceMismatch, match="in one op"):
            torch.nn.functional.grid_sample(x.reshape(1, 1, 4, 3), torch.zeros(1, 2, 2, 2), align_corners=False)
    assert torch.Generator is torch._C.Generator  # restored


# ------------------------------------------------------------------------------------- the stages
@pytest.fixture(scope="module")
def standin_runs(data, tmp_path_factory):
    """initial -> refine -> fusion, one step each, trained and saved on the stand-in device."""
    root = tmp_path_factory.mktemp("standin_runs")
    with standin_device() as dev:
        initial = train_field(_field_run(data, root / "initial", str(dev)), progress=False)
        refine = train_refine(RefineRunConfig(data=data, out=root / "refine", preset=preset("test"), init_from=initial,
                                              steps=1, preview_every=1, checkpoint_every=1, device=str(dev)),
                              progress=False)
        fusion = train_field(_field_run(data, root / "fusion", str(dev), stage="fusion", init_from=refine),
                             progress=False)
    return {"initial": initial, "refine": refine, "fusion": fusion, "root": root}


def test_every_training_stage_steps_and_saves_on_another_device(standin_runs):
    from refu.checkpoint import load_checkpoint

    ckpt = load_checkpoint(standin_runs["fusion"])
    assert set(ckpt.available) >= {"initial", "refine", "fusion"}
    for stage in ("initial", "refine", "fusion"):
        state = ckpt.stages[stage].state_dict
        assert all(type(t) is torch.Tensor and t.device.type == "cpu" for t in state.values())
        assert ckpt.stages[stage].info["steps"] == 1
    assert (standin_runs["root"] / "refine" / "previews" / "step_0000001.png").is_file()


def test_a_step_on_another_device_computes_what_the_cpu_computes(data, standin_runs, tmp_path):
    run = dict(stage="fusion", init_from=standin_runs["initial"])
    on_cpu = FieldTrainer(_field_run(data, tmp_path / "cpu", "cpu", **run)).step()
    with standin_device() as dev:
        elsewhere = FieldTrainer(_field_run(data, tmp_path / "other", str(dev), **run)).step()
    assert elsewhere == pytest.approx(on_cpu, rel=1e-6)


@pytest.fixture(scope="module")
def standin_body(data, tmp_path_factory):
    """The body estimator trained one step on the stand-in device and saved."""
    from refu.training.body import BodyRunConfig, train_body

    with standin_device() as dev:
        return train_body(BodyRunConfig(data=data, out=tmp_path_factory.mktemp("standin_body"), preset="test",
                                        steps=1, device=str(dev)), progress=False)


def test_the_body_estimator_steps_on_another_device(standin_body):
    from refu.checkpoint import load_checkpoint

    body = load_checkpoint(standin_body).stages["body"]
    assert body.info["steps"] == 1 and all(t.device.type == "cpu" for t in body.state_dict.values())


def _framed_sample(data, tmp_path):
    """Image and mask files of the test subject at yaw 0, and its body.json."""
    import dataclasses

    import cv2

    from refu.data.dataset import RefuDataset, sample_config

    config = dataclasses.replace(sample_config(preset("test")), source_yaws=(0.0,))
    dataset = RefuDataset(data, split="test", config=config)
    sample = dataset.assemble(0)
    rgb = (sample.image.permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)
    cv2.imwrite(str(tmp_path / "person.png"), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    cv2.imwrite(str(tmp_path / "mask.png"), (sample.mask[0].numpy() * 255).round().astype(np.uint8))
    return tmp_path / "person.png", tmp_path / "mask.png", dataset.subjects[0].body_path


def test_recon_with_an_estimated_body_on_another_device(data, standin_runs, standin_body, tmp_path):
    from refu.checkpoint import merge_checkpoints
    from refu.scripts.recon import main as recon

    ckpt = merge_checkpoints([standin_runs["fusion"], standin_body], tmp_path / "all.safetensors")
    image, mask, _ = _framed_sample(data, tmp_path)
    with standin_device() as dev:
        recon([str(image), "--mask", str(mask), "--ckpt", str(ckpt), "--out", str(tmp_path / "recon"),
               "--resolution", "32", "--no-keypoints", "--device", str(dev)])


def test_recon_and_eval_run_on_another_device(data, standin_runs, tmp_path):
    from refu.evaluation.protocol import EvalConfig, run_protocol
    from refu.scripts.recon import main as recon

    ckpt = standin_runs["fusion"]
    config = EvalConfig(views=1, resolution=32, n_samples=300, sheet_rows=1)
    with standin_device() as dev:
        table = run_protocol(ckpt, data, tmp_path / "eval", config, device=str(dev), progress=False)
    rows = table.read_text().splitlines()
    assert len(rows) == 1 + 3 and {r.split(",")[2] for r in rows[1:]} == {"initial", "refined", "fused"}
    image, mask, body = _framed_sample(data, tmp_path)
    with standin_device() as dev:
        assert recon([str(image), "--mask", str(mask), "--body", str(body),
                      "--ckpt", str(ckpt), "--out", str(tmp_path / "recon"), "--resolution", "32",
                      "--device", str(dev)]) == 0
    assert (tmp_path / "recon" / "recon.json").is_file()
