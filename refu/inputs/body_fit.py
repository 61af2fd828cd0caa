"""Body reference optimisation (the idea of PaMIR's, used by the paper at inference, section 4.1.2): refine
an estimated body so that it agrees with the reconstructed occupancy field and the image's silhouette.

Everything lives in the source-canonical world box (the frame of the fields and of ``BodyParams``
normalised into it). Adam optimises, from the initial estimate, additive corrections of the Anny
phenotypes (in logit space, so they stay in (0, 1)), of the joint rotations (axis-angle, added), a
rotation applied on top of the global rotation, a log-scale and a world translation of the
normalisation. The energy, per step:

* ``inside``: "no body outside the predicted volume": mean of ``relu(0.5 - alpha(v))^2`` over a fixed,
  area-uniform subset of the body's skin vertices (occupancy queries cost most, so not all of them).
  Squared, because any field has a transition band: bare skin ON the surface sits at alpha ~ 0.5 with
  half its vertices just below, and a linear hinge there shrank the whole body (scale -16% in a
  trial); the squared one vanishes at the level set.
* ``surface``: a one-sided, weak pull of the same vertices towards the 0.5 level set from inside,
  mean of ``relu(alpha(v) - 0.5)``. Clothing makes the clothed surface lie outside the body, so a
  two-sided "on the surface" term would inflate the body into skirts and coats. This one only acts
  where alpha still varies, i.e. within the field's transition band of the surface: bare or tight
  skin is drawn onto the surface, while under thick clothing alpha saturates at 1 and the term is
  flat (the priors hold the body there). Its weight is a tenth of ``inside``'s.
* ``silhouette``: every body vertex projects inside the mask (the clothed silhouette contains the
  body's): mean of the mask's outside distance transform (image units, bilinear) at the projected
  vertices, plus how far they leave the image.
* ``coverage``: mask pixels should be near the projected body: the distance from a subset of mask
  pixels to the nearest projected vertex, truncated at ``coverage_cap`` because clothing and hair
  cover pixels no body vertex reaches. It pulls a wrong limb towards its uncovered silhouette.
* ``keypoints`` (only with :class:`KeypointTargets`, e.g. MediaPipe's landmarks on a photo): the body
  model's keypoints (Anny's COCO regressor, a fixed linear blend of the vertices) projected by the
  camera should land on the detected 2D keypoints: confidence-weighted mean of the robust
  ``c d^2 / (d^2 + c^2)`` of the image distance ``d`` (``c = keypoint_scale``; quadratic below ``c``,
  saturating at ``c`` so a wrong detection cannot drag a limb across the image).
* ``bones`` (only when the targets carry 3D landmarks): the directions of the limbs (shoulder-elbow,
  elbow-wrist, hip-knee, knee-ankle, and across the shoulders and hips) should agree with the
  detector's 3D ones: weighted mean of ``1 - cos``. It adds what 2D keypoints cannot say, which way a
  limb points in depth.
* ``prior``: squared corrections of pose (rad^2) and shape, keeping the result near the estimate.
* ``learned_pose_prior`` (only with ``BodyFitSettings.pose_prior``): the joint rotations' best-component negative
  log-likelihood per dimension under a Gaussian mixture fitted to posed training bodies
  (:class:`refu.body.pose_prior.PosePrior`, SMPLify's MaxMixture idea): which 3D poses people take, what the
  image terms cannot say about limbs in depth.

The result is the parameters of the step with the lowest energy (Adam may overshoot at the end).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace

import numpy as np
import torch

from refu.body.anny_backend import PHENOTYPES, AnnyBody
from refu.body.frames import Normalisation
from refu.body.model import BodyParams
from refu.body.pose_prior import PosePrior, default_pose_prior
from refu.cameras import Camera
from refu.body.posing import POSED_JOINTS, posed_vertices
from refu.body.rotations import matrix_to_rotvec
from refu.nets.sampling import sample_image, sample_volume

Occupancy = Callable[[torch.Tensor], object]
"""points ``(1, N, 3)`` world -> alpha ``(1, N)`` (or ``(1, N, 1)``), or an object with ``.alpha``
(``refu.fields.FieldQuery``): differentiable with respect to the points."""


@dataclass(frozen=True)
class BodyFitSettings:
    """Optimiser and sampling settings of :func:`optimise_body`."""

    lr: float = 0.01
    """Adam's learning rate."""
    occupancy_vertices: int = 2000
    """Skin vertices that feed the occupancy terms (see :func:`skin_vertex_subset`)."""
    coverage_pixels: int = 500
    """Mask pixels that feed the coverage term."""
    seed: int = 0
    """Picks the vertices and the pixels."""
    pose_prior: PosePrior | None = None
    """The learned pose prior of the ``learned_pose_prior`` term (None: the tracked ``refu/body/pose_prior.npz``,
    loaded when that weight is > 0)."""


@dataclass(frozen=True)
class BodyFitWeights:
    """Weights of the body-fit energy (see the module docstring)."""

    inside: float = 1.0
    """Body vertices with alpha < 0.5."""
    surface: float = 0.1
    """One-sided pull of body vertices with alpha > 0.5 towards the level set."""
    silhouette: float = 1.0
    """Projected vertices outside the mask (distance, image units)."""
    coverage: float = 0.3
    """Mask pixels far from the projected body (truncated distance, image units)."""
    pose_prior: float = 0.05
    """Squared joint and global rotation corrections (rad^2)."""
    shape_prior: float = 0.05
    """Squared phenotype corrections."""
    placement_prior: float = 1.0
    """Squared log-scale and translation (world units) corrections."""
    coverage_cap: float = 0.05
    """Truncation of the coverage distance (image units; 0.05 ~ 6 px at 256^2)."""
    keypoints: float = 1.0
    """Projected body keypoints far from detected 2D keypoints (robust distance, image units)."""
    keypoint_scale: float = 0.05
    """Scale ``c`` of the robust keypoint distance (image units): errors well beyond it stop pulling."""
    bones: float = 0.1
    """Limb directions that disagree with the detector's 3D landmarks (1 - cos)."""
    learned_pose_prior: float = 0.0
    """Joint rotations unlikely under the learned pose prior (nll per dimension; ``BodyFitSettings.pose_prior``);
    0, the default, leaves the term out. On the 36 held-out demo views (``benchmarks/bench_body_init.py``) 0.03
    took the body error 13.79 -> 13.63 cm (PA 9.22 -> 8.91), 0.01 13.74 (9.06), 0.1 13.88 (9.27); but at 0.03 17
    views got better and 17 worse (median change -0.03 cm, one view -8.8 cm), and the prior is fitted to the
    synthetic sampler's poses, which the held-out subjects share and photographs do not: off until it is
    measured on photographs."""

    def __post_init__(self) -> None:
        for name in ("inside", "surface", "silhouette", "coverage", "pose_prior", "shape_prior", "placement_prior",
                     "coverage_cap", "keypoints", "keypoint_scale", "bones", "learned_pose_prior"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and np.isfinite(value) and value >= 0):
                raise ValueError(f"BodyFitWeights.{name} must be a finite number >= 0, got {value!r}")
        if self.keypoint_scale <= 0:
            raise ValueError(f"BodyFitWeights.keypoint_scale must be > 0, got {self.keypoint_scale!r}")


BONES: tuple[tuple[str, str], ...] = (
    ("left_shoulder", "left_elbow"), ("left_elbow", "left_wrist"), ("right_shoulder", "right_elbow"),
    ("right_elbow", "right_wrist"), ("left_hip", "left_knee"), ("left_knee", "left_ankle"),
    ("right_hip", "right_knee"), ("right_knee", "right_ankle"), ("right_shoulder", "left_shoulder"),
    ("right_hip", "left_hip"))
"""Keypoint pairs (body-model keypoint names) whose direction the ``bones`` term compares."""


@dataclass(frozen=True, eq=False)
class KeypointTargets:
    """Detected keypoints for the fit, named by the body model's keypoint names (``BodyMesh.keypoint_names``)."""

    names: tuple[str, ...]
    """The K body-model keypoints the rows correspond to (unique)."""
    uv: np.ndarray
    """(K, 2) float64 detections in the fit camera's normalised image coordinates ([-1, 1], x right, y down)."""
    weight: np.ndarray
    """(K,) float64 >= 0: detection confidence times a per-keypoint weight (0 = ignore)."""
    world: np.ndarray | None = None
    """(K, 3) float64 3D detections in our axes (+Y up, +Z towards the camera), any origin and scale (only
    directions are used), or None."""
    source: str = ""
    """Where they came from (for notes)."""

    def __post_init__(self) -> None:
        K = len(self.names)
        if K == 0 or len(set(self.names)) != K:
            raise ValueError(f"names must be non-empty and unique, got {self.names!r}")
        for name, value, shape in (("uv", self.uv, (K, 2)), ("weight", self.weight, (K,)),
                                   ("world", self.world, (K, 3))):
            if value is None and name == "world":
                continue
            arr = np.asarray(value, dtype=np.float64)
            if arr.shape != shape:
                raise ValueError(f"KeypointTargets.{name} must be {shape} for {K} names, got {arr.shape}")
            if not np.isfinite(arr).all():
                raise ValueError(f"KeypointTargets.{name} contains NaN or inf")
            object.__setattr__(self, name, arr)
        if (self.weight < 0).any():
            raise ValueError("KeypointTargets.weight must be >= 0")

    @property
    def count(self) -> int:
        """Keypoints with a positive weight."""
        return int((self.weight > 0).sum())


def keypoint_regressor(body_model: AnnyBody) -> tuple[tuple[str, ...], torch.Tensor]:
    """The body model's keypoint names and its ``(K, V)`` float32 regression matrix (rows sum to 1, so
    ``W @ vertices`` commutes with any rotation, scale and translation of the body)."""
    import anny

    regressor = anny.KeypointsRegressor.coco(body_model.model)
    if getattr(regressor, "is_sparse", False):
        raise ValueError("expected Anny's dense COCO keypoint regressor")
    weights = regressor.regression_weights.detach().to(torch.float32)
    names = tuple(body_model.keypoint_names)
    if weights.shape != (len(names), len(body_model.model.template_vertices)):
        raise ValueError(f"keypoint regressor is {tuple(weights.shape)}, expected ({len(names)}, V)")
    return names, weights


def keypoint_terms(projected: torch.Tensor, world: torch.Tensor, targets: KeypointTargets,
                   weights: BodyFitWeights) -> dict[str, torch.Tensor]:
    """The ``keypoints`` and ``bones`` energies for body keypoints ``projected (K, 2)`` (image units) and
    ``world (K, 3)`` (world box), rows already in ``targets.names`` order (see the module docstring)."""
    uv = torch.as_tensor(targets.uv, dtype=projected.dtype, device=projected.device)
    w = torch.as_tensor(targets.weight, dtype=projected.dtype, device=projected.device)
    c = weights.keypoint_scale
    d2 = (projected - uv).square().sum(-1)
    terms = {"keypoints": (w * c * d2 / (d2 + c * c)).sum() / w.sum().clamp_min(1e-9)}
    if targets.world is not None:
        index = {n: i for i, n in enumerate(targets.names)}
        pairs = [(index[a], index[b]) for a, b in BONES if a in index and b in index]
        if pairs:
            a, b = (torch.tensor(i, device=projected.device) for i in zip(*pairs))
            target = torch.as_tensor(targets.world, dtype=world.dtype, device=world.device)
            cos = torch.nn.functional.cosine_similarity(world[b] - world[a], target[b] - target[a], dim=-1)
            wb = torch.minimum(w[a], w[b])
            terms["bones"] = (wb * (1 - cos)).sum() / wb.sum().clamp_min(1e-9)
    return terms


@dataclass(frozen=True)
class BodyFitResult:
    """What :func:`optimise_body` did."""

    before: BodyParams
    """The initial body."""
    after: BodyParams
    """The optimised body (lowest-energy step), same frame and normalisation convention."""
    losses: tuple[dict[str, float], ...]
    """Energy terms and ``total`` before each of the ``steps`` updates and after the last (steps + 1)."""
    seconds: float
    """Wall time of the optimisation."""
    best_step: int = 0
    """Index in ``losses`` of the step whose parameters were returned."""
    vertex_subset: tuple[int, ...] = field(default=(), repr=False)
    """Body vertices the occupancy terms used."""


@dataclass(frozen=True, eq=False)
class VolumeOccupancy:
    """An occupancy field read from a volume by trilinear sampling: the ground truth's (or any closed
    mesh's) inside-ness as an :data:`Occupancy`. Zero outside the box."""

    volume: torch.Tensor
    """(1, 1, D, H, W) alpha in [0, 1] over the box, ``refu.nets.sampling.sample_volume`` order."""
    bound: float = 1.0
    """Half-size of the box the volume covers."""

    def __post_init__(self) -> None:
        if self.volume.ndim != 5 or self.volume.shape[:2] != (1, 1):
            raise ValueError(f"volume must be (1, 1, D, H, W), got {tuple(self.volume.shape)}")

    def __call__(self, points: torch.Tensor) -> torch.Tensor:
        """points ``(1, N, 3)`` world -> alpha ``(1, N)``."""
        return sample_volume(self.volume, points, bound=self.bound, padding_mode="zeros")[..., 0]

    @classmethod
    def from_mesh(cls, vertices: np.ndarray, faces: np.ndarray, *, resolution: int = 128,
                  blur_voxels: float = 1.0) -> VolumeOccupancy:
        """The voxelised inside of a closed mesh ``(V, 3)``/``(F, 3)`` in the box, Gaussian-blurred by
        ``blur_voxels`` (so the 0.5 level stays at the surface and gradients reach a few voxels out)."""
        from scipy import ndimage

        from refu.body.voxelize import voxelize

        occ = voxelize(np.asarray(vertices), np.asarray(faces), resolution=resolution).astype(np.float32)
        if blur_voxels > 0:
            occ = ndimage.gaussian_filter(occ, blur_voxels)
        return cls(torch.from_numpy(np.ascontiguousarray(occ))[None, None])


def _alpha(occupancy: Occupancy, points: torch.Tensor) -> torch.Tensor:
    out = occupancy(points)
    alpha = getattr(out, "alpha", out)
    if not isinstance(alpha, torch.Tensor):
        raise TypeError(f"occupancy must return a tensor or an object with .alpha, got {type(out).__name__}")
    if alpha.ndim == 3 and alpha.shape[-1] == 1:
        alpha = alpha[..., 0]
    if alpha.shape != points.shape[:2]:
        raise ValueError(f"occupancy returned alpha of shape {tuple(alpha.shape)} for points {tuple(points.shape)}")
    return alpha


def outside_distance(mask: torch.Tensor) -> torch.Tensor:
    """``(H, W)`` mask -> ``(H, W)`` distance (image units, [-1, 1] spans the image) from every pixel outside
    the mask (< 0.5) to the nearest pixel inside it; 0 inside. Same device and dtype as ``mask``."""
    from scipy import ndimage

    if mask.ndim != 2:
        raise ValueError(f"mask must be (H, W), got {tuple(mask.shape)}")
    outside = (mask.detach().cpu().numpy() < 0.5)
    if outside.all():
        raise ValueError("mask is empty: there is no silhouette to fit")
    dt = ndimage.distance_transform_edt(outside) * (2.0 / max(mask.shape))
    return torch.from_numpy(dt).to(mask)


def skin_vertex_subset(body: AnnyBody, count: int, *, seed: int = 0) -> np.ndarray:
    """``count`` vertex indices of Anny's main (skin) component, drawn with probability proportional to
    their area (uniform over the surface; the eyes and the inner mouth part are left out)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    faces = body.faces
    rest = body.model.template_vertices.detach().double().cpu().numpy()  # areas need no exact shape
    V = len(rest)
    edges = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    graph = coo_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(V, V))
    _, labels = connected_components(graph, directed=False)
    main = labels == np.bincount(labels).argmax()
    tri = rest[faces]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    vertex_area = np.bincount(faces.ravel(), weights=np.repeat(area, 3), minlength=V) * main
    count = min(int(count), int(main.sum()))
    rng = np.random.default_rng(seed)
    return np.sort(rng.choice(V, size=count, replace=False, p=vertex_area / vertex_area.sum()))


def optimise_body(body_model: AnnyBody, initial: BodyParams, *, occupancy: Occupancy, mask: torch.Tensor,
                  camera: Camera, steps: int = 50, weights: BodyFitWeights = BodyFitWeights(),
                  joints: Sequence[str] | None = None, settings: BodyFitSettings = BodyFitSettings(),
                  keypoints: KeypointTargets | None = None) -> BodyFitResult:
    """Refine ``initial`` (normalised into the world box of ``camera`` and ``occupancy``) against the
    occupancy field and the source silhouette ``mask (H, W)`` (1 on the subject) seen by ``camera``,
    and against detected ``keypoints`` when given (None, or no positive weight: the terms are left out).

    ``joints``: bones whose rotations are optimised (default: those the synthetic data poses plus any
    ``initial`` poses); ``settings``: learning rate and how many skin vertices and mask pixels the terms
    sample (:class:`BodyFitSettings`)."""
    lr, occupancy_vertices, coverage_pixels, seed = (settings.lr, settings.occupancy_vertices,
                                                     settings.coverage_pixels, settings.seed)
    if initial.backend != body_model.name:
        raise ValueError(f"initial is a {initial.backend!r} body, the body model is {body_model.name!r}")
    if initial.normalisation is None:
        raise ValueError("initial must be normalised into the world box (BodyParams.normalisation)")
    if not isinstance(mask, torch.Tensor) or mask.ndim != 2:
        raise ValueError(f"mask must be an (H, W) tensor, got {getattr(mask, 'shape', type(mask).__name__)}")
    if int(steps) != steps or steps < 0:
        raise ValueError(f"steps must be a non-negative integer, got {steps!r}")
    if keypoints is not None and not isinstance(keypoints, KeypointTargets):
        raise TypeError(f"keypoints must be KeypointTargets or None, got {type(keypoints).__name__}")
    import roma

    start = time.perf_counter()
    device = mask.device
    dtype = mask.dtype if mask.dtype.is_floating_point else torch.float32
    mask = mask.to(dtype)
    names = tuple(dict.fromkeys([*POSED_JOINTS, *initial.pose])) if joints is None else tuple(joints)
    subset = skin_vertex_subset(body_model, occupancy_vertices, seed=seed)
    subset_t = torch.from_numpy(subset).to(device)
    dt = outside_distance(mask)[None, None]
    pixels = _coverage_pixels(mask, coverage_pixels, seed=seed).to(device, dtype)

    shape0, logit0, pose0, G0, tm, scale0, tn0 = _start_values(initial, names, like=mask)
    # Offsets from the start, all zero at first: shape logits, joint rotvecs, global rotvec, log scale, translation.
    variables = [torch.zeros(size, dtype=dtype, device=device, requires_grad=True)
                 for size in (6, (len(names), 3), 3, (), 3)]
    d_shape, d_pose, d_global, d_log_scale, d_translation = variables
    regress = _keypoint_rows(body_model, keypoints, like=mask)
    learned = _prior_input(initial, names, settings.pose_prior, like=mask) if weights.learned_pose_prior > 0 else None
    optimizer = torch.optim.Adam(variables, lr=lr)

    def evaluate() -> tuple[dict[str, torch.Tensor], tuple]:
        shape = torch.sigmoid(logit0 + d_shape)
        rotations = roma.rotvec_to_rotmat(pose0 + d_pose)
        G = roma.rotvec_to_rotmat(d_global) @ G0
        metric = posed_vertices(body_model, shape[None], rotations[None], names, G[None])[0] + tm
        scale = scale0 * torch.exp(d_log_scale)
        translation = tn0 + d_translation
        world = metric * scale + translation
        uv, _ = camera.project(world)
        outside_image = (uv.abs() - 1).clamp_min(0).sum(-1)
        sil = sample_image(dt, uv[None]).reshape(-1) + outside_image
        alpha = _alpha(occupancy, world[subset_t][None])[0]
        projected = uv[subset_t]
        with torch.no_grad():  # which vertex is nearest needs no gradient (cdist's backward is slow)
            index = torch.cdist(pixels, projected).argmin(1)
        nearest = (pixels - projected[index]).norm(dim=-1)
        terms = {
            "inside": (0.5 - alpha).clamp_min(0).square().mean(),
            "surface": (alpha - 0.5).clamp_min(0).mean(),
            "silhouette": sil.mean(),
            "coverage": nearest.clamp_max(weights.coverage_cap).mean(),
            "pose_prior": d_pose.square().sum(-1).mean() + d_global.square().sum(),
            "shape_prior": (shape - shape0).square().sum(),
            "placement_prior": d_log_scale.square() + d_translation.square().sum(),
        }
        if learned is not None:
            terms["learned_pose_prior"] = learned(pose0 + d_pose)
        if regress is not None:
            kp_world = regress @ world
            terms.update(keypoint_terms(camera.project(kp_world)[0], kp_world, keypoints, weights))
        terms["total"] = sum(getattr(weights, k) * v for k, v in terms.items())
        return terms, (shape, pose0 + d_pose, G, scale, translation)

    losses, best_step, state = _minimise(evaluate, optimizer, steps)
    return BodyFitResult(before=initial, after=_fitted(initial, names, state), losses=losses,
                         seconds=time.perf_counter() - start, best_step=best_step,
                         vertex_subset=tuple(int(i) for i in subset))


def _start_values(initial: BodyParams, names: Sequence[str], *, like: torch.Tensor) -> tuple:
    """``initial`` as tensors (dtype/device of ``like``): shape in (0, 1) and its logits, joint rotvecs of
    ``names`` ``(J, 3)``, global rotation matrix, translation (metres), normalisation scale and translation."""
    import roma

    def as_t(x) -> torch.Tensor:
        return torch.as_tensor(np.asarray(x, dtype=np.float64), dtype=like.dtype, device=like.device)

    shape0 = as_t([initial.shape.get(k, 0.5) for k in PHENOTYPES]).clamp(1e-3, 1 - 1e-3)
    logit0 = torch.log(shape0) - torch.log1p(-shape0)
    pose0 = as_t([initial.pose.get(j, (0.0, 0.0, 0.0)) for j in names]).reshape(len(names), 3)
    G0 = roma.rotvec_to_rotmat(as_t(initial.global_rotation))
    norm0 = initial.normalisation
    return (shape0, logit0, pose0, G0, as_t(initial.translation_m), float(norm0.scale),
            as_t(norm0.translation))


def _minimise(evaluate, optimizer: torch.optim.Optimizer, steps: int) -> tuple[tuple[dict[str, float], ...], int,
                                                                                 tuple]:
    """``steps`` optimiser steps on ``evaluate()``'s total; returns every evaluation's losses, the best step and
    its (detached) state. The final parameters are evaluated, not updated."""
    losses: list[dict[str, float]] = []
    best: tuple[float, int, tuple] | None = None
    for step in range(steps + 1):
        terms, state = evaluate()
        losses.append({k: float(v.detach()) for k, v in terms.items()})
        if best is None or losses[-1]["total"] < best[0]:
            best = (losses[-1]["total"], step, tuple(t.detach().clone() for t in state))
        if step == steps:
            break
        optimizer.zero_grad(set_to_none=True)
        terms["total"].backward()
        optimizer.step()
    return tuple(losses), best[1], best[2]


def _prior_input(initial: BodyParams, names: Sequence[str], prior: PosePrior | None, *, like: torch.Tensor
                 ) -> Callable[[torch.Tensor], torch.Tensor]:
    """The ``learned_pose_prior`` energy of ``prior`` (None: the tracked one) as a function of the optimised joint
    rotvecs ``(J, 3)`` (rows in ``names`` order): the prior's joints are taken from them, or fixed at ``initial``'s rotation (rest when it
    has none) where the fit does not optimise them."""
    if prior is None:
        prior = default_pose_prior()
    index = torch.tensor([names.index(j) if j in names else -1 for j in prior.joints], device=like.device)
    fixed = torch.as_tensor(np.asarray([initial.pose.get(j, (0.0, 0.0, 0.0)) for j in prior.joints],
                                       dtype=np.float64), dtype=like.dtype, device=like.device)
    optimised = (index >= 0)[:, None]

    def energy(pose: torch.Tensor) -> torch.Tensor:
        rows = torch.where(optimised, pose[index.clamp_min(0)], fixed)
        return prior.nll(rows.reshape(-1))

    return energy


def _coverage_pixels(mask: torch.Tensor, count: int, *, seed: int) -> torch.Tensor:
    """``(P, 2)`` float64 centres (image units) of up to ``count`` mask pixels drawn with ``seed``."""
    rng = np.random.default_rng(seed)
    on = np.argwhere(mask.detach().cpu().numpy() >= 0.5)
    pick = on[rng.choice(len(on), size=min(count, len(on)), replace=False)]
    H, W = mask.shape
    return torch.from_numpy(np.stack([(2 * pick[:, 1] + 1) / W - 1, (2 * pick[:, 0] + 1) / H - 1], -1))


def _keypoint_rows(body_model: AnnyBody, keypoints: KeypointTargets | None, *, like: torch.Tensor
                   ) -> torch.Tensor | None:
    """The keypoint regressor's rows ``(K, V)`` for ``keypoints``' names (dtype/device of ``like``), or None
    when there are no keypoints."""
    if keypoints is None or keypoints.count == 0:
        return None
    kp_names, kp_weights = keypoint_regressor(body_model)
    unknown = [n for n in keypoints.names if n not in kp_names]
    if unknown:
        raise ValueError(f"keypoints name {unknown}, not keypoints of the body model ({kp_names})")
    return kp_weights[[kp_names.index(n) for n in keypoints.names]].to(like.device, like.dtype)


def _fitted(initial: BodyParams, names: Sequence[str], state: tuple) -> BodyParams:
    """``initial`` with the optimised ``state`` (shape, joint rotvecs of ``names``, global rotation, scale,
    translation) written in."""
    shape, pose, G, scale, translation = state
    return replace(
        initial,
        shape={k: float(shape[i]) for i, k in enumerate(PHENOTYPES)},
        pose={**initial.pose, **{j: tuple(float(a) for a in pose[i]) for i, j in enumerate(names)}},
        global_rotation=tuple(float(a) for a in matrix_to_rotvec(G)),
        normalisation=Normalisation(scale=float(scale), translation=tuple(float(a) for a in translation)))
