"""The real-photo path wired in: the body fit's keypoint term (shifted 2D keypoints pull the body, none keep the old
energy), MediaPipe landmarks -> keypoint targets, the segmentation choice of ``foreground_mask`` and the
pipeline options; and, with the photo extra installed, MediaPipe's mask and keypoints on a render over a photo."""

import importlib.util
import types

import numpy as np
import pytest
import torch

from refu.body.frames import fit_normalisation
from refu.body.sampling import sample_body
from refu.cameras import Camera
from refu.data.mesh import TexturedMesh
from refu.data.render import MeshRenderer
from refu.inputs.body_fit import (BodyFitSettings, BodyFitWeights, KeypointTargets, VolumeOccupancy, keypoint_regressor,
                                  optimise_body)
from refu.inputs.image import InputError, from_array
from refu.inputs.mask import foreground_mask
from refu.inputs.photo import CORRESPONDENCES, LANDMARK_NAMES, PhotoPerson, keypoint_targets
from refu.pipeline import ReconstructOptions

HAVE_MEDIAPIPE = importlib.util.find_spec("mediapipe") is not None


pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def scene(anny_body):
    """A true body in the box, its 128^2 silhouette and blurred 64^3 inside, its projected keypoints."""
    _, params = sample_body(np.random.default_rng(3))
    truth = params.with_normalisation(fit_normalisation(anny_body.pose(params).vertices))
    posed = anny_body.pose(truth)
    camera = Camera(resolution=128)
    mesh = TexturedMesh(posed.vertices, anny_body.faces, vertex_colors=np.full(posed.vertices.shape, 0.5, np.float32))
    mask = torch.from_numpy(MeshRenderer(mesh).render(camera).mask.astype(np.float32))
    occupancy = VolumeOccupancy.from_mesh(posed.vertices, anny_body.faces, resolution=64)
    uv, _ = camera.project(torch.as_tensor(posed.keypoints, dtype=torch.float32))
    return types.SimpleNamespace(truth=truth, posed=posed, camera=camera, mask=mask, occupancy=occupancy,
                                 uv=uv.numpy().astype(np.float64), names=tuple(posed.keypoint_names))


def _targets(scene, shift=(0.0, 0.0)):
    names = scene.names[:17]
    return KeypointTargets(names=names, uv=scene.uv[:17] + np.asarray(shift), weight=np.ones(17))


def test_regressor_matches_the_body_models_keypoints(anny_body, scene):
    names, W = keypoint_regressor(anny_body)
    assert names == scene.names
    np.testing.assert_allclose((W.double() @ torch.from_numpy(scene.posed.vertices)).numpy(), scene.posed.keypoints,
                               atol=1e-4)


def test_shifted_keypoints_pull_the_body_and_none_keep_the_old_energy(anny_body, scene):
    common = dict(occupancy=scene.occupancy, mask=scene.mask, camera=scene.camera, steps=12,
                  settings=BodyFitSettings(occupancy_vertices=300, coverage_pixels=100),
                  weights=BodyFitWeights(keypoints=20.0))
    centre = lambda p: anny_body.pose(p).vertices.mean(0)  # noqa: E731
    plain = optimise_body(anny_body, scene.truth, **common)
    assert "keypoints" not in plain.losses[0] and "bones" not in plain.losses[0]
    silent = optimise_body(anny_body, scene.truth, keypoints=KeypointTargets(
        names=scene.names[:17], uv=scene.uv[:17], weight=np.zeros(17)), **common)
    assert silent.losses == plain.losses  # no positive weight: exactly the old fit
    exact = optimise_body(anny_body, scene.truth, keypoints=_targets(scene), **common)
    assert exact.losses[0]["keypoints"] < 1e-6
    shifted = optimise_body(anny_body, scene.truth, keypoints=_targets(scene, (0.06, 0.0)), **common)
    assert shifted.losses[0]["keypoints"] > 0.01
    assert shifted.losses[shifted.best_step]["keypoints"] < 0.8 * shifted.losses[0]["keypoints"]
    # +u is world +X for the yaw-0 camera: the body moved right, towards the detections; without them it stays.
    moved = centre(shifted.after)[0] - centre(scene.truth)[0]
    assert moved > 0.01 and moved > 3 * abs(centre(plain.after)[0] - centre(scene.truth)[0])


def test_bone_term_prefers_the_detected_limb_directions(anny_body, scene):
    world = scene.posed.keypoints[:17].copy()
    targets = KeypointTargets(names=scene.names[:17], uv=scene.uv[:17], weight=np.ones(17), world=world * 3.0 + 1.0)
    fit = optimise_body(anny_body, scene.truth, occupancy=scene.occupancy, mask=scene.mask, camera=scene.camera,
                        steps=0, keypoints=targets)
    assert fit.losses[0]["bones"] < 1e-6  # scale and origin do not matter, only directions
    flipped = world.copy()
    flipped[:, 2] *= -1.0  # limbs pointing the other way in depth
    flipped[:, 1] *= -1.0
    fit = optimise_body(anny_body, scene.truth, occupancy=scene.occupancy, mask=scene.mask, camera=scene.camera,
                        steps=0, keypoints=KeypointTargets(names=targets.names, uv=targets.uv, weight=targets.weight,
                                                           world=flipped))
    assert fit.losses[0]["bones"] > 0.2


def test_keypoint_targets_checks(anny_body, scene):
    with pytest.raises(ValueError, match="unique"):
        KeypointTargets(names=("nose", "nose"), uv=np.zeros((2, 2)), weight=np.ones(2))
    with pytest.raises(ValueError, match=r"uv must be \(2, 2\)"):
        KeypointTargets(names=("nose", "left_eye"), uv=np.zeros((3, 2)), weight=np.ones(2))
    with pytest.raises(ValueError, match=">= 0"):
        KeypointTargets(names=("nose",), uv=np.zeros((1, 2)), weight=-np.ones(1))
    with pytest.raises(ValueError, match="not keypoints of the body model"):
        optimise_body(anny_body, scene.truth, occupancy=scene.occupancy, mask=scene.mask, camera=scene.camera, steps=0,
                      keypoints=KeypointTargets(names=("left_pinky",), uv=np.zeros((1, 2)), weight=np.ones(1)))


def test_landmarks_become_targets_by_correspondence_and_visibility(anny_body):
    keypoints = np.stack([np.arange(33) * 2.0, np.arange(33) * 3.0], axis=1)
    visibility = np.full(33, 0.9)
    visibility[LANDMARK_NAMES.index("left_knee")] = 0.1
    person = PhotoPerson(mask=np.zeros((4, 4), np.float32), keypoints=keypoints, visibility=visibility,
                         world_landmarks=np.tile([1.0, 2.0, 3.0], (33, 1)), crop=None, note="found on the full image")
    targets = keypoint_targets(person, to_uv=lambda px: px / 100.0)
    assert set(targets.names) <= set(anny_body.keypoint_names) and len(targets.names) == len(CORRESPONDENCES)
    i = targets.names.index("left_big_toe")
    np.testing.assert_allclose(targets.uv[i], keypoints[LANDMARK_NAMES.index("left_foot_index")] / 100.0)
    assert targets.weight[targets.names.index("left_knee")] == 0.0  # below min_visibility
    assert targets.weight[targets.names.index("left_hip")] == pytest.approx(0.9)
    assert targets.weight[targets.names.index("nose")] == pytest.approx(0.45)  # face points count half
    np.testing.assert_allclose(targets.world[0], [1.0, -2.0, -3.0])
    assert keypoint_targets(person, to_uv=lambda px: px, world=False).world is None


def _person_on_white():
    image = np.ones((120, 80, 3), np.float32)
    image[10:110, 25:55] = (0.2, 0.3, 0.6)
    return from_array(np.round(image * 255).astype(np.uint8))


def _found_at_centre(rgb):
    """A stand-in for MediaPipe that finds a person (mask: the middle third of the columns) in any image."""
    h, w = rgb.shape[:2]
    mask = np.zeros((h, w), np.float32)
    mask[:, w // 3:2 * w // 3] = 0.9
    return PhotoPerson(mask=mask, keypoints=np.tile([w / 2, h / 2], (33, 1)), visibility=np.ones(33),
                       world_landmarks=np.zeros((33, 3)), crop=None, note="found on the full image")


def test_segmentation_choice_colour_and_auto_on_a_clean_backdrop(monkeypatch):
    import refu.inputs.mask

    colour = foreground_mask(_person_on_white(), segmentation="colour")
    assert colour.source == "segmentation:plain" and colour.person is None and not colour.mediapipe_tried
    monkeypatch.setattr(refu.inputs.mask, "mediapipe_available", lambda: True)
    monkeypatch.setattr(refu.inputs.mask, "detect_person", _found_at_centre)
    auto = foreground_mask(_person_on_white(), segmentation="auto")  # a clean backdrop keeps the colour model
    assert auto.source == "segmentation:plain" and np.array_equal(auto.mask, colour.mask)
    assert "clean plain backdrop" in auto.note and auto.person is not None and auto.mediapipe_tried
    forced = foreground_mask(_person_on_white(), segmentation="mediapipe")  # MediaPipe's mask, not the colour one
    assert forced.source == "segmentation:mediapipe" and forced.mask[:, 40].all() and not forced.mask[:, 10].any()
    with pytest.raises(ValueError, match="segmentation must be"):
        foreground_mask(_person_on_white(), segmentation="blobs")


@pytest.mark.skipif(HAVE_MEDIAPIPE, reason="mediapipe is installed here")
def test_mediapipe_segmentation_without_the_extra_says_how_to_install():
    with pytest.raises(InputError, match=r"pip install 'refu\[photo\]'"):
        foreground_mask(_person_on_white(), segmentation="mediapipe")


def test_reconstruct_options_check_the_photo_choices():
    assert ReconstructOptions().segmentation == "auto" and ReconstructOptions().keypoints == "auto"
    with pytest.raises(ValueError, match="segmentation"):
        ReconstructOptions(segmentation="grabcut")
    with pytest.raises(ValueError, match="keypoints"):
        ReconstructOptions(keypoints="on")


def test_mediapipe_mask_and_keypoints_on_a_render_over_a_photo(anny_body):
    pytest.importorskip("mediapipe", reason="the photo extra (mediapipe 0.10.14) is not installed")
    import cv2
    import skimage.data

    from refu.inputs.framing import pixels_to_uv
    from refu.inputs.mask import mask_iou

    from refu.data.synth.build import build_subject

    subject = build_subject(anny_body, 7, voxel_size=0.012)  # a clothed synthetic human, as in test_photo.py
    posed = anny_body.pose(subject.body)
    camera = Camera(resolution=256)
    view = MeshRenderer(subject.mesh).render(camera)
    photo = skimage.data.rocket()  # the centre square, as benchmarks/bench_photo.py composites it
    h, w = photo.shape[:2]
    side = min(h, w)
    crop = photo[(h - side) // 2:(h - side) // 2 + side, (w - side) // 2:(w - side) // 2 + side]
    bg = cv2.resize(crop, (256, 256), interpolation=cv2.INTER_AREA).astype(np.float32) / 255.0
    a = view.mask[..., None]
    found = foreground_mask(from_array(np.round((view.rgb * a + bg * (1 - a)) * 255).astype(np.uint8)),
                            segmentation="mediapipe")
    assert found.source == "segmentation:mediapipe" and found.person is not None
    assert mask_iou(found.mask, view.mask) > 0.75
    targets = keypoint_targets(found.person, to_uv=lambda px: pixels_to_uv(px, 256))
    uv, _ = camera.project(torch.as_tensor(posed.keypoints, dtype=torch.float32))
    shoulders = [targets.names.index(n) for n in ("left_shoulder", "right_shoulder", "left_hip", "right_hip")]
    truth_uv = uv.numpy()[[posed.keypoint_names.index(targets.names[i]) for i in shoulders]]
    assert np.abs(targets.uv[shoulders] - truth_uv).max() < 0.1  # ~13 px at 256^2, left and right not swapped
