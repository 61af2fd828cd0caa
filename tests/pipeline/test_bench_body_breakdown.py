"""The body benchmark's error breakdown (``benchmarks/bench_body_init.py`` ``error_breakdown``): a body that differs
from the truth only by a known depth shift, image-plane shift, scale, global rotation, pose or shape puts its
error in that column and leaves the others near zero."""

import importlib.util
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from refu.body.frames import Normalisation, fit_normalisation
from refu.body.sampling import sample_body
from refu.cameras import Camera

pytestmark = pytest.mark.usefixtures("one_torch_thread")
BENCH = Path(__file__).resolve().parents[2] / "benchmarks" / "bench_body_init.py"


@pytest.fixture(scope="module")
def bench():
    spec = importlib.util.spec_from_file_location("bench_body_init", BENCH)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def truth(anny_body):
    _, params = sample_body(np.random.default_rng(3), pose_names=("walking_l",))
    return params.with_normalisation(fit_normalisation(anny_body.pose(params).vertices))


def _moved(params, offset=(0.0, 0.0, 0.0), scale=1.0):
    n = params.normalisation
    return params.with_normalisation(Normalisation(scale=n.scale * scale, translation=tuple(
        np.asarray(n.translation) * scale + np.asarray(offset))))


def test_translation_splits_into_depth_and_image_plane(bench, anny_body, truth):
    camera, cm = Camera(), 100.0
    depth = bench.error_breakdown(anny_body, _moved(truth, (0.0, 0.0, 0.1)), truth, camera, cm)
    assert depth["v2v"] == pytest.approx(10.0, abs=1e-6) and depth["depth"] == pytest.approx(10.0, abs=1e-6)
    assert depth["plane"] < 1e-6 and depth["no_t"] < 1e-6 and depth["pa"] < 1e-4
    side = bench.error_breakdown(anny_body, _moved(truth, (0.03, 0.04, 0.0)), truth, camera.with_yaw(90.0), cm)
    # Seen from +X (yaw 90), a shift along X is depth and the one along Y is in the image plane.
    assert side["depth"] == pytest.approx(3.0, abs=1e-6) and side["plane"] == pytest.approx(4.0, abs=1e-6)


def test_scale_rotation_pose_and_shape_land_in_their_columns(bench, anny_body, truth):
    camera, cm = Camera(), 100.0
    scaled = bench.error_breakdown(anny_body, _moved(truth, scale=1.1), truth, camera, cm)
    assert scaled["height_pct"] == pytest.approx(110.0, rel=1e-6)
    assert scaled["no_t"] > 1.0 and scaled["no_ts"] < 1e-4 and scaled["pa"] < 1e-4

    turn = Rotation.from_euler("y", 20, degrees=True) * Rotation.from_rotvec(truth.global_rotation)
    turned = bench.error_breakdown(anny_body, replace(truth, global_rotation=tuple(turn.as_rotvec())), truth,
                                   camera, cm)
    assert turned["rot_deg"] == pytest.approx(20.0, abs=1e-6)
    assert turned["no_ts"] > 1.0 and turned["pa"] < 1e-4 and turned["pa_pose"] < 1e-4

    pose = dict(truth.pose, **{"upperarm01.L": (0.0, -1.2, 0.0), "upperleg01.R": (-0.8, 0.0, 0.0)})
    posed = bench.error_breakdown(anny_body, replace(truth, pose=pose), truth, camera, cm)
    assert posed["pa"] > 1.0 and posed["pa_pose"] > 1.0 and posed["pa_shape"] < 1e-4 and posed["phen"] == 0.0

    shape = dict(truth.shape, weight=0.95, proportions=0.1)
    shaped = bench.error_breakdown(anny_body, replace(truth, shape=shape), truth, camera, cm)
    assert shaped["pa_shape"] > 0.3 and shaped["pa_pose"] < 1e-4
    assert shaped["phen"] == pytest.approx(max(abs(0.95 - truth.shape["weight"]), abs(0.1 - truth.shape["proportions"])))


def test_similarity_recovers_a_known_transform(bench):
    rng = np.random.default_rng(0)
    T = rng.normal(size=(200, 3))
    R = Rotation.from_euler("xyz", [10, -30, 50], degrees=True).as_matrix()
    P = (T @ R) / 1.5 + np.array([1.0, 2.0, 3.0])  # T = 1.5 R (P - t)
    s, R_fit, left = bench.similarity(P, T)
    assert s == pytest.approx(1.5) and np.allclose(R_fit, R) and left < 1e-9


def test_the_oracle_start_is_close_on_exact_keypoints_and_ignores_the_fit(bench, anny_body, truth):
    camera = Camera()
    exact = bench.oracle_start_pa(anny_body, truth, camera, 100.0)
    assert 0.0 <= exact < 4.0  # cm: the landmark start's method on the truth's own keypoints
    # It is built from the truth alone, so it is the same whatever body was fitted.
    moved = bench.error_breakdown(anny_body, _moved(truth, (0.0, 0.0, 0.2)), truth, camera, 100.0)
    assert moved["oracle_pa"] == pytest.approx(exact)
