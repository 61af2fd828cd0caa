"""Rotation maths of the body prior, batched in torch: the continuous 6D representation, rotations about +Y
and the yaw of a rotation (the way a body faces) and its sector, axis-angle, the shortest arc between two
directions and the rotation of a body frame given by its left and up axes. Used by the body estimator
(``refu.inputs.body_estimator``), body reference optimisation (``refu.inputs.body_fit``), the landmark
initialisation (``refu.inputs.landmark_init``) and the body estimator's training; world frame of
``refu.cameras`` (+Y up, facing +Z)."""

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


def shortest_arc(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """``(..., 3)`` directions ``a``, ``b`` (any length > 0) -> ``(..., 3, 3)`` the smallest rotation taking ``a``'s
    direction to ``b``'s (no twist about them). Opposite directions turn by 180 degrees about an axis
    perpendicular to ``a``."""
    a = a / a.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    b = b / b.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    v = torch.linalg.cross(a, b, dim=-1)
    c = (a * b).sum(-1)
    # Opposite directions: any perpendicular axis will do; take the one through the smallest component of a.
    e = torch.zeros_like(a).scatter_(-1, a.abs().argmin(-1, keepdim=True), 1.0)
    axis = torch.linalg.cross(a, e, dim=-1)
    axis = axis / axis.norm(dim=-1, keepdim=True)
    opposite = c < -1.0 + 1e-9
    eye = torch.eye(3, dtype=a.dtype, device=a.device).expand(*a.shape[:-1], 3, 3)
    K = _skew(v)
    R = eye + K + K @ K / (1.0 + c).clamp_min(1e-12)[..., None, None]
    flip = 2.0 * axis[..., :, None] * axis[..., None, :] - eye
    return torch.where(opposite[..., None, None], flip, R)


def frame_from_axes(left: torch.Tensor, up: torch.Tensor) -> torch.Tensor:
    """``(..., 3)`` a body's left and up directions (not necessarily orthogonal) -> ``(..., 3, 3)`` the rotation
    whose columns are its left (+X), up (+Y, made orthogonal to left) and forward (+Z = left x up) axes: the
    rotation taking a body at rest (left +X, up +Y, facing +Z) to one with these axes."""
    x = left / left.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    z = torch.linalg.cross(x, up, dim=-1)
    z = z / z.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    y = torch.linalg.cross(z, x, dim=-1)
    return torch.stack([x, y, z], dim=-1)


def _skew(v: torch.Tensor) -> torch.Tensor:
    """``(..., 3)`` -> ``(..., 3, 3)`` the cross-product matrix ``[v]x``."""
    z = torch.zeros_like(v[..., 0])
    return torch.stack([z, -v[..., 2], v[..., 1], v[..., 2], z, -v[..., 0], -v[..., 1], v[..., 0], z],
                       dim=-1).reshape(*v.shape[:-1], 3, 3)
