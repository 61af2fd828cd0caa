"""Bilinear/trilinear feature sampling S(F, .): the one place the index order of feature maps and volumes
is tied to image and world coordinates.

Two different frames meet here, and they differ in the direction of y:

- **Images** ``(B, C, H, W)`` are indexed by *image* coordinates ``uv`` in [-1, 1] with x right and
  **y down** (``refu.cameras``): ``uv = (-1, -1)`` is the top-left corner of the top-left pixel, and
  pixel ``(row i, column j)`` has its centre at ``u = -1 + (2 j + 1) / W``, ``v = -1 + (2 i + 1) / H``.
  ``uv`` comes from ``Camera.project`` (pi(p)).
- **Volumes** ``(B, C, D, H, W)`` are indexed by *world* coordinates ``(x, y, z)`` in the box
  ``[-bound, bound]^3`` with world **+Y up** and no flip: voxel ``[d, h, w]`` is centred at
  ``x = bound * (-1 + (2 w + 1) / W)``, ``y = bound * (-1 + (2 h + 1) / H)``,
  ``z = bound * (-1 + (2 d + 1) / D)``. So W runs along +X, H along **+Y** (h = 0 is the *bottom* slab
  of the box: a slice ``V[..., d, :, :]`` shown as a picture with row 0 on top is upside down) and D
  along +Z (d = 0 is the back, furthest from the source camera). :func:`voxel_centres` gives these
  centres; whoever builds a volume (the body voxeliser) must fill it in this order.

Both use ``grid_sample`` with ``align_corners=False`` (pixel/voxel *edges* at +-1). Pure functions.
"""

from __future__ import annotations

from typing import Literal

import torch
import torch.nn.functional as F

PaddingMode = Literal["border", "zeros"]


def sample_image(
    feature: torch.Tensor,
    uv: torch.Tensor,
    *,
    padding_mode: PaddingMode = "border",
) -> torch.Tensor:
    """S(F, uv): bilinear samples of an image-space feature map.

    Args:
        feature: ``(B, C, H, W)`` feature map (or image), row 0 at the top.
        uv: ``(B, N, 2)`` normalised image coordinates (x right, y down, [-1, 1] covers the image,
            ``align_corners=False``), e.g. pi(p) from ``Camera.project``.
        padding_mode: outside the image, ``"border"`` repeats the edge value (PaMIR), ``"zeros"``
            returns 0.

    Returns:
        ``(B, N, C)`` sampled features, same dtype/device as ``feature``.
    """
    if feature.ndim != 4:
        raise ValueError(f"feature must be (B, C, H, W), got shape {tuple(feature.shape)}")
    if uv.ndim != 3 or uv.shape[-1] != 2 or uv.shape[0] != feature.shape[0]:
        raise ValueError(
            f"uv must be (B, N, 2) with B = {feature.shape[0]} (feature's batch), got {tuple(uv.shape)}"
        )
    grid = uv.to(feature.dtype).unsqueeze(2)  # (B, N, 1, 2): grid[..., 0] indexes W, [..., 1] indexes H
    out = F.grid_sample(feature, grid, mode="bilinear", padding_mode=padding_mode, align_corners=False)
    return out.squeeze(-1).transpose(1, 2)  # (B, C, N, 1) -> (B, N, C)


def sample_volume(
    volume: torch.Tensor,
    points: torch.Tensor,
    *,
    bound: float = 1.0,
    padding_mode: PaddingMode = "border",
) -> torch.Tensor:
    """S(F_V, p): trilinear samples of a world-aligned feature volume at world points.

    Args:
        volume: ``(B, C, D, H, W)`` with W along world +X, H along world +Y (up, not flipped), D along
            world +Z; the volume spans ``[-bound, bound]^3`` (``align_corners=False``).
        points: ``(B, N, 3)`` world points ``(x, y, z)``.
        bound: half-size of the box the volume covers (world units).
        padding_mode: outside the box, ``"border"`` repeats the face value, ``"zeros"`` returns 0.

    Returns:
        ``(B, N, C)`` sampled features, same dtype/device as ``volume``.
    """
    if volume.ndim != 5:
        raise ValueError(f"volume must be (B, C, D, H, W), got shape {tuple(volume.shape)}")
    if points.ndim != 3 or points.shape[-1] != 3 or points.shape[0] != volume.shape[0]:
        raise ValueError(
            f"points must be (B, N, 3) with B = {volume.shape[0]} (volume's batch), got {tuple(points.shape)}"
        )
    if bound <= 0:
        raise ValueError(f"bound must be positive, got {bound}")
    # grid_sample's last component order is (W, H, D) = (x, y, z): world coordinates pass straight in.
    grid = (points.to(volume.dtype) / bound)[:, :, None, None, :]  # (B, N, 1, 1, 3)
    out = F.grid_sample(volume, grid, mode="bilinear", padding_mode=padding_mode, align_corners=False)
    return out.reshape(volume.shape[0], volume.shape[1], -1).transpose(1, 2)  # (B, N, C)


def voxel_centres(
    shape: tuple[int, int, int],
    *,
    bound: float = 1.0,
    dtype: torch.dtype = torch.float32,
    device: torch.device | str | None = None,
) -> torch.Tensor:
    """World centres of every voxel of a ``(D, H, W)`` volume in the order :func:`sample_volume` reads.

    Returns ``(D, H, W, 3)`` with ``[d, h, w] = (x(w), y(h), z(d))``, each coordinate
    ``bound * (-1 + (2 i + 1) / n)``.
    """
    if len(shape) != 3 or min(shape) <= 0:
        raise ValueError(f"shape must be three positive sizes (D, H, W), got {shape}")
    D, H, W = shape

    def centres(n: int) -> torch.Tensor:
        return bound * ((2.0 * torch.arange(n, dtype=dtype, device=device) + 1.0) / n - 1.0)

    z, y, x = torch.meshgrid(centres(D), centres(H), centres(W), indexing="ij")
    return torch.stack([x, y, z], dim=-1)
