"""The learned pose prior: EM finds known clusters, the tracked prior prefers the sampler's poses to random
rotations, the file round-trips, and the body fit's term has gradients and is left out at weight 0."""

import numpy as np
import pytest
import torch

from refu.body.pose_prior import (DEFAULT_PATH, PRIOR_JOINTS, PosePrior, fit_mixture, pose_vector)
from refu.body.sampling import sample_body


def test_em_recovers_two_separated_clusters():
    rng = np.random.default_rng(0)
    a = rng.normal(0.0, 0.05, (60, 3)) + [0.5, 0.0, 0.0]
    b = rng.normal(0.0, 0.05, (140, 3)) + [-0.5, 0.2, 0.0]
    weights, means, covariances = fit_mixture(np.concatenate([a, b]), 2, floor=1e-6)
    order = np.argsort(means[:, 0])
    np.testing.assert_allclose(weights[order], [0.7, 0.3], atol=1e-6)
    np.testing.assert_allclose(means[order], [[-0.5, 0.2, 0.0], [0.5, 0.0, 0.0]], atol=0.02)
    np.testing.assert_allclose(np.sqrt(np.diagonal(covariances[order], axis1=1, axis2=2)), 0.05, atol=0.01)


def test_tracked_prior_prefers_sampled_poses_to_random_rotations():
    prior = PosePrior.load(DEFAULT_PATH)
    assert prior.joints == PRIOR_JOINTS
    rng = np.random.default_rng(123)
    poses = torch.from_numpy(np.stack([pose_vector(sample_body(rng)[1]) for _ in range(20)]))
    random = torch.from_numpy(rng.normal(0.0, 0.3, poses.shape))
    assert prior.nll(poses).max() < prior.nll(random).min()


def test_file_round_trips_and_a_missing_file_says_how_to_make_it(tmp_path):
    rng = np.random.default_rng(1)
    X = rng.normal(0.0, 0.1, (40, 3 * len(PRIOR_JOINTS)))
    prior = PosePrior(PRIOR_JOINTS, *fit_mixture(X, 3))
    prior.save(tmp_path / "p.npz")
    again = PosePrior.load(tmp_path / "p.npz")
    assert again.joints == prior.joints
    x = torch.from_numpy(X[:5])
    torch.testing.assert_close(again.nll(x), prior.nll(x), rtol=1e-4, atol=1e-4)
    with pytest.raises(FileNotFoundError, match="python -m refu.body.pose_prior"):
        PosePrior.load(tmp_path / "missing.npz")


def test_nll_is_the_best_component():
    prior = PosePrior(("head",), np.array([0.5, 0.5]), np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]]),
                      np.repeat(np.eye(3)[None] * 0.01, 2, 0))
    at_second = prior.nll(torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64))
    expected = (0.5 * np.log(0.01 ** 3) - np.log(0.5)) / 3
    assert float(at_second) == pytest.approx(expected)


@pytest.mark.usefixtures("one_torch_thread")
def test_fit_term_has_gradients_and_is_left_out_at_weight_zero(anny_body):
    from refu.body.frames import fit_normalisation
    from refu.cameras import Camera
    from refu.inputs.body_fit import BodyFitSettings, BodyFitWeights, _prior_input, optimise_body

    prior = PosePrior.load(DEFAULT_PATH)
    _, params = sample_body(np.random.default_rng(6))
    names = ("upperarm01.L", *PRIOR_JOINTS[:4])  # some prior joints not optimised: fixed at the start
    energy = _prior_input(params, names, prior, like=torch.zeros((), dtype=torch.float64))
    pose = torch.full((len(names), 3), 0.4, dtype=torch.float64, requires_grad=True)
    energy(pose).backward()
    assert torch.isfinite(pose.grad).all() and (pose.grad.abs().sum(-1) > 0).all()

    truth = params.with_normalisation(fit_normalisation(anny_body.pose(params).vertices))
    mask = torch.zeros(64, 64)
    mask[8:56, 20:44] = 1
    occupancy = lambda p: torch.full(p.shape[:2], 0.6)  # noqa: E731
    weights = BodyFitWeights(learned_pose_prior=1.0)
    off = optimise_body(anny_body, truth, occupancy=occupancy, mask=mask, camera=Camera(resolution=64), steps=0,
                        weights=BodyFitWeights(learned_pose_prior=0.0))
    assert "learned_pose_prior" not in off.losses[0]
    assert BodyFitWeights().learned_pose_prior == 0  # off by default (see BodyFitWeights); a weight loads the tracked prior
    result = optimise_body(anny_body, truth, occupancy=occupancy, mask=mask, camera=Camera(resolution=64), steps=1,
                           weights=weights, settings=BodyFitSettings(pose_prior=prior))
    assert "learned_pose_prior" in result.losses[0]
    tracked = optimise_body(anny_body, truth, occupancy=occupancy, mask=mask, camera=Camera(resolution=64),
                            steps=0, weights=weights)
    assert tracked.losses[0]["learned_pose_prior"] == pytest.approx(result.losses[0]["learned_pose_prior"])
    assert result.losses[0]["learned_pose_prior"] == pytest.approx(float(prior.nll(torch.from_numpy(
        pose_vector(truth)))), rel=1e-4)
