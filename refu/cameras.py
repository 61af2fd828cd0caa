"""Camera models, the projection pi and ray generation: the one place the project's frames are defined.

World frame: right-handed, +Y up, the subject faces +Z (towards the source camera), +X is the
subject's left (the viewer's right in the source view). Subjects live in the box [-1, 1]^3.

A view is named by its yaw about +Y (degrees): yaw 0 is the source camera on the +Z axis looking
towards -Z, yaw 180 the back view, yaw 90 a camera on the +X side. Pitch (degrees) raises the camera
above the horizon (positive looks down on the subject).

Camera frame: OpenCV style, x right, y down, z forward. Image coordinates for sampling are normalised
to [-1, 1] with x right and y down (``grid_sample`` with ``align_corners=False``): pixel ``i`` of ``W``
has its centre at ``-1 + (2 i + 1) / W``.

Both models share ``half_extent``: the half-size of the square the image covers on the plane through
the origin facing the camera, in world units. Orthographic: ``uv = xy_cam / half_extent``.
Perspective (PaMIR-style far camera with a long focal length): ``uv = xy_cam / z_cam * distance /
half_extent``, so both models agree on that plane and differ only by depth.

Functions take numpy arrays or torch tensors (points ``(..., 3)``) and return the same kind, on the
same device and in the same dtype.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Literal

import numpy as np
import torch

CameraModel = Literal["perspective", "orthographic"]


def rotation_y(angle_deg: float) -> np.ndarray:
    """(3, 3) rotation about +Y by ``angle_deg`` (right-handed: +Z turns towards +X)."""
    a = math.radians(angle_deg)
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rotation_x(angle_deg: float) -> np.ndarray:
    """(3, 3) rotation about +X by ``angle_deg`` (right-handed: +Y turns towards +Z)."""
    a = math.radians(angle_deg)
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


@dataclass(frozen=True)
class Camera:
    """A camera looking at the world origin from ``distance`` along the direction given by yaw/pitch."""

    model: CameraModel = "perspective"
    """Projection model."""
    yaw: float = 0.0
    """Degrees about +Y; 0 = source view (camera on +Z), 180 = back view."""
    pitch: float = 0.0
    """Degrees above the horizon; the camera looks down on the subject when positive."""
    distance: float = 10.0
    """Camera centre's distance from the origin (world units); for orthographic it only sets near/far."""
    half_extent: float = 1.0
    """Half-size of the square the image covers on the plane through the origin (world units)."""
    resolution: int = 512
    """Square image size in pixels."""

    def __post_init__(self) -> None:
        if self.model not in ("perspective", "orthographic"):
            raise ValueError(f"camera model must be 'perspective' or 'orthographic', got {self.model!r}")
        if self.distance <= 1.0 and self.model == "perspective":
            raise ValueError(f"perspective camera distance must exceed 1 (the box), got {self.distance}")
        if self.half_extent <= 0 or self.resolution <= 0:
            raise ValueError("half_extent and resolution must be positive")

    # ----------------------------------------------------------------------------------- frames
    @property
    def R_world_cam(self) -> np.ndarray:
        """(3, 3) rotation whose columns are the camera's x (right), y (down), z (forward) in world."""
        # Yaw-0 camera: right = +X, down = -Y, forward = -Z. Pitch tilts it about its own x axis first.
        base = np.diag([1.0, -1.0, -1.0])
        return rotation_y(self.yaw) @ rotation_x(-self.pitch) @ base

    @property
    def centre(self) -> np.ndarray:
        """(3,) camera centre in world coordinates."""
        return -self.distance * self.R_world_cam[:, 2]

    @property
    def T_world_cam(self) -> np.ndarray:
        """(4, 4) camera-to-world transform."""
        T = np.eye(4)
        T[:3, :3] = self.R_world_cam
        T[:3, 3] = self.centre
        return T

    @property
    def T_cam_world(self) -> np.ndarray:
        """(4, 4) world-to-camera transform."""
        return np.linalg.inv(self.T_world_cam)

    def with_yaw(self, yaw: float) -> Camera:
        """The same camera moved to another yaw."""
        return replace(self, yaw=yaw)

    def with_resolution(self, resolution: int) -> Camera:
        """The same camera with another image size."""
        return replace(self, resolution=resolution)

    # ------------------------------------------------------------------------------ projection
    def world_to_camera(self, points):
        """Points ``(..., 3)`` in world -> camera frame (same array type)."""
        R_cam_world = self.R_world_cam.T  # the inverse of a rotation, without T_cam_world's general inverse
        R, t = _as_like(R_cam_world, points), _as_like(-R_cam_world @ self.centre, points)
        return points @ R.T + t

    def project(self, points):
        """pi(p): world points ``(..., 3)`` -> normalised image coordinates ``(..., 2)`` in [-1, 1] inside
        the image (x right, y down), and camera depth ``(...)`` (z in the camera frame)."""
        pc = self.world_to_camera(points)
        z = pc[..., 2]
        if self.model == "orthographic":
            uv = pc[..., :2] / self.half_extent
        else:
            scale = self.distance / self.half_extent
            uv = pc[..., :2] * (scale / _clamp_min(z, 1e-6))[..., None]
        return uv, z

    def unproject(self, uv, depth):
        """Inverse of :meth:`project`: normalised coordinates ``(..., 2)`` and camera depth ``(...)``
        -> world points ``(..., 3)``."""
        if self.model == "orthographic":
            xy = uv * self.half_extent
        else:
            xy = uv * (depth * (self.half_extent / self.distance))[..., None]
        pc = _stack_like([xy[..., 0], xy[..., 1], depth], uv)
        R, t = _as_like(self.R_world_cam, uv), _as_like(self.centre, uv)
        return pc @ R.T + t

    # ------------------------------------------------------------------------------------ rays
    def pixel_centres(self) -> np.ndarray:
        """(H, W, 2) normalised coordinates of every pixel centre (x right, y down)."""
        r = self.resolution
        c = (2.0 * np.arange(r) + 1.0) / r - 1.0
        u, v = np.meshgrid(c, c, indexing="xy")
        return np.stack([u, v], axis=-1)

    def rays(self, uv=None):
        """Rays through normalised image coordinates ``uv (..., 2)`` (default: every pixel centre,
        ``(H, W, 2)``). Returns world ``origins (..., 3)`` and unit ``directions (..., 3)``.

        Perspective rays start at the camera centre; orthographic rays start on the plane at
        ``distance`` behind the origin, so both reach the box at a positive ray parameter."""
        if uv is None:
            uv = self.pixel_centres()
        R = _as_like(self.R_world_cam, uv)
        if self.model == "orthographic":
            xy = uv * self.half_extent
            zeros = xy[..., 0] * 0.0
            local = _stack_like([xy[..., 0], xy[..., 1], zeros], uv)
            origins = local @ R.T + _as_like(self.centre, uv)
            directions = (zeros[..., None] + 1.0) * R[:, 2]
        else:
            ones = uv[..., 0] * 0.0 + 1.0
            local = _stack_like([uv[..., 0] * self.half_extent / self.distance,
                                 uv[..., 1] * self.half_extent / self.distance, ones], uv)
            directions = local @ R.T
            directions = directions / _norm(directions)[..., None]
            origins = ones[..., None] * _as_like(self.centre, uv)
        return origins, directions

    def box_interval(self, origins, directions, bound: float = 1.0):
        """Ray parameters ``(near, far)`` where rays enter and leave the box [-bound, bound]^3 (slab
        method); rays that miss get ``near = far``. Shapes ``(...)``."""
        inv = 1.0 / _where_small(directions)
        t0 = (-bound - origins) * inv
        t1 = (bound - origins) * inv
        lo = _minimum(t0, t1)
        hi = _maximum(t0, t1)
        near = _clamp_min(lo.amax(-1) if isinstance(lo, torch.Tensor) else lo.max(-1), 0.0)
        far = hi.amin(-1) if isinstance(hi, torch.Tensor) else hi.min(-1)
        far = _maximum(far, near)
        return near, far


# --------------------------------------------------------------------- array-type helpers
def _as_like(a: np.ndarray, like):
    if isinstance(like, torch.Tensor):
        return torch.as_tensor(a, dtype=like.dtype, device=like.device)
    return np.asarray(a, dtype=np.result_type(like, np.float32) if np.asarray(like).dtype.kind == "f" else np.float64)


def _stack_like(items, like):
    if isinstance(like, torch.Tensor):
        return torch.stack(items, dim=-1)
    return np.stack(items, axis=-1)


def _clamp_min(x, lo: float):
    return x.clamp_min(lo) if isinstance(x, torch.Tensor) else np.maximum(x, lo)


def _norm(x):
    return torch.linalg.norm(x, dim=-1) if isinstance(x, torch.Tensor) else np.linalg.norm(x, axis=-1)


def _minimum(a, b):
    return torch.minimum(a, b) if isinstance(a, torch.Tensor) else np.minimum(a, b)


def _maximum(a, b):
    return torch.maximum(a, b) if isinstance(a, torch.Tensor) else np.maximum(a, b)


def _where_small(d, eps: float = 1e-12):
    if isinstance(d, torch.Tensor):
        return torch.where(d.abs() < eps, torch.full_like(d, eps), d)
    return np.where(np.abs(d) < eps, eps, d)
