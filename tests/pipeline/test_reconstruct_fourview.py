"""The 4-view variant end to end (supplementary C.2) on a test-preset checkpoint whose fusion field takes the
back, left and right views: every target view rendered, refined and kept, the fusion field conditioned on
all of them, the refined mesh coloured from every view, ``refu-recon`` writing the side views, and the
clear refusals when the views asked for are not the checkpoint's."""

import dataclasses

import numpy as np
import pytest
import torch

from refu.body.model import BodyParams
from refu.configs import preset
from refu.data.dataset import RefuDataset, sample_config
from refu.pipeline import ReconstructionError, Reconstructor, ReconstructOptions, gamma_rgb
from refu.pipeline.stages import refine_back, render_back
from refu.refine.warp import TARGET_VIEWS
from refu.rendering.cached import cache_field, render_cached
from refu.scripts.recon import main as recon
from refu.training.field import FieldRunConfig, train_field
from refu.training.target_views import preset_with_views

OPTIONS = ReconstructOptions(resolution=32)
pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def four(trained_test_checkpoints, tmp_path_factory):
    """The session's test checkpoints plus a 4-view one (its fusion stage trained a step on three target views
    from the full checkpoint, whose initial and refine stages it carries), a training sample and its body."""
    data = trained_test_checkpoints["data"]
    out = tmp_path_factory.mktemp("four") / "f"
    run = FieldRunConfig(data=data, out=out, preset=preset_with_views(preset("test"), 4), stage="fusion", steps=1,
                         preview_every=0, init_from=trained_test_checkpoints["full"])
    config = dataclasses.replace(sample_config(preset("test")), source_yaws=(0.0,))
    ds = RefuDataset(data, split="train", config=config, seed=0)
    return {**trained_test_checkpoints, "four": train_field(run, progress=False), "sample": ds.assemble(0),
            "body": BodyParams.load(ds.subjects[0].body_path), "body_path": ds.subjects[0].body_path}


@pytest.fixture(scope="module")
def reconstructed(four):
    """The 4-view checkpoint's Reconstructor and its reconstruction of the fixture's sample, on one torch thread
    as the tests that recompute its stages run (a module fixture is made before the per-test one_torch_thread, and
    another thread count rounds differently)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        rec = Reconstructor.from_checkpoint(four["four"])
        s = four["sample"]
        return rec, rec.reconstruct(s.image, s.mask, four["body"], options=OPTIONS)
    finally:
        torch.set_num_threads(threads)


def test_a_4_view_checkpoint_refines_and_fuses_every_target_view(reconstructed):
    rec, out = reconstructed
    assert rec.target_views() == 3 and rec.missing_stages == []
    assert out.missing == () and [v.name for v in out.target_views] == ["back", "left", "right"]
    assert [round(v.camera.yaw) for v in out.target_views] == [180, 90, 270]
    for view in out.side_views:
        assert view.coarse.warp.shape == (1, 2, 64, 64) and view.refined.image.shape == (3, 64, 64)
        # Each side view is the stages run with that view's camera.
        again = render_back(out.initial_field, out.inputs.camera, rec.preset.renderer,
                            grid=out.surfaces.grids["initial"], target=TARGET_VIEWS[view.name])
        assert torch.equal(again.coarse_back, view.coarse.coarse_back)
        assert torch.equal(refine_back(rec.generator, out.inputs, again).image, view.refined.image)
    assert not torch.equal(out.side_views[0].refined.image, out.side_views[1].refined.image)
    cond = out.fusion_field.condition
    assert cond.num_targets == 3 and torch.equal(cond.back_image[1], out.side_views[0].refined.image)
    assert len(out.surfaces.rule("refined").views) == 4  # source + back + left + right
    fused = out.meshes["fused"]
    if not fused.is_empty:
        g = fused.attributes["gamma"]
        assert g.shape[1] == 5 and np.allclose(g.sum(1), 1, atol=1e-3)
        assert gamma_rgb("fused", g).shape == (len(g), 3)
    # The viewer's cached volume takes the 5-channel gammas as they are.
    volume = cache_field(out.fusion_field, resolution=16, occupancy_grid=out.surfaces.grids["fusion"])
    shown = render_cached(volume, out.inputs.camera.with_resolution(16), values=("gamma",))
    assert shown.values["gamma"].shape[0] == 5


def test_views_asked_for_must_be_the_checkpoints(four):
    s = four["sample"]
    with pytest.raises(ReconstructionError, match="takes 4"):
        Reconstructor.from_checkpoint(four["four"]).reconstruct(s.image, s.mask, four["body"],
                                                                options=dataclasses.replace(OPTIONS, views=2))
    two = Reconstructor.from_checkpoint(four["full"])
    with pytest.raises(ReconstructionError, match="--views 4"):
        two.reconstruct(s.image, s.mask, four["body"], options=dataclasses.replace(OPTIONS, views=4))
    # The 2-view default keeps no side views.
    out = two.reconstruct(s.image, s.mask, four["body"], options=OPTIONS)
    assert out.side_views == () and [v.name for v in out.target_views] == ["back"]
    assert out.fusion_field.condition.num_targets == 1
    with pytest.raises(ValueError, match="views"):
        ReconstructOptions(views=3)


def test_refu_recon_writes_the_side_views_and_refuses_4_views_with_a_2_view_checkpoint(four, tmp_path, capsys):
    import cv2

    s = four["sample"]
    image = tmp_path / "person.png"
    cv2.imwrite(str(image), cv2.cvtColor((s.image.permute(1, 2, 0).numpy() * 255).round().astype(np.uint8),
                                         cv2.COLOR_RGB2BGR))
    mask = tmp_path / "mask.png"
    cv2.imwrite(str(mask), (s.mask[0].numpy() * 255).astype(np.uint8))
    common = [str(image), "--mask", str(mask), "--body", str(four["body_path"]), "--resolution", "32"]
    out = tmp_path / "out"
    # --exact: the reference paths (the side views rendered along whole rays) run too.
    assert recon(common + ["--ckpt", str(four["four"]), "--out", str(out), "--views", "4", "--exact"]) == 0
    for name in ("refined_back", "refined_left", "refined_right", "coarse_left", "coarse_right", "left_mask",
                 "right_mask"):
        assert (out / f"{name}.png").is_file(), name
    capsys.readouterr()
    bad = tmp_path / "bad"
    assert recon(common + ["--ckpt", str(four["full"]), "--out", str(bad), "--views", "4"]) == 2
    err = capsys.readouterr().err
    lines = [x for x in err.replace("\r", "\n").splitlines() if x.strip().startswith("refu-recon")]
    assert len(lines) == 1 and "--views 4" in lines[0] and "Traceback" not in err
    assert not bad.exists() or not any(bad.iterdir())


def test_the_evaluation_colours_the_refined_mesh_from_every_refined_view(four, reconstructed, monkeypatch):
    import refu.evaluation.protocol as protocol

    s, out = four["sample"], reconstructed[1]
    seen = []

    class Stop(Exception):
        pass

    def spy(vertices, faces, views, fallback, method):
        seen.append(views)
        raise Stop

    monkeypatch.setattr(protocol, "colours_from_views", spy)
    vertices, faces = np.zeros((3, 3), np.float32), np.array([[0, 1, 2]])
    with pytest.raises(Stop):
        protocol.evaluate_view(out, s, vertices, faces, protocol.EvalConfig(views=1, resolution=32))
    images = [image for image, _ in seen[0]]
    assert len(images) == 4  # source, back, left, right
    assert all(torch.equal(a, v.refined.image) for a, v in zip(images[1:], out.target_views))
