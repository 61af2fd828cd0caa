"""benchmarks/bench_real_multiview.py: the Qualisys calibration's reading, the triangulated reference (with a camera
whose left and right are swapped), the camera frame turned to the person, and the scores."""

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "benchmarks"))  # the benchmarks are scripts
from bench_real_multiview import (SWAP, CalibratedCamera, centred_frame, facing, limb_errors, pa_mpjpe,  # noqa: E402
                                  read_calibration, reference)

CALIB = """<?xml version='1.0' encoding='ASCII'?>
<calibration><cameras>
<camera serial="cam01"><transform r11="1" r12="0" r13="0" r21="0" r22="0" r23="1" r31="0" r32="-1" r33="0"
 x="0" y="-3000" z="1000"/>
<intrinsic centerPointU="34560" centerPointV="61440" focalLengthU="107520" focalLengthV="107520"/></camera>
</cameras></calibration>"""


def _ring(n=4, radius=3000.0, height=1500.0):
    """``n`` cameras on a circle around the origin, looking at (0, 0, 900) mm, z up (as the lab's world)."""
    cams = {}
    for i in range(n):
        a = 2 * np.pi * i / n
        C = np.array([radius * np.cos(a), radius * np.sin(a), height])
        z = np.array([0.0, 0.0, 900.0]) - C
        z /= np.linalg.norm(z)
        x = np.cross(z, [0.0, 0.0, 1.0])
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
        K = np.array([[1680.0, 0.0, 540.0], [0.0, 1680.0, 960.0], [0.0, 0.0, 1.0]])
        cams[f"cam0{i + 1}"] = CalibratedCamera(f"cam0{i + 1}", np.stack([x, y, z]), C, K)
    return cams


def test_the_calibration_is_read_in_its_sub_pixel_units_and_its_rotation_convention():
    cam = read_calibration(CALIB)["cam01"]
    assert cam.K[0, 0] == pytest.approx(1680.0) and cam.K[:2, 2] == pytest.approx([540.0, 960.0])
    # The file's R rows (1,0,0), (0,0,1), (0,-1,0), flipped by diag(1,-1,-1): a camera at y = -3 m looking along +y.
    assert np.allclose(cam.M[2], [0.0, 1.0, 0.0]) and np.allclose(cam.M[1], [0.0, 0.0, -1.0])
    uv = cam.project(np.array([[0.0, 0.0, 1000.0], [0.0, 0.0, 1300.0]]))
    assert uv[0] == pytest.approx([540.0, 960.0])
    assert uv[1, 1] < 960.0  # higher in the world, higher in the picture


def test_the_reference_triangulates_and_undoes_a_camera_that_swapped_the_sides():
    rng = np.random.default_rng(0)
    cams = _ring()
    X = rng.uniform([-300, -300, 0], [300, 300, 1800], size=(33, 3))
    found = {}
    for name, cam in cams.items():
        lm = np.concatenate([cam.project(X) + rng.normal(0, 1.0, (33, 2)), np.ones((33, 1))], axis=1)
        found[name] = lm[SWAP] if name == "cam03" else lm  # this one calls the left side right
    ref, residual = reference(cams, found)
    assert residual < 3.0
    assert np.abs(ref - X).max() < 15.0  # mm


def test_the_centred_frame_looks_at_the_person_with_the_camera_up():
    cam = _ring()["cam01"]
    target = np.array([200.0, 100.0, 900.0])
    R = centred_frame(cam, target)
    assert np.allclose(R @ R.T, np.eye(3), atol=1e-9)
    towards = R @ (cam.C - target)
    assert towards[:2] == pytest.approx([0.0, 0.0], abs=1e-6) and towards[2] > 0  # +z: towards the camera
    assert (R @ np.array([0.0, 0.0, 1.0]))[1] > 0.9  # the world's up is up


def test_scores_are_zero_for_the_truth_and_see_a_bent_arm_and_a_turned_torso():
    rng = np.random.default_rng(1)
    names = ("left_shoulder", "right_shoulder", "left_elbow", "right_elbow", "left_wrist", "right_wrist",
             "left_hip", "right_hip", "left_knee", "right_knee", "left_ankle", "right_ankle")
    truth = dict(zip(names, rng.normal(size=(12, 3))))
    truth.update(left_shoulder=np.array([0.2, 0.5, 0.0]), right_shoulder=np.array([-0.2, 0.5, 0.0]),
                 left_hip=np.array([0.1, 0.0, 0.0]), right_hip=np.array([-0.1, 0.0, 0.0]))
    assert limb_errors(truth, truth) == pytest.approx(np.zeros(8), abs=1e-5)
    assert facing(truth) == pytest.approx(0.0, abs=1e-6)
    P = np.array([truth[n] for n in names])
    assert pa_mpjpe(2.0 * P + 5.0, P) == pytest.approx(0.0, abs=1e-9)
    bent = dict(truth, left_wrist=truth["left_elbow"] + (truth["left_elbow"] - truth["left_shoulder"]))
    assert limb_errors(bent, truth)[1] > 1.0 and limb_errors(bent, truth)[[0, 2, 3]] == pytest.approx(0, abs=1e-5)
    turn = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])  # 90 degrees about +y
    assert abs(facing({n: turn @ p for n, p in truth.items()})) == pytest.approx(90.0)
