"""Rotation maths of the body prior, batched in torch: the continuous 6D representation, rotations about +Y
and the yaw of a rotation (the way a body faces) and its sector, axis-angle. Used by the body estimator
(``refu.inputs.body_estimator``), body reference optimisation (``refu.inputs.body_fit``) and the body
estimator's training; world frame of ``refu.cameras`` (+Y up, facing +Z)."""

from __future__ import annotations

import torch


def rotation_6d_to_matrix(d6: torch.Tensor) -> torch.Tensor:
    """``(..., 6)`` two stacked columns -> ``(..., 3, 3)`` rotation (Gram-Schmidt, continuous)."""
    import roma

    return roma.special_gramschmidt(torch.stack([d6[..., :3], d6[..., 3:]], dim=-1), epsilon=1e-8)


def rotation_y(angle_deg: torch.Tensor) -> torch.Tensor:
    """``(...)`` degrees -> ``(..., 3, 3)`` rotations about +Y (``refu.cameras.rotation_y``, batched)."""
    a = torch.deg2rad(angle_deg)
    c, s, z, o = torch.cos(a), torch.sin(a), torch.zeros_like(a), torch.ones_like(a)
    return torch.stack([c, z, s, z, o, z, -s, z, c], dim=-1).reshape(*a.shape, 3, 3)


def yaw_of(R: torch.Tensor) -> torch.Tensor:
    """``(..., 3, 3)`` rotations -> ``(...)`` yaw in degrees of the rotated +Z (the way the body faces)."""
    return torch.rad2deg(torch.atan2(R[..., 0, 2], R[..., 2, 2]))


def yaw_bin(R: torch.Tensor, bins: int) -> torch.Tensor:
    """``(..., 3, 3)`` rotations -> ``(...)`` int64 index of the nearest of ``bins`` yaw-sector centres."""
    return torch.round(yaw_of(R) * (bins / 360.0)).long() % bins


def matrix_to_rotvec(R: torch.Tensor) -> torch.Tensor:
    """``(..., 3, 3)`` rotations -> ``(..., 3)`` axis-angle (radians)."""
    import roma

    return roma.rotmat_to_rotvec(R)
