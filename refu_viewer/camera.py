"""The browser's camera in refu's world frame: Viser's client camera state as a frozen :class:`ViewCamera`,
rays through its pixels, and the camera poses of refu's named views (front, side, back) for the buttons.

Viser reports a client camera as ``position`` (world), ``wxyz`` (the rotation ``R_world_cam`` as a
quaternion), ``fov`` (vertical field of view, radians) and ``aspect`` (width / height). Its camera frame is
OpenCV's, x right, y down, z forward, the same as :mod:`refu.cameras`, and the app sets Viser's up
direction to +Y, so Viser's world *is* refu's world (+Y up, subject facing +Z, box [-1, 1]^3) and no axis
swap happens anywhere. The background image Viser draws behind the scene is stretched over the whole
viewport, so a frame of ``H`` rows has ``round(H * aspect)`` columns and pixel centres at
``-1 + (2 i + 1) / W`` (x) and ``-1 + (2 j + 1) / H`` (y), as refu's normalised image coordinates.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Literal

import numpy as np
import viser.transforms as vtf

from refu.cameras import Camera

NamedView = Literal["front", "side", "back", "start"]
NAMED_YAWS: dict[str, float] = {"front": 0.0, "side": 90.0, "back": 180.0, "start": 35.0}
"""Yaw of each named view from the source camera. ``start`` (a browser's first view) is turned 35 degrees so the
meshes show beside the source camera's frustum and image instead of behind them."""
"""Yaw about +Y of each named view (refu's convention: 0 = source camera on +Z)."""


@dataclass(frozen=True)
class ViewCamera:
    """One browser camera: a perspective pinhole anywhere in the world frame."""

    position: tuple[float, float, float]
    """Camera centre in world units."""
    wxyz: tuple[float, float, float, float]
    """Unit quaternion of ``R_world_cam`` (camera x right, y down, z forward, in world)."""
    fov: float
    """Vertical field of view in radians, in (0, pi)."""
    aspect: float
    """Viewport width / height."""

    def __post_init__(self) -> None:
        if len(self.position) != 3 or len(self.wxyz) != 4:
            raise ValueError(f"position must have 3 values and wxyz 4, got {self.position} and {self.wxyz}")
        if not 0.0 < self.fov < math.pi:
            raise ValueError(f"fov must lie in (0, pi) radians, got {self.fov}")
        if not self.aspect > 0.0:
            raise ValueError(f"aspect must be positive, got {self.aspect}")
        if not np.all(np.isfinite([*self.position, *self.wxyz])):
            raise ValueError("position and wxyz must be finite")

    @classmethod
    def from_client(cls, camera) -> ViewCamera:
        """The state of a Viser ``CameraHandle`` (``client.camera``), copied."""
        return cls(position=tuple(float(v) for v in camera.position), wxyz=tuple(float(v) for v in camera.wxyz),
                   fov=float(camera.fov), aspect=float(camera.aspect))

    @property
    def R_world_cam(self) -> np.ndarray:
        """(3, 3) rotation whose columns are the camera's x (right), y (down), z (forward) in world."""
        return vtf.SO3(np.asarray(self.wxyz, dtype=np.float64)).as_matrix()

    def frame_size(self, height: int) -> tuple[int, int]:
        """``(H, W)`` of a frame ``height`` rows tall that fills this viewport."""
        if height < 1:
            raise ValueError(f"height must be a positive number of rows, got {height}")
        return int(height), max(1, int(round(height * self.aspect)))

    def is_near(self, other: ViewCamera | None, *, tolerance: float = 1e-4) -> bool:
        """Whether ``other`` is (almost) the same view: a camera that stopped moving."""
        if other is None:
            return False
        a = np.array([*self.position, *self.wxyz, self.fov, self.aspect])
        b = np.array([*other.position, *other.wxyz, other.fov, other.aspect])
        # q and -q are the same rotation.
        b_flip = np.array([*other.position, *(-np.asarray(other.wxyz)), other.fov, other.aspect])
        return bool(min(np.abs(a - b).max(), np.abs(a - b_flip).max()) <= tolerance)


@dataclass(frozen=True, eq=False)
class ViewRays:
    """Rays through every pixel centre of a frame, rows top to bottom, columns left to right."""

    origins: np.ndarray
    """(H, W, 3) world ray origins (the camera centre)."""
    directions: np.ndarray
    """(H, W, 3) world unit directions."""
    z_per_t: np.ndarray
    """(H, W) camera-frame z gained per unit of ray parameter (``direction . forward``): depth = t * z_per_t."""

    @property
    def shape(self) -> tuple[int, int]:
        """``(H, W)``."""
        return self.origins.shape[:2]


def view_rays(view: ViewCamera, height: int) -> ViewRays:
    """Rays of a frame ``height`` rows tall (width from the aspect) through ``view``'s pixel centres."""
    H, W = view.frame_size(height)
    tan_y = math.tan(0.5 * view.fov)
    u = ((2.0 * np.arange(W) + 1.0) / W - 1.0) * tan_y * view.aspect
    v = ((2.0 * np.arange(H) + 1.0) / H - 1.0) * tan_y
    uu, vv = np.meshgrid(u, v, indexing="xy")
    local = np.stack([uu, vv, np.ones_like(uu)], axis=-1)
    norm = np.linalg.norm(local, axis=-1)
    directions = (local / norm[..., None]) @ view.R_world_cam.T
    origins = np.broadcast_to(np.asarray(view.position, dtype=np.float64), directions.shape).copy()
    return ViewRays(origins=origins, directions=directions, z_per_t=1.0 / norm)


def view_of_camera(camera: Camera, *, aspect: float = 1.0) -> ViewCamera:
    """The browser camera that sees what refu's ``camera`` sees (perspective; an orthographic camera is
    approximated by a pinhole at its distance with the same extent on the plane through the origin)."""
    fov = 2.0 * math.atan(camera.half_extent / camera.distance)
    wxyz = vtf.SO3.from_matrix(camera.R_world_cam).wxyz
    return ViewCamera(position=tuple(float(v) for v in camera.centre), wxyz=tuple(float(v) for v in wxyz),
                      fov=fov, aspect=float(aspect))


def named_view(source: Camera, name: NamedView, *, margin: float = 1.15) -> ViewCamera:
    """The source camera turned to the named view's yaw (pitch kept), its extent widened by ``margin`` so
    the whole box shows."""
    if name not in NAMED_YAWS:
        raise ValueError(f"name must be one of {sorted(NAMED_YAWS)}, got {name!r}")
    cam = replace(source.with_yaw((source.yaw + NAMED_YAWS[name]) % 360.0), half_extent=source.half_extent * margin)
    return view_of_camera(cam)


@dataclass(frozen=True)
class SquareCrop:
    """A browser view as a square refu :class:`Camera` and the centred part of its image the viewport shows."""

    camera: Camera
    """Yaw/pitch/distance of the view, square image covering the viewport's wider side."""
    rows: slice
    """Rows of the square image inside the viewport."""
    cols: slice
    """Columns of the square image inside the viewport."""


def orbit_camera(view: ViewCamera, height: int, *, tolerance: float = 1e-3) -> SquareCrop | None:
    """``view`` as a refu camera when it looks at the world origin with +Y up and no roll (how Viser's
    orbit controls move unless the user pans), else None. The square image spans the viewport's wider
    side; ``rows``/``cols`` crop it to the viewport (``height`` rows when the viewport is wide)."""
    p = np.asarray(view.position, dtype=np.float64)
    distance = float(np.linalg.norm(p))
    if distance <= 1.0 + 1e-6:
        return None  # inside the box: a refu perspective camera needs distance > 1
    yaw = math.degrees(math.atan2(p[0], p[2]))
    pitch = math.degrees(math.asin(np.clip(p[1] / distance, -1.0, 1.0)))
    if abs(pitch) > 89.0:
        return None
    h = distance * math.tan(0.5 * view.fov)
    H, W = view.frame_size(height)
    size = max(H, W)
    cam = Camera(model="perspective", yaw=yaw, pitch=pitch, distance=distance,
                 half_extent=h * max(view.aspect, 1.0), resolution=size)
    if np.abs(cam.R_world_cam - view.R_world_cam).max() > tolerance:
        return None
    # Keep the crop centred: trim an even count of pixels so crop and square share pixel centres.
    keep_rows = size - 2 * ((size - H) // 2)
    keep_cols = size - 2 * ((size - W) // 2)
    r0, c0 = (size - keep_rows) // 2, (size - keep_cols) // 2
    return SquareCrop(camera=cam, rows=slice(r0, r0 + keep_rows), cols=slice(c0, c0 + keep_cols))
