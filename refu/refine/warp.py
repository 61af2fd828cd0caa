"""The front-to-back warp and the coarse back view (paper 3.3.1, first paragraph): the initial field seen
from the back, and the map that tells each back pixel where to look in the source image.

:func:`render_back_view` volume-renders the initial field (any :class:`~refu.rendering.volume.PointQuery`,
e.g. ``ImplicitField.query_fn``) from a target camera, the source camera turned about +Y by
``target.yaw`` (180 = the back view; any yaw works, so the 4-view variant is the same call). It
composites, with occupancy as alpha (eq. 5), the colour c' (``rgb_composited``) into the coarse back
view I'_trg and the source-image coordinates pi_src(p) (``uv_source``) into the warp f. The warp is
normalised by the accumulated alpha, so it is a coordinate (``composite_normalised``), not a coordinate
times opacity; the mask is the accumulated alpha thresholded at tau (0.5). Off the mask the warp holds
:data:`OUTSIDE_FLOW` = -2 in both channels: ``grid_sample`` with zero padding reads exactly 0 there
(bilinear and nearest), and :func:`warp` also recognises it. :func:`warp` resamples source features or
the source image into the target view along f; :func:`resize_flow` brings f to another resolution and
:func:`warp_to_image` colour-codes it for display. All images are ``(B, C, H, W)``, row 0 at the top;
coordinates are ``refu.cameras``' normalised image coordinates (x right, y down, ``align_corners=False``).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Literal

import torch
import torch.nn.functional as F

from refu.cameras import Camera
from refu.rendering.guided import OccupancyGuide, render_rays_guided
from refu.rendering.volume import PointQuery, VolumeRendererConfig, reference_tensor, render_rays

OUTSIDE_FLOW = -2.0
"""The warp's value (both channels) at target pixels off the mask. It lies a whole image width outside
[-1, 1], so bilinear or nearest ``grid_sample`` with ``padding_mode="zeros"`` reads no source pixel
there (every tap it would blend is out of bounds), and :func:`warp` treats it as "outside"."""

WarpMode = Literal["bilinear", "nearest"]


@dataclass(frozen=True, eq=False)
class BackView:
    """The initial field rendered from one target view per subject (``B`` subjects, ``H x W`` pixels).

    Always batched, B = 1 for one subject; every image is ``(B, C, H, W)`` as :func:`warp` takes it."""

    coarse_back: torch.Tensor
    """``(B, 3, H, W)`` I'_trg: composited c' (``rgb_composited``), sRGB, over the renderer's background
    (``config.background``, white by default; premultiplied when the config has no background)."""
    alpha: torch.Tensor
    """``(B, 1, H, W)`` accumulated alpha (occupancy-based opacity) in [0, 1]."""
    mask: torch.Tensor
    """``(B, 1, H, W)`` float 0/1: ``alpha > tau``."""
    warp: torch.Tensor
    """``(B, 2, H, W)`` f: the visible surface's source-image coordinates pi_src(p) (x then y, [-1, 1] inside
    the source image, x right, y down); :data:`OUTSIDE_FLOW` off the mask."""
    depth: torch.Tensor
    """``(B, 1, H, W)`` target-camera z (world units) of the expected surface point, 0 where alpha is 0."""
    camera: tuple[Camera, ...]
    """The target camera of each subject (length B), at the rendered resolution."""
    tau: float
    """The threshold that made ``mask``."""

    @property
    def batch_size(self) -> int:
        """B, the number of subjects."""
        return self.warp.shape[0]

    @property
    def resolution(self) -> tuple[int, int]:
        """(H, W) of the rendered view."""
        return tuple(self.warp.shape[-2:])


def target_camera(source_camera: Camera, *, target_yaw: float = 180.0, target_pitch: float = 0.0,
                  resolution: int | None = None) -> Camera:
    """The source camera turned about +Y by ``target_yaw`` degrees (180: the back view), its pitch raised by
    ``target_pitch`` degrees (0 keeps the source's, as the training samples' back camera does); model,
    distance and extent kept, ``resolution`` (default the source's) set."""
    cam = source_camera.with_yaw((source_camera.yaw + float(target_yaw)) % 360.0)
    if target_pitch:
        cam = replace(cam, pitch=source_camera.pitch + float(target_pitch))
    return cam if resolution is None else cam.with_resolution(int(resolution))


@dataclass(frozen=True)
class TargetView:
    """Where the back view is seen from, relative to the source camera (see :func:`target_camera`)."""

    yaw: float = 180.0
    """Degrees about +Y from the source view (180: the back; 90 / 270: the sides of the 4-view variant)."""
    pitch: float = 0.0
    """Degrees added to the source camera's pitch."""
    resolution: int | None = None
    """Image side in pixels (None: the source camera's)."""

    def camera(self, source_camera: Camera) -> Camera:
        """The target camera of ``source_camera``."""
        return target_camera(source_camera, target_yaw=self.yaw, target_pitch=self.pitch,
                             resolution=self.resolution)


BACK = TargetView()
"""The back view at the source's resolution."""

TARGET_NAMES: tuple[str, ...] = ("back", "left", "right")
"""The target views of the 4-view variant (supplementary C.2) in the fusion field's order; the 2-view
default uses the first alone."""
TARGET_VIEWS: dict[str, TargetView] = {"back": BACK, "left": TargetView(yaw=90.0), "right": TargetView(yaw=270.0)}
"""Each target view relative to the source camera: the back (yaw + 180), the subject's left (yaw + 90: the
camera on the +X side, where a subject facing the source camera has its left hand) and right (yaw + 270)."""


def target_names(count: int) -> tuple[str, ...]:
    """The names of the first ``count`` target views (1: back; 3: back, left, right)."""
    if count not in (1, 3):
        raise ValueError(f"there are 1 (back) or 3 (back, left, right) target views, got {count!r}")
    return TARGET_NAMES[:count]


def render_back_view(query: PointQuery, source_camera: Camera | Sequence[Camera], *, target: TargetView = BACK,
                     config: VolumeRendererConfig, tau: float = 0.5, bound: float = 1.0,
                     like: torch.Tensor | None = None, generator: torch.Generator | None = None,
                     footprint: torch.Tensor | None = None, guide: OccupancyGuide | None = None) -> BackView:
    """Volume-render the initial field from the target view: coarse image, alpha, mask, warp and depth.

    Args:
        query: the field, points ``(B, N, 3)`` world -> outputs with ``alpha``, ``rgb_composited (B, N, 3)``
            and ``uv_source (B, N, 2)`` (pi_src(p)); ``ImplicitField.query_fn(condition)`` or any mapping or
            dataclass with those names.
        source_camera: one Camera (the query holds one subject, B = 1) or one per subject (length B).
        target: the target camera relative to each source camera (default: the back view).
        config: sampling (pass ``config.deterministic()`` for a noise-free view); ``uv_source`` must not
            be in ``config.background_keys``.
        tau: mask threshold on the accumulated alpha, in (0, 1).
        bound: the box [-bound, bound]^3 rays are sampled in.
        like: tensor whose dtype/device the rays take (default: the query's ``dtype``/``device``, or its
            first floating parameter when it is an ``nn.Module``, else float32 on the CPU).
        generator: randomness when ``config.perturb`` is on.
        footprint: optional ``(B, 1, H, W)`` or ``(B, H, W)`` bool: render only these pixels (empty-space
            skipping; the subject covers a fifth of a typical view). Pixels off it read as empty: the
            background colour, alpha 0, depth 0, :data:`OUTSIDE_FLOW`. Use the ground-truth mask dilated
            in training, or :func:`estimate_footprint` at inference.
        guide: render instead with :func:`refu.rendering.guided.render_rays_guided`: the field queried only
            at samples in cells the guide (from the same field's occupancy grid) calls occupied, each ray
            stopped once opaque; ``config`` then gives only the background (one subject, B = 1; not with
            ``footprint``). Samples are 2 bound / 128 apart.

    Call under ``torch.no_grad()`` unless gradients are wanted.
    """
    if "uv_source" in config.background_keys:
        raise ValueError("config.background_keys must not contain 'uv_source': the warp is a coordinate, "
                         "not a colour to put over a background")
    if not 0.0 < tau < 1.0:
        raise ValueError(f"tau must lie in (0, 1), got {tau}")
    sources = (source_camera,) if isinstance(source_camera, Camera) else tuple(source_camera)
    if not sources or not all(isinstance(c, Camera) for c in sources):
        raise ValueError(f"source_camera must be a Camera or a non-empty sequence of Cameras, got "
                         f"{type(source_camera).__name__}")
    cams = tuple(target.camera(c) for c in sources)
    if len({c.resolution for c in cams}) != 1:
        raise ValueError(f"the source cameras disagree on resolution {sorted({c.resolution for c in cams})}; "
                         f"pass target=TargetView(resolution=...)")
    ref = reference_tensor(query, like)
    rays = [c.rays() for c in cams]
    intervals = [c.box_interval(o, d, bound=bound) for c, (o, d) in zip(cams, rays)]

    def stack(items) -> torch.Tensor:
        return torch.stack([torch.as_tensor(a, dtype=ref.dtype, device=ref.device).reshape(-1, *a.shape[2:])
                            for a in items])

    origins, directions = stack([o for o, _ in rays]), stack([d for _, d in rays])
    near, far = stack([n for n, _ in intervals]), stack([f for _, f in intervals])
    B, H, W = len(cams), cams[0].resolution, cams[0].resolution
    keys = ("rgb_composited", "uv_source")
    if guide is not None:
        acc, values, t_depth = _render_guided(query, guide, origins, directions, footprint, config=config, keys=keys)
    elif footprint is None:
        out = render_rays(query, origins, directions, near, far, config=config, generator=generator, values=keys)
        acc, values, t_depth = out.acc, out.values, out.depth  # (B, R), (B, R, C), (B, R)
    else:
        acc, values, t_depth = _render_footprint(query, origins, directions, near, far, footprint, (B, H, W),
                                                 config=config, generator=generator, keys=keys)
    out = None
    inside = acc > tau
    uv = values["uv_source"] / acc.clamp_min(1e-10)[..., None]  # composite_normalised, weights summed
    uv = torch.where(inside[..., None], uv, torch.full_like(uv, OUTSIDE_FLOW))
    surface = origins + t_depth[..., None] * directions
    z = torch.stack([c.world_to_camera(surface[b])[:, 2] for b, c in enumerate(cams)])
    depth = torch.where(acc > 0, z, torch.zeros_like(z))

    def image(x: torch.Tensor) -> torch.Tensor:  # (B, R, C) -> (B, C, H, W)
        return x.reshape(B, H, W, x.shape[-1]).permute(0, 3, 1, 2)

    return BackView(coarse_back=image(values["rgb_composited"]), alpha=image(acc[..., None]),
                    mask=image(inside[..., None].to(acc.dtype)), warp=image(uv), depth=image(depth[..., None]),
                    camera=cams, tau=float(tau))


def _render_guided(query, guide, origins, directions, footprint, *, config, keys):
    """:func:`render_rays_guided` over the one subject's rays -> ``(B=1, R)`` acc, values, t (as ``render_rays``)."""
    if origins.shape[0] != 1:
        raise ValueError(f"a guided back view renders one subject, got {origins.shape[0]} source cameras")
    if footprint is not None:
        raise ValueError("pass footprint or guide, not both (the guide skips empty space itself)")
    out = render_rays_guided(query, guide, origins[0], directions[0], values=keys, background=config.background,
                             background_keys=config.background_keys)
    return out.acc[None], {k: v[None] for k, v in out.values.items()}, out.depth[None]


def _render_footprint(query, origins, directions, near, far, footprint, shape, *, config, generator, keys):
    """``render_rays`` on the footprint's pixels only (each subject padded to the largest count with
    zero-length rays), scattered back into full ``(B, R)`` outputs that read as empty elsewhere."""
    B, H, W = shape
    if footprint.ndim == 4 and footprint.shape[1] == 1:
        footprint = footprint[:, 0]
    if tuple(footprint.shape) != (B, H, W):
        raise ValueError(f"footprint must be (B, 1, H, W) or (B, H, W) = {(B, H, W)}, got {tuple(footprint.shape)}")
    sel = footprint.reshape(B, H * W).to(device=origins.device, dtype=torch.bool)
    counts = sel.sum(1)
    K = max(int(counts.max()), 1)
    # Per subject: the selected ray indices first (stable), then padding that repeats index 0.
    order = torch.argsort((~sel).to(torch.int8), dim=1, stable=True)[:, :K]
    valid = torch.arange(K, device=sel.device)[None] < counts[:, None]
    idx = torch.where(valid, order, torch.zeros_like(order))

    def take(x):
        return torch.gather(x, 1, idx.reshape(B, K, *([1] * (x.ndim - 2))).expand(B, K, *x.shape[2:]))

    n, f = take(near), take(far)
    f = torch.where(valid, f, n)  # padding rays: zero length
    out = render_rays(query, take(origins), take(directions), n, f, config=config, generator=generator, values=keys)
    R = H * W
    acc = origins.new_zeros(B, R)
    t_depth = origins.new_zeros(B, R)
    values = {}
    for k in keys:
        v = out.values[k]
        full = v.new_zeros(B, R, v.shape[-1])
        if k in config.background_keys and config.background is not None:
            full[:] = torch.as_tensor(config.background, dtype=v.dtype, device=v.device)
        values[k] = full
    rows = torch.arange(B, device=sel.device)[:, None].expand(B, K)[valid]
    cols = idx[valid]
    acc[rows, cols] = out.acc[valid]
    t_depth[rows, cols] = out.depth[valid]
    for k in keys:
        values[k][rows, cols] = out.values[k][valid]
    return acc, values, t_depth


def estimate_footprint(query: PointQuery, source_camera: Camera | Sequence[Camera], *, resolution: int,
                       config: VolumeRendererConfig, target: TargetView = BACK, scale: int = 4,
                       threshold: float = 0.02, dilate: int = 2, bound: float = 1.0,
                       like: torch.Tensor | None = None) -> torch.Tensor:
    """Pixels worth rendering at ``resolution``: a ``resolution // scale`` render's accumulated alpha above
    ``threshold``, dilated by ``dilate`` low-resolution pixels and upsampled (nearest) -> ``(B, 1, H, W)``
    bool. Parts thinner than ~``scale`` pixels can be missed; the dilation covers the usual misses."""
    low = max(1, int(resolution) // int(scale))
    view = render_back_view(query, source_camera, target=replace(target, resolution=low),
                            config=config.deterministic(), tau=0.5, bound=bound, like=like)
    keep = (view.alpha > threshold).to(view.alpha.dtype)
    if dilate > 0:
        keep = F.max_pool2d(keep, kernel_size=2 * dilate + 1, stride=1, padding=dilate)
    return F.interpolate(keep, size=(int(resolution), int(resolution)), mode="nearest") > 0.5


# ------------------------------------------------------------------------------------------ warping
def _check_flow(flow: torch.Tensor) -> None:
    if not isinstance(flow, torch.Tensor) or flow.ndim != 4 or flow.shape[1] != 2:
        shape = tuple(flow.shape) if isinstance(flow, torch.Tensor) else type(flow).__name__
        raise ValueError(f"flow must be a (B, 2, H, W) tensor of source coordinates, got {shape}")


def _valid(flow: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
    """``(B, 1, H, W)`` weight of each target pixel: ``mask`` (if given) times "the flow is not OUTSIDE_FLOW"."""
    valid = (flow != OUTSIDE_FLOW).any(dim=1, keepdim=True).to(flow.dtype)
    if mask is None:
        return valid
    if mask.ndim == 3:
        mask = mask[:, None]
    if mask.ndim != 4 or mask.shape[1] != 1 or mask.shape[0] != flow.shape[0] or mask.shape[2:] != flow.shape[2:]:
        raise ValueError(f"mask must be (B, 1, H, W) or (B, H, W) like the flow {tuple(flow.shape)}, "
                         f"got {tuple(mask.shape)}")
    return valid * mask.to(flow.dtype)


def resize_flow(flow: torch.Tensor, size: tuple[int, int], *, mask: torch.Tensor | None = None
                ) -> tuple[torch.Tensor, torch.Tensor]:
    """The warp at another target resolution, and the mask coverage there.

    ``flow (B, 2, H, W)`` source coordinates (:data:`OUTSIDE_FLOW` marks pixels off the mask), ``mask``
    ``(B, 1, H, W)`` or ``(B, H, W)`` optional (0/1 or soft) -> ``flow (B, 2, h, w)`` and ``coverage``
    ``(B, 1, h, w)`` in [0, 1]. The flow is a coordinate field, so its coordinates themselves are
    interpolated (never rescaled: [-1, 1] means the same source image at every size), mask-weighted
    so that outside pixels never blend into inside ones: ``resize(flow * m) / resize(m)``, with area
    averaging when shrinking (the mean coordinate of the pixels a coarse pixel covers) and bilinear
    interpolation (``align_corners=False``) when enlarging. Integer shrink factors keep a linear map
    (e.g. the identity) exact; enlarging keeps it exact except in the outermost half input pixel, where
    bilinear interpolation repeats the edge coordinate (at most half an input pixel off, at the image
    border). ``coverage = resize(m)``; the flow is :data:`OUTSIDE_FLOW` where the coverage is 0."""
    _check_flow(flow)
    h, w = (int(s) for s in size)
    if h < 1 or w < 1:
        raise ValueError(f"size must be two positive ints, got {size}")
    m = _valid(flow, mask)
    if (h, w) == tuple(flow.shape[-2:]):
        return torch.where(m > 0, flow, torch.full_like(flow, OUTSIDE_FLOW)), m
    shrink = h <= flow.shape[-2] and w <= flow.shape[-1]
    opts = dict(mode="area") if shrink else dict(mode="bilinear", align_corners=False)
    weighted = F.interpolate(torch.cat([torch.where(m > 0, flow, torch.zeros_like(flow)) * m, m], dim=1),
                             size=(h, w), **opts)
    coverage = weighted[:, 2:].clamp(0.0, 1.0)
    resized = weighted[:, :2] / weighted[:, 2:].clamp_min(1e-8)
    resized = torch.where(coverage > 0, resized, torch.full_like(resized, OUTSIDE_FLOW))
    return resized, coverage


def warp(features: torch.Tensor, flow: torch.Tensor, *, mask: torch.Tensor | None = None,
         size: tuple[int, int] | None = None, mode: WarpMode = "bilinear") -> torch.Tensor:
    """Source features (or the source image) resampled into the target view along the warp.

    Args:
        features: ``(B, C, Hs, Ws)`` in the source view, at any resolution (the coordinates are normalised).
        flow: ``(B, 2, Ht, Wt)`` source coordinates per target pixel (``BackView.warp``); pixels holding
            :data:`OUTSIDE_FLOW` count as off the mask.
        mask: optional ``(B, 1, Ht, Wt)`` or ``(B, Ht, Wt)`` target mask (0/1 or soft); the output is
            multiplied by it, so it is 0 outside.
        size: output ``(h, w)``; default the features' ``(Hs, Ws)`` (a pyramid level of source features
            lands on the same level of the target). The flow and mask are brought there by
            :func:`resize_flow` and the output is multiplied by the coverage.
        mode: ``grid_sample`` interpolation; zero padding, ``align_corners=False``.

    Returns ``(B, C, h, w)`` in the target view, the features' dtype and device.
    """
    if not isinstance(features, torch.Tensor) or features.ndim != 4:
        shape = tuple(features.shape) if isinstance(features, torch.Tensor) else type(features).__name__
        raise ValueError(f"features must be (B, C, Hs, Ws), got {shape}")
    _check_flow(flow)
    if flow.shape[0] != features.shape[0]:
        raise ValueError(f"flow has batch size {flow.shape[0]}, features {features.shape[0]}")
    if mode not in ("bilinear", "nearest"):
        raise ValueError(f"mode must be 'bilinear' or 'nearest', got {mode!r}")
    flow = flow.to(features.dtype)
    if mask is not None:
        mask = mask.to(features.dtype)
    grid, coverage = resize_flow(flow, tuple(features.shape[-2:]) if size is None else size, mask=mask)
    out = F.grid_sample(features, grid.permute(0, 2, 3, 1), mode=mode, padding_mode="zeros", align_corners=False)
    return out * coverage


def warp_to_image(flow: torch.Tensor, *, mask: torch.Tensor | None = None) -> torch.Tensor:
    """A colour picture of the warp for display: red = (x + 1) / 2, green = (y + 1) / 2 (so the source's
    left edge has no red, its bottom edge full green), blue = 0.5 on the mask; black (0, 0, 0) off it
    (:data:`OUTSIDE_FLOW` pixels, or where ``mask`` is 0). Coordinates past the source image clip.

    ``flow (B, 2, H, W)`` or ``(2, H, W)`` -> ``(B, 3, H, W)`` or ``(3, H, W)`` sRGB in [0, 1]."""
    unbatched = isinstance(flow, torch.Tensor) and flow.ndim == 3
    if unbatched:
        flow = flow[None]
        mask = None if mask is None else mask[None]
    _check_flow(flow)
    inside = _valid(flow, mask) > 0.5
    rg = ((flow + 1.0) * 0.5).clamp(0.0, 1.0)
    rgb = torch.cat([rg, torch.full_like(rg[:, :1], 0.5)], dim=1)
    rgb = torch.where(inside, rgb, torch.zeros_like(rgb))
    return rgb[0] if unbatched else rgb
