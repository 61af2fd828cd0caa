"""benchmarks/bench_fusion_oracle.py: the fused variants re-encode the fusion field with each back view (the
refined one gives back the reconstruction's own fused mesh; the true one another field), and the script
prints its table."""

import dataclasses
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "benchmarks"))  # the benchmarks are scripts
import bench_fusion_oracle  # noqa: E402


def test_the_refined_variant_is_the_reconstructions_fused_mesh_and_the_true_back_changes_the_field(
        trained_test_checkpoints, one_torch_thread):
    from refu.data.dataset import RefuDataset, sample_config
    from refu.pipeline import ReconstructOptions, Reconstructor

    ckpt, data = trained_test_checkpoints["full"], trained_test_checkpoints["data"]
    reconstructor = Reconstructor.from_checkpoint(ckpt)
    dataset = RefuDataset(data, split="test", seed=0,
                          config=dataclasses.replace(sample_config(reconstructor.preset), source_yaws=(0.0,)))
    sample = dataset.assemble(0)
    rec = reconstructor.reconstruct(sample.image, sample.mask, options=ReconstructOptions(resolution=32))
    variants = bench_fusion_oracle.fused_variants(rec, sample, reconstructor, 32)
    assert set(variants) == set(bench_fusion_oracle.VARIANTS[1:])
    mesh, _ = variants["fused/refined"]
    assert np.array_equal(mesh.vertices, rec.meshes["fused"].vertices)
    pts = torch.rand(1, 64, 3, generator=torch.Generator().manual_seed(0)) - 0.5
    refined, true = (variants[k][1](pts).rgb_composited for k in ("fused/refined", "fused/true"))
    assert not torch.allclose(refined, true)


def test_the_script_prints_every_variant(trained_test_checkpoints, one_torch_thread, monkeypatch, capsys):
    monkeypatch.setattr(sys, "argv", ["bench_fusion_oracle.py", "--ckpt", str(trained_test_checkpoints["full"]),
                                      "--data", str(trained_test_checkpoints["data"]), "--views", "1",
                                      "--resolution", "32"])
    bench_fusion_oracle.main()
    out = capsys.readouterr().out
    assert "means over 1 views" in out
    for name in bench_fusion_oracle.VARIANTS:
        assert f"| {name} |" in out
