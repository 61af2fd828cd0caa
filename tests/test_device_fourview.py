"""The 4-view variant on a device other than the default, without a GPU (the stand-in device of
``tests/device_standin.py``, which raises on any op mixing it with CPU tensors): a refine step on side
targets, a 4-view fusion step (computing what the CPU computes) and a ``refu-recon --views 4``."""

from __future__ import annotations

import dataclasses
import numpy as np
import pytest
from device_standin import standin_device

from refu.configs import preset
from refu.training.field import FieldRunConfig, FieldTrainer, train_field
from refu.training.refine import RefineRunConfig, train_refine
from refu.training.target_views import preset_with_views

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _fusion4(data, out, device, init_from):
    return FieldRunConfig(data=data, out=out, preset=preset_with_views(preset("test"), 4), stage="fusion", steps=1,
                          preview_every=0, checkpoint_every=1, device=device, init_from=init_from)


def test_the_4_view_stages_and_recon_run_on_another_device(trained_test_checkpoints, tmp_path):
    import cv2

    from refu.data.dataset import RefuDataset, sample_config
    from refu.scripts.recon import main as recon

    # The session's 2-subject folder and initial stage (tests/conftest.py): no data or initial run of its own.
    data, initial = trained_test_checkpoints["data"], trained_test_checkpoints["initial"]
    with standin_device() as dev:
        refine = train_refine(RefineRunConfig(data=data, out=tmp_path / "r", preset=preset("test"), init_from=initial,
                                              steps=1, preview_every=0, checkpoint_every=1, device=str(dev),
                                              views_per_subject=2, targets="back+sides"), progress=False)
        elsewhere = FieldTrainer(_fusion4(data, tmp_path / "f_other", str(dev), refine)).step()
        four = train_field(_fusion4(data, tmp_path / "f", str(dev), refine), progress=False)
    on_cpu = FieldTrainer(_fusion4(data, tmp_path / "f_cpu", "cpu", refine)).step()
    assert elsewhere == pytest.approx(on_cpu, rel=1e-6)
    dataset = RefuDataset(data, split="test", config=dataclasses.replace(sample_config(preset("test")),
                                                                         source_yaws=(0.0,)))
    sample = dataset.assemble(0)
    rgb = (sample.image.permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)
    cv2.imwrite(str(tmp_path / "person.png"), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    cv2.imwrite(str(tmp_path / "mask.png"), (sample.mask[0].numpy() * 255).round().astype(np.uint8))
    with standin_device() as dev:
        assert recon([str(tmp_path / "person.png"), "--mask", str(tmp_path / "mask.png"), "--body",
                      str(dataset.subjects[0].body_path), "--ckpt", str(four), "--out", str(tmp_path / "recon"),
                      "--resolution", "32", "--views", "4", "--device", str(dev)]) == 0
    assert (tmp_path / "recon" / "refined_left.png").is_file() and (tmp_path / "recon" / "refined_right.png").is_file()
