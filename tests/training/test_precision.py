"""Mixed precision and TF32 (``refu.training.precision``): off on the CPU with a note; the autocast and
loss-scaling paths of a field step, exercised on the CPU by handing the trainer a CPU ``MixedPrecision``
(CUDA is not available here), agree with float32; float16 loss scaling skips an overflowing step."""

import pytest
import torch

from refu.configs import preset
from refu.training.field import FieldRunConfig, FieldTrainer
from refu.training.precision import MixedPrecision, PrecisionConfig

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    from refu.data.synth.folder import synthesise

    out = tmp_path_factory.mktemp("amp") / "data"
    synthesise(out, subjects=1, seed=2, workers=1, voxel_size=0.012, test_fraction=0.0)
    return out


def test_mixed_precision_and_tf32_are_off_on_the_cpu_with_a_note():
    p = MixedPrecision.for_device(PrecisionConfig(amp="bf16", tf32=True), "cpu")
    assert not p.enabled and p.describe() == "float32" and len(p.notes) == 2
    assert all("CUDA" in n for n in p.notes) and not p.scaler.is_enabled()
    assert MixedPrecision.for_device(PrecisionConfig(), "cpu").notes == ()
    with pytest.raises(ValueError, match="amp must be"):
        PrecisionConfig(amp="fp8")


def test_fp16_loss_scaling_skips_a_step_whose_gradients_overflow():
    p = MixedPrecision(device_type="cpu", dtype=torch.float16)
    w = torch.nn.Parameter(torch.ones(3))
    opt = torch.optim.SGD([w], lr=0.1)
    scale = p.scaler.get_scale()
    p.backward((w * torch.tensor([1.0, float("inf"), 1.0])).sum())
    p.step(opt)
    p.update()
    assert torch.equal(w.detach(), torch.ones(3)) and p.scaler.get_scale() == scale / 2
    opt.zero_grad()
    p.backward(w.sum())
    p.step(opt)
    p.update()
    assert torch.allclose(w.detach(), torch.full((3,), 0.9))  # unscaled before the step


@pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float16])
def test_a_field_step_under_autocast_matches_float32(data, tmp_path, dtype):
    run = FieldRunConfig(data=data, out=tmp_path, preset=preset("test"), steps=1)
    reference = FieldTrainer(run).step()
    trainer = FieldTrainer(run)
    trainer.precision = MixedPrecision(device_type="cpu", dtype=dtype)  # what for_device gives on CUDA
    terms = trainer.step()
    assert terms == pytest.approx(reference, rel=2e-2)
    assert trainer.precision.describe().startswith("autocast")
