"""benchmarks/bench_back_view.py: the front-leak measure's range (the true back at -d, the mirrored source
at +d), its mask, and the face detector from the installed mediapipe wheel."""

import math
import sys
from pathlib import Path

import pytest
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "benchmarks"))  # the benchmarks are scripts
from bench_back_view import front_leak  # noqa: E402


def _views(seed=0, size=16):
    g = torch.Generator().manual_seed(seed)
    source, truth = torch.rand(3, size, size, generator=g), torch.rand(3, size, size, generator=g)
    source_mask, truth_mask = torch.zeros(1, size, size), torch.zeros(1, size, size)
    source_mask[..., 2:10, 1:9] = 1  # off centre: its mirror covers columns 7-14
    truth_mask[..., 2:12, 4:12] = 1
    return source, source_mask, truth, truth_mask


def test_front_leak_runs_from_minus_d_for_the_true_back_to_plus_d_for_the_mirrored_front():
    source, source_mask, truth, truth_mask = _views()
    leak_truth, d = front_leak(truth, truth, truth_mask, source, source_mask)
    leak_front, d2 = front_leak(source.flip(-1), truth, truth_mask, source, source_mask)
    assert d > 0 and d == d2
    assert leak_truth == pytest.approx(-d) and leak_front == pytest.approx(d)
    halfway = 0.5 * (truth + source.flip(-1))
    assert front_leak(halfway, truth, truth_mask, source, source_mask)[0] == pytest.approx(0.0, abs=1e-6)


def test_front_leak_counts_only_pixels_inside_both_the_back_and_the_mirrored_source_mask():
    source, source_mask, truth, truth_mask = _views(1)
    inside = (truth_mask > 0.5) & (source_mask.flip(-1) > 0.5)
    view = truth.clone()
    view[(~inside).expand_as(view)] = source.flip(-1)[(~inside).expand_as(view)]  # the front, outside M only
    assert front_leak(view, truth, truth_mask, source, source_mask)[0] == pytest.approx(-front_leak(
        truth, truth, truth_mask, source, source_mask)[1])
    not_mirrored = torch.zeros_like(source_mask)
    not_mirrored[..., 2:10, 13:16] = 1  # mirrored onto columns 0-2, outside the back mask
    assert all(math.isnan(x) for x in front_leak(truth, truth, truth_mask, source, not_mirrored))


def test_the_face_detector_comes_from_the_installed_wheel():
    pytest.importorskip("mediapipe", reason="the photo extra (mediapipe) is not installed")
    from bench_back_view import face_detector

    with face_detector() as detect:
        assert detect(torch.zeros(3, 64, 64)) == 0  # a blank image has no face, and nothing was downloaded


def test_head_crop_is_the_top_quarter_of_the_silhouette_centred_on_its_top():
    from bench_back_view import head_crop

    image, mask = torch.zeros(3, 64, 64), torch.zeros(1, 64, 64)
    mask[..., 8:56, 20:44] = 1  # a 48-pixel silhouette: a 12-pixel box from row 8 - 1, centred on column 31.5
    image[0, 7:19, 26:38] = 1.0  # the box in red
    crop = head_crop(image, mask, size=24)
    assert crop.shape == (3, 24, 24)
    assert float(crop[0, 2:-2, 2:-2].min()) == pytest.approx(1.0) and float(crop[1:].abs().max()) == 0.0
    assert head_crop(image, torch.zeros(1, 64, 64), size=24).shape == (3, 24, 24)  # empty mask: whole image


def test_the_side_target_is_the_initial_field_seen_from_that_camera_scored_without_a_front_leak(
        trained_test_checkpoints, one_torch_thread, capsys):
    import dataclasses

    from bench_back_view import measure, report, view_line
    from bench_refine import back_views
    from refu.configs import preset
    from refu.data.dataset import sample_config
    from refu.pipeline.stages import render_back
    from refu.refine.warp import TARGET_VIEWS
    from refu.training.refine import load_initial_field
    from refu.training.target_views import TargetViewDataset

    ckpt, data = trained_test_checkpoints["full"], trained_test_checkpoints["data"]
    (left,) = back_views(ckpt, data, target="left", split="test", views=1)
    (back,) = back_views(ckpt, data, target="back", split="test", views=1)
    config = dataclasses.replace(sample_config(preset("test")), source_yaws=(0.0,))
    sample = TargetViewDataset(data, split="test", config=config, seed=0, targets=("left",)).assemble(0)
    assert torch.equal(left.truth, sample.target_images[0]) and torch.equal(left.truth_mask, sample.target_masks[0])
    assert torch.equal(back.truth, sample.back_image) and not torch.equal(left.truth, back.truth)
    assert torch.equal(left.source, back.source)
    # the coarse view is the pipeline's exact render from the left camera (the reference twin of stage 4)
    field, _ = load_initial_field(ckpt, preset("test"), torch.device("cpu"))
    with torch.no_grad():
        query = field.query_fn(field.encode(sample.image[None], sample.body_volume[None], [sample.source_camera]))
        expected = render_back(query, sample.source_camera, preset("test").renderer, target=TARGET_VIEWS["left"])
    assert torch.allclose(left.coarse, expected.coarse_back[0].clamp(0, 1), atol=1e-6)
    assert left.refined.shape == left.coarse.shape == left.truth.shape

    # a perfect refiner: the truth inside the rendered mask, the coarse view outside; it bounds the refined view
    inside = left.mask > 0.5
    assert torch.equal(left.perfect[inside.expand_as(left.truth)], left.truth[inside.expand_as(left.truth)])
    assert torch.equal(left.perfect[~inside.expand_as(left.truth)], left.coarse[~inside.expand_as(left.truth)])
    r = measure(left, None, target="left")
    assert r.scores["perfect"][0] <= r.scores["refined"][0] and r.scores["perfect"][0] <= r.scores["coarse"][0]
    assert r.leak == {} and math.isnan(r.spread) and r.scores["truth"][0] == 0.0
    assert "front leak: back view only" in view_line(r) and "leak +" not in view_line(r)
    report([r], "test")
    out = capsys.readouterr().out
    assert "fidelity of the left view, mean over 1 views" in out and "front leak: back view only" in out
    assert f"a perfect refiner (the true view inside the rendered mask, the coarse one outside) L1 " \
           f"{r.scores['perfect'][0]:.4f}" in out
    assert "mirrored source" not in out
    # by default the refined view is the mirror average, as the pipeline's; the single pass is scored beside it
    from refu.checkpoint import load_checkpoint, load_into
    from refu.refine.generator import RefineGenerator, composite_refined, refine_mirror_averaged

    gen = RefineGenerator(preset("test").refine)
    load_into(gen, load_checkpoint(ckpt).stages["refine"])
    gen.eval()
    with torch.no_grad():
        view = render_back(query, sample.source_camera, preset("test").renderer)
        inputs = (sample.image[None], view.coarse_back.clamp(0, 1), view.warp, view.mask)
        once = composite_refined(gen(*inputs, noise_mode="const")[0].clamp(0, 1), inputs[1][0], view.mask[0])
        averaged = composite_refined(refine_mirror_averaged(gen, *inputs, noise_mode="const")[0].clamp(0, 1),
                                     inputs[1][0], view.mask[0])
    torch.testing.assert_close(back.refined_once, once, atol=1e-5, rtol=0)
    torch.testing.assert_close(back.refined, averaged, atol=1e-5, rtol=0)
    (plain,) = back_views(ckpt, data, target="back", split="test", views=1, mirror_average=False)
    assert plain.refined_once is None and torch.equal(plain.refined, back.refined_once)
    report([measure(back, None)], "test")
    assert "refined once (no mirror average, as the paper) L1" in capsys.readouterr().out


def test_views_are_also_reported_by_the_accessories_their_subject_carries(tmp_path, capsys):
    import json

    from bench_back_view import ViewScores, report_accessories

    def row(sid, coarse, refined):
        return ViewScores(subject_id=sid, yaw=0.0, scores={"coarse": (coarse, 15.0), "refined": (refined, 16.0),
                                                           "truth": (0.0, math.inf)}, leak={}, spread=math.nan,
                          faces=None)

    for sid, extras in (("a", ["backpack"]), ("b", []), ("c", ["backpack"])):
        (tmp_path / sid).mkdir()
        (tmp_path / sid / "meta.json").write_text(json.dumps({"accessories": extras}))
    rows = [row("a", 0.1, 0.08), row("b", 0.1, 0.1), row("c", 0.2, 0.1)]
    report_accessories(rows, tmp_path)
    out = capsys.readouterr().out.splitlines()
    assert len(out) == 2
    assert out[0].startswith("fidelity, mean over 2 views of subjects with backpack: coarse L1 0.1500")
    assert "refined L1 0.0900" in out[0] and "(40.0% lower)" in out[0]
    assert out[1].startswith("fidelity, mean over 1 views of subjects without accessories: coarse L1 0.1000")
    (tmp_path / "b" / "meta.json").write_text("{}")  # a folder made without the option: no split
    report_accessories(rows, tmp_path)
    assert capsys.readouterr().out == ""
