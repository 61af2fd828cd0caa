"""bench_refiners.py: the coarse views rendered once are bench_refine's, every refiner is scored on them as
bench_back_view.py scores it (single pass and mirror average), the cache is reused only for the same views, and a
checkpoint with another initial stage is refused."""

import sys
from pathlib import Path

import pytest
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "benchmarks"))


def test_refiners_are_scored_on_the_views_bench_back_view_renders(trained_test_checkpoints, one_torch_thread,
                                                                  tmp_path, monkeypatch, capsys):
    import bench_refiners
    from bench_refine import back_views

    ckpt, data = trained_test_checkpoints["full"], trained_test_checkpoints["data"]
    cache = tmp_path / "views.pt"
    views = bench_refiners.rendered_views(ckpt, data, split="test", views=2, cache=cache)
    reference = list(back_views(ckpt, data, split="test", views=2))
    assert [(v.subject_id, v.yaw) for v in views] == [(v.subject_id, v.yaw) for v in reference] and len(views) == 2
    refined, parameters, seconds = bench_refiners.refined_views(ckpt, views)
    from refu.checkpoint import config_from_dict, load_checkpoint
    from refu.refine.generator import RefineConfig, RefineGenerator
    stage = load_checkpoint(ckpt).stages["refine"]
    built = RefineGenerator(config_from_dict(RefineConfig, stage.config))
    assert parameters == sum(p.numel() for p in built.parameters()) > 0  # the checkpoint's own architecture
    assert 0 < seconds < 60
    for v, r, once, mirror in zip(views, reference, refined["once"], refined["mirror"]):
        assert torch.equal(v.coarse, r.coarse) and torch.equal(v.warp, r.warp) and torch.equal(v.truth, r.truth)
        torch.testing.assert_close(once, r.refined_once, atol=1e-6, rtol=0)
        torch.testing.assert_close(mirror, r.refined, atol=1e-6, rtol=0)
    # the cache gives the same views back without rendering; for other views it renders again
    monkeypatch.setattr(bench_refiners, "back_views", lambda *a, **k: pytest.fail("rendered again"))
    again = bench_refiners.rendered_views(ckpt, data, split="test", views=2, cache=cache)
    assert all(torch.equal(a.coarse, b.coarse) for a, b in zip(again, views))
    monkeypatch.setattr(bench_refiners, "back_views", lambda *a, **k: iter(()))
    assert bench_refiners.rendered_views(ckpt, data, split="test", views=1, cache=cache) == []
    assert "holds other views" in capsys.readouterr().out
    # a file it cannot read (an older pickled cache, or junk) is rendered again, not a crash
    cache.write_bytes(b"not a torch file")
    assert bench_refiners.rendered_views(ckpt, data, split="test", views=1, cache=cache) == []
    assert "not a cache this script can read" in capsys.readouterr().out


def test_a_checkpoint_with_another_initial_stage_is_refused(trained_test_checkpoints, monkeypatch, tmp_path):
    import bench_refiners
    from safetensors import safe_open
    from safetensors.torch import load_file, save_file

    ckpt, data = trained_test_checkpoints["full"], trained_test_checkpoints["data"]
    tensors = load_file(ckpt)
    with safe_open(str(ckpt), "pt") as f:
        metadata = f.metadata()
    name = next(k for k in sorted(tensors) if k.startswith("initial.") and tensors[k].is_floating_point())
    tensors[name] = tensors[name] + 0.01  # the same file with another initial stage
    other = tmp_path / "other.safetensors"
    save_file(tensors, str(other), metadata=metadata)
    assert bench_refiners.initial_sha1(ckpt) != bench_refiners.initial_sha1(other)
    monkeypatch.setattr(sys, "argv", ["bench_refiners.py", "--data", str(data), "--ckpt", str(ckpt), str(other)])
    with pytest.raises(SystemExit, match="initial stage differs"):
        bench_refiners.main()
