"""Occupancy-based volume rendering of a point-query field: rays in, composited values, mask and depth out.

ReFu renders its implicit field with alpha = occupancy (paper eq. 5) and NeRF's hierarchical sampling.
One network answers both passes: the coarse pass queries stratified samples in the ray's box interval;
the fine pass queries only the new samples drawn from the coarse weights, and composites them merged
(sorted) with the coarse ones, whose outputs are reused rather than queried again (the same network at
the same point gives the same answer). The paper's "48 samples per ray" are therefore 48 queries per
ray, split 32 coarse + 16 fine in :meth:`VolumeRendererConfig.paper`: with occupancy as alpha a ray
stops at its first occupied sample, so the coarse spacing decides what can be missed (32 samples over
a 2-unit ray are ~6 cm apart at the 1.8-unit subject scale, under a forearm's width) and is where
free space gets supervised, while 16 fine samples in the surface's ~6 cm bin resolve depth to ~4 mm,
about one pixel of a 512^2 view of the box. :class:`RenderedRays` returns both passes; the fine one
(all 48 samples) is the render, and a loss may add the coarse one (it is free: no extra queries).

The field is anything callable as :class:`PointQuery`: world points ``(B, N, 3)`` in, a mapping or a
frozen dataclass with ``alpha (B, N)`` and per-point values ``(B, N, C)`` out. The renderer chunks over
rays, draws all its randomness up front (so results do not depend on the chunk size), works under
autograd and under ``torch.no_grad``. :func:`render_rays_loop` is the slow, obvious reference twin.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace

import torch

from refu.cameras import Camera
from refu.fields import PointQuery, read_output  # the query contract (PointQuery re-exported from here)
from refu.rendering.compositing import (TRANSMITTANCE_EPS, accumulated_alpha, composite,
                                        composite_background, expected_depth_normalised,
                                        weights_from_alpha)
from refu.rendering.samplers import (RaySamples, gather_samples, importance_samples, merge_order,
                                     stratified_samples)


@dataclass(frozen=True)
class VolumeRendererConfig:
    """Sampling and compositing options of the volume renderer."""

    n_coarse: int = 32
    """Stratified samples per ray in the coarse pass."""
    n_fine: int = 16
    """Importance samples per ray added in the fine pass (0: coarse pass only)."""
    chunk_rays: int = 1024
    """Rays per field query (times the batch size); bounds memory, not the result."""
    perturb: bool = True
    """Jitter the coarse samples and randomise the fine levels (training); off gives a deterministic render."""
    background: tuple[float, ...] | None = (1.0, 1.0, 1.0)
    """Colour composited behind the keys in ``background_keys`` (white by default); None leaves them premultiplied."""
    background_keys: tuple[str, ...] = ("rgb", "rgb_composited")
    """Value keys that are colours and get the background; other values stay premultiplied by the mask."""

    def __post_init__(self) -> None:
        if self.n_coarse < 1 or self.n_fine < 0:
            raise ValueError(f"need n_coarse >= 1 and n_fine >= 0, got {self.n_coarse} and {self.n_fine}")
        if self.chunk_rays < 1:
            raise ValueError(f"chunk_rays must be positive, got {self.chunk_rays}")
        if self.background is not None and len(self.background) == 0:
            raise ValueError("background must be None or a non-empty colour")

    @property
    def n_samples(self) -> int:
        """Field queries per ray (coarse + fine), the samples the fine composite uses."""
        return self.n_coarse + self.n_fine

    def deterministic(self) -> VolumeRendererConfig:
        """The same sampling without randomness (for rendering images)."""
        return replace(self, perturb=False)

    @classmethod
    def paper(cls) -> VolumeRendererConfig:
        """Paper: 48 samples per ray (32 coarse + 16 fine), 1000 training rays fit one chunk."""
        return cls(n_coarse=32, n_fine=16, chunk_rays=1024)

    @classmethod
    def demo(cls) -> VolumeRendererConfig:
        """Demo (CPU training): 32 samples per ray (24 coarse, ~8 cm apart, + 8 fine)."""
        return cls(n_coarse=24, n_fine=8, chunk_rays=1024)

    @classmethod
    def test(cls) -> VolumeRendererConfig:
        """Tests: 16 samples per ray (8 + 8), small chunks so chunking is exercised."""
        return cls(n_coarse=8, n_fine=8, chunk_rays=64)


@dataclass(frozen=True, eq=False)
class RenderPass:
    """Composites of one sample set along ``R`` rays (leading batch dims ``...`` as given)."""

    values: Mapping[str, torch.Tensor]
    """Key -> (..., R, C) composited value; colour keys over the background, others premultiplied."""
    acc: torch.Tensor
    """(..., R) accumulated alpha: the rendered mask."""
    depth: torch.Tensor
    """(..., R) normalised expected ray parameter t of the visible surface (world units); 0 on empty rays."""
    t: torch.Tensor | None = None
    """(..., R, S) sample positions, when asked for (``keep_samples``)."""
    weights: torch.Tensor | None = None
    """(..., R, S) compositing weights, when asked for (``keep_samples``)."""


@dataclass(frozen=True, eq=False)
class RenderedRays:
    """Both passes of a hierarchical render; the fine pass is the render."""

    fine: RenderPass
    """Composite of all coarse + fine samples (the coarse pass itself when ``n_fine = 0``)."""
    coarse: RenderPass
    """Composite of the coarse samples only."""

    @property
    def values(self) -> Mapping[str, torch.Tensor]:
        """Fine-pass values (..., R, C)."""
        return self.fine.values

    @property
    def acc(self) -> torch.Tensor:
        """Fine-pass mask (..., R)."""
        return self.fine.acc

    @property
    def depth(self) -> torch.Tensor:
        """Fine-pass depth (..., R)."""
        return self.fine.depth


@dataclass(frozen=True, eq=False)
class RenderedImage:
    """A volume-rendered view; images are row 0 at the top, column 0 at the left."""

    values: Mapping[str, torch.Tensor]
    """Key -> (C, H, W) image of the composited value."""
    acc: torch.Tensor
    """(H, W) mask (accumulated alpha)."""
    depth: torch.Tensor
    """(H, W) camera-frame z (world units) of the expected surface point, 0 where empty (as
    :class:`refu.data.render.RenderOutput`)."""
    camera: Camera
    """The camera (at the rendered resolution)."""


# ----------------------------------------------------------------------------------- compositing
def composite_samples(alpha: torch.Tensor, values: Mapping[str, torch.Tensor], t: torch.Tensor, *,
                      background: torch.Tensor | None = None, background_keys: Sequence[str] = (),
                      keep_samples: bool = False) -> RenderPass:
    """Composite per-sample ``alpha (..., S)`` and ``values`` key -> ``(..., S, C)`` at sorted ``t (..., S)``.

    ``background`` (broadcastable to ``(..., C)``) goes behind the keys in ``background_keys``. Shared by
    the volume renderer and anything else with samples along rays (e.g. a cached-grid renderer)."""
    weights = weights_from_alpha(alpha)
    acc = accumulated_alpha(weights)
    out = {}
    for key, v in values.items():
        c = composite(weights, v)
        if background is not None and key in background_keys:
            c = composite_background(c, acc, background)
        out[key] = c
    return RenderPass(values=out, acc=acc, depth=expected_depth_normalised(weights, t),
                      t=t if keep_samples else None, weights=weights if keep_samples else None)


def _query_samples(query: PointQuery, samples: RaySamples, keys: Sequence[str]
                   ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """Query the field at ``samples`` (B, R, S) -> alpha (B, R, S) and values key -> (B, R, S, C)."""
    B, R, S = samples.t.shape
    outputs = query(samples.points.reshape(B, R * S, 3))
    alpha = read_output(outputs, "alpha", batch=B, points=R * S)[..., 0]
    vals = {}
    for key in keys:
        v = read_output(outputs, key, batch=B, points=R * S)
        vals[key] = v.reshape(B, R, S, v.shape[-1])
    return alpha.reshape(B, R, S), vals


# ------------------------------------------------------------------------------------ rendering
def _check_rays(origins, directions, near, far) -> tuple[torch.Tensor, ...]:
    """Validate ``(R, 3)`` / ``(B, R, 3)`` rays; return them with a batch dim."""
    if origins.ndim not in (2, 3) or origins.shape[-1] != 3:
        raise ValueError(f"origins must be (R, 3) or (B, R, 3), got {tuple(origins.shape)}")
    if directions.shape != origins.shape:
        raise ValueError(f"directions must have the shape of origins {tuple(origins.shape)}, "
                         f"got {tuple(directions.shape)}")
    for name, x in (("near", near), ("far", far)):
        if x.shape != origins.shape[:-1]:
            raise ValueError(f"{name} must be {tuple(origins.shape[:-1])}, got {tuple(x.shape)}")
    if origins.ndim == 2:
        return origins[None], directions[None], near[None], far[None]
    return origins, directions, near, far


def _draw_noise(config: VolumeRendererConfig, shape: tuple[int, int], like: torch.Tensor,
                generator: torch.Generator | None) -> tuple[torch.Tensor | None, torch.Tensor | None]:
    """All of a render's random draws, coarse then fine, for every ray at once."""
    if not config.perturb:
        return None, None
    coarse = torch.rand(shape + (config.n_coarse,), generator=generator, dtype=like.dtype, device=like.device)
    fine = (torch.rand(shape + (config.n_fine,), generator=generator, dtype=like.dtype, device=like.device)
            if config.n_fine > 0 else None)
    return coarse, fine


def _background_for(config: VolumeRendererConfig, background, like: torch.Tensor,
                    batch_shape: tuple[int, int]) -> torch.Tensor | None:
    """The background as a (B, R, C) view (per-call override, else the config's colour)."""
    bg = config.background if background is None else background
    if bg is None:
        return None
    bg = torch.as_tensor(bg, dtype=like.dtype, device=like.device)
    if bg.ndim == 1:
        bg = bg[None, None]
    elif bg.ndim == 2:
        bg = bg[None]
    if bg.ndim != 3:
        raise ValueError(f"background must be (C,), (R, C) or (B, R, C), got {tuple(bg.shape)}")
    return bg.expand(batch_shape + (bg.shape[-1],))


def _cat_passes(passes: Sequence[RenderPass]) -> RenderPass:
    if len(passes) == 1:
        return passes[0]
    keep = passes[0].t is not None
    return RenderPass(values={k: torch.cat([p.values[k] for p in passes], dim=1) for k in passes[0].values},
                      acc=torch.cat([p.acc for p in passes], dim=1),
                      depth=torch.cat([p.depth for p in passes], dim=1),
                      t=torch.cat([p.t for p in passes], dim=1) if keep else None,
                      weights=torch.cat([p.weights for p in passes], dim=1) if keep else None)


def _unbatch(p: RenderPass) -> RenderPass:
    return RenderPass(values={k: v[0] for k, v in p.values.items()}, acc=p.acc[0], depth=p.depth[0],
                      t=None if p.t is None else p.t[0], weights=None if p.weights is None else p.weights[0])


def _render_chunk(query, origins, directions, near, far, noise, background, *,
                  config: VolumeRendererConfig, keys: Sequence[str], keep_samples: bool
                  ) -> tuple[RenderPass, RenderPass]:
    """Coarse and fine passes over one chunk of (B, R) rays; ``noise`` = (coarse, fine) jitter or Nones."""
    noise_coarse, noise_fine = noise
    # Rays that miss the box (far <= near) are empty: occupancy alpha has no step length to vanish with.
    valid = (far > near).to(origins.dtype)[..., None]
    opts = dict(background=background, background_keys=config.background_keys, keep_samples=keep_samples)
    t_coarse = stratified_samples(near, far, config.n_coarse, perturb=config.perturb, noise=noise_coarse)
    alpha_c, vals_c = _query_samples(query, RaySamples(origins, directions, t_coarse), keys)
    alpha_c = alpha_c * valid
    coarse = composite_samples(alpha_c, vals_c, t_coarse, **opts)
    if config.n_fine == 0:
        return coarse, coarse
    t_fine = importance_samples(t_coarse, weights_from_alpha(alpha_c), config.n_fine,
                                deterministic=not config.perturb, noise=noise_fine)
    alpha_f, vals_f = _query_samples(query, RaySamples(origins, directions, t_fine), keys)
    t, order = merge_order(t_coarse, t_fine)
    alpha = gather_samples(torch.cat([alpha_c, alpha_f * valid], dim=-1), order)
    vals = {k: gather_samples(torch.cat([vals_c[k], vals_f[k]], dim=-2), order) for k in keys}
    return composite_samples(alpha, vals, t, **opts), coarse


def render_rays(query: PointQuery, origins: torch.Tensor, directions: torch.Tensor, near: torch.Tensor,
                far: torch.Tensor, *, config: VolumeRendererConfig, generator: torch.Generator | None = None,
                values: Sequence[str] = ("rgb",), background: torch.Tensor | Sequence[float] | None = None,
                keep_samples: bool = False) -> RenderedRays:
    """Volume-render rays ``origins + t * directions``, ``t`` in ``[near, far]`` (world frame).

    ``origins, directions (R, 3)`` (unit directions) and ``near, far (R,)``, or with a leading batch
    ``(B, R, 3)`` / ``(B, R)`` when the field holds ``B`` subjects; the query then gets ``(B, N, 3)``.
    ``values``: the per-point outputs to composite. ``background`` overrides the config's colour:
    ``(C,)`` or per ray ``(..., R, C)``. Outputs keep the rays' leading shape."""
    unbatched = origins.ndim == 2
    origins, directions, near, far = _check_rays(origins, directions, near, far)
    B, R = near.shape
    noise_c, noise_f = _draw_noise(config, (B, R), origins, generator)
    bg = _background_for(config, background, origins, (B, R))
    fine, coarse = [], []
    for start in range(0, R, config.chunk_rays):
        sl = slice(start, min(R, start + config.chunk_rays))
        noise = (None if noise_c is None else noise_c[:, sl], None if noise_f is None else noise_f[:, sl])
        f, c = _render_chunk(query, origins[:, sl], directions[:, sl], near[:, sl], far[:, sl], noise,
                             None if bg is None else bg[:, sl],
                             config=config, keys=tuple(values), keep_samples=keep_samples)
        fine.append(f)
        coarse.append(c)
    fine_pass, coarse_pass = _cat_passes(fine), _cat_passes(coarse)
    if unbatched:
        fine_pass, coarse_pass = _unbatch(fine_pass), _unbatch(coarse_pass)
    return RenderedRays(fine=fine_pass, coarse=coarse_pass)


# --------------------------------------------------------------------------------- reference twin
def _loop_composite(ts: list[torch.Tensor], alphas: list[torch.Tensor], vals: dict[str, list[torch.Tensor]],
                    background: torch.Tensor | None, background_keys: Sequence[str]
                    ) -> tuple[dict[str, torch.Tensor], torch.Tensor, torch.Tensor, list[torch.Tensor]]:
    """Front-to-back compositing of one ray, one sample at a time."""
    trans = torch.ones_like(alphas[0])
    acc = torch.zeros_like(alphas[0])
    depth_sum = torch.zeros_like(alphas[0])
    sums = {k: torch.zeros_like(v[0]) for k, v in vals.items()}
    weights = []
    for j, a in enumerate(alphas):
        w = a * trans
        weights.append(w)
        acc = acc + w
        depth_sum = depth_sum + w * ts[j]
        for k in sums:
            sums[k] = sums[k] + w * vals[k][j]
        trans = trans * (1.0 - a + TRANSMITTANCE_EPS)
    for k in sums:
        if background is not None and k in background_keys:
            sums[k] = sums[k] + (1.0 - acc) * background
    return sums, acc, depth_sum / acc.clamp_min(1e-10), weights


def _loop_fine_samples(ts: list[torch.Tensor], weights: list[torch.Tensor], n: int,
                       xi: list[torch.Tensor] | None) -> list[torch.Tensor]:
    """Inverse-CDF samples of one ray, walking the bins between coarse midpoints by hand."""
    S = len(ts)
    edges = [ts[0]] + [0.5 * (ts[j] + ts[j + 1]) for j in range(S - 1)] + [ts[-1]]
    widths = [edges[j + 1] - edges[j] for j in range(S)]
    mass = [w.clamp_min(0.0) for w in weights]
    total = sum(mass)
    if not total > torch.finfo(total.dtype).tiny:
        length = sum(widths)
        mass = widths if length > 0 else [torch.ones_like(w) for w in widths]
        total = sum(mass)
    pdf = [m / total for m in mass]
    cdf = [torch.zeros_like(total)]
    for j in range(S - 1):
        cdf.append(cdf[-1] + pdf[j])
    cdf.append(torch.ones_like(total))
    out = []
    for i in range(n):
        u = (i + (0.5 if xi is None else xi[i])) / n
        b = 0
        while b < S - 1 and cdf[b + 1] <= u:
            b += 1
        frac = ((u - cdf[b]) / pdf[b].clamp_min(torch.finfo(total.dtype).tiny)).clamp(0.0, 1.0)
        out.append((edges[b] + frac * widths[b]).clamp(edges[0], edges[-1]))
    return sorted(out, key=float)


def render_rays_loop(query: PointQuery, origins: torch.Tensor, directions: torch.Tensor, near: torch.Tensor,
                     far: torch.Tensor, *, config: VolumeRendererConfig,
                     generator: torch.Generator | None = None, values: Sequence[str] = ("rgb",),
                     background: torch.Tensor | Sequence[float] | None = None) -> RenderedRays:
    """Reference twin of :func:`render_rays` for unbatched rays ``(R, 3)``: one ray at a time, plain loops.

    Draws the same random numbers in the same order as :func:`render_rays`, so with the same
    generator state both render the same samples. Slow; for tests."""
    if origins.ndim != 2:
        raise ValueError(f"render_rays_loop takes unbatched origins (R, 3), got {tuple(origins.shape)}")
    _check_rays(origins, directions, near, far)
    R = origins.shape[0]
    noise_c, noise_f = _draw_noise(config, (1, R), origins, generator)
    bg_all = _background_for(config, background, origins, (1, R))
    keys = tuple(values)
    passes: dict[str, list] = {"fine": [], "coarse": []}
    for r in range(R):
        o, d, n0, f0 = origins[r], directions[r], near[r], far[r]
        bg = None if bg_all is None else bg_all[0, r]
        length = f0 - n0
        xi_c = [0.5] * config.n_coarse if noise_c is None else list(noise_c[0, r])
        t_coarse = [n0 + length * (j + xi_c[j]) / config.n_coarse for j in range(config.n_coarse)]
        # (t, alpha, {key: value}) per sample
        coarse = _loop_query(query, o, d, t_coarse, keys, valid=bool(f0 > n0))
        c_vals, c_acc, c_depth, c_w = _loop_composite([s[0] for s in coarse], [s[1] for s in coarse],
                                                      {k: [s[2][k] for s in coarse] for k in keys},
                                                      bg, config.background_keys)
        passes["coarse"].append((c_vals, c_acc, c_depth))
        if config.n_fine == 0:
            passes["fine"].append((c_vals, c_acc, c_depth))
            continue
        xi_f = None if noise_f is None else list(noise_f[0, r])
        t_fine = _loop_fine_samples([s[0] for s in coarse], c_w, config.n_fine, xi_f)
        merged = sorted(coarse + _loop_query(query, o, d, t_fine, keys, valid=bool(f0 > n0)),
                        key=lambda s: float(s[0]))
        passes["fine"].append(_loop_composite([s[0] for s in merged], [s[1] for s in merged],
                                              {k: [s[2][k] for s in merged] for k in keys},
                                              bg, config.background_keys)[:3])

    def stack(items) -> RenderPass:
        return RenderPass(values={k: torch.stack([it[0][k] for it in items]) for k in keys},
                          acc=torch.stack([it[1] for it in items]), depth=torch.stack([it[2] for it in items]))

    return RenderedRays(fine=stack(passes["fine"]), coarse=stack(passes["coarse"]))


def _loop_query(query: PointQuery, origin: torch.Tensor, direction: torch.Tensor, ts: list[torch.Tensor],
                keys: Sequence[str], *, valid: bool) -> list[tuple[torch.Tensor, torch.Tensor, dict]]:
    """Query one ray's samples; returns (t, alpha, {key: value (C,)}) per sample."""
    points = torch.stack([origin + t * direction for t in ts])[None]
    outputs = query(points)
    alpha = read_output(outputs, "alpha", batch=1, points=len(ts)).reshape(len(ts))
    if not valid:
        alpha = alpha * 0.0
    vals = {k: read_output(outputs, k, batch=1, points=len(ts))[0] for k in keys}
    return [(ts[j], alpha[j], {k: vals[k][j] for k in keys}) for j in range(len(ts))]


# ------------------------------------------------------------------------------------------ images
def reference_tensor(query: PointQuery, like: torch.Tensor | None) -> torch.Tensor:
    """The dtype/device rays should take: ``like``, else the query module's first parameter or
    buffer, else the query's ``dtype``/``device`` attributes, else float32 on the CPU."""
    if like is not None:
        return like
    if isinstance(query, torch.nn.Module):
        for tensor in (*query.parameters(), *query.buffers()):
            if tensor.is_floating_point():
                return tensor
    dtype, device = getattr(query, "dtype", None), getattr(query, "device", None)
    if isinstance(dtype, torch.dtype):
        return torch.empty(0, dtype=dtype, device=device)
    return torch.empty(0, dtype=torch.float32)


def render_image(query: PointQuery, camera: Camera, *, config: VolumeRendererConfig,
                 resolution: int | None = None, values: Sequence[str] = ("rgb",), bound: float = 1.0,
                 background: torch.Tensor | Sequence[float] | None = None,
                 like: torch.Tensor | None = None, generator: torch.Generator | None = None) -> RenderedImage:
    """Volume-render the view of ``camera`` (one ray per pixel centre, inside the box [-bound, bound]^3).

    ``resolution`` overrides the camera's. Rays take the dtype/device of ``like`` (default: the
    query's, see :func:`reference_tensor`). Call under ``torch.no_grad()`` unless gradients are wanted;
    pass ``config.deterministic()`` for a noise-free image."""
    cam = camera if resolution is None else camera.with_resolution(resolution)
    ref = reference_tensor(query, like)
    o_np, d_np = cam.rays()
    near_np, far_np = cam.box_interval(o_np, d_np, bound=bound)

    def as_t(a) -> torch.Tensor:
        return torch.as_tensor(a, dtype=ref.dtype, device=ref.device)

    origins, directions = as_t(o_np).reshape(-1, 3), as_t(d_np).reshape(-1, 3)
    out = render_rays(query, origins, directions, as_t(near_np).reshape(-1), as_t(far_np).reshape(-1),
                      config=config, generator=generator, values=values, background=background)
    H = W = cam.resolution
    images = {k: v.reshape(H, W, v.shape[-1]).permute(2, 0, 1) for k, v in out.values.items()}
    surface = origins + out.depth[:, None] * directions
    z = cam.world_to_camera(surface)[:, 2]
    depth = torch.where(out.acc > 0, z, torch.zeros_like(z)).reshape(H, W)
    return RenderedImage(values=images, acc=out.acc.reshape(H, W), depth=depth, camera=cam)
