"""A learned pose prior: a Gaussian mixture over the joint rotations of posed training bodies (issue 15).

The body fit's old pose prior only keeps the joints near the start; it does not know which 3D poses people take,
and MediaPipe's limb directions in depth (the start and the ``bones`` term) are often wrong. This module fits a
mixture of ``K`` Gaussians to the axis-angle rotations (radians, Anny local-ref, :data:`PRIOR_JOINTS` in order,
``3 J`` numbers) of the training subjects' true bodies (``refu.body/1`` files), each body also mirrored left-right
(the left and right bones swap and every rotation vector ``(x, y, z)`` becomes ``(x, -y, -z)``, as
``refu.body.sampling`` mirrors its poses), with EM of our own.

Its energy is SMPLify's "MaxMixture" idea (Bogo et al. 2016): the negative log-likelihood of the best single
component, ``min_k [0.5 (x - mu_k)^T P_k (x - mu_k) + 0.5 log det S_k - log w_k]`` (the constant
``0.5 D log 2 pi`` left out), here divided by ``D`` so its size does not grow with the number of joints.

Remake the tracked file with::

    python -m refu.body.pose_prior --data data/demo/train --out refu/body/pose_prior.npz

Caveat: the demo subjects' poses all come from ``refu.body.sampling``'s named poses, so this prior knows that
sampler's poses, not photographs'.
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np
import torch

from refu.body.model import BodyParams

PRIOR_JOINTS: tuple[str, ...] = (
    "spine01", "spine03", "neck01", "head", "upperarm01.L", "upperarm01.R", "lowerarm01.L", "lowerarm01.R",
    "upperleg01.L", "upperleg01.R", "lowerleg01.L", "lowerleg01.R")
"""The joints the prior covers: ``refu.body.posing.POSED_JOINTS`` without the feet (the sampler poses them
almost never)."""

DEFAULT_PATH = Path(__file__).with_name("pose_prior.npz")
"""The tracked prior fitted to ``data/demo/train``."""

FORMAT = "refu.pose_prior/1"


def _mirror_name(name: str) -> str:
    if name.endswith(".L"):
        return name[:-2] + ".R"
    if name.endswith(".R"):
        return name[:-2] + ".L"
    return name


def pose_vector(params: BodyParams, joints: Sequence[str] = PRIOR_JOINTS, *, mirror: bool = False) -> np.ndarray:
    """``(3 J,)`` float64 axis-angles (radians) of ``joints`` in ``params.pose`` (rest = 0), optionally of the
    left-right mirrored body."""
    rows = []
    for name in joints:
        if mirror:
            x, y, z = params.pose.get(_mirror_name(name), (0.0, 0.0, 0.0))
            rows.append((x, -y, -z))
        else:
            rows.append(params.pose.get(name, (0.0, 0.0, 0.0)))
    return np.asarray(rows, dtype=np.float64).reshape(-1)


@dataclass(frozen=True, eq=False)
class PosePrior:
    """A Gaussian mixture over ``(3 J,)`` joint axis-angles; see the module docstring."""

    joints: tuple[str, ...]
    """The J joints, in the order of the vector."""
    weights: np.ndarray
    """(K,) mixture weights, summing to 1."""
    means: np.ndarray
    """(K, D) component means (radians), D = 3 J."""
    covariances: np.ndarray
    """(K, D, D) component covariances (rad^2), symmetric positive definite."""

    def __post_init__(self) -> None:
        K, D = np.shape(self.means)
        if D != 3 * len(self.joints):
            raise ValueError(f"means are (K, {D}), expected D = 3 x {len(self.joints)} joints")
        if np.shape(self.weights) != (K,) or np.shape(self.covariances) != (K, D, D):
            raise ValueError(f"weights {np.shape(self.weights)} / covariances {np.shape(self.covariances)} do not "
                             f"match means ({K}, {D})")
        if not np.isclose(np.sum(self.weights), 1.0) or (np.asarray(self.weights) <= 0).any():
            raise ValueError("mixture weights must be positive and sum to 1")
        np.linalg.cholesky(self.covariances)  # raises LinAlgError when one is not positive definite

    @property
    def dim(self) -> int:
        return int(self.means.shape[1])

    def nll(self, x: torch.Tensor) -> torch.Tensor:
        """``x (..., D)`` axis-angles -> ``(...)`` best-component negative log-likelihood per dimension
        (differentiable; dtype/device of ``x``)."""
        if x.shape[-1] != self.dim:
            raise ValueError(f"pose vectors must be (..., {self.dim}), got {tuple(x.shape)}")
        precision = torch.as_tensor(np.linalg.inv(self.covariances), dtype=x.dtype, device=x.device)
        means = torch.as_tensor(self.means, dtype=x.dtype, device=x.device)
        const = 0.5 * np.linalg.slogdet(self.covariances)[1] - np.log(self.weights)
        d = x[..., None, :] - means  # (..., K, D)
        maha = torch.einsum("...ki,kij,...kj->...k", d, precision, d)
        per_component = 0.5 * maha + torch.as_tensor(const, dtype=x.dtype, device=x.device)
        return per_component.min(-1).values / self.dim

    def save(self, path: str | Path) -> None:
        np.savez(path, format=FORMAT, joints=np.asarray(self.joints), weights=self.weights.astype(np.float32),
                 means=self.means.astype(np.float32), covariances=self.covariances.astype(np.float32))

    @classmethod
    def load(cls, path: str | Path = DEFAULT_PATH) -> PosePrior:
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"no pose prior at {path}; make it with `python -m refu.body.pose_prior "
                                    f"--data data/demo/train --out {path}`")
        with np.load(path) as f:
            if str(f["format"]) != FORMAT:
                raise ValueError(f"{path} is {str(f['format'])!r}, expected {FORMAT!r}")
            return cls(joints=tuple(str(j) for j in f["joints"]), weights=f["weights"].astype(np.float64),
                       means=f["means"].astype(np.float64), covariances=f["covariances"].astype(np.float64))


@lru_cache(maxsize=1)
def default_pose_prior() -> PosePrior:
    """The tracked prior (:data:`DEFAULT_PATH`), loaded once (FileNotFoundError saying how to remake it)."""
    return PosePrior.load(DEFAULT_PATH)


def fit_mixture(X: np.ndarray, components: int = 4, *, diagonal: bool = False, floor: float = 0.003,
                iterations: int = 200, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """EM for a Gaussian mixture on ``X (N, D)``: returns weights ``(K,)``, means ``(K, D)`` and covariances
    ``(K, D, D)``. ``floor`` (rad^2, 0.003 ~ 3 degrees std) is added to every variance, so a direction the few
    training poses never vary in is not forbidden outright; ``diagonal`` keeps only the variances. Starts from
    ``K`` distinct samples (k-means++ style, ``seed``)."""
    N, D = X.shape
    if N < components:
        raise ValueError(f"{N} samples cannot fit {components} components")
    rng = np.random.default_rng(seed)
    centres = [X[rng.integers(N)]]
    for _ in range(components - 1):
        d2 = np.min([((X - c) ** 2).sum(1) for c in centres], axis=0)
        centres.append(X[rng.choice(N, p=d2 / d2.sum()) if d2.sum() > 0 else rng.integers(N)])
    means = np.array(centres)
    covariances = np.repeat((np.cov(X.T, bias=True) + floor * np.eye(D))[None], components, 0)
    weights = np.full(components, 1.0 / components)
    previous = -np.inf
    for _ in range(iterations):
        log_p = _log_gaussians(X, means, covariances) + np.log(weights)  # (N, K)
        top = log_p.max(1, keepdims=True)
        log_norm = top + np.log(np.exp(log_p - top).sum(1, keepdims=True))
        resp = np.exp(log_p - log_norm)
        nk = resp.sum(0) + 1e-10
        weights = nk / N
        means = (resp.T @ X) / nk[:, None]
        for k in range(components):
            d = X - means[k]
            cov = (resp[:, k, None] * d).T @ d / nk[k]
            covariances[k] = (np.diag(np.diag(cov)) if diagonal else cov) + floor * np.eye(D)
        total = float(log_norm.sum())
        if total - previous < 1e-6 * abs(total):
            break
        previous = total
    return weights, means, covariances


def _log_gaussians(X: np.ndarray, means: np.ndarray, covariances: np.ndarray) -> np.ndarray:
    """``(N, K)`` log N(x_n | mu_k, S_k)."""
    D = X.shape[1]
    out = np.empty((len(X), len(means)))
    for k, (mu, cov) in enumerate(zip(means, covariances)):
        L = np.linalg.cholesky(cov)
        z = np.linalg.solve(L, (X - mu).T)
        out[:, k] = -0.5 * (z ** 2).sum(0) - np.log(np.diag(L)).sum() - 0.5 * D * np.log(2 * np.pi)
    return out


def training_poses(data: str | Path, joints: Sequence[str] = PRIOR_JOINTS, *, mirror: bool = True) -> np.ndarray:
    """``(N, 3 J)`` pose vectors of every ``data/*/body.json`` (and their mirror images when ``mirror``)."""
    files = sorted(Path(data).glob("*/body.json"))
    if not files:
        raise FileNotFoundError(f"no */body.json under {data}")
    bodies = [BodyParams.load(f) for f in files]
    rows = [pose_vector(b, joints) for b in bodies]
    if mirror:
        rows += [pose_vector(b, joints, mirror=True) for b in bodies]
    return np.stack(rows)


def fit_pose_prior(data: str | Path, components: int = 4, *, diagonal: bool = False, floor: float = 0.003,
                   seed: int = 0) -> PosePrior:
    """The prior of the training bodies under ``data`` (see :func:`fit_mixture`)."""
    X = training_poses(data)
    weights, means, covariances = fit_mixture(X, components, diagonal=diagonal, floor=floor, seed=seed)
    return PosePrior(joints=PRIOR_JOINTS, weights=weights, means=means, covariances=covariances)


def main(argv: Sequence[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--data", required=True, help="a split folder with */body.json (training subjects only)")
    p.add_argument("--out", default=str(DEFAULT_PATH))
    p.add_argument("--components", type=int, default=4)
    p.add_argument("--diagonal", action="store_true")
    p.add_argument("--floor", type=float, default=0.003, help="variance added to every direction (rad^2)")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    prior = fit_pose_prior(args.data, args.components, diagonal=args.diagonal, floor=args.floor, seed=args.seed)
    prior.save(args.out)
    X = torch.from_numpy(training_poses(args.data))
    print(f"{args.out}: {len(prior.weights)} components over {prior.dim} dims from {len(X)} poses; weights "
          f"{np.round(prior.weights, 3).tolist()}; mean nll/dim at the training poses {float(prior.nll(X).mean()):.3f},"
          f" at rest {float(prior.nll(torch.zeros(prior.dim, dtype=torch.float64))):.3f}")


if __name__ == "__main__":
    main()
