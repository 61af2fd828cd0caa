"""The landmark start of the body (``refu.inputs.landmark_init``): landmarks made from a posed Anny body at known
yaws and pitches give back its facing and its limb directions; a face turned towards the camera never gets a body
facing away, even when the detector swapped the sides; the body stage starts from the landmarks when they are there
and from the estimator when MediaPipe is absent (``refu.pipeline.body.estimated_body``)."""

import importlib.util
import types
from dataclasses import replace

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from refu.body.frames import fit_normalisation
from refu.body.sampling import sample_body
from refu.cameras import Camera
from refu.inputs.body_fit import KeypointTargets
from refu.inputs.landmark_init import (LIMBS, face_towards_camera, facing_camera, landmark_body, landmark_pose,
                                       limbs_in_image, rest_keypoints, swap_sides)
from refu.inputs.photo import CORRESPONDENCES

pytestmark = pytest.mark.usefixtures("one_torch_thread")
NAMES = tuple(theirs for _, theirs, _ in CORRESPONDENCES)


def _yaw(R: np.ndarray) -> float:
    return float(np.degrees(np.arctan2(R[0, 2], R[2, 2])))


def _wrapped(a: float, b: float) -> float:
    return abs((a - b + 180.0) % 360.0 - 180.0)


def _landmarks(anny_body, camera, *, yaw, pitch=0.0, pose="walking_l", seed=4, face=True, noise=0.0):
    """The truth and MediaPipe-like targets of an Anny body turned by ``yaw`` (and tilted by ``pitch`` about X):
    2D keypoints projected by ``camera``, 3D ones hip-centred in metres in the axes of a yaw-0 camera (what
    ``keypoint_targets`` gives), the face's weights zero unless ``face``."""
    _, params = sample_body(np.random.default_rng(seed), pose_names=(pose,))
    R = Rotation.from_euler("YX", [yaw, pitch], degrees=True)
    params = replace(params, global_rotation=tuple(R.as_rotvec()))
    truth = params.with_normalisation(fit_normalisation(anny_body.pose(params).vertices))
    mesh = anny_body.pose(truth)
    K = mesh.keypoints[[mesh.keypoint_names.index(n) for n in NAMES]]
    uv = camera.project(torch.as_tensor(K))[0].numpy()
    weight = np.array([w for _, _, w in CORRESPONDENCES])
    if not face:
        weight[:5] = 0.0
    hips = 0.5 * (K[NAMES.index("left_hip")] + K[NAMES.index("right_hip")])
    world = (K - hips) / truth.normalisation.scale
    # What the world box is to a camera at another yaw: its R_world_cam turns the camera's axes into the world.
    to_cam = np.diag([1.0, -1.0, -1.0]) @ np.asarray(camera.R_world_cam).T
    world = world @ to_cam.T + noise * np.random.default_rng(seed).normal(size=world.shape)
    targets = KeypointTargets(names=NAMES, uv=uv, weight=weight, world=world, source="synthetic")
    return types.SimpleNamespace(truth=truth, mesh=mesh, targets=targets, yaw=_yaw(R.as_matrix()))


def _limb_angles(world: np.ndarray, truth: np.ndarray) -> dict[str, float]:
    out = {}
    for bone, _, head, tail in LIMBS:
        a = world[NAMES.index(tail)] - world[NAMES.index(head)]
        b = truth[NAMES.index(tail)] - truth[NAMES.index(head)]
        out[bone] = float(np.degrees(np.arccos(np.clip(a @ b / np.linalg.norm(a) / np.linalg.norm(b), -1, 1))))
    return out


@pytest.mark.parametrize("yaw", [0, 60, 180])
def test_limbs_in_image_take_their_image_plane_direction_from_the_2d_keypoints(anny_body, yaw):
    camera = Camera(resolution=256)
    scene = _landmarks(anny_body, camera, yaw=yaw, pose="arms_forward")
    exact = scene.targets.world
    # Spoil the 3D the way a detector does in the image plane: every limb's end swung by 25 degrees about the
    # camera's axis, its elevation and length kept.
    spoilt = exact.copy()
    c, s = np.cos(np.radians(25.0)), np.sin(np.radians(25.0))
    turn = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    for _, _, head, tail in LIMBS:
        h, t = NAMES.index(head), NAMES.index(tail)
        spoilt[t] = spoilt[h] + turn @ (exact[t] - exact[h])
    before = _limb_angles(spoilt, exact)
    fixed = limbs_in_image(replace(scene.targets, world=spoilt))
    after = _limb_angles(fixed.world, exact)
    assert min(before.values()) > 5.0
    # Back within a few degrees (the perspective camera bends image directions a little).
    assert max(after.values()) < 4.0, after
    # Lengths kept; torso and head rows untouched; the 2D keypoints are not changed.
    for _, _, head, tail in LIMBS:
        h, t = NAMES.index(head), NAMES.index(tail)
        assert np.linalg.norm(fixed.world[t] - fixed.world[h]) == pytest.approx(np.linalg.norm(spoilt[t] - spoilt[h]))
    for n in ("nose", "left_ear", "left_shoulder", "right_shoulder", "left_hip", "right_hip"):
        assert np.array_equal(fixed.world[NAMES.index(n)], spoilt[NAMES.index(n)])
    assert np.array_equal(fixed.uv, scene.targets.uv)
    # The feet travel with their ankles.
    heel, ankle = NAMES.index("left_heel"), NAMES.index("left_ankle")
    assert np.allclose(fixed.world[heel] - fixed.world[ankle], spoilt[heel] - spoilt[ankle])


def test_limbs_in_image_keep_a_limb_that_points_at_the_camera(anny_body):
    camera = Camera(resolution=256)
    scene = _landmarks(anny_body, camera, yaw=0, pose="arms_forward")
    world = scene.targets.world.copy()
    e, w = NAMES.index("left_elbow"), NAMES.index("left_wrist")
    uv = scene.targets.uv.copy()
    uv[w] = uv[e]  # the forearm is foreshortened to nothing in the image
    world[w] = world[e] + np.array([0.0, 0.0, 0.25])
    fixed = limbs_in_image(replace(scene.targets, uv=uv, world=world))
    assert np.allclose(fixed.world[w] - fixed.world[e], world[w] - world[e])
    assert limbs_in_image(replace(scene.targets, world=None)).world is None


@pytest.mark.parametrize("yaw,pitch", [(0, 0), (90, 0), (180, 0), (270, 0), (30, 15), (200, -10)])
def test_facing_and_limbs_are_recovered_at_known_yaws(anny_body, yaw, pitch):
    camera = Camera(resolution=256)
    scene = _landmarks(anny_body, camera, yaw=yaw, pitch=pitch, face=abs((yaw + 180) % 360 - 180) < 90)
    params, found = landmark_body(anny_body, scene.targets, camera, shape=scene.truth.shape)
    assert not found.swapped
    assert _wrapped(found.facing_deg, scene.yaw) < 3.0
    R = Rotation.from_rotvec(params.global_rotation).as_matrix()
    R_true = Rotation.from_rotvec(scene.truth.global_rotation).as_matrix()
    assert np.degrees(np.arccos(np.clip((np.trace(R.T @ R_true) - 1) / 2, -1, 1))) < 5.0  # pitch too
    # Each limb of the started body points where its landmarks do.
    mesh = anny_body.pose(params)
    k, t = ({n: m.keypoints[m.keypoint_names.index(n)] for n in NAMES} for m in (mesh, scene.mesh))
    for bone, _, head, tail in LIMBS:
        a, b = k[tail] - k[head], t[tail] - t[head]
        angle = np.degrees(np.arccos(np.clip(a @ b / np.linalg.norm(a) / np.linalg.norm(b), -1, 1)))
        assert angle < 6.0, (bone, angle)
    # Placed on the 2D keypoints: the whole body lands within 2.5 cm of the truth on average.
    error_cm = (np.linalg.norm(mesh.vertices - scene.mesh.vertices, axis=1).mean()
                * scene.truth.normalisation.cm_per_unit)
    assert error_cm < 2.5


def test_bone_rotations_reproduce_crossed_arms(anny_body):
    """Arms crossed in front (issue 15: the old fit made one stick out sideways): the limb rotations alone, on the
    true shape, point every limb of the body where its landmarks do."""
    camera = Camera(resolution=256)
    scene = _landmarks(anny_body, camera, yaw=40, pose="arms_crossed", seed=9)
    rest = rest_keypoints(anny_body, scene.truth.shape)
    found = landmark_pose(scene.targets, rest, camera)
    mesh = anny_body.pose(replace(scene.truth, pose=found.pose, global_rotation=tuple(
        Rotation.from_matrix(found.global_rotation).as_rotvec())))
    seen = scene.targets.world  # in the world's axes already for the yaw-0 camera
    for bone, _, head, tail in LIMBS:
        a = mesh.keypoints[mesh.keypoint_names.index(tail)] - mesh.keypoints[mesh.keypoint_names.index(head)]
        b = seen[NAMES.index(tail)] - seen[NAMES.index(head)]
        assert np.degrees(np.arccos(np.clip(a @ b / np.linalg.norm(a) / np.linalg.norm(b), -1, 1))) < 6.0, bone


def test_a_face_seen_from_the_front_never_gets_a_body_facing_away(anny_body):
    camera = Camera(resolution=256)
    scene = _landmarks(anny_body, camera, yaw=10)
    assert face_towards_camera(scene.targets, camera)
    # The detector swapped the person's sides: its torso now faces away, the face still towards the camera.
    swapped = swap_sides(scene.targets)
    assert face_towards_camera(swapped, camera)
    params, found = landmark_body(anny_body, swapped, camera)
    assert found.swapped and found.face_visible and _wrapped(found.facing_deg, scene.yaw) < 3.0
    assert found.targets.names == scene.targets.names  # swapped back, 2D keypoints included
    # Seen from behind (nose hidden, or behind the ears), nothing is forced.
    back = _landmarks(anny_body, camera, yaw=180)
    assert not face_towards_camera(back.targets, camera)
    assert not face_towards_camera(_landmarks(anny_body, camera, yaw=0, face=False).targets, camera)
    assert _wrapped(landmark_body(anny_body, back.targets, camera)[1].facing_deg, 180.0) < 3.0
    # Any rotation is turned back to at most 90 degrees, the least it can be, about +Y only.
    for yaw in (100.0, -150.0, 180.0, 60.0):
        R = Rotation.from_euler("YX", [yaw, 12.0], degrees=True).as_matrix()
        turned = facing_camera(R, camera)
        assert _wrapped(_yaw(turned), 0.0) <= 90.0 + 1e-6
        assert _wrapped(_yaw(turned), yaw) == pytest.approx(max(0.0, _wrapped(yaw, 0.0) - 90.0), abs=1e-6)
        np.testing.assert_allclose((turned @ R.T)[1], [0.0, 1.0, 0.0], atol=1e-9)


def test_a_side_view_with_a_profile_is_not_mirrored(anny_body):
    """Profiles (nose seen) just either side of 90 degrees keep their sides: swapping them would mirror the body."""
    camera = Camera(resolution=256)
    for yaw in (80.0, 95.0, -85.0):
        scene = _landmarks(anny_body, camera, yaw=yaw)
        _, found = landmark_body(anny_body, scene.targets, camera)
        assert not found.swapped and _wrapped(found.facing_deg, yaw) < 3.0


def test_no_torso_no_start(anny_body):
    camera = Camera(resolution=256)
    scene = _landmarks(anny_body, camera, yaw=0)
    assert landmark_body(anny_body, replace(scene.targets, world=None), camera) is None
    weight = scene.targets.weight.copy()
    weight[NAMES.index("left_hip")] = 0.0
    assert landmark_body(anny_body, replace(scene.targets, weight=weight), camera, unseen=False) is None
    assert landmark_body(anny_body, replace(scene.targets, weight=weight), camera) is not None  # unseen used


@pytest.fixture(scope="module")
def stage(anny_body):
    """A test-preset initial field and estimator, and a framed render of a body with its landmarks."""
    from refu.configs import preset
    from refu.data.mesh import TexturedMesh
    from refu.data.render import MeshRenderer
    from refu.fields import ImplicitField
    from refu.inputs.body_estimator import BodyEstimator, BodyEstimatorConfig
    from refu.pipeline.stages import frame_inputs

    torch.manual_seed(0)
    p = preset("test")
    camera = replace(p.camera, resolution=p.image_size)
    scene = _landmarks(anny_body, camera, yaw=20)
    mesh = TexturedMesh(scene.mesh.vertices, anny_body.faces,
                        vertex_colors=np.full(scene.mesh.vertices.shape, 0.6, np.float32))
    view = MeshRenderer(mesh).render(camera)
    image = torch.from_numpy(np.ascontiguousarray(view.rgb.transpose(2, 0, 1), dtype=np.float32))
    inputs = frame_inputs(image, torch.from_numpy(view.mask.astype(np.float32)), camera=camera,
                          background=(1.0, 1.0, 1.0))
    field = ImplicitField(p.field_config("initial")).eval().requires_grad_(False)
    estimator = BodyEstimator(BodyEstimatorConfig.test()).eval()
    return types.SimpleNamespace(scene=scene, inputs=inputs, field=field, estimator=estimator, preset=p)


def test_the_body_stage_starts_from_landmarks_or_from_the_estimator(anny_body, stage):
    from refu.pipeline.body import BodyStageSettings, estimated_body

    common = dict(steps=3, resolution=stage.preset.body_resolution,
                  settings=BodyStageSettings(landmark_steps=2))
    from_landmarks = estimated_body(stage.estimator, anny_body, stage.field, stage.inputs,
                                    keypoints=stage.scene.targets, **common)
    assert "MediaPipe's 3D landmarks" in from_landmarks.notes[0] and "2 steps" in from_landmarks.notes[0]
    assert _wrapped(_yaw(Rotation.from_rotvec(from_landmarks.params.global_rotation).as_matrix()), 20.0) < 15.0
    # MediaPipe absent: no keypoints for the fit, and the estimator's sectors start it, as before.
    import refu.inputs.photo as photo
    from refu.pipeline.body import keypoints_for

    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(photo, "mediapipe_available", lambda: False)
        keypoints, notes = keypoints_for(stage.inputs, enabled=True)
    assert keypoints is None and notes == ()
    from_estimator = estimated_body(stage.estimator, anny_body, stage.field, stage.inputs, keypoints=keypoints,
                                    **common)
    assert from_estimator.notes[0].startswith("body: estimated (") and "3 steps" in from_estimator.notes[0]
    assert from_estimator.params is not None and from_estimator.volume.shape[1:] == (stage.preset.body_resolution,) * 3
    # Keypoints without 3D landmarks start from the estimator too.
    flat = estimated_body(stage.estimator, anny_body, stage.field, stage.inputs,
                          keypoints=replace(stage.scene.targets, world=None), **common)
    assert flat.notes[0].startswith("body: estimated (")


def test_a_front_fit_is_turned_back_to_the_camera(anny_body, stage, monkeypatch):
    """Whatever the fit does, a face towards the camera ends with a body facing at most 90 degrees away; the fit runs
    on one torch thread and the caller's thread count is restored."""
    import refu.inputs.body_fit as body_fit
    from refu.pipeline.body import estimated_body

    real = body_fit.optimise_body
    threads_seen = []

    def turned_away(model, initial, **kwargs):
        threads_seen.append(torch.get_num_threads())
        fit = real(model, initial, **kwargs)
        away = Rotation.from_euler("Y", 170, degrees=True) * Rotation.from_rotvec(fit.after.global_rotation)
        return replace(fit, after=replace(fit.after, global_rotation=tuple(away.as_rotvec())))

    monkeypatch.setattr(body_fit, "optimise_body", turned_away)
    torch.set_num_threads(2)  # the fixture restores the count after the test
    posed = estimated_body(stage.estimator, anny_body, stage.field, stage.inputs, keypoints=stage.scene.targets,
                           steps=1, resolution=stage.preset.body_resolution)
    assert _wrapped(_yaw(Rotation.from_rotvec(posed.params.global_rotation).as_matrix()), 0.0) <= 90.0 + 1e-6
    assert "turned back" in posed.notes[0]
    # The fit ran on one torch thread (BodyStageSettings.threads) and the caller's count came back.
    assert threads_seen == [1] and torch.get_num_threads() == 2


@pytest.mark.skipif(importlib.util.find_spec("mediapipe") is None, reason="needs the photo extra (mediapipe)")
@pytest.mark.parametrize("sample", ["heldout-subject_00000", "heldout-subject_00001", "heldout-subject_00002"])
def test_mediapipe_world_axes_on_renders_of_known_bodies(anny_body, sample):
    """MediaPipe itself on the bundled held-out renders (their true bodies known): the axes of its world landmarks
    as ``PhotoPerson.world_landmarks_ours`` reads them give the true facing within 20 degrees, towards the camera."""
    from pathlib import Path

    import imageio.v3 as iio

    from refu.body.model import BodyParams
    from refu.inputs.framing import pixels_to_uv
    from refu.inputs.photo import detect_person, keypoint_targets

    folder = Path(__file__).resolve().parents[2] / "assets" / "samples" / sample
    image = iio.imread(folder / "image.png")[..., :3]
    truth = BodyParams.load(folder / "body.json")
    camera = Camera(resolution=image.shape[0])
    person = detect_person(image)
    assert person is not None
    targets = keypoint_targets(person, to_uv=lambda px: pixels_to_uv(px, image.shape[0]))
    _, found = landmark_body(anny_body, targets, camera)
    true_facing = _yaw(Rotation.from_rotvec(truth.global_rotation).as_matrix())
    assert found.face_visible and not found.swapped
    assert _wrapped(found.facing_deg, true_facing) < 20.0


def test_a_person_seen_from_behind_starts_from_an_estimator_sector_that_agrees(anny_body, stage):
    """No face towards the camera: with ``away="estimator"`` the estimator's sectors facing within 90 degrees of
    MediaPipe's facing start the fit (the landmarks when none does); by default (``away="landmarks"``) the
    landmarks do."""
    from refu.pipeline.body import BodyStageSettings, estimated_body

    camera = stage.inputs.camera
    back = _landmarks(anny_body, camera, yaw=180, face=False)
    common = dict(steps=1, resolution=stage.preset.body_resolution, keypoints=back.targets)
    posed = estimated_body(stage.estimator, anny_body, stage.field, stage.inputs,
                           settings=BodyStageSettings(away="estimator"), **common)
    if "agreeing with MediaPipe's facing" in posed.notes[0]:
        assert _wrapped(_yaw(Rotation.from_rotvec(posed.estimated.global_rotation).as_matrix()), 180.0) <= 90.0
    else:
        assert "MediaPipe's 3D landmarks" in posed.notes[0]
    kept = estimated_body(stage.estimator, anny_body, stage.field, stage.inputs, **common)  # the default
    assert BodyStageSettings().away == "landmarks" and "MediaPipe's 3D landmarks" in kept.notes[0]
    with pytest.raises(ValueError, match="away"):
        BodyStageSettings(away="never")


def test_a_lifter_start_replaces_the_3d_landmarks(anny_body, stage):
    """``landmark_body(lifter=...)`` starts from the lifted 3D landmarks (a lifter without residual: the same start),
    and the body stage's ``start="lifter"`` uses the tracked lifter (``refu.body.pose_lifter``)."""
    from refu.body.pose_lifter import PoseLifter, default_lifter
    from refu.pipeline.body import BodyStageSettings, estimated_body

    camera = Camera(resolution=256)
    scene = _landmarks(anny_body, camera, yaw=30)
    zero = PoseLifter(layers=((np.zeros((126, 63)), np.zeros(63)),), mean=np.zeros(126), std=np.ones(126))
    plain, _ = landmark_body(anny_body, scene.targets, camera)
    same, found = landmark_body(anny_body, scene.targets, camera, lifter=zero)
    assert np.allclose(same.global_rotation, plain.global_rotation, atol=1e-6) and "lifted" in found.targets.source
    for bone in plain.pose:
        assert np.allclose(same.pose[bone], plain.pose[bone], atol=1e-6)
    lifted, _ = landmark_body(anny_body, scene.targets, camera, lifter=default_lifter())
    assert any(not np.allclose(lifted.pose[b], plain.pose[b], atol=1e-3) for b in plain.pose)
    posed = estimated_body(stage.estimator, anny_body, stage.field, stage.inputs, keypoints=stage.scene.targets,
                           steps=2, resolution=stage.preset.body_resolution,
                           settings=BodyStageSettings(start="lifter", landmark_steps=2))
    assert "lifted by refu.body.pose_lifter" in posed.notes[0]
    # No face seen: lifted only with lift_away (the landmark start: the estimator's sectors disagree or are absent).
    faceless = replace(stage.scene.targets, weight=np.where(np.arange(len(NAMES)) < 5, 0.0, stage.scene.targets.weight))
    for lift_away in (True, False):
        settings = BodyStageSettings(start="lifter", landmark_steps=0, lift_away=lift_away, away="landmarks")
        posed = estimated_body(None, anny_body, stage.field, stage.inputs, keypoints=faceless, steps=0,
                               resolution=stage.preset.body_resolution, settings=settings)
        assert ("lifted" in posed.notes[0]) == lift_away, posed.notes[0]
