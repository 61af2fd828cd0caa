"""The Reconstructor on a test-preset checkpoint trained for a step per stage (shapes, stages, options)."""

import dataclasses

import numpy as np
import pytest
import torch

from refu.body.model import BodyParams
from refu.configs import preset
from refu.data.dataset import RefuDataset, sample_config
from refu.pipeline import Cancelled, ReconstructionError, Reconstructor, ReconstructOptions, gamma_rgb

OPTIONS = ReconstructOptions(resolution=32)


@pytest.fixture(scope="module")
def checkpoints(trained_test_checkpoints):
    data = trained_test_checkpoints["data"]
    p = preset("test")
    # The training subject seen from yaw 0, so its body parameters (world frame) apply without a rotation.
    config = dataclasses.replace(sample_config(p), source_yaws=(0.0,))
    ds = RefuDataset(data, split="train", config=config, seed=0)
    body = BodyParams.load(ds.subjects[0].body_path)
    return {**trained_test_checkpoints, "sample": ds.assemble(0), "body": body}


def test_full_checkpoint_gives_every_intermediate_deterministically(checkpoints):
    rec = Reconstructor.from_checkpoint(checkpoints["full"])
    assert rec.missing_stages == []
    s = checkpoints["sample"]
    stages = []
    out = rec.reconstruct(s.image, s.mask, checkpoints["body"], options=OPTIONS,
                          progress=lambda name, f: stages.append((name, f)))
    assert out.missing == () and set(out.meshes) <= {"initial", "refined", "fused"} and "initial" in out.meshes
    assert out.back_view.warp.shape == (1, 2, 64, 64) and out.refined.image.shape == (3, 64, 64)
    assert out.fusion_field is not None and set(out.surfaces.grids) == {"initial", "fusion"}
    assert out.posed.volume.shape == (1, 32, 32, 32) and out.posed.estimated is None
    assert [n for n, f in stages if f == 0.0] == ["inputs", "body", "initial", "back view", "refine", "fusion",
                                                  "meshes"]
    assert set(out.timings) == {n for n, _ in stages}
    again = rec.reconstruct(s.image, s.mask, checkpoints["body"], options=OPTIONS)
    for name, mesh in out.meshes.items():
        assert np.array_equal(mesh.vertices, again.meshes[name].vertices)
        if mesh.vertex_colors is not None:
            assert np.array_equal(mesh.vertex_colors, again.meshes[name].vertex_colors)
    assert torch.equal(out.refined.image, again.refined.image)
    # Another threshold inside the band re-extracts from the kept grid.
    other = out.mesh("initial", 0.4)
    assert other.threshold == 0.4
    if "fused" in out.meshes and not out.meshes["fused"].is_empty:
        g = out.meshes["fused"].attributes["gamma"]
        assert g.shape[1] == 3 and np.allclose(g.sum(1), 1, atol=1e-4)
        assert gamma_rgb("fused", g).shape == (len(g), 3)


def test_partial_checkpoint_says_what_is_missing(checkpoints):
    rec = Reconstructor.from_checkpoint(checkpoints["initial"])
    assert rec.missing_stages == ["refine", "fusion"]
    s = checkpoints["sample"]
    out = rec.reconstruct(s.image, s.mask, checkpoints["body"], options=OPTIONS)
    assert out.refined is None and out.fusion_field is None and "fused" not in out.meshes
    assert any("refine" in m for m in out.missing) and any("fusion" in m for m in out.missing)
    # A mesh the reconstruction lacks: the error says why it is missing.
    fusion_reason = next(m for m in out.missing if "fusion" in m)
    with pytest.raises(ReconstructionError, match="fused") as err:
        out.mesh("fused", 0.4)
    assert fusion_reason in str(err.value)
    assert out.mesh("initial", 0.4).threshold == 0.4


def test_bad_inputs_are_clear_errors_and_cancel_stops(checkpoints):
    rec = Reconstructor.from_checkpoint(checkpoints["initial"])
    s = checkpoints["sample"]
    with pytest.raises(ReconstructionError, match="mask is empty"):
        rec.reconstruct(s.image, torch.zeros_like(s.mask), checkpoints["body"], options=OPTIONS)
    with pytest.raises(ReconstructionError, match="NaN"):
        rec.reconstruct(torch.full_like(s.image, float("nan")), s.mask, checkpoints["body"], options=OPTIONS)
    with pytest.raises(ReconstructionError, match=r"\(3, 64, 64\)"):
        rec.reconstruct(s.image[:, :32], s.mask, checkpoints["body"], options=OPTIONS)
    # No body, no estimator and no landmarks (keypoints off; with them MediaPipe's 3D landmarks start a body).
    with pytest.raises(ReconstructionError, match="body"):
        rec.reconstruct(s.image, s.mask, None, options=dataclasses.replace(OPTIONS, keypoints="off"))
    with pytest.raises(Cancelled):
        rec.reconstruct(s.image, s.mask, checkpoints["body"], options=OPTIONS, cancel=lambda: True)


def test_gamma_colour_code():
    assert np.allclose(gamma_rgb("initial", np.array([[1.0], [0.0]])), [[0, 1, 0], [1, 0, 0]])
    assert np.allclose(gamma_rgb("fused", np.array([[0.0, 1.0, 0.0]])), [[0, 0, 1]])


def test_an_ablation_generator_loads_from_its_own_stage_config(checkpoints, tmp_path):
    from refu.scripts.train import main as train

    out = tmp_path / "adain"
    assert train(["refine", "--data", str(checkpoints["data"]), "--out", str(out), "--preset", "test", "--from",
                  str(checkpoints["initial"]), "--steps", "1", "--preview-every", "0", "--modulation", "adain"]) == 0
    rec = Reconstructor.from_checkpoint(out / "refine.safetensors")
    assert rec.generator.config.modulation == "adain"


def test_without_a_body_the_estimator_and_body_reference_optimisation_provide_one(checkpoints, tmp_path):
    from refu.training.body import BodyRunConfig, train_body

    ckpt = train_body(BodyRunConfig(data=checkpoints["data"], out=tmp_path / "b", preset="test", steps=2,
                                    cache_views=1, init_from=checkpoints["full"], threads=1), progress=False)
    rec = Reconstructor.from_checkpoint(ckpt)
    assert rec.estimator is not None and rec.missing_stages == []
    s = checkpoints["sample"]
    out = rec.reconstruct(s.image, s.mask, None, options=ReconstructOptions(resolution=32, body_fit_steps=3))
    assert out.posed.estimated is not None and out.posed.params is not None and out.posed.params != out.posed.estimated
    assert any(n.startswith("body: estimated") for n in out.notes)
    quick = rec.reconstruct(s.image, s.mask, None, options=ReconstructOptions(resolution=32, body_fit_steps=0))
    assert quick.posed.params == quick.posed.estimated


# ------------------------------------------------------------------ photos by default (issue 15)
def _as_photo(sample):
    """The sample's framed view as a uint8 (H, W, 3) picture with no mask: the automatic segmentation's input."""
    return (sample.image.permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)


def _half_body(rgb):
    """A stand-in MediaPipe detection with the knees and feet beyond the picture's bottom edge."""
    from refu.inputs.photo import BODY_PARTS, LANDMARK_NAMES, PhotoPerson

    h, w = rgb.shape[:2]
    keypoints = np.tile([w / 2, h / 2], (33, 1))
    for part, names in BODY_PARTS:
        if part in ("knees", "feet"):
            keypoints[[LANDMARK_NAMES.index(n) for n in names], 1] = 1.5 * h
    mask = np.zeros((h, w), np.float32)
    mask[4:-4, w // 3:2 * w // 3] = 1.0
    return PhotoPerson(mask=mask, keypoints=keypoints, visibility=np.full(33, 0.9), world_landmarks=np.zeros((33, 3)),
                       crop=None, note="found on the full image")


def test_an_image_with_nobody_is_a_reconstruction_error_the_viewer_shows_as_it_is(checkpoints, monkeypatch):
    import refu.inputs.mask
    from refu.inputs.image import InputError
    from refu_viewer.jobs import describe_error

    monkeypatch.setattr(refu.inputs.mask, "mediapipe_available", lambda: True)
    monkeypatch.setattr(refu.inputs.mask, "detect_person", lambda rgb: None)
    rec = Reconstructor.from_checkpoint(checkpoints["initial"])
    with pytest.raises(ReconstructionError) as err:
        rec.reconstruct(_as_photo(checkpoints["sample"]), None, checkpoints["body"], options=OPTIONS)
    message = str(err.value)
    assert message.startswith("no person found in <array>: MediaPipe found nobody") and "--mask" in message
    assert "\n" not in message and isinstance(err.value.__cause__, InputError)
    assert describe_error(err.value) == message  # the viewer's "Reconstruction failed" notification, word for word
    given = rec.reconstruct(_as_photo(checkpoints["sample"]), checkpoints["sample"].mask[0].numpy() > 0.5,
                            checkpoints["body"], options=OPTIONS)  # with a mask MediaPipe is not asked
    assert given.inputs.mask_source == "array"


def test_a_partial_body_is_reconstructed_with_a_note(checkpoints, monkeypatch):
    import refu.inputs.mask

    monkeypatch.setattr(refu.inputs.mask, "mediapipe_available", lambda: True)
    monkeypatch.setattr(refu.inputs.mask, "detect_person", _half_body)
    rec = Reconstructor.from_checkpoint(checkpoints["initial"])
    out = rec.reconstruct(_as_photo(checkpoints["sample"]), None, checkpoints["body"], options=OPTIONS)
    partial = [n for n in out.notes if n.startswith("partial body:")]
    assert len(partial) == 1 and "knees or feet" in partial[0] and "initial" in out.meshes
    assert out.inputs.person is not None


def test_mediapipe_landmarks_start_a_body_without_an_estimator_or_fit_steps(checkpoints, monkeypatch):
    """The body stage asks for MediaPipe's keypoints whatever the fit steps; a checkpoint without a body
    estimator then still reconstructs from the 3D landmarks, and says what to do when there are none."""
    import types

    import refu.pipeline.reconstructor as module
    from refu.pipeline.body import posed_body

    rec = Reconstructor.from_checkpoint(checkpoints["full"])
    assert rec.estimator is None
    s = checkpoints["sample"]
    asked, used = [], []
    landmarks = types.SimpleNamespace(world=np.zeros((12, 3)))

    def fake_keypoints(inputs, *, enabled):
        asked.append(enabled)
        return (landmarks if asked[-1] else None), ()

    def fake_estimated(estimator, model, initial, inputs, *, steps, resolution, keypoints, settings):
        used.append((estimator, steps, keypoints))
        assert settings.start == "landmarks"  # ReconstructOptions' default start
        return posed_body(model.pose(checkpoints["body"]), resolution, params=checkpoints["body"])

    monkeypatch.setattr(module, "keypoints_for", fake_keypoints)
    monkeypatch.setattr(module, "estimated_body", fake_estimated)
    for steps in (0, 3):
        rec.pose(None, module.frame_inputs(s.image, s.mask, camera=rec.camera.with_resolution(rec.preset.image_size),
                                           background=(1.0, 1.0, 1.0)), ReconstructOptions(body_fit_steps=steps))
    assert asked == [True, True] and [(e, n, k) for e, n, k in used] == [(None, 0, landmarks), (None, 3, landmarks)]
    with pytest.raises(ReconstructionError, match="no 3D landmarks"):
        rec.pose(None, module.frame_inputs(s.image, s.mask, camera=rec.camera.with_resolution(rec.preset.image_size),
                                           background=(1.0, 1.0, 1.0)), ReconstructOptions(keypoints="off"))


def test_the_body_start_option_reaches_the_body_stage(checkpoints, monkeypatch):
    import refu.pipeline.reconstructor as reconstructor

    seen = []

    class Stop(Exception):
        pass

    def spy(*args, settings, **kw):
        seen.append(settings.start)
        raise Stop

    monkeypatch.setattr(reconstructor, "estimated_body", spy)
    rec = Reconstructor.from_checkpoint(checkpoints["full"])
    s = checkpoints["sample"]
    for start in ("landmarks", "lifter"):
        with pytest.raises(Stop):
            rec.reconstruct(s.image, s.mask, None, options=ReconstructOptions(resolution=32, body_start=start))
    assert seen == ["landmarks", "lifter"]
    assert ReconstructOptions().body_start == "landmarks"
    with pytest.raises(ValueError, match="body_start"):
        ReconstructOptions(body_start="guess")
