"""Frames of the live view: a field volume-rendered through a browser camera's rays, turned into the
background image (sRGB uint8) and depth (camera-frame z) Viser composites behind the meshes.

:func:`render_frame` renders any browser camera with a :class:`RayRenderer`: :class:`GuidedRenderer` (used
when the camera is still), which queries the field only near the surface its occupancy grid found
(:mod:`refu.rendering.guided`), or :class:`ExactRenderer`, which queries it along whole rays through
:func:`refu.rendering.volume.render_rays` (the reference); only the rays that cross the box, chunk by
chunk, polling ``should_stop`` between chunks so a newer camera interrupts a frame in flight.
:func:`render_cached_frame` renders from the grids cached by :func:`refu.rendering.cached.cache_field` (used
while the camera moves); that renderer takes refu cameras, so it serves views that orbit the origin
(:func:`refu_viewer.camera.orbit_camera`) and returns None for others, which then fall back to the still
frame's renderer. The render modes are the paper's quantities: composited colour c' (``rgb_composited``),
predicted colour c (``rgb``), occupancy (accumulated alpha), depth, gamma (the Fig. C code of
:func:`refu.pipeline.gamma_rgb`: red = predicted colour, green = source image, blue = back view) and the
warp (the volume-rendered source coordinates pi(p), coloured as :func:`refu.refine.warp.warp_to_image`).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Literal, Protocol

import cv2
import numpy as np
import torch

from refu.cameras import Camera
from refu.pipeline import gamma_rgb
from refu.refine.warp import warp_to_image
from refu.rendering.volume import VolumeRendererConfig, render_rays
from refu_viewer.camera import ViewCamera, ViewRays, orbit_camera
from refu_viewer.render_loop import Interrupted

RenderMode = Literal["c'", "c", "alpha", "depth", "gamma", "warp"]
RENDER_MODES: dict[str, str] = {
    "c'": "composited colour c'", "c": "predicted colour c", "alpha": "occupancy (alpha)", "depth": "depth",
    "gamma": "gamma (R = predicted, G = source, B = back)", "warp": "warp f (source coordinates)",
}
"""Mode -> label shown in the panel."""
_KEYS: dict[str, tuple[str, ...]] = {"c'": ("rgb_composited",), "c": ("rgb",), "alpha": (), "depth": (),
                                     "gamma": ("gamma",), "warp": ("uv_source",)}
_COLOUR_KEYS = ("rgb", "rgb_composited")
FAR_DEPTH = 160.0
"""Depth sent for empty pixels (inside Viser's 0-167.77 fixed-point range): behind every mesh."""
MASK_LEVEL = 0.5
"""Accumulated alpha from which a pixel counts as surface for the depth buffer."""


@dataclass(frozen=True, eq=False)
class RayPass:
    """Composited values along ``R`` rays."""

    values: Mapping[str, torch.Tensor]
    """Key -> (R, C): colour keys over the background, others premultiplied by the accumulated alpha."""
    acc: torch.Tensor
    """(R,) accumulated alpha."""
    t: torch.Tensor
    """(R,) expected ray parameter of the surface (world units along the unit direction), 0 on empty rays."""


class RayRenderer(Protocol):
    """Renders world rays ``(R, 3)`` with ``t`` in ``[near, far]`` ``(R,)`` and composites ``keys``."""

    name: str

    def __call__(self, origins: torch.Tensor, directions: torch.Tensor, near: torch.Tensor, far: torch.Tensor,
                 keys: Sequence[str]) -> RayPass: ...


@dataclass(frozen=True, eq=False)
class ExactRenderer:
    """The field's own volume rendering (``refu.rendering.volume``), deterministic."""

    query: Any
    """A point query (``FieldQuery``): points ``(1, N, 3)`` -> outputs with ``alpha`` and the keys."""
    config: VolumeRendererConfig
    """Sampling; ``perturb`` is switched off."""
    name: str = "exact"

    def __call__(self, origins, directions, near, far, keys) -> RayPass:
        out = render_rays(self.query, origins, directions, near, far, config=self.config.deterministic(),
                          values=tuple(keys))
        return RayPass(values=dict(out.values), acc=out.acc, t=out.depth)


class GuidedRenderer:
    """The field's own answers composited near its surface only (``refu.rendering.guided``): the still
    frame's renderer once the reconstruction has the field's occupancy grid. Its guide is built from the
    grid on the first frame (~0.3-0.7 s, once per field; a lock makes concurrent first frames build it once)
    and kept; the sample spacing is two voxels of a 256^3 grid, about the exact renderer's near the surface
    (one voxel cost 1.5-3x the time for no visible change)."""

    name = "guided"
    chunk_rays = 16384
    """Rays per call: its per-call cost (the guide's jumps) wants large chunks; ~0.2-0.4 s each here, so a newer
    camera still interrupts a frame quickly."""

    def __init__(self, query: Any, grid: Any, config: VolumeRendererConfig, *, n_samples: int = 128) -> None:
        """``query``: the field (``FieldQuery``); ``grid``: its ``OccupancyGrid``; ``config``: background and
        background keys as the exact renderer's."""
        self.query, self.grid, self.config, self.n_samples = query, grid, config, int(n_samples)
        self._guide = None
        self._lock = threading.Lock()

    def guide(self):
        """The :class:`refu.rendering.guided.OccupancyGuide` of the grid (built once)."""
        from refu.rendering.guided import guide_from_grid

        with self._lock:
            if self._guide is None:
                self._guide = guide_from_grid(self.grid)
            return self._guide

    def __call__(self, origins, directions, near, far, keys) -> RayPass:
        from refu.rendering.guided import render_rays_guided

        out = render_rays_guided(self.query, self.guide(), origins, directions, n_samples=self.n_samples,
                                 values=tuple(keys), background=self.config.background,
                                 background_keys=self.config.background_keys)
        return RayPass(values=dict(out.values), acc=out.acc, t=out.depth)


def still_renderer(query: Any, grid: Any, config: VolumeRendererConfig) -> RayRenderer:
    """The renderer of a still frame of ``query``: guided by its occupancy ``grid`` when there is one, else
    the exact renderer."""
    return ExactRenderer(query, config) if grid is None else GuidedRenderer(query, grid, config)


@dataclass(frozen=True, eq=False)
class Frame:
    """One background frame for a browser."""

    rgb: np.ndarray
    """(H, W, 3) uint8 sRGB, row 0 at the top."""
    depth: np.ndarray
    """(H, W) float32 camera-frame z (world units); :data:`FAR_DEPTH` where the field is empty."""
    mode: str
    """The render mode."""
    renderer: str
    """Which renderer made it ("exact" or "cached")."""
    seconds: float
    """Wall time spent rendering (colouring included, encoding excluded)."""


@torch.no_grad()
def render_frame(renderer: RayRenderer, rays: ViewRays, *, mode: RenderMode, chunk_rays: int | None = None,
                 background: Sequence[float] = (1.0, 1.0, 1.0), should_stop: Callable[[], bool] | None = None,
                 depth_range: tuple[float, float] | None = None) -> Frame:
    """Render ``rays`` in ``mode``; raises :class:`Interrupted` when ``should_stop()`` turns True between
    chunks of ``chunk_rays`` rays (default: the renderer's ``chunk_rays``, else 2048). Rays that miss the box
    [-1, 1]^3 are not rendered (they show ``background``).

    ``depth_range``: camera-frame z mapped to the ends of the depth colour map (default: where the rays
    meet the box)."""
    if mode not in _KEYS:
        raise ValueError(f"mode must be one of {sorted(_KEYS)}, got {mode!r}")
    t0 = time.perf_counter()
    chunk_rays = int(chunk_rays or getattr(renderer, "chunk_rays", 2048))
    H, W = rays.shape
    o = torch.as_tensor(rays.origins.reshape(-1, 3), dtype=torch.float32)
    d = torch.as_tensor(rays.directions.reshape(-1, 3), dtype=torch.float32)
    near, far = Camera().box_interval(o, d)  # the slab test reads only the rays, not the camera's pose
    hit = torch.nonzero(far > near + 1e-6).squeeze(1)
    keys = _KEYS[mode]
    R = o.shape[0]
    acc = o.new_zeros(R)
    t = o.new_zeros(R)
    bg = torch.as_tensor(background, dtype=torch.float32)
    # Rays that miss the box keep the background in colour modes, zeros elsewhere.
    values: dict[str, torch.Tensor | None] = {k: (bg.expand(R, bg.numel()).clone() if k in _COLOUR_KEYS else None)
                                              for k in keys}
    for start in range(0, hit.numel(), chunk_rays):
        if should_stop is not None and should_stop():
            raise Interrupted(f"frame superseded after {start} of {hit.numel()} rays")
        idx = hit[start:start + chunk_rays]
        out = renderer(o[idx], d[idx], near[idx], far[idx], keys)
        acc[idx] = out.acc.reshape(-1).to(acc.dtype)
        t[idx] = out.t.reshape(-1).to(t.dtype)
        for k in keys:
            v = out.values[k].reshape(idx.numel(), -1).to(torch.float32)
            if values[k] is None:
                values[k] = o.new_zeros(R, v.shape[1])
            values[k][idx] = v
    z = (t * torch.as_tensor(rays.z_per_t.reshape(-1), dtype=torch.float32)).numpy()
    acc_np = acc.numpy()
    if depth_range is None:
        zn = (near * torch.as_tensor(rays.z_per_t.reshape(-1), dtype=torch.float32)).numpy()
        zf = (far * torch.as_tensor(rays.z_per_t.reshape(-1), dtype=torch.float32)).numpy()
        inside = far.numpy() > near.numpy()
        depth_range = (float(zn[inside].min()), float(zf[inside].max())) if inside.any() else (0.0, 1.0)
    vals = {k: (v.numpy() if v is not None else np.zeros((R, 1), np.float32)) for k, v in values.items()}
    rgb = colour(mode, vals, acc_np, z, background=np.asarray(background, dtype=np.float32),
                 depth_range=depth_range)
    depth = np.where(acc_np > MASK_LEVEL, z, FAR_DEPTH).astype(np.float32)
    image = (np.clip(rgb, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8).reshape(H, W, 3)
    return Frame(rgb=image, depth=depth.reshape(H, W), mode=mode, renderer=renderer.name,
                 seconds=time.perf_counter() - t0)


def colour(mode: RenderMode, values: Mapping[str, np.ndarray], acc: np.ndarray, z: np.ndarray, *,
           background: np.ndarray, depth_range: tuple[float, float]) -> np.ndarray:
    """Per-ray display colours ``(R, 3)`` in [0, 1] of the composited ``values`` (key -> ``(R, C)``), the
    accumulated alpha ``acc (R,)`` and camera-frame depth ``z (R,)``."""
    a = acc[:, None]
    bg = background[None, :3]
    if mode == "c'":
        return values["rgb_composited"]
    if mode == "c":
        return values["rgb"]
    if mode == "alpha":
        return np.repeat(a, 3, axis=1)
    if mode == "depth":
        lo, hi = depth_range
        level = np.clip((z - lo) / max(hi - lo, 1e-6), 0.0, 1.0)
        mapped = cv2.applyColorMap((255 * (1.0 - level)).astype(np.uint8)[:, None], cv2.COLORMAP_TURBO)
        rgb = mapped[:, 0, ::-1].astype(np.float32) / 255.0
        return rgb * a + bg * (1.0 - a)
    normalised = {k: v / np.maximum(a, 1e-6) for k, v in values.items()}
    if mode == "gamma":
        g = normalised["gamma"]
        if g.shape[1] != 1 and g.shape[1] < 3:
            raise ValueError(f"the field's gamma has {g.shape[1]} channels; expected 1 (initial), 3 (fusion) "
                             f"or T + 2 (the 4-view fusion: source, T target views, predicted colour)")
        # gamma_rgb: red = predicted colour, green = source, blue = the target views' (summed) weight.
        return gamma_rgb("initial" if g.shape[1] == 1 else "fused", np.clip(g, 0.0, 1.0)) * a + bg * (1.0 - a)
    if mode == "warp":
        flow = torch.from_numpy(np.ascontiguousarray(normalised["uv_source"].T[None, :, :, None]))
        mask = torch.from_numpy((acc > MASK_LEVEL).astype(np.float32)[None, None, :, None])
        return warp_to_image(flow, mask=mask)[0, :, :, 0].numpy().T
    raise ValueError(f"unknown render mode {mode!r}")


@torch.no_grad()
def render_cached_frame(volume: Any, view: ViewCamera, *, height: int, mode: RenderMode,
                        background: Sequence[float] = (1.0, 1.0, 1.0)) -> Frame | None:
    """``view`` rendered from a ``refu.rendering.cached.CachedVolume``, or None when the view does not orbit
    the origin (panned) or the volume lacks the mode's values."""
    from refu.rendering.cached import render_cached

    if mode not in _KEYS:
        raise ValueError(f"mode must be one of {sorted(_KEYS)}, got {mode!r}")
    crop = orbit_camera(view, height)
    keys = _KEYS[mode]
    if crop is None or any(k not in volume.keys for k in keys):
        return None
    t0 = time.perf_counter()
    out = render_cached(volume, crop.camera, values=keys, background=tuple(background))
    rows, cols = crop.rows, crop.cols
    acc = out.acc[rows, cols].reshape(-1).float().numpy()
    z = out.depth[rows, cols].reshape(-1).float().numpy()
    vals = {k: out.values[k][:, rows, cols].reshape(out.values[k].shape[0], -1).T.float().numpy() for k in keys}
    H, W = out.acc[rows, cols].shape
    d = crop.camera.distance
    rgb = colour(mode, vals, acc, z, background=np.asarray(background, dtype=np.float32),
                 depth_range=(max(d - 1.8, 1e-3), d + 1.8))
    depth = np.where(acc > MASK_LEVEL, z, FAR_DEPTH).astype(np.float32)
    image = (np.clip(rgb, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8).reshape(H, W, 3)
    return Frame(rgb=image, depth=depth.reshape(H, W), mode=mode, renderer="cached",
                 seconds=time.perf_counter() - t0)
