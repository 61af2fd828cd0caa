"""bench_body_init.py's depth oracles: MediaPipe's limbs with the truth's depth sign or elevation put in, rebuilt
from the torso outwards (a diagnosis of where the landmark start's pose error comes from, issue 15)."""

import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "benchmarks"))

NAMES = ("left_shoulder", "right_shoulder", "left_hip", "right_hip", "left_elbow", "right_elbow", "left_wrist",
         "right_wrist", "left_knee", "right_knee", "left_ankle", "right_ankle", "left_heel")


def _targets(world):
    from refu.inputs.body_fit import KeypointTargets

    return KeypointTargets(names=NAMES, uv=np.zeros((len(NAMES), 2)), weight=np.ones(len(NAMES)),
                           world=np.asarray(world, dtype=np.float64), source="test")


def _truth():
    rng = np.random.default_rng(0)
    return rng.normal(scale=0.3, size=(len(NAMES), 3))


def test_true_landmarks_are_left_as_they_are():
    from bench_body_init import limbs_with_true_depth

    truth = _truth()
    for mode in ("sign", "elevation"):
        got, wrong, seen = limbs_with_true_depth(_targets(truth), truth, mode, min_elevation=0.0)
        np.testing.assert_allclose(got.world, truth, atol=1e-9)
        assert wrong == 0 and seen == 8
    with pytest.raises(ValueError, match="mode"):
        limbs_with_true_depth(_targets(truth), truth, "depth")


def test_a_limb_seen_the_wrong_way_in_depth_is_turned_back_and_its_child_and_foot_follow():
    from bench_body_init import limbs_with_true_depth

    truth = _truth()
    i = {n: k for k, n in enumerate(NAMES)}
    for head, tail in (("left_shoulder", "left_elbow"), ("left_knee", "left_ankle")):  # depth mirrored
        d = truth[i[tail]] - truth[i[head]]
        truth[i[tail]][2] = truth[i[head]][2] + np.sign(d[2]) * max(abs(d[2]), 0.3)  # well out of the image plane
    # the elbow's and the ankle's depth in MediaPipe's landmarks point the other way; the rest is the truth
    seen = truth.copy()
    for head, tail in (("left_shoulder", "left_elbow"), ("left_knee", "left_ankle")):
        seen[i[tail]][2] = 2 * truth[i[head]][2] - truth[i[tail]][2]
    seen[i["left_wrist"]] = seen[i["left_elbow"]] + (truth[i["left_wrist"]] - truth[i["left_elbow"]])
    seen[i["left_heel"]] = seen[i["left_ankle"]] + (truth[i["left_heel"]] - truth[i["left_ankle"]])
    assert not np.allclose(seen, truth)
    for mode in ("sign", "elevation"):
        got, wrong, limbs = limbs_with_true_depth(_targets(seen), truth, mode)
        np.testing.assert_allclose(got.world, truth, atol=1e-9)  # wrist and heel carried along
        assert wrong == 2 and limbs == 8
    # a limb across the image plane has no depth sign to get wrong: not counted, not changed
    flat = truth.copy()
    flat[i["right_elbow"]][2] = flat[i["right_shoulder"]][2] + 1e-3
    mirrored = flat.copy()
    mirrored[i["right_elbow"]][2] = flat[i["right_shoulder"]][2] - 1e-3
    mirrored[i["right_wrist"]] += mirrored[i["right_elbow"]] - flat[i["right_elbow"]]
    got, wrong, _ = limbs_with_true_depth(_targets(mirrored), flat, "sign")
    assert wrong == 0 and np.allclose(got.world, mirrored)


def test_the_oracles_are_nan_without_3d_landmarks():
    from bench_body_init import depth_oracles

    out = depth_oracles(None, None, None, 1.0, replace(_targets(_truth()), world=None))
    assert all(np.isnan(v) for v in out.values()) and set(out) == {"start_pa", "sign_pa", "elevation_pa",
                                                                      "sign_flips", "limbs"}
