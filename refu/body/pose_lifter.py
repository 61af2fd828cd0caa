"""A learned 3D pose start from MediaPipe's landmarks (issue 15): the "lifter".

MediaPipe's 2D landmarks of a framed view are accurate (~0.02 image units), its 3D world landmarks' depth is not,
and the landmark start (``refu.inputs.landmark_init``) turns those 3D directions into Anny's limb rotations: on
held-out renders the start from the true keypoints leaves 2.0 cm PA, the start from MediaPipe's ~9-10 cm. The
lifter learns the depth: a small regressor from one view's MediaPipe landmarks (the :data:`refu.inputs.photo.
CORRESPONDENCES` rows of a :class:`~refu.inputs.body_fit.KeypointTargets`: 2D image coordinates centred on the hips'
midpoint and divided by the 2D torso length, visibility, and the 3D world landmarks centred on the hips, divided by
the 3D torso length and turned about the vertical into the torso's own yaw frame, :func:`torso_yaw`) to the **true 3D
keypoints** of the same rows (same centring, scale and frame; in the axes ``KeypointTargets.world`` uses: our axes of
a yaw-0, pitch-0 camera). Its output replaces ``targets.world``, and the landmark start then sets the joint
rotations from it exactly as it does from MediaPipe's (same parametrisation: the global rotation from the torso
frame, shortest arcs for the eight limbs); the fit's ``bones`` term follows the lifted directions too. It predicts
the residual ``true - MediaPipe``: a ridge regression (:func:`fit_lifter`) or a two-hidden-layer MLP
(:func:`fit_mlp_lifter`), whichever has the lower subject-wise cross-validated limb error (the MLP: 18.96 -> 15.23
degrees mean limb-direction error on 599 training views x 2 mirrors, ridge 30: 15.46).

Training data: renders of the training subjects (``data/demo/train``, both of its splits, never ``data/demo/test``)
at many source yaws with the dataset's own renderer and framing (as ``benchmarks/bench_body_init.py`` renders),
MediaPipe run once per view and cached (``refu.training.pose_lifter.harvest``, which renders through the
pipeline and so lives in ``refu.training``), each view also mirrored left-right (:func:`mirrored`).
Remake the tracked weights with::

    python -m refu.training.pose_lifter --data data/demo/train [--cache runs/lifter_views.npz] [--yaws 0,30,...]

Caveat: the demo subjects' poses (train and test alike) come from ``refu.body.sampling``'s named poses, so the
lifter learns that sampler's poses; on photographs it may gain less.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace
from functools import lru_cache
from pathlib import Path

import numpy as np

from refu.inputs.body_fit import KeypointTargets

NAMES: tuple[str, ...] = (
    "nose", "left_eye", "right_eye", "left_ear", "right_ear", "left_shoulder", "right_shoulder", "left_elbow",
    "right_elbow", "left_wrist", "right_wrist", "left_hip", "right_hip", "left_knee", "right_knee", "left_ankle",
    "right_ankle", "left_heel", "right_heel", "left_big_toe", "right_big_toe")
"""The body-model keypoints of :data:`refu.inputs.photo.CORRESPONDENCES`, in that order: the lifter's rows."""
DEFAULT_PATH = Path(__file__).with_name("pose_lifter.npz")
"""The tracked lifter fitted to ``data/demo/train``."""
FORMAT = "refu.pose_lifter/1"
DEFAULT_YAWS = tuple(float(y) for y in range(0, 360, 24))
"""Source yaws (degrees) rendered per training subject: 15, offset from the held-out bench's multiples of 30."""


def _mirror_index() -> np.ndarray:
    def other(n: str) -> str:
        for a, b in (("left_", "right_"), ("right_", "left_")):
            if n.startswith(a):
                return b + n[len(a):]
        return n

    return np.array([NAMES.index(other(n)) for n in NAMES])


MIRROR = _mirror_index()
"""Row permutation that swaps every left keypoint with its right one."""


def _rows(targets: KeypointTargets) -> np.ndarray:
    try:
        return np.array([targets.names.index(n) for n in NAMES])
    except ValueError as error:
        raise ValueError(f"the lifter needs the keypoints {NAMES}, the targets have {targets.names}") from error


def _centre_scale(points: np.ndarray) -> tuple[np.ndarray, float]:
    """Hips' midpoint and torso length (hips' midpoint to shoulders' midpoint) of ``points (21, D)``."""
    hips = 0.5 * (points[11] + points[12])
    shoulders = 0.5 * (points[5] + points[6])
    return hips, max(float(np.linalg.norm(shoulders - hips)), 1e-6)


def torso_yaw(world: np.ndarray) -> np.ndarray:
    """``(3, 3)`` rotation about +Y that turns the torso's left (the mean right-to-left vector across the shoulders
    and across the hips of ``world (21, 3)``, projected on the ground plane) onto +X: the frame the lifter works
    in, so that it need not learn the view's yaw."""
    left = (world[5] - world[6]) + (world[11] - world[12])
    a = np.arctan2(left[2], left[0])  # the yaw that brings left onto +X
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def features(uv: np.ndarray, visibility: np.ndarray, world: np.ndarray) -> np.ndarray:
    """``(126,)`` input of one view: centred, torso-scaled 2D ``uv (21, 2)``, the ``visibility (21,)`` in [0, 1]
    and the 3D ``world (21, 3)`` (our axes) rows of :data:`NAMES`, the last centred, torso-scaled and turned by
    :func:`torso_yaw`."""
    c2, s2 = _centre_scale(uv)
    w = normalised_world(world)
    return np.concatenate([((uv - c2) / s2).ravel(), np.clip(visibility, 0.0, 1.0), (w @ torso_yaw(w).T).ravel()])


def normalised_world(world: np.ndarray) -> np.ndarray:
    """``world (21, 3)`` centred on the hips and divided by the torso length."""
    c, s = _centre_scale(world)
    return (world - c) / s


def view_arrays(targets: KeypointTargets) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(uv (21, 2), visibility (21,), world (21, 3))`` of ``targets`` in :data:`NAMES` order; the visibility is
    the weight divided by its correspondence weight."""
    from refu.inputs.photo import CORRESPONDENCES

    if targets.world is None:
        raise ValueError("the lifter needs 3D world landmarks (KeypointTargets.world)")
    rows = _rows(targets)
    per = np.array([{theirs: w for _, theirs, w in CORRESPONDENCES}[n] for n in NAMES])
    return targets.uv[rows], targets.weight[rows] / per, targets.world[rows]


def mirrored(uv: np.ndarray, visibility: np.ndarray, world: np.ndarray, truth: np.ndarray):
    """One view's arrays (:func:`view_arrays` and the true 3D ``(21, 3)``) seen in a mirror: image x and camera x
    negated, left and right rows swapped."""
    flip2, flip3 = np.array([-1.0, 1.0]), np.array([-1.0, 1.0, 1.0])
    return uv[MIRROR] * flip2, visibility[MIRROR], world[MIRROR] * flip3, truth[MIRROR] * flip3


@dataclass(frozen=True)
class PoseLifter:
    """``normalised true 3D = normalised MediaPipe 3D + f((features - mean) / std)`` in the torso-yaw frame (see the
    module), ``f`` a stack of affine layers with ReLU between them: one layer is the ridge regression
    (:func:`fit_lifter`), more a small MLP (:func:`fit_mlp_lifter`)."""

    layers: tuple[tuple[np.ndarray, np.ndarray], ...]
    """``(W (n_in, n_out), b (n_out,))`` float64 per layer; the first takes the 126 features, the last gives the
    21 x 3 residuals."""
    mean: np.ndarray
    """(126,) feature means."""
    std: np.ndarray
    """(126,) feature standard deviations (at least :data:`MIN_STD`); standardised features are clipped to
    +-:data:`MAX_Z`."""

    def predict(self, X: np.ndarray) -> np.ndarray:
        """``(N, 21, 3)`` normalised 3D keypoints (torso-yaw frame) for features ``X (N, 126)``."""
        h = np.clip((X - self.mean) / self.std, -MAX_Z, MAX_Z)
        for k, (W, b) in enumerate(self.layers):
            h = h @ W + b
            if k < len(self.layers) - 1:
                h = np.maximum(h, 0.0)
        return (X[:, 63:] + h).reshape(-1, 21, 3)

    def lift(self, targets: KeypointTargets) -> KeypointTargets:
        """``targets`` with ``world`` replaced by the lifted 3D keypoints (MediaPipe's metric scale and hips'
        centre kept; rows outside :data:`NAMES` keep MediaPipe's)."""
        uv, vis, world = view_arrays(targets)
        # Predicted in the torso-yaw frame of MediaPipe's 3D (features), turned back into the camera's axes.
        lifted = self.predict(features(uv, vis, world)[None])[0] @ torso_yaw(normalised_world(world))
        centre, scale = _centre_scale(world)
        out = np.array(targets.world, dtype=np.float64)
        out[_rows(targets)] = centre + scale * lifted
        return replace(targets, world=out, source=f"{targets.source}, 3D lifted (refu.body.pose_lifter)")

    def save(self, path: Path, **meta) -> None:
        """Write the lifter (and ``meta`` arrays, for the record) as an npz of :data:`FORMAT`."""
        arrays = {f"{kind}{k}": a for k, (W, b) in enumerate(self.layers) for kind, a in (("W", W), ("b", b))}
        np.savez_compressed(path, format=np.array(FORMAT), mean=self.mean, std=self.std, **arrays,
                            **{k: np.asarray(v) for k, v in meta.items()})

    @classmethod
    def load(cls, path: Path) -> PoseLifter:
        with np.load(path) as data:
            if "format" not in data or str(data["format"]) != FORMAT:
                raise ValueError(f"{path}: not a {FORMAT} file")
            layers, k = [], 0
            while f"W{k}" in data:
                layers.append((data[f"W{k}"], data[f"b{k}"]))
                k += 1
            return cls(layers=tuple(layers), mean=data["mean"], std=data["std"])


MIN_STD = 0.1
"""Floor of the features' standard deviations: MediaPipe's visibility on renders is nearly always 1, and a feature
that hardly varies in training must not blow up on a photograph where it does (the features are torso lengths
and visibilities, of order 1)."""
MAX_Z = 5.0
"""Standardised features are clipped to +-this at prediction (no extrapolation far beyond the training views)."""


def _standardise(X: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    mean, std = X.mean(0), np.maximum(X.std(0), MIN_STD)
    return (X - mean) / std, mean, std


def fit_lifter(X: np.ndarray, Y: np.ndarray, *, ridge: float = 10.0) -> PoseLifter:
    """The ridge regression from features ``X (N, 126)`` to normalised true 3D ``Y (N, 21, 3)`` (residual over
    MediaPipe's normalised 3D, standardised features, penalty ``ridge`` on all but the bias)."""
    Z, mean, std = _standardise(X)
    Z1 = np.concatenate([Z, np.ones((len(X), 1))], axis=1)
    R = Y.reshape(len(Y), -1) - X[:, 63:]
    penalty = ridge * np.eye(Z1.shape[1])
    penalty[-1, -1] = 0.0
    W = np.linalg.solve(Z1.T @ Z1 + penalty, Z1.T @ R)
    return PoseLifter(layers=((W[:-1], W[-1]),), mean=mean, std=std)


@dataclass(frozen=True)
class MLPSettings:
    """How :func:`fit_mlp_lifter` trains (AdamW on the mean squared residual, minibatches of ``batch``)."""

    hidden: int = 256
    """Width of the two hidden layers."""
    epochs: int = 150
    lr: float = 1e-3
    weight_decay: float = 0.01
    dropout: float = 0.1
    """Dropout after the first hidden layer while training."""
    batch: int = 64
    seed: int = 0


def fit_mlp_lifter(X: np.ndarray, Y: np.ndarray, settings: MLPSettings = MLPSettings()) -> PoseLifter:
    """A two-hidden-layer MLP from features ``X (N, 126)`` to the residual of normalised true 3D ``Y (N, 21, 3)``
    over MediaPipe's (torch on the CPU, deterministic for a seed)."""
    import torch

    Zn, mean, std = _standardise(X)
    Z = torch.tensor(Zn, dtype=torch.float32)
    R = torch.tensor(Y.reshape(len(Y), -1) - X[:, 63:], dtype=torch.float32)
    torch.manual_seed(settings.seed)
    rng = np.random.default_rng(settings.seed)
    h = settings.hidden
    net = torch.nn.Sequential(torch.nn.Linear(Z.shape[1], h), torch.nn.ReLU(), torch.nn.Dropout(settings.dropout),
                              torch.nn.Linear(h, h), torch.nn.ReLU(), torch.nn.Linear(h, R.shape[1]))
    opt = torch.optim.AdamW(net.parameters(), lr=settings.lr, weight_decay=settings.weight_decay)
    with torch.enable_grad():
        for _ in range(settings.epochs):
            for idx in np.array_split(rng.permutation(len(Z)), max(1, len(Z) // settings.batch)):
                loss = ((net(Z[idx]) - R[idx]) ** 2).mean()
                opt.zero_grad()
                loss.backward()
                opt.step()
    linear = [m for m in net if isinstance(m, torch.nn.Linear)]
    layers = tuple((m.weight.detach().double().numpy().T.copy(), m.bias.detach().double().numpy().copy())
                   for m in linear)
    return PoseLifter(layers=layers, mean=mean, std=std)


def limb_angle_error(pred: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """``(N, 8)`` angles (degrees) between predicted and true limb directions (upper arm, forearm, thigh, shin;
    left and right) of ``(N, 21, 3)`` keypoints."""
    limbs = ((5, 7), (7, 9), (6, 8), (8, 10), (11, 13), (13, 15), (12, 14), (14, 16))
    out = []
    for a, b in limbs:
        p, t = pred[:, b] - pred[:, a], truth[:, b] - truth[:, a]
        cos = (p * t).sum(-1) / np.maximum(np.linalg.norm(p, axis=-1) * np.linalg.norm(t, axis=-1), 1e-9)
        out.append(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))
    return np.stack(out, axis=1)


@lru_cache(maxsize=1)
def default_lifter() -> PoseLifter:
    """The tracked lifter (:data:`DEFAULT_PATH`), loaded once."""
    if not DEFAULT_PATH.exists():
        raise FileNotFoundError(f"{DEFAULT_PATH} is missing; remake it with "
                                "python -m refu.training.pose_lifter --data data/demo/train")
    return PoseLifter.load(DEFAULT_PATH)


def training_set(views: dict, *, mirror: bool = True) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Features ``X (M, 126)``, normalised true 3D ``Y (M, 21, 3)`` and subject ids ``(M,)`` of harvested
    ``views`` (``refu.training.pose_lifter.harvest``), each view followed by its mirror image when ``mirror``."""
    X, Y, who = [], [], []
    for uv, vis, world, truth, subject in zip(views["uv"], views["vis"], views["world"], views["truth"],
                                              views["subject"]):
        for arrays in ((uv, vis, world, truth),) + ((mirrored(uv, vis, world, truth),) if mirror else ()):
            X.append(features(*arrays[:3]))
            Y.append(normalised_world(arrays[3]) @ torso_yaw(normalised_world(arrays[2])).T)
            who.append(str(subject))
    return np.asarray(X), np.asarray(Y), np.asarray(who)


def cross_validate(X: np.ndarray, Y: np.ndarray, who: np.ndarray, fit: Callable[[np.ndarray, np.ndarray], PoseLifter],
                   *, folds: int = 5) -> dict:
    """Subject-wise ``folds``-fold cross-validation of ``fit`` (features, targets -> lifter) on :func:`training_set`
    arrays: mean limb-direction and torso-yaw errors (degrees) of MediaPipe's 3D and of the lifter on the left-out
    subjects' views."""
    subjects = np.unique(who)
    rng = np.random.default_rng(0)
    order = rng.permutation(subjects)
    before, after = [], []
    for k in range(folds):
        test = np.isin(who, order[k::folds])
        lifter = fit(X[~test], Y[~test])
        before.append(_errors(X[test, 63:].reshape(-1, 21, 3), Y[test]))
        after.append(_errors(lifter.predict(X[test]), Y[test]))
    b, a = np.concatenate(before), np.concatenate(after)
    return {"mediapipe_deg": float(b[:, :8].mean()), "lifter_deg": float(a[:, :8].mean()),
            "mediapipe_torso_deg": float(b[:, 8].mean()), "lifter_torso_deg": float(a[:, 8].mean()), "views": len(b)}


def _errors(pred: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """``(N, 9)``: :func:`limb_angle_error` and the torso's yaw error (degrees) of :func:`torso_yaw`."""
    yaw = [np.degrees(np.arccos(np.clip((torso_yaw(p) @ torso_yaw(t).T)[0, 0], -1.0, 1.0)))
           for p, t in zip(pred, truth)]
    return np.concatenate([limb_angle_error(pred, truth), np.asarray(yaw)[:, None]], axis=1)
