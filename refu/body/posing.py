"""Differentiable posing of Anny for estimation and fitting: the bones the synthetic data poses
(:data:`POSED_JOINTS`), :func:`posed_vertices` (a lean twin of ``AnnyBody.forward``: vertices only, without the
per-vertex transforms and keypoints that triple its cost, tested to agree with it), the data's box placement
rule (:func:`box_placement`, ``refu.body.frames``) and the change to a source-canonical frame
(:func:`canonical_params`)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace

import torch

from refu.body.anny_backend import PHENOTYPES, AnnyBody
from refu.body.frames import BOX_MARGIN, TARGET_HEIGHT, Normalisation, R_world_anny
from refu.body.model import BodyParams

POSED_JOINTS: tuple[str, ...] = (
    "spine01", "spine03", "neck01", "head", "upperarm01.L", "upperarm01.R", "lowerarm01.L", "lowerarm01.R",
    "upperleg01.L", "upperleg01.R", "lowerleg01.L", "lowerleg01.R", "foot.L", "foot.R")
"""The Anny bones that ``refu.body.sampling`` poses (every other bone stays at rest in the data)."""


def posed_vertices(body: AnnyBody, shape: torch.Tensor, joint_rotations: torch.Tensor,
                   joint_names: Sequence[str], global_rotation: torch.Tensor) -> torch.Tensor:
    """Differentiable posed Anny vertices ``(B, V, 3)``: metres, our axes (Y up, facing +Z), no translation.

    shape ``(B, 6)`` phenotypes in ``PHENOTYPES`` order; joint_rotations ``(B, J, 3, 3)`` Anny local-ref
    rotations of the bones ``joint_names`` (others at rest); global_rotation ``(B, 3, 3)`` in our axes.
    Equals ``body.forward(...).vertices`` with the same rotations and zero translation."""
    B = shape.shape[0]
    if shape.ndim != 2 or shape.shape[1] != len(PHENOTYPES):
        raise ValueError(f"shape must be (B, {len(PHENOTYPES)}), got {tuple(shape.shape)}")
    if joint_rotations.shape != (B, len(joint_names), 3, 3):
        raise ValueError(f"joint_rotations must be (B, {len(joint_names)}, 3, 3), got {tuple(joint_rotations.shape)}")
    if global_rotation.shape != (B, 3, 3):
        raise ValueError(f"global_rotation must be (B, 3, 3), got {tuple(global_rotation.shape)}")
    names = body.joint_names
    unknown = [n for n in joint_names if n not in names]
    if unknown:
        raise ValueError(f"unknown Anny bones {unknown}")
    index = torch.tensor([names.index(n) for n in joint_names], device=shape.device)
    T = torch.eye(4, dtype=shape.dtype, device=shape.device).repeat(B, len(names), 1, 1)
    T[:, index, :3, :3] = joint_rotations.to(shape.dtype)
    out = body.model(pose_parameters=T, phenotype_kwargs={k: shape[:, i] for i, k in enumerate(PHENOTYPES)})
    G = global_rotation.to(shape.dtype) @ torch.as_tensor(R_world_anny, dtype=shape.dtype, device=shape.device)
    return out["vertices"] @ G.transpose(-1, -2)


def box_placement(metric_vertices: torch.Tensor, log_scale: torch.Tensor, offset: torch.Tensor
                  ) -> tuple[torch.Tensor, torch.Tensor]:
    """The data's normalisation rule applied to a posed body, corrected: scale ``(B,)`` world units per
    metre and translation ``(B, 3)`` such that ``world = scale * metric + translation``.

    metric_vertices ``(B, V, 3)`` (metres, our axes); log_scale ``(B,)`` multiplies the rule's scale by
    ``exp``; offset ``(B, 3)`` (world units) moves the body's bounding-box centre away from the origin."""
    lo, hi = metric_vertices.amin(1), metric_vertices.amax(1)
    extent = hi - lo
    rule = torch.minimum(TARGET_HEIGHT / extent[:, 1].clamp_min(1e-3),
                         (2.0 - 2.0 * BOX_MARGIN) / extent.amax(-1).clamp_min(1e-3))
    scale = rule * torch.exp(log_scale)
    return scale, offset - scale[:, None] * 0.5 * (lo + hi)


def canonical_params(params: BodyParams, source_yaw: float) -> BodyParams:
    """World-frame body parameters -> the source-canonical frame of ``source_yaw`` (degrees): the global
    rotation and the normalisation's translation turn by ``R_y(-source_yaw)``; vertices then equal
    ``world vertices @ source_canonical_rotation(source_yaw).T``."""
    from scipy.spatial.transform import Rotation

    if params.normalisation is None:
        raise ValueError("params must carry a normalisation into the box")
    R = Rotation.from_euler("y", -float(source_yaw), degrees=True)
    rot = (R * Rotation.from_rotvec(params.global_rotation)).as_rotvec()
    # The translation in metres is applied after the global rotation, so it turns as well.
    tm = R.apply(params.translation_m)
    norm = params.normalisation
    return replace(params, global_rotation=tuple(float(a) for a in rot), translation_m=tuple(float(a) for a in tm),
                   normalisation=Normalisation(scale=norm.scale,
                                               translation=tuple(float(a) for a in R.apply(norm.translation))))
