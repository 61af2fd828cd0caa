"""A fast volume renderer over dense grids cached from a field once: the viewer's view while the camera moves.

:func:`cache_field` samples a ``refu.fields.PointQuery`` (``ImplicitField.query_fn`` of one subject, or an
analytic function) at the ``(R+1)^3`` vertices of a lattice over ``[-bound, bound]^3``, index order
``(D, H, W) = (z, y, x)`` as in :mod:`refu.extraction.grid`, into a frozen :class:`CachedVolume`: alpha,
and per value key a premultiplied volume ``(alpha, alpha * v)``. Given the reconstruction's
``OccupancyGrid`` it takes that grid's alpha (resampled to the cache lattice) and queries values only where
alpha exceeds ``eps``; alpha at or below ``eps`` is stored as 0, so "empty" is exactly empty. A cell is
occupied when one of its 8 corners is not 0; a Chebyshev distance map to the occupied cells and their
bounding box drive the empty-space skipping.

:func:`render_cached` composites as :mod:`refu.rendering.volume` does (paper eq. 5: alpha is the
occupancy, ``w_j = alpha_j prod_{k<j} (1 - alpha_k)``, through :mod:`refu.rendering.compositing`; colour
keys over the background, other values premultiplied; depth the camera z of the normalised expected ray
parameter). Alpha and values come from trilinear lookups, one ``grid_sample`` per sample set on the 5-D
``(alpha, alpha * v)`` volume, with ``align_corners=True`` because -1 and 1 are the first and last
vertices of the lattice. A sample's value term is the interpolated premultiplied one, ``w_j v_j = T_j
(alpha v)_j``: interpolating ``alpha * v`` rather than ``v`` keeps the unqueried zeros out of the colours
at the surface. Samples sit at ``(k + 1/2) step`` along each ray, ``step = 2 bound / n_samples`` (fixed
positions, so they do not crawl while the camera moves); a ray starts at its first sample in an
occupied cell, found by jumps through the distance map (every sample skipped is exactly 0), and stops
once its transmittance falls below ``early_stop``. The exact renderer places 24-32 samples in each
ray's box interval plus importance samples, so the two agree where the field is sharp and differ by
about a sample spacing in depth, and in opacity where alpha is diffuse (alpha is a per-sample
probability, so opacity grows with the sample count). :func:`render_cached_reference` is the slow,
obvious twin: every sample of the box interval, no skipping, no early stop. Timings on this 2-core CPU:
``benchmarks/bench_view.py`` (~30 ms of CPU per 128^2 frame of a person, one thread; a second thread did
not help in our runs, and on a loaded machine OpenMP's default spinning wait makes 2 threads 10-30x slower
unless ``OMP_WAIT_POLICY=PASSIVE``). Half precision is slower
here (CPU ``grid_sample`` in float16 15-25x, bfloat16 ~3x the float32 time), so volumes stay float32.
"""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import torch
import torch.nn.functional as F

from refu.cameras import Camera
from refu.fields import QUERY_CHUNK, PointQuery, query_like, read_output
from refu.rendering.compositing import (TRANSMITTANCE_EPS, composite, composite_background, expected_depth,
                                        transmittance)
from refu.rendering.guided import MAX_JUMPS, aabb_interval, distance_and_bounds, first_occupied
from refu.rendering.volume import RenderedImage

DEFAULT_KEYS = ("rgb_composited", "rgb", "gamma", "uv_source")
"""Per-point values :func:`cache_field` stores by default (``FieldOutputs`` attribute names)."""
COLOUR_KEYS = ("rgb", "rgb_composited")
"""Value keys that are colours and get the background (as ``VolumeRendererConfig.background_keys``)."""


@dataclass(frozen=True, eq=False)
class CachedVolume:
    """A field sampled at the ``(R+1)^3`` vertices of a lattice over ``[-bound, bound]^3``, index order
    ``(D, H, W) = (z, y, x)``: vertex ``[k, j, i]`` is world ``-bound + (i, j, k) * 2 bound / R``."""

    alpha: torch.Tensor
    """``(1, R+1, R+1, R+1)`` occupancy in [0, 1]; values at or below ``eps`` are stored as 0."""
    premultiplied: Mapping[str, torch.Tensor]
    """Key -> ``(1 + C, R+1, R+1, R+1)``: channel 0 is alpha, channels 1.. are ``alpha * value``
    (0 where alpha <= ``eps``); one ``grid_sample`` then gives a sample's alpha and value."""
    distance: torch.Tensor
    """``(R, R, R)`` uint8, cells (z, y, x): Chebyshev distance in cells to the nearest occupied cell (one
    with a corner alpha above ``eps``; 0 for the occupied cells themselves), saturating at 255."""
    bounds: torch.Tensor | None
    """``(2, 3)`` world (x, y, z) min and max corners of the occupied cells; None when none is occupied."""
    bound: float = 1.0
    """Half-size of the box the lattice spans (world units)."""
    eps: float = 1e-3
    """alpha at or below which a vertex counts as empty (its values are not queried)."""
    num_queries: int = 0
    """Points queried to build the cache."""
    build_seconds: float = 0.0
    """Wall time of the build."""

    def __post_init__(self) -> None:
        a = self.alpha
        if not isinstance(a, torch.Tensor) or a.ndim != 4 or a.shape[0] != 1 or len(set(a.shape[1:])) != 1 \
                or a.shape[1] < 2:
            shape = tuple(a.shape) if isinstance(a, torch.Tensor) else type(a).__name__
            raise ValueError(f"alpha must be (1, R+1, R+1, R+1) with R >= 1, got {shape}")
        for key, v in self.premultiplied.items():
            if v.ndim != 4 or v.shape[1:] != a.shape[1:] or v.shape[0] < 2:
                raise ValueError(f"premultiplied[{key!r}] must be (1 + C, {', '.join(map(str, a.shape[1:]))}), "
                                 f"got {tuple(v.shape)}")
        R = self.resolution
        if self.distance.dtype != torch.uint8 or tuple(self.distance.shape) != (R, R, R):
            raise ValueError(f"distance must be a ({R}, {R}, {R}) uint8 cell distance, got "
                             f"{self.distance.dtype} {tuple(self.distance.shape)}")
        if self.bounds is not None and tuple(self.bounds.shape) != (2, 3):
            raise ValueError(f"bounds must be (2, 3) or None, got {tuple(self.bounds.shape)}")
        if not self.bound > 0:
            raise ValueError(f"bound must be positive, got {self.bound}")

    @property
    def resolution(self) -> int:
        """R, cells per axis."""
        return self.alpha.shape[-1] - 1

    @property
    def spacing(self) -> float:
        """Vertex spacing in world units, ``2 bound / R``."""
        return 2.0 * self.bound / self.resolution

    @property
    def keys(self) -> tuple[str, ...]:
        """The cached value keys."""
        return tuple(self.premultiplied)

    def channels(self, key: str) -> int:
        """C of value ``key``."""
        return self.premultiplied[key].shape[0] - 1


# ------------------------------------------------------------------------------------------- build
def _vertex_points(flat: torch.Tensor, R: int, bound: float, like: torch.Tensor) -> torch.Tensor:
    """World (x, y, z) ``(M, 3)`` of the vertices with flat (z, y, x) indices ``flat`` of an (R+1)^3 lattice."""
    n = R + 1
    k, rem = flat // (n * n), flat % (n * n)
    j, i = rem // n, rem % n
    idx = torch.stack([i, j, k], dim=-1).to(torch.float64)
    return (idx * (2.0 * bound / R) - bound).to(dtype=like.dtype, device=like.device)


def _occupancy(alpha: torch.Tensor, eps: float, bound: float) -> tuple[torch.Tensor, torch.Tensor | None]:
    """Cell distance map and world bounds of the cells with a corner alpha above ``eps``; ``alpha (R+1)^3``."""
    cells = F.max_pool3d(alpha[None, None].float(), kernel_size=2, stride=1)[0, 0] > eps  # (R, R, R)
    return distance_and_bounds(cells, bound)


def cache_field(query: PointQuery, *, resolution: int = 128,
                keys: Sequence[str] = DEFAULT_KEYS, bound: float = 1.0, chunk: int = QUERY_CHUNK,
                occupancy_grid: Any = None, eps: float = 1e-3) -> CachedVolume:
    """Sample ``query`` once on the ``(resolution + 1)^3`` vertex lattice over ``[-bound, bound]^3``.

    Args:
        query: world points ``(1, N, 3)`` -> a ``refu.fields.QueryResult`` holding ``alpha (1, N)`` (or
            ``(1, N, 1)``) and each of ``keys`` as ``(1, N, C)`` (read by ``refu.fields.read_output``).
        resolution: R, cells per axis of the cache.
        keys: the per-point values to cache (``gamma`` may have 1 or 3 channels).
        bound: the lattice spans ``[-bound, bound]^3``.
        chunk: points per query call.
        occupancy_grid: an ``OccupancyGrid`` of the same field (only ``.alpha``, ``.bound`` and
            ``.resolution`` are read): its alpha, trilinearly resampled to the cache lattice (exact
            subsampling when its resolution is a multiple of R), replaces the alpha queries, and values
            are queried only at vertices with alpha above ``eps``. Without it every vertex is queried.
        eps: alpha at or below which a vertex is empty.

    Returns a :class:`CachedVolume` on the query's device (float32 unless the query is float64).
    Runs under ``torch.no_grad``.
    """
    if int(resolution) != resolution or resolution < 1:
        raise ValueError(f"resolution must be a positive integer (cells per axis), got {resolution!r}")
    if not bound > 0 or int(chunk) != chunk or chunk < 1:
        raise ValueError(f"need bound > 0 and a positive integer chunk, got {bound} and {chunk!r}")
    if not 0 <= eps < 1:
        raise ValueError(f"eps must be in [0, 1), got {eps}")
    keys = tuple(keys)
    if len(set(keys)) != len(keys):
        raise ValueError(f"keys must be distinct, got {keys}")
    start = time.perf_counter()
    R, n = int(resolution), int(resolution) + 1
    like = query_like(query)
    dtype = torch.float64 if like.dtype == torch.float64 else torch.float32
    with torch.no_grad():
        if occupancy_grid is not None:
            g_alpha = occupancy_grid.alpha
            if abs(float(occupancy_grid.bound) - bound) > 1e-9 * bound:
                raise ValueError(f"occupancy_grid spans [-{occupancy_grid.bound}, {occupancy_grid.bound}]^3, "
                                 f"the cache [-{bound}, {bound}]^3")
            if g_alpha.shape != (occupancy_grid.resolution + 1,) * 3:
                raise ValueError(f"occupancy_grid.alpha must be (R+1)^3, got {tuple(g_alpha.shape)}")
            alpha = F.interpolate(g_alpha[None, None].to(device=like.device, dtype=dtype), size=(n, n, n),
                                  mode="trilinear", align_corners=True)[0, 0].clamp(0.0, 1.0)
            flat = (alpha.reshape(-1) > eps).nonzero()[:, 0]
        else:
            alpha = torch.zeros((n, n, n), dtype=dtype, device=like.device)
            flat = torch.arange(n ** 3, device=like.device)
        values: dict[str, torch.Tensor] = {}
        queried = int(flat.numel())
        for s in range(0, flat.numel(), chunk):
            part = flat[s:s + chunk]
            out = query(_vertex_points(part, R, bound, like)[None])
            if occupancy_grid is None:
                a = read_output(out, "alpha", batch=1, points=part.numel())[0, :, 0]
                alpha.view(-1)[part] = a.to(dtype)
            for key in keys:
                v = read_output(out, key, batch=1, points=part.numel())[0].to(dtype)
                if key not in values:
                    values[key] = torch.zeros((v.shape[1], n ** 3), dtype=dtype, device=like.device)
                values[key][:, part] = v.T
        if not torch.isfinite(alpha).all():
            raise ValueError("the field gave non-finite alpha")
        alpha = torch.where(alpha > eps, alpha, torch.zeros_like(alpha))  # empty is empty: nothing to skip wrongly
        if keys and not values:  # nothing was queried (an empty grid): one point tells the channel counts
            out = query(_vertex_points(flat.new_zeros(1), R, bound, like)[None])
            queried += 1
            values = {key: torch.zeros((read_output(out, key, batch=1, points=1).shape[-1], n ** 3), dtype=dtype,
                                       device=like.device) for key in keys}
        premultiplied = {}
        for key in keys:
            v = values.pop(key).reshape(-1, n, n, n)
            premultiplied[key] = torch.cat([alpha[None], alpha[None] * v]).contiguous()
        distance, bounds = _occupancy(alpha, eps, bound)
    return CachedVolume(alpha=alpha[None].contiguous(), premultiplied=premultiplied, distance=distance,
                        bounds=bounds, bound=float(bound), eps=float(eps),
                        num_queries=queried, build_seconds=time.perf_counter() - start)


def cached_values(volume: CachedVolume, key: str, points: torch.Tensor) -> torch.Tensor:
    """The cached ``key`` at world ``points (V, 3)`` -> ``(V, C)`` in the volume's dtype and device: trilinear
    lookups of the premultiplied ``(alpha, alpha * value)``, divided by the interpolated alpha (0 where that is
    at or below ``eps``: the cache is empty there). No query."""
    pm = volume.premultiplied[key]
    grid = (points.to(dtype=pm.dtype, device=pm.device) / volume.bound).reshape(1, 1, 1, -1, 3)
    with torch.no_grad():
        out = F.grid_sample(pm[None], grid, mode="bilinear", padding_mode="border", align_corners=True)[0, :, 0, 0]
    values = torch.where(out[0] > volume.eps, out[1:] / out[0].clamp_min(1e-6), torch.zeros_like(out[1:]))
    return values.T


# ------------------------------------------------------------------------------------------ render
def _sample(vol: torch.Tensor, grid: torch.Tensor) -> torch.Tensor:
    """Trilinear lookup of the vertex lattice ``vol (C, D, H, W)`` at ``grid (..., 3)`` (world / bound,
    x y z) -> ``(C, ...)``; outside the box the lattice is padded with zeros."""
    out = F.grid_sample(vol[None], grid.reshape(1, 1, 1, -1, 3), mode="bilinear", padding_mode="zeros",
                        align_corners=True)
    return out.reshape(vol.shape[0], *grid.shape[:-1])


def _march(volume: CachedVolume, o: torch.Tensor, d: torch.Tensor, k0: torch.Tensor, last: torch.Tensor, *,
           step: float, keys: Sequence[str], segment: int, early_stop: float) -> torch.Tensor:
    """Composite rays ``(N, 3)`` over their samples ``(k + 1/2) step``, ``k0 <= k <= last``: ``segment``
    samples per ray at a time, the segment doubling (up to 8x) while the ray goes on, and a ray dropped once
    its transmittance is below ``early_stop``. Returns ``(N, 2 + sum C)``: ``acc``, ``sum_j w_j t_j`` and
    the keys' ``sum_j w_j v_j`` in order."""
    widths = [volume.channels(k) for k in keys]
    out = o.new_zeros(o.shape[0], 2 + sum(widths))
    vols = [volume.premultiplied[k] for k in keys] or [volume.alpha]
    active = (k0 <= last).nonzero()[:, 0]
    o, d = o[active] / volume.bound, d[active] / volume.bound  # grid coordinates (world / bound)
    k, last = k0[active], last[active]
    trans = o.new_ones(active.numel())
    sums = out[active]
    size = segment
    while active.numel():
        kk = k[:, None] + torch.arange(size, dtype=o.dtype, device=o.device)
        valid = (kk <= last[:, None]).to(o.dtype)
        t = (kk + 0.5) * step
        grid = torch.addcmul(o[:, None], t[..., None], d[:, None])
        first = _sample(vols[0], grid)
        alpha = first[0] * valid
        T = transmittance(alpha) * trans[:, None]
        w = alpha * T
        Tv = T * valid
        parts = [w.sum(-1, keepdim=True), (w * t).sum(-1, keepdim=True)]
        for i in range(len(keys)):
            pm = first[1:] if i == 0 else _sample(vols[i], grid)[1:]
            parts.append(composite(Tv, pm.permute(1, 2, 0)))
        sums += torch.cat(parts, dim=-1)
        trans = T[:, -1] * (1.0 - alpha[:, -1] + TRANSMITTANCE_EPS)
        k = k + size
        keep = (trans >= early_stop) & (k <= last)
        if not bool(keep.all()):
            out[active[~keep]] = sums[~keep]
            sel = keep.nonzero()[:, 0]
            active, o, d, k, last, trans, sums = (x[sel] for x in (active, o, d, k, last, trans, sums))
        size = min(2 * size, 8 * segment)
    return out


def _check_render_args(volume: CachedVolume, camera: Camera, n_samples: int, values: Sequence[str],
                       early_stop: float) -> None:
    if not isinstance(volume, CachedVolume):
        raise TypeError(f"volume must be a CachedVolume (from cache_field), got {type(volume).__name__}")
    if not isinstance(camera, Camera):
        raise TypeError(f"camera must be a Camera, got {type(camera).__name__}")
    if int(n_samples) != n_samples or n_samples < 1:
        raise ValueError(f"n_samples must be a positive integer, got {n_samples!r}")
    missing = [k for k in values if k not in volume.premultiplied]
    if missing:
        raise KeyError(f"values {missing} are not cached (the volume holds {list(volume.keys)})")
    if not 0 <= early_stop < 1:
        raise ValueError(f"early_stop must be in [0, 1), got {early_stop}")


def _image(volume: CachedVolume, cam: Camera, o: torch.Tensor, d: torch.Tensor, acc: torch.Tensor,
           depth_sum: torch.Tensor, sums: Mapping[str, torch.Tensor], background: Sequence[float] | None,
           background_keys: Sequence[str]) -> RenderedImage:
    """Rays' composites -> a :class:`RenderedImage` (background behind colour keys, depth as camera z)."""
    H = W = cam.resolution
    images = {}
    for key, v in sums.items():
        if background is not None and key in background_keys:
            v = composite_background(v, acc, background)
        images[key] = v.reshape(H, W, -1).permute(2, 0, 1)
    t = depth_sum / acc.clamp_min(1e-10)  # = expected_depth_normalised over the ray's samples
    z = cam.world_to_camera(o + t[:, None] * d)[:, 2]
    depth = torch.where(acc > 0, z, torch.zeros_like(z)).reshape(H, W)
    return RenderedImage(values=images, acc=acc.reshape(H, W), depth=depth, camera=cam)


def _rays(volume: CachedVolume, cam: Camera) -> tuple[torch.Tensor, torch.Tensor]:
    uv = torch.as_tensor(cam.pixel_centres(), dtype=volume.alpha.dtype, device=volume.alpha.device)
    o, d = cam.rays(uv.reshape(-1, 2))
    return o, d


def render_cached(volume: CachedVolume, camera: Camera, *, resolution: int | None = None, n_samples: int = 64,
                  values: Sequence[str] = ("rgb_composited",), background: Sequence[float] | None = (1.0, 1.0, 1.0),
                  background_keys: Sequence[str] = COLOUR_KEYS, early_stop: float = 1e-3,
                  chunk_rays: int = 32768, segment: int = 4) -> RenderedImage:
    """Volume-render the view of ``camera`` from the cache (one ray per pixel centre, world frame).

    Args:
        volume: from :func:`cache_field`.
        camera: any yaw/pitch, perspective or orthographic; ``resolution`` overrides its image size.
        n_samples: samples per box edge: the sample spacing is ``2 bound / n_samples`` world units
            (64: 2 vertices of a 128^3 cache, ~3 cm at the 1.8-unit subject scale).
        values: cached keys to composite (may be empty: mask and depth only).
        background: colour behind ``background_keys`` (None: premultiplied); other keys stay premultiplied.
        early_stop: a ray stops when its transmittance drops below this (0: never); the colour it
            ignores is at most this fraction.
        chunk_rays: rays per batch (bounds memory).
        segment: samples per ray in the first ``grid_sample`` call after a ray's first occupied sample
            (doubling up to 8x in later ones); between calls rays that stopped are dropped.

    Returns a :class:`RenderedImage` (values ``(C, H, W)``, acc and depth ``(H, W)``, the camera at the
    rendered resolution) in the volume's dtype and device. Runs under ``torch.no_grad``.
    """
    values = tuple(values)
    _check_render_args(volume, camera, n_samples, values, early_stop)
    if int(chunk_rays) != chunk_rays or chunk_rays < 1 or int(segment) != segment or segment < 1:
        raise ValueError(f"chunk_rays and segment must be positive integers, got {chunk_rays!r}, {segment!r}")
    cam = camera if resolution is None else camera.with_resolution(resolution)
    step = 2.0 * volume.bound / n_samples
    with torch.no_grad():
        o, d = _rays(volume, cam)
        composites = o.new_zeros(o.shape[0], 2 + sum(volume.channels(k) for k in values))
        if volume.bounds is not None:
            near, far = aabb_interval(o, d, volume.bounds[0].to(o), volume.bounds[1].to(o))
            # Samples outside the occupied cells' box lie in empty cells: start and end inside it.
            k0, last = torch.ceil(near / step - 0.5), torch.floor(far / step - 0.5)
            hit = ((far > near) & (last >= k0)).nonzero()[:, 0]
            for s in range(0, hit.numel(), int(chunk_rays)):
                rays = hit[s:s + int(chunk_rays)]
                ro, rd = o[rays], d[rays]
                start = first_occupied(volume, ro, rd, k0[rays], last[rays], step, max_iterations=MAX_JUMPS)
                composites[rays] = _march(volume, ro, rd, start, last[rays], step=step, keys=values,
                                          segment=int(segment), early_stop=float(early_stop))
        acc, depth_sum = composites[:, 0], composites[:, 1]
        sums, c = {}, 2
        for k in values:
            sums[k] = composites[:, c:c + volume.channels(k)]
            c += volume.channels(k)
        return _image(volume, cam, o, d, acc, depth_sum, sums, background, background_keys)


def render_cached_reference(volume: CachedVolume, camera: Camera, *, resolution: int | None = None,
                            n_samples: int = 64, values: Sequence[str] = ("rgb_composited",),
                            background: Sequence[float] | None = (1.0, 1.0, 1.0),
                            background_keys: Sequence[str] = COLOUR_KEYS) -> RenderedImage:
    """Reference twin of :func:`render_cached`: the same samples ``(k + 1/2) step`` but every one of them
    inside the box ``[-bound, bound]^3``, all rays at once, no bricks, bounds or early stop. Slow and
    memory-hungry (rays x samples); for tests."""
    values = tuple(values)
    _check_render_args(volume, camera, n_samples, values, 0.0)
    cam = camera if resolution is None else camera.with_resolution(resolution)
    step = 2.0 * volume.bound / n_samples
    with torch.no_grad():
        o, d = _rays(volume, cam)
        near, far = cam.box_interval(o, d, bound=volume.bound)
        k0, last = torch.ceil(near / step - 0.5), torch.floor(far / step - 0.5)
        m = max(int((last - k0).max()) + 1, 1)
        k = k0[:, None] + torch.arange(m, dtype=o.dtype, device=o.device)
        valid = ((k <= last[:, None]) & (far > near)[:, None]).to(o.dtype)
        t = (k + 0.5) * step
        p = o[:, None] + t[..., None] * d[:, None]
        alpha = _sample(volume.alpha, p / volume.bound)[0] * valid
        T = transmittance(alpha)
        w = alpha * T
        acc = w.sum(-1)
        depth_sum = expected_depth(w, t)
        sums = {key: composite(T, (_sample(volume.premultiplied[key], p / volume.bound)[1:] * valid)
                               .permute(1, 2, 0)) for key in values}
        return _image(volume, cam, o, d, acc, depth_sum, sums, background, background_keys)
