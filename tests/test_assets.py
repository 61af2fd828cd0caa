"""The bundled demo checkpoint and samples (``assets/``, made by ``refu-train all --assets assets``): present,
small, complete, and they reconstruct through the same path ``refu-view`` and ``refu-recon`` take by default."""

import json
from pathlib import Path

import numpy as np
from PIL import Image

from refu.checkpoint import load_checkpoint
from refu.pipeline import ReconstructOptions, Reconstructor
from refu.scripts.recon import DEFAULT_CKPT
from refu_viewer.cli import DEMO_CHECKPOINT, SAMPLES
from refu_viewer.samples import bundled_samples

ASSETS = Path(__file__).resolve().parents[1] / "assets"


def test_the_bundled_checkpoint_is_the_default_of_both_commands_and_is_small():
    assert DEMO_CHECKPOINT == DEFAULT_CKPT == ASSETS / "demo.safetensors"
    assert DEMO_CHECKPOINT.is_file(), "assets/demo.safetensors is missing: refu-train all --assets assets remakes it"
    assert DEMO_CHECKPOINT.stat().st_size < 50 * 2**20


def test_the_bundled_checkpoint_holds_every_stage_trained():
    ckpt = load_checkpoint(DEMO_CHECKPOINT)
    assert ckpt.meta["preset"] == "demo"
    assert ckpt.missing(("initial", "refine", "fusion", "body")) == []
    for stage in ("initial", "refine", "fusion", "body"):
        assert ckpt.stages[stage].info.get("steps", 0) >= 500, stage
    assert ckpt.meta["provenance"].get("merged_from")


def test_the_bundled_samples_are_framed_inputs_with_masks_and_bodies():
    samples = bundled_samples(SAMPLES)
    assert len(samples) >= 3
    for s in samples:
        image = np.asarray(Image.open(s.image))
        mask = np.asarray(Image.open(s.mask))
        assert image.shape == (256, 256, 3) and mask.shape == (256, 256)
        assert 0.05 < (mask > 127).mean() < 0.6, s.name
        assert json.loads(Path(s.body).read_text())["format"].startswith("refu.body/")


def test_the_first_bundled_sample_reconstructs_with_the_bundled_checkpoint():
    rec = Reconstructor.from_checkpoint(DEMO_CHECKPOINT)
    s = bundled_samples(SAMPLES)[0]
    out = rec.reconstruct(s.image, s.mask, s.body, options=ReconstructOptions(resolution=64))
    for stage in ("initial", "refined", "fused"):
        mesh = out.meshes[stage]
        assert not mesh.is_empty and len(mesh.faces) > 500, stage
        assert np.isfinite(mesh.vertices).all()
    assert out.refined is not None and out.refined.image.shape[-2:] == (256, 256)
