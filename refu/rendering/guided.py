"""A grid-guided exact renderer: the field queried only near its surface, found through the occupancy grid.

The exact renderer (:func:`refu.rendering.volume.render_rays`) spends ``n_coarse + n_fine`` field queries on
every ray of its box interval, most of them in empty space; the paper preset's 512^2 back view cost ~120 s
that way on a 2-core CPU. A reconstruction has already found the surface: its coarse-to-fine
:class:`refu.extraction.grid.OccupancyGrid` holds the field's alpha exactly in the cells around the
surface. :func:`guide_from_grid` turns that grid into an :class:`OccupancyGuide`: the cells of a coarser
lattice (128^3 by default) whose grid alpha rises above ``eps`` anywhere, dilated by ``dilate`` cells,
with a Chebyshev distance map to them (as :class:`refu.rendering.cached.CachedVolume` has). Then
:func:`render_rays_guided` composites exactly what the field answers (paper eq. 5: occupancy as alpha,
``w_j = alpha_j prod_{k<j} (1 - alpha_k)``) at samples ``(k + 1/2) step`` along each ray, but

- skips, by jumps through the distance map, every sample in a cell the guide calls empty (the grid says
  alpha stays below ``eps`` there: each skipped sample would have added at most ~``eps`` of opacity), both
  before the ray first reaches the subject and wherever it leaves it again (between the legs);
- stops a ray once its transmittance falls below ``early_stop`` (the colour it ignores is at most that
  fraction), which for a trained, sharp field is 3-6 samples after the surface.

So a ray costs the handful of samples that straddle its surface instead of 48. Against the exact
renderer the sample positions differ (fixed spacing ``2 bound / n_samples`` instead of stratified plus
importance samples over the box interval), so the two agree where the field is sharp and differ by about a
sample spacing in depth and, where alpha is diffuse, in opacity (alpha is a per-sample probability, so
opacity grows with the sample count); ``benchmarks/bench_speed.py`` measures both against the true back
view. The exact renderer stays the reference twin (``ReconstructOptions(back_view="exact")``).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import torch
import torch.nn.functional as F

from refu.fields import QUERY_CHUNK, PointQuery, read_output
from refu.rendering.compositing import TRANSMITTANCE_EPS, composite_background, transmittance

MAX_JUMPS = 12
"""Distance-map jumps per ray before it is marched sample by sample (each round costs ~0.5 ms at 128^2;
the rays still searching after 12 mostly graze the subject). Shared with :mod:`refu.rendering.cached`,
which skips empty space with the same functions."""


@dataclass(frozen=True, eq=False)
class OccupancyGuide:
    """Where a field may be non-empty: occupied cells of a lattice over ``[-bound, bound]^3`` (index order
    ``(D, H, W) = (z, y, x)``), as a distance map and the occupied cells' bounding box."""

    distance: torch.Tensor
    """``(R, R, R)`` uint8: Chebyshev distance in cells to the nearest occupied cell (0 for occupied cells),
    saturating at 255."""
    bounds: torch.Tensor | None
    """``(2, 3)`` world (x, y, z) min and max corners of the occupied cells; None when none is occupied."""
    alpha: torch.Tensor | None = None
    """``(D, H, W)`` the grid's alpha at its own (finer) vertices over the box of vertices that starts at
    ``alpha_start``, or None: samples where its trilinear interpolation is at or below ``eps`` are not
    queried (taken as empty); outside the box it reads 0."""
    alpha_start: tuple[int, int, int] = (0, 0, 0)
    """First vertex (z, y, x) of ``alpha``'s box on the grid's lattice."""
    alpha_resolution: int = 0
    """Cells per axis of the grid's lattice (``alpha``'s vertex spacing is ``2 bound / alpha_resolution``)."""
    bound: float = 1.0
    """Half-size of the box the lattice spans (world units)."""
    eps: float = 0.01
    """The grid alpha above which a cell counts as occupied (and a sample is queried)."""
    coarse: OccupancyGuide | None = None
    """The same occupancy max-pooled to a lattice :data:`COARSE_FACTOR` times coarser (its own distance map):
    rays far from the subject cross the box in a few long jumps there before the fine search."""

    def __post_init__(self) -> None:
        d = self.distance
        if d.dtype != torch.uint8 or d.ndim != 3 or len(set(d.shape)) != 1:
            raise ValueError(f"distance must be an (R, R, R) uint8 cell distance, got {d.dtype} {tuple(d.shape)}")
        if self.bounds is not None and tuple(self.bounds.shape) != (2, 3):
            raise ValueError(f"bounds must be (2, 3) or None, got {tuple(self.bounds.shape)}")
        if self.alpha is not None and (self.alpha.ndim != 3 or min(self.alpha.shape) < 2 or self.alpha_resolution < 1):
            raise ValueError(f"alpha must be a (D, H, W) vertex box (each side >= 2) with alpha_resolution >= 1, "
                             f"got {tuple(self.alpha.shape)} and {self.alpha_resolution}")

    def grid_alpha(self, points: torch.Tensor) -> torch.Tensor:
        """The grid's trilinear alpha at world ``points (..., 3)`` -> ``(...)`` (zeros outside the box; ones
        everywhere when the guide holds no alpha, so every sample is queried)."""
        if self.alpha is None:
            return points.new_ones(points.shape[:-1])
        # World -> the box's vertex coordinates (x, y, z) -> [-1, 1] across the box (align_corners=True).
        index = (points.to(self.alpha.dtype) + self.bound) * (self.alpha_resolution / (2.0 * self.bound))
        start = index.new_tensor(self.alpha_start[::-1])
        size = index.new_tensor(self.alpha.shape[::-1]) - 1.0
        grid = ((index - start) * (2.0 / size) - 1.0).reshape(1, 1, 1, -1, 3)
        out = F.grid_sample(self.alpha[None, None], grid, mode="bilinear", padding_mode="zeros", align_corners=True)
        return out.reshape(points.shape[:-1]).to(points.dtype)

    @property
    def resolution(self) -> int:
        """R, cells per axis."""
        return self.distance.shape[0]

    @property
    def spacing(self) -> float:
        """Cell width in world units, ``2 bound / R``."""
        return 2.0 * self.bound / self.resolution


def distance_and_bounds(cells: torch.Tensor, bound: float) -> tuple[torch.Tensor, torch.Tensor | None]:
    """Chebyshev cell distance map ``(R, R, R)`` uint8 to the occupied ``cells (R, R, R)`` bool, and the world
    bounds ``(2, 3)`` of those cells (None when there are none)."""
    from scipy import ndimage

    R = cells.shape[-1]
    if not bool(cells.any()):
        return torch.full((R, R, R), 255, dtype=torch.uint8, device=cells.device), None
    # Exact chessboard distance in cells (~0.25 s at 128^3, ~1.7 s at 256^3 on this CPU).
    dist = ndimage.distance_transform_cdt(~cells.cpu().numpy(), metric="chessboard")
    distance = torch.from_numpy(dist.clip(0, 255).astype("uint8")).to(cells.device)
    lo, hi = [], []
    for dim in (2, 1, 0):  # x (W), y (H), z (D)
        other = tuple(d for d in range(3) if d != dim)
        idx = cells.any(dim=other[1]).any(dim=other[0]).nonzero()[:, 0]
        lo.append(int(idx.min()))
        hi.append(int(idx.max()) + 1)
    h = 2.0 * bound / R
    return distance, torch.tensor([lo, hi], dtype=torch.float32, device=cells.device) * h - bound


def guide_from_grid(grid, *, resolution: int | None = None, eps: float = 0.01, dilate: int = 1) -> OccupancyGuide:
    """The guide of an ``OccupancyGrid`` (``band_box``, ``volume``, ``resolution`` and ``bound`` are read): a
    cell of the ``resolution``^3 lattice (default :data:`GUIDE_RESOLUTION`, at most the grid's) is occupied
    when any grid vertex in or on it has alpha above ``eps``, then the occupied set is dilated by ``dilate``
    cells (the grid interpolates alpha away from its band, so the faint outer shell of a surface may read
    slightly low there). The grid's resolution must be a multiple of ``resolution``."""
    R = int(grid.resolution)
    resolution = min(GUIDE_RESOLUTION, R) if resolution is None else resolution
    if int(resolution) != resolution or resolution < 1 or R % int(resolution):
        raise ValueError(f"resolution must be a positive divisor of the grid's {R}, got {resolution!r}")
    if not 0 <= eps < 1 or int(dilate) != dilate or dilate < 0:
        raise ValueError(f"need eps in [0, 1) and an integer dilate >= 0, got {eps}, {dilate!r}")
    f = R // int(resolution)
    box = grid.band_box()
    cells = torch.zeros((int(resolution),) * 3, dtype=torch.bool, device=grid.base.device)
    if box is None:  # nothing reaches the band: an empty guide
        distance, bounds = distance_and_bounds(cells, float(grid.bound))
        return OccupancyGuide(distance=distance, bounds=bounds, bound=float(grid.bound), eps=float(eps))
    # The box of the band's cells, grown by PAD_CELLS guide cells (a surface's faint outer shell lies just
    # outside its band; beyond the box every grid value is below the band and, here, taken as empty), on guide
    # cell boundaries so that each guide cell is pooled from whole.
    lo = [max(0, (b // f - PAD_CELLS) * f) for b in box[0]]
    hi = [min(R, -(-(b - 1) // f) * f + PAD_CELLS * f) + 1 for b in box[1]]
    alpha = grid.volume(tuple(lo), tuple(hi))[0].float()  # (D, H, W) vertices lo .. hi - 1
    part = F.max_pool3d(alpha[None, None], kernel_size=f + 1, stride=f)[0, 0] > eps
    c0 = [a // f for a in lo]
    cells[c0[0]:c0[0] + part.shape[0], c0[1]:c0[1] + part.shape[1], c0[2]:c0[2] + part.shape[2]] = part
    if dilate:
        cells = F.max_pool3d(cells[None, None].float(), kernel_size=2 * int(dilate) + 1, stride=1,
                             padding=int(dilate))[0, 0] > 0.5
    distance, bounds = distance_and_bounds(cells, float(grid.bound))
    coarse = None
    if resolution % COARSE_FACTOR == 0 and resolution // COARSE_FACTOR >= 2:
        pooled = F.max_pool3d(cells[None, None].float(), kernel_size=COARSE_FACTOR)[0, 0] > 0.5
        coarse = OccupancyGuide(*distance_and_bounds(pooled, float(grid.bound)), bound=float(grid.bound),
                                eps=float(eps))
    return OccupancyGuide(distance=distance, bounds=bounds, alpha=alpha.contiguous(), alpha_start=tuple(lo),
                          alpha_resolution=R, bound=float(grid.bound), eps=float(eps), coarse=coarse)


GUIDE_RESOLUTION = 128
"""Default cells per side of a guide (at most the grid's): its Chebyshev transform costs ~0.25 s at 128^3,
~1.7 s at 256^3; the guide still filters samples with the grid's own alpha at the grid's resolution."""
COARSE_FACTOR = 8
"""Fine guide cells per coarse guide cell along each axis (128^3 -> 16^3)."""
PAD_CELLS = 2
"""Guide cells the band's box is grown by before the grid's values are read (see :func:`guide_from_grid`)."""


def aabb_interval(o: torch.Tensor, d: torch.Tensor, lo: torch.Tensor, hi: torch.Tensor
                  ) -> tuple[torch.Tensor, torch.Tensor]:
    """Slab-method ``(near, far)`` of rays ``(N, 3)`` in the box ``[lo, hi]``; misses get ``far = near``."""
    inv = 1.0 / torch.where(d.abs() < 1e-12, torch.full_like(d, 1e-12), d)
    t0, t1 = (lo - o) * inv, (hi - o) * inv
    near = torch.minimum(t0, t1).amax(-1).clamp_min(0.0)
    far = torch.maximum(t0, t1).amin(-1)
    return near, torch.maximum(far, near)


def first_occupied(guide, o: torch.Tensor, d: torch.Tensor, k: torch.Tensor, last: torch.Tensor, step: float, *,
                   max_iterations: int = MAX_JUMPS) -> torch.Tensor:
    """Index ``k`` of each ray's first sample ``(k + 1/2) step`` in an occupied cell of ``guide`` (anything with
    ``distance``, ``bound``, ``resolution`` and ``spacing``: an :class:`OccupancyGuide` or a ``CachedVolume``),
    searched from ``k`` up to ``last`` (``> last`` where there is none); after ``max_iterations`` jumps a ray
    keeps the sample it reached.

    A point in a cell ``m`` cells (Chebyshev) from the nearest occupied cell may move ``m - 1`` cell widths
    along every axis and stay in empty cells; along a unit direction ``d`` that is ``(m - 1) h / max_i |d_i|``
    of ray length, so no occupied cell is jumped over (a ray that stops searching early only costs more
    samples)."""
    R = guide.resolution
    scale = R / (2.0 * guide.bound)
    flat = guide.distance.view(-1)
    wide = torch.float64 if R ** 3 > 2 ** 24 else o.dtype  # flat (z, y, x) indices exact in float32 up to 256^3
    strides = torch.tensor([1.0, R, R * R], dtype=wide, device=o.device)
    out = k.clone()
    todo = (k <= last).nonzero()[:, 0]
    # Per ray: cell coordinates q + (k + 1/2) dq, samples per cell width, k, last.
    state = torch.cat([(o + guide.bound) * scale, d * (scale * step),
                       (guide.spacing / step) / d.abs().amax(-1, keepdim=True), k[:, None], last[:, None]],
                      dim=-1)[todo]
    for _ in range(max_iterations):
        if not todo.numel():
            break
        kk = state[:, 7:8]
        cell = torch.addcmul(state[:, 0:3], kk + 0.5, state[:, 3:6]).floor_().clamp_(0, R - 1)
        m = flat[(cell.to(wide) @ strides).long()].to(o.dtype)
        jump = torch.floor((m - 1.0) * state[:, 6]).clamp_min_(1.0).mul_(m > 0)
        state[:, 7] += jump
        out[todo] = state[:, 7]
        go = ((m > 0) & (state[:, 7] <= state[:, 8])).nonzero()[:, 0]
        todo, state = todo[go], state[go]
    return out


@dataclass(frozen=True, eq=False)
class GuidedRays:
    """Composites of ``N`` rays: colour keys over the background (when one was given), others premultiplied."""

    values: Mapping[str, torch.Tensor]
    """Key -> ``(N, C)``."""
    acc: torch.Tensor
    """``(N,)`` accumulated alpha."""
    depth: torch.Tensor
    """``(N,)`` normalised expected ray parameter of the visible surface (world units); 0 on empty rays."""
    num_queries: int
    """Field queries spent."""


def _query_points(query: PointQuery, points: torch.Tensor, keys: Sequence[str], chunk: int
                  ) -> tuple[torch.Tensor, list[torch.Tensor]]:
    """alpha ``(M,)`` and each key's values ``(M, C)`` at world ``points (M, 3)``, ``chunk`` points per call."""
    alphas, vals = [], [[] for _ in keys]
    for s in range(0, points.shape[0], chunk):
        p = points[s:s + chunk]
        out = query(p[None])
        alphas.append(read_output(out, "alpha", batch=1, points=p.shape[0])[0, :, 0])
        for i, key in enumerate(keys):
            vals[i].append(read_output(out, key, batch=1, points=p.shape[0])[0])
    return torch.cat(alphas), [torch.cat(v) for v in vals]


SEGMENT = 4
"""Samples per ray queried at a time (a ray that stops wastes at most ``SEGMENT - 1`` queries)."""


class _Sums:
    """The running composites of ``N`` rays (acc, sum of w t, sum of w v per key) and the queries spent."""

    def __init__(self, like: torch.Tensor, keys: Sequence[str]) -> None:
        self.acc, self.depth = like.new_zeros(like.shape[0]), like.new_zeros(like.shape[0])
        self.values: list[torch.Tensor | None] = [None] * len(keys)
        self.queries = 0


def _march_segment(query: PointQuery, guide: OccupancyGuide, rays: tuple[torch.Tensor, ...], step: float,
                   keys: Sequence[str], sums: _Sums) -> tuple[torch.Tensor, ...]:
    """One round: the active ``rays`` = (index, origin, direction, k, last, transmittance) jump over empty
    cells, query their next :data:`SEGMENT` samples (those the grid does not call empty) and composite them
    into ``sums``; returns the rays still going."""
    active, o, d, k, last, trans = rays
    k = first_occupied(guide, o, d, k, last, step)
    go = (k <= last).nonzero()[:, 0]  # rays with nothing more before their end are done
    active, o, d, k, last, trans = (x[go] for x in (active, o, d, k, last, trans))
    if not active.numel():
        return active, o, d, k, last, trans
    kk = k[:, None] + torch.arange(SEGMENT, dtype=o.dtype, device=o.device)
    t = (kk + 0.5) * step
    points = torch.addcmul(o[:, None], t[..., None], d[:, None])
    valid = (kk <= last[:, None]) & (guide.grid_alpha(points) > guide.eps)  # query only what may be non-empty
    alpha = o.new_zeros(valid.shape)
    vals: list[torch.Tensor] = []
    if bool(valid.any()):
        a, vals = _query_points(query, points[valid], keys, QUERY_CHUNK)
        sums.queries += int(valid.sum())
        alpha[valid] = a.to(o.dtype)
    T = transmittance(alpha) * trans[:, None]
    w = alpha * T
    sums.acc.index_add_(0, active, w.sum(-1))
    sums.depth.index_add_(0, active, (w * t).sum(-1))
    rows = active[:, None].expand_as(valid)[valid]
    for i, v in enumerate(vals):  # weighted values of the queried samples only (every other weight is 0)
        if sums.values[i] is None:
            sums.values[i] = sums.acc.new_zeros(sums.acc.shape[0], v.shape[-1])
        sums.values[i].index_add_(0, rows, w[valid][:, None] * v.to(o.dtype))
    trans = T[:, -1] * (1.0 - alpha[:, -1] + TRANSMITTANCE_EPS)
    return active, o, d, k + SEGMENT, last, trans


def render_rays_guided(query: PointQuery, guide: OccupancyGuide, origins: torch.Tensor, directions: torch.Tensor, *,
                       n_samples: int = 128, values: Sequence[str] = ("rgb_composited",),
                       background: Sequence[float] | None = None, background_keys: Sequence[str] = (),
                       early_stop: float = 1e-3) -> GuidedRays:
    """Composite the field along rays ``origins + t directions`` (world, ``(N, 3)``, unit directions) at the
    samples ``(k + 1/2) 2 bound / n_samples`` that lie in cells ``guide`` calls occupied and where the grid's
    alpha exceeds ``guide.eps``, each ray stopped once its transmittance is below ``early_stop``.

    Args:
        query: one subject's field: world points ``(1, M, 3)`` -> ``alpha`` and each of ``values``.
        guide: from :func:`guide_from_grid` (the same field's occupancy grid).
        n_samples: samples per box edge (128: two voxels of a 256^3 grid, ~1.6 cm at the subject's scale; one
            voxel doubled the queries and moved the demo's back view 38.5 dB from the exact render against
            41.4 dB at 128).
        values: per-point outputs to composite.
        background: colour behind ``background_keys`` (None: every key premultiplied).
        early_stop: transmittance below which a ray stops (0: never).

    Runs under ``torch.no_grad`` with :data:`refu.fields.QUERY_CHUNK` points per query call; outputs take
    the rays' dtype and device.
    """
    keys = tuple(values)
    if int(n_samples) != n_samples or n_samples < 1:
        raise ValueError(f"n_samples must be a positive integer, got {n_samples!r}")
    if not 0 <= early_stop < 1:
        raise ValueError(f"early_stop must be in [0, 1), got {early_stop}")
    if origins.ndim != 2 or origins.shape[-1] != 3 or directions.shape != origins.shape:
        raise ValueError(f"origins and directions must both be (N, 3), got {tuple(origins.shape)} and "
                         f"{tuple(directions.shape)}")
    N, step = origins.shape[0], 2.0 * guide.bound / int(n_samples)
    with torch.no_grad():
        sums = _Sums(origins, keys)
        if guide.bounds is not None and N:
            near, far = aabb_interval(origins, directions, guide.bounds[0].to(origins), guide.bounds[1].to(origins))
            k, last = torch.ceil(near / step - 0.5), torch.floor(far / step - 0.5)
            active = ((far > near) & (last >= k)).nonzero()[:, 0]
            o, d, k, last = origins[active], directions[active], k[active], last[active]
            if guide.coarse is not None:  # long jumps first: most rays of a view miss the subject
                k = first_occupied(guide.coarse, o, d, k, last, step)
                go = (k <= last).nonzero()[:, 0]
                active, o, d, k, last = active[go], o[go], d[go], k[go], last[go]
            rays = (active, o, d, k, last, origins.new_ones(active.numel()))
            while rays[0].numel():
                rays = _march_segment(query, guide, rays, step, keys, sums)
                keep = ((rays[5] >= early_stop) & (rays[3] <= rays[4])).nonzero()[:, 0]
                rays = tuple(x[keep] for x in rays)
        out = {}
        for i, key in enumerate(keys):
            v = sums.values[i]
            if v is None:  # no ray reached the subject: one query tells the channel count
                _, (probe,) = _query_points(query, origins.new_zeros(1, 3), (key,), 1)
                sums.queries += 1
                v = origins.new_zeros(N, probe.shape[-1])
            if background is not None and key in background_keys:
                v = composite_background(v, sums.acc, background)
            out[key] = v
        acc = sums.acc
        depth = torch.where(acc > 0, sums.depth / acc.clamp_min(1e-10), torch.zeros_like(acc))
    return GuidedRays(values=out, acc=acc, depth=depth, num_queries=sums.queries)


def render_rays_reference(query: PointQuery, origins: torch.Tensor, directions: torch.Tensor, *, n_samples: int = 128,
                          values: Sequence[str] = ("rgb_composited",), bound: float = 1.0,
                          background: Sequence[float] | None = None, background_keys: Sequence[str] = ()
                          ) -> GuidedRays:
    """Reference twin of :func:`render_rays_guided`: the same samples ``(k + 1/2) 2 bound / n_samples`` but
    every one of them inside the box ``[-bound, bound]^3`` queried, all rays at once, no guide, no early stop.
    Slow and memory-hungry (rays x samples); for tests."""
    keys = tuple(values)
    step = 2.0 * bound / int(n_samples)
    with torch.no_grad():
        lo = origins.new_full((3,), -float(bound))
        near, far = aabb_interval(origins, directions, lo, -lo)
        k0, last = torch.ceil(near / step - 0.5), torch.floor(far / step - 0.5)
        m = max(int((last - k0).max()) + 1, 1) if origins.shape[0] else 1
        k = k0[:, None] + torch.arange(m, dtype=origins.dtype, device=origins.device)
        valid = (k <= last[:, None]) & (far > near)[:, None]
        t = (k + 0.5) * step
        points = torch.addcmul(origins[:, None], t[..., None], directions[:, None])
        alpha_all, vals = _query_points(query, points.reshape(-1, 3), keys, max(1, points.shape[0] * m))
        alpha = alpha_all.reshape(valid.shape).to(origins.dtype) * valid
        w = alpha * transmittance(alpha)
        acc = w.sum(-1)
        out = {}
        for key, v in zip(keys, vals):
            v = (w[..., None] * v.reshape(*valid.shape, -1).to(origins.dtype)).sum(1)
            out[key] = composite_background(v, acc, background) if background is not None and key in background_keys \
                else v
        depth = torch.where(acc > 0, (w * t).sum(-1) / acc.clamp_min(1e-10), torch.zeros_like(acc))
    return GuidedRays(values=out, acc=acc, depth=depth, num_queries=int(points.shape[0] * m))
