"""The pose lifter (``refu.body.pose_lifter``): its frames (torso yaw, mirror images) are exact, the ridge and MLP fits
learn a known residual, a lifter that predicts no residual gives MediaPipe's 3D back (and the landmark start
unchanged), the file round-trips, and the tracked lifter loads and lifts a view."""

from dataclasses import replace

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from refu.body.pose_lifter import (MIRROR, NAMES, MLPSettings, PoseLifter, default_lifter, features, fit_lifter,
                                   fit_mlp_lifter, limb_angle_error, mirrored, torso_yaw)
from refu.inputs.body_fit import KeypointTargets

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _view(seed: int = 0, yaw: float = 40.0):
    """A person-like set of 21 keypoints (the Anny rest keypoints' rough layout, noise added) turned by ``yaw``."""
    rng = np.random.default_rng(seed)
    base = {"nose": (0, 0.65, 0.1), "left_eye": (0.03, 0.68, 0.08), "right_eye": (-0.03, 0.68, 0.08),
            "left_ear": (0.07, 0.66, 0), "right_ear": (-0.07, 0.66, 0), "left_shoulder": (0.18, 0.5, 0),
            "right_shoulder": (-0.18, 0.5, 0), "left_elbow": (0.3, 0.25, 0), "right_elbow": (-0.3, 0.25, 0),
            "left_wrist": (0.35, 0.0, 0.05), "right_wrist": (-0.35, 0.0, 0.05), "left_hip": (0.1, 0, 0),
            "right_hip": (-0.1, 0, 0), "left_knee": (0.1, -0.45, 0.02), "right_knee": (-0.1, -0.45, 0.02),
            "left_ankle": (0.1, -0.85, 0), "right_ankle": (-0.1, -0.85, 0), "left_heel": (0.1, -0.9, -0.05),
            "right_heel": (-0.1, -0.9, -0.05), "left_big_toe": (0.1, -0.9, 0.12), "right_big_toe": (-0.1, -0.9, 0.12)}
    world = np.array([base[n] for n in NAMES]) + 0.03 * rng.normal(size=(21, 3))
    world = world @ Rotation.from_euler("Y", yaw, degrees=True).as_matrix().T
    uv = np.stack([world[:, 0], -world[:, 1]], axis=1) * 0.8
    return uv, rng.uniform(0.5, 1.0, size=21), world


def test_the_torso_yaw_frame_and_mirror_images_are_exact():
    uv, vis, world = _view(yaw=130.0)
    R = torso_yaw(world)
    left = (world[5] - world[6]) + (world[11] - world[12])
    turned = R @ left
    assert turned[0] > 0 and abs(turned[2]) < 1e-9 and np.allclose(R @ R.T, np.eye(3))
    # The features do not depend on the view's yaw (their 3D part is in the torso-yaw frame).
    assert np.allclose(features(uv, vis, world)[63:], features(uv, vis, _view(yaw=-70.0)[2])[63:])
    twice = mirrored(*mirrored(uv, vis, world, world))
    for a, b in zip(twice, (uv, vis, world, world)):
        assert np.allclose(a, b)
    assert NAMES[MIRROR[NAMES.index("left_knee")]] == "right_knee"


def test_the_fits_learn_a_known_depth_residual():
    rng = np.random.default_rng(1)
    X = np.stack([features(*_view(seed=s, yaw=rng.uniform(0, 360))) for s in range(300)])
    A = 0.05 * rng.normal(size=(126, 63))
    Y = (X[:, 63:] + np.tanh((X - X.mean(0)) / np.maximum(X.std(0), 1e-6)) @ A).reshape(-1, 21, 3)
    train, test = slice(0, 240), slice(240, None)
    base = limb_angle_error(X[test, 63:].reshape(-1, 21, 3), Y[test]).mean()
    ridge = limb_angle_error(fit_lifter(X[train], Y[train], ridge=1.0).predict(X[test]), Y[test]).mean()
    mlp = fit_mlp_lifter(X[train], Y[train], MLPSettings(hidden=64, epochs=60, dropout=0.0))
    assert ridge < 0.4 * base, (base, ridge)
    assert limb_angle_error(mlp.predict(X[test]), Y[test]).mean() < 0.6 * base


def _targets(seed: int = 2) -> KeypointTargets:
    uv, vis, world = _view(seed=seed, yaw=25.0)
    per = np.array([0.5] * 5 + [1.0] * 12 + [0.5] * 4)
    return KeypointTargets(names=NAMES, uv=uv, weight=vis * per, world=world + (0.3, 1.0, -2.0), source="test")


def test_a_lifter_without_residual_gives_mediapipe_back_and_files_round_trip(tmp_path):
    X = np.stack([features(*_view(seed=s)) for s in range(10)])
    zero = PoseLifter(layers=((np.zeros((126, 63)), np.zeros(63)),), mean=X.mean(0), std=np.maximum(X.std(0), 1e-6))
    targets = _targets()
    lifted = zero.lift(targets)
    assert np.allclose(lifted.world, targets.world) and "lifted" in lifted.source
    assert np.array_equal(lifted.uv, targets.uv) and np.array_equal(lifted.weight, targets.weight)
    rng = np.random.default_rng(3)
    some = replace(zero, layers=((rng.normal(size=(126, 16)), rng.normal(size=16)),
                                 (rng.normal(size=(16, 63)) * 0.01, np.zeros(63))))
    some.save(tmp_path / "l.npz")
    back = PoseLifter.load(tmp_path / "l.npz")
    assert np.allclose(back.predict(X), some.predict(X)) and not np.allclose(back.lift(targets).world, targets.world)
    np.savez(tmp_path / "other.npz", x=np.zeros(1))
    with pytest.raises(ValueError, match="refu.pose_lifter/1"):
        PoseLifter.load(tmp_path / "other.npz")
    with pytest.raises(ValueError, match="3D world landmarks"):
        zero.lift(replace(targets, world=None))


def test_the_tracked_lifter_loads_and_lifts():
    lifter = default_lifter()
    assert lifter.layers[0][0].shape[0] == 126 and lifter.layers[-1][0].shape[1] == 63
    lifted = lifter.lift(_targets())
    assert lifted.world.shape == (21, 3) and np.isfinite(lifted.world).all()
    # Its output stays a body: with MediaPipe's visibilities on renders (nearly all 1) the lifted limbs stay near
    # the input's, and odd visibilities (a photograph) do not throw them about (the features' std floor and clip).
    assert limb_angle_error(lifted.world[None], _targets().world[None]).mean() < 45.0
    seen = replace(_targets(), weight=np.array([0.5] * 5 + [1.0] * 12 + [0.5] * 4))
    assert limb_angle_error(lifter.lift(seen).world[None], seen.world[None]).mean() < 30.0


def test_the_body_stage_accepts_the_lifter_start():
    from refu.pipeline.body import BodyStageSettings

    assert BodyStageSettings(start="lifter").start == "lifter"
    with pytest.raises(ValueError, match="start must be"):
        BodyStageSettings(start="lifted")
