"""Occupancy grids for mesh extraction: the field's alpha at the vertices of a regular lattice over the
world box, evaluated coarse-to-fine so that only the vertices near the surface cost field queries.

A grid of ``resolution`` R has R cells and R + 1 vertices per axis; vertex ``i`` sits at
``-bound + i * 2 bound / R`` (both box faces included), so the cells are exactly the voxels of
``refu.body.voxelize`` at the same resolution and the vertices are their corners. Index order is that
of the voxeliser: arrays are ``(D, H, W) = (z, y, x)``, ``alpha[k, j, i]`` is the field at world
``(x_i, y_j, z_k)``, and +Y of the world is +H.

:func:`evaluate_coarse_to_fine` queries every vertex of a coarse lattice (``coarse`` cells), then
doubles the resolution until it reaches R. A cell *reaches into* the band ``[lo, hi]`` of thresholds
when its corners do (max >= lo and min <= hi). At each doubling every fine vertex inside or on a coarse
cell that reaches into the band (dilated by ``margin`` coarse cells) is queried; an unqueried vertex
holds the trilinear interpolation of the level below. A closure then queries the missing corners of
every fine cell that reaches into the band, looks again around what it queried, and repeats: it follows
the band along the surface, so a part the coarse levels do not resolve but touch (a finger of a hand)
is traced at the resolution that resolves it. Hence the grid's contract: **every cell that reaches into
the band has all 8 corners queried**, so for any tau in the band marching cubes sees the dense grid's
values in every cell the tau-surface crosses, and a cell with an interpolated corner lies (by
convexity) wholly on one side of the band. Against the dense grid the mesh is therefore the same at
every tau in the band, for every part of the band connected to one the coarse lattice sees; a separate
part that no coarse corner brings into the band (smaller than a coarse cell, away from the surface by
more than ``margin`` coarse cells) is missed. A threshold outside the band needs
:meth:`OccupancyGrid.refine`, which queries only what the wider band adds. :func:`evaluate_dense` is
the slow, obvious reference twin.

The grid is stored sparsely (the coarse lattice, then per level the vertices queried there) and built
without any dense volume finer than the coarse one: vertices are named by packed coordinates, found
through index arrays left uninitialised (only the pages near the surface are touched; an entry counts
only when its stored key matches), duplicates are resolved by ownership or by tickets instead of
sorting, and an unqueried vertex is classified through the lowest corner of the coarse element it
interpolates, which is on the same side of the band. So the bookkeeping follows the number of queries,
not R^3: on one CPU thread, person-shaped field, default band, 0.05 s of CPU (0.1 s wall on a loaded
shared machine) at 256^3, 0.3 s and +0.2 GB of peak memory at 512^3 (``benchmarks/bench_extraction.py``).
:meth:`OccupancyGrid.volume` materialises a box densely (marching cubes asks only for the box around
the surface); ``alpha`` and ``exact`` materialise the whole lattice (0.3 s and 67 MB at 256^3).

The query is a ``refu.fields.PointQuery`` of one subject (``ImplicitField.query_fn`` of one subject,
or an analytic function): world points ``(1, N, 3)`` in, alpha ``(1, N)`` or ``(1, N, 1)`` out, read
through ``refu.fields.read_output``. Points take ``refu.fields.query_like``'s dtype/device; the grid lives
on that device. Everything runs under ``torch.no_grad`` in chunks of ``chunk`` points.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Literal

import torch

from refu.extraction._sparse import (_CHILDREN, _Lattice, _SparseLevel, _dilate, _pairwise, _query_into,
                                     _refine_level, _world, query_alpha)
from refu.extraction.recorded import Recorder, VertexValues
from refu.fields import QUERY_CHUNK, query_like

Storage = Literal["float16", "float32", "float64"]

DEFAULT_BAND = (0.25, 0.75)
"""Thresholds a default grid re-extracts without any query: the range a threshold slider scrubs at once.
Leaving it costs one :meth:`OccupancyGrid.refine` to the union band (``Surfaces.mesh`` does it),
which queries only the new shell: 0.4% of the dense queries at 256^3 out to (0.1, 0.9) on a
person-shaped field with a one-voxel profile, where this band costs 1.5% and (0.1, 0.9) 2.0%."""

_STORAGE = {"float16": torch.float16, "float32": torch.float32, "float64": torch.float64}
_SLAB_ELEMENTS = 1 << 24  # grid values per slab of the dense cell-wise sweeps: bounds their temporaries


# ------------------------------------------------------------------------------- dense operations
def band_cells(values: torch.Tensor, band: tuple[float, float]) -> torch.Tensor:
    """Cells ``(a, b, c)`` of a dense vertex volume ``(a+1, b+1, c+1)`` whose corners reach into ``band``."""
    lo, hi = band
    out = torch.empty(tuple(s - 1 for s in values.shape), dtype=torch.bool, device=values.device)
    step = max(1, _SLAB_ELEMENTS // (values.shape[1] * values.shape[2]))
    for z0 in range(0, out.shape[0], step):
        v = values[z0:z0 + step + 1]
        out[z0:z0 + step] = (_pairwise(v, torch.maximum) >= lo) & (_pairwise(v, torch.minimum) <= hi)
    return out


def _upsample(values: torch.Tensor) -> torch.Tensor:
    """(a+1, b+1, c+1) -> (2a+1, 2b+1, 2c+1) trilinear on the dyadic lattice: vertices kept, midpoints averaged."""
    v = values
    for dim in (2, 1, 0):  # last along dim 0, so the result comes out contiguous
        m = v.movedim(dim, 0)
        out = m.new_empty((2 * m.shape[0] - 1, *m.shape[1:]))
        out[0::2] = m
        torch.add(m[:-1], m[1:], out=out[1::2])
        out[1::2] *= 0.5
        v = out.movedim(0, dim)
    return v


def _split_flat(flat: torch.Tensor, n: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Flat (z, y, x) indices of an ``(n+1)^3`` lattice -> ``(k, j, i)``."""
    k, r = flat // (n + 1) ** 2, flat % (n + 1) ** 2
    return k, r // (n + 1), r % (n + 1)


# ------------------------------------------------------------------------------------------- grid
@dataclass(frozen=True, eq=False)
class GridLevel:
    """The vertices one doubling queried (or took from the grid it refines)."""

    resolution: int
    """Cells per axis of this level."""
    index: torch.Tensor
    """``(M,)`` int64 flat (z, y, x) indices into this level's ``(resolution+1)^3`` vertices, distinct."""
    alpha: torch.Tensor
    """``(M,)`` the field's alpha there."""


@dataclass(frozen=True, eq=False)
class OccupancyGrid:
    """alpha at the ``(R+1)^3`` vertices of a lattice over ``[-bound, bound]^3``, index order
    ``(D, H, W) = (z, y, x)``: a fully queried coarse lattice and, per doubling, the vertices queried
    there; every other vertex holds the trilinear interpolation of the level below."""

    base: torch.Tensor
    """``(C+1, C+1, C+1)`` alpha of the coarse lattice (C = R and no levels: a dense grid)."""
    levels: tuple[GridLevel, ...]
    """The levels 2C, 4C, ..., R."""
    band: tuple[float, float]
    """``(lo, hi)``: every cell whose corners reach into it has queried corners (``(-inf, inf)``: dense)."""
    bound: float = 1.0
    """Half-size of the box the lattice spans."""
    margin: int = 0
    """Coarse cells of dilation around the band's cells at each doubling."""
    num_queries: int = 0
    """Points this grid's construction queried (a refined grid counts only its new ones)."""
    recorded: VertexValues | None = None
    """Field outputs recorded at the queried vertices (``evaluate_coarse_to_fine(record=...)``), which colour
    meshes without new queries (:mod:`refu.extraction.recorded`); None when nothing was recorded."""

    def __post_init__(self) -> None:
        b = self.base
        if not isinstance(b, torch.Tensor) or b.ndim != 3 or len(set(b.shape)) != 1 or b.shape[0] < 2:
            shape = tuple(b.shape) if isinstance(b, torch.Tensor) else type(b).__name__
            raise ValueError(f"base must be a cubic (C+1, C+1, C+1) tensor with C >= 1, got {shape}")
        if not b.is_floating_point():
            raise ValueError(f"base must be floating point, got {b.dtype}")
        n = b.shape[0] - 1
        for level in self.levels:
            n *= 2
            if level.resolution != n or level.index.ndim != 1 or level.index.shape != level.alpha.shape:
                raise ValueError(f"levels must double the resolution from {b.shape[0] - 1}, each with (M,) index "
                                 f"and alpha; got resolution {level.resolution} (expected {n}) with "
                                 f"{tuple(level.index.shape)} and {tuple(level.alpha.shape)}")
        lo, hi = (float(v) for v in self.band)
        if not lo <= hi:
            raise ValueError(f"band must be (lo, hi) with lo <= hi, got {self.band}")
        object.__setattr__(self, "band", (lo, hi))
        if not self.bound > 0:
            raise ValueError(f"bound must be positive, got {self.bound}")

    @property
    def resolution(self) -> int:
        """R, cells per axis."""
        return self.levels[-1].resolution if self.levels else self.base.shape[0] - 1

    @property
    def coarse(self) -> int:
        """Cells per axis of the coarse lattice (``refine`` restarts there)."""
        return self.base.shape[0] - 1

    @property
    def spacing(self) -> float:
        """Vertex spacing in world units, ``2 bound / R``."""
        return 2.0 * self.bound / self.resolution

    @property
    def num_exact(self) -> int:
        """Vertices whose value was queried (by this grid or the grid it refines)."""
        return self.base.numel() + sum(level.index.numel() for level in self.levels)

    @property
    def alpha(self) -> torch.Tensor:
        """``(R+1, R+1, R+1)`` every vertex's alpha, materialised (0.3 s and 67 MB in float32 at 256^3)."""
        return self.volume()[0]

    @property
    def exact(self) -> torch.Tensor:
        """``(R+1, R+1, R+1)`` bool, materialised: the vertex was queried (not an interpolation)."""
        return self.volume()[1]

    def covers(self, threshold: float) -> bool:
        """Whether a mesh at ``threshold`` can be extracted from this grid without a new query."""
        lo, hi = self.band
        return lo <= float(threshold) <= hi

    def band_box(self) -> tuple[tuple[int, int, int], tuple[int, int, int]] | None:
        """Vertex box ``[start, stop)`` (z, y, x) holding every cell that reaches into the band (each has a
        corner the last level queried); the whole lattice for a single-level grid; None when empty."""
        R = self.resolution
        if not self.levels:
            return (0, 0, 0), (R + 1,) * 3
        if self.levels[-1].index.numel() == 0:
            return None
        k, j, i = _split_flat(self.levels[-1].index, R)
        return (tuple(max(0, int(c.min()) - 1) for c in (k, j, i)),
                tuple(min(R + 1, int(c.max()) + 2) for c in (k, j, i)))

    def volume(self, start: tuple[int, int, int] = (0, 0, 0), stop: tuple[int, int, int] | None = None
               ) -> tuple[torch.Tensor, torch.Tensor]:
        """``(alpha, exact)`` of the vertex box ``[start, stop)`` (z, y, x; the whole lattice by default),
        dense: the coarse lattice upsampled level by level over that box only."""
        R = self.resolution
        start = tuple(int(s) for s in start)
        stop = (R + 1,) * 3 if stop is None else tuple(int(s) for s in stop)
        if not all(0 <= a < b <= R + 1 for a, b in zip(start, stop)):
            raise ValueError(f"box [{start}, {stop}) must be non-empty and lie within [0, {R + 1}) per axis")

        def box(n: int) -> tuple[list[int], list[int]]:  # the vertex range of level n covering the box
            return [a // (R // n) for a in start], [-(-(b - 1) // (R // n)) for b in stop]

        lo, hi = box(self.coarse)
        alpha = self.base[lo[0]:hi[0] + 1, lo[1]:hi[1] + 1, lo[2]:hi[2] + 1]
        exact = torch.ones_like(alpha, dtype=torch.bool)
        for level in self.levels:
            alpha, coarse = _upsample(alpha), exact
            exact = exact.new_zeros(alpha.shape)
            exact[::2, ::2, ::2] = coarse
            prev, (lo, hi) = lo, box(level.resolution)
            cut = tuple(slice(a - 2 * p, b - 2 * p + 1) for a, b, p in zip(lo, hi, prev))
            alpha, exact = alpha[cut].contiguous(), exact[cut].contiguous()
            k, j, i = _split_flat(level.index, level.resolution)
            inside = (k >= lo[0]) & (k <= hi[0]) & (j >= lo[1]) & (j <= hi[1]) & (i >= lo[2]) & (i <= hi[2])
            k, j, i = k[inside] - lo[0], j[inside] - lo[1], i[inside] - lo[2]
            local = (k * alpha.shape[1] + j) * alpha.shape[2] + i
            alpha.view(-1)[local] = level.alpha[inside].to(alpha.dtype)
            exact.view(-1)[local] = True
        return alpha, exact

    def vertex_points(self) -> torch.Tensor:
        """World points ``(R+1, R+1, R+1, 3)`` (x, y, z) of every vertex, in the grid's index order
        (float32, or float64 for a float64 grid)."""
        c = torch.arange(self.resolution + 1, dtype=torch.float64) * (2.0 * self.bound / self.resolution) - self.bound
        z, y, x = torch.meshgrid(c, c, c, indexing="ij")
        dtype = torch.float64 if self.base.dtype == torch.float64 else torch.float32
        return torch.stack([x, y, z], dim=-1).to(dtype=dtype, device=self.base.device)

    def refine(self, query: Any, band: tuple[float, float], *, margin: int | None = None,
               chunk: int = QUERY_CHUNK) -> OccupancyGrid:
        """A grid of the same lattice covering ``band`` (pass the union with ``self.band`` to keep both),
        rerunning the coarse-to-fine pass with every value this grid holds taken as given; the result's
        ``num_queries`` counts only the new queries. A grid that covers ``band`` already (a dense one
        covers every band) is returned as is."""
        if self.covers(band[0]) and self.covers(band[1]):
            return self
        return _coarse_to_fine(query, resolution=self.resolution, coarse=self.coarse, band=band,
                               margin=self.margin if margin is None else margin, bound=self.bound, chunk=chunk,
                               storage=self.base.dtype, prior=self,
                               record=() if self.recorded is None else self.recorded.keys)


# ------------------------------------------------------------------------------------- evaluation
def _storage_dtype(storage: Storage | torch.dtype) -> torch.dtype:
    if isinstance(storage, torch.dtype):
        return storage
    if storage not in _STORAGE:
        raise ValueError(f"storage must be one of {sorted(_STORAGE)}, got {storage!r}")
    return _STORAGE[storage]


def _check_common(resolution: int, bound: float, chunk: int) -> None:
    if int(resolution) != resolution or resolution < 1:
        raise ValueError(f"resolution must be a positive integer (cells per axis), got {resolution!r}")
    if not bound > 0:
        raise ValueError(f"bound must be positive, got {bound}")
    if int(chunk) != chunk or chunk < 1:
        raise ValueError(f"chunk must be a positive integer, got {chunk!r}")


def evaluate_dense(query: Any, resolution: int, *, bound: float = 1.0, chunk: int = QUERY_CHUNK,
                   storage: Storage = "float32") -> OccupancyGrid:
    """Reference twin: query every one of the ``(R+1)^3`` vertices. Its band is ``(-inf, inf)``."""
    _check_common(resolution, bound, chunk)
    like = query_like(query)
    n = int(resolution)
    values = torch.empty((n + 1,) * 3, dtype=_storage_dtype(storage), device=like.device)
    j, i = (c.reshape(-1) for c in torch.meshgrid(*(torch.arange(n + 1, device=like.device),) * 2, indexing="ij"))
    for k in range(n + 1):
        points = _world((torch.full_like(j, k), j, i), 1, n, bound, like)
        values[k] = query_alpha(query, points, chunk=chunk).reshape(n + 1, n + 1).to(values.dtype)
    return OccupancyGrid(base=values, levels=(), band=(-math.inf, math.inf), bound=float(bound), margin=0,
                         num_queries=(n + 1) ** 3)


def evaluate_coarse_to_fine(query: Any, *, resolution: int = 256, coarse: int = 32,
                            band: tuple[float, float] = DEFAULT_BAND, margin: int = 0, bound: float = 1.0,
                            chunk: int = QUERY_CHUNK, storage: Storage = "float32",
                            record: Sequence[str] = ()) -> OccupancyGrid:
    """The occupancy grid of ``query`` at ``resolution`` cells per axis, exact wherever the band matters.

    Args:
        query: world points ``(1, N, 3)`` -> outputs with ``alpha`` (see the module docstring).
        resolution: R, cells per axis; must be ``coarse * 2**k`` (k >= 0).
        coarse: cells per axis of the first, fully queried level.
        band: ``(lo, hi)`` thresholds the grid must serve exactly (default ``DEFAULT_BAND``).
        margin: coarse cells of dilation around the band's cells at each doubling (>= 0). The closure
            traces whatever is connected to the band; a margin also finds separate parts that come
            within that many coarse cells of it (1 costs ~1.6x the queries).
        bound: the lattice spans ``[-bound, bound]^3``.
        chunk: points per query call.
        storage: dtype of the stored alpha.
        record: output keys to keep at every queried vertex (``grid.recorded``), e.g. ``("rgb_composited",
            "gamma")`` to colour meshes without querying again (a refined grid records the same keys).

    Returns an :class:`OccupancyGrid` whose ``num_queries`` says how many points were queried.
    """
    return _coarse_to_fine(query, resolution=resolution, coarse=coarse, band=band, margin=margin, bound=bound,
                           chunk=chunk, storage=storage, prior=None, record=tuple(record))


def _known_points(prior: OccupancyGrid, lattices: list[_Lattice]) -> list[tuple[torch.Tensor, torch.Tensor] | None]:
    """The prior's queried values per level after the coarse one: ``(vertices, alpha)`` of the points
    that are vertices of that level and of no coarser one (None where there are none)."""
    out: list = [None] * len(lattices)
    carried = None
    for depth in range(len(lattices) - 1, 0, -1):
        level, lattice = prior.levels[depth - 1], lattices[depth]
        p, alpha = lattice.pack(*_split_flat(level.index, level.resolution)), level.alpha
        if carried is not None:
            p, alpha = torch.cat([p, carried[0]]), torch.cat([alpha, carried[1]])
        coarser = (p & lattice.even) == 0  # a vertex of the level below too
        carried = (lattice.parent(p[coarser]), alpha[coarser])
        if bool((~coarser).any()):
            out[depth] = (p[~coarser], alpha[~coarser])
    return out


def _coarse_to_fine(query: Any, *, resolution: int, coarse: int, band: tuple[float, float], margin: int,
                    bound: float, chunk: int, storage: Storage | torch.dtype,
                    prior: OccupancyGrid | None, record: tuple[str, ...] = ()) -> OccupancyGrid:
    _check_common(resolution, bound, chunk)
    if record:
        query = Recorder(query, record, resolution=int(resolution), bound=float(bound))
    if int(coarse) != coarse or coarse < 1:
        raise ValueError(f"coarse must be a positive integer (cells per axis), got {coarse!r}")
    R, n = int(resolution), int(coarse)
    resolutions = [n]
    while resolutions[-1] < R:
        resolutions.append(2 * resolutions[-1])
    if resolutions[-1] != R:
        raise ValueError(f"resolution ({R}) must be coarse ({n}) times a power of two")
    if int(margin) != margin or margin < 0:
        raise ValueError(f"margin must be a non-negative integer, got {margin!r}")
    if len(band) != 2 or not float(band[0]) <= float(band[1]):
        raise ValueError(f"band must be (lo, hi) with lo <= hi, got {band}")
    band = (float(band[0]), float(band[1]))
    like = query_like(query)
    dtype, device = _storage_dtype(storage), like.device
    bits = max(2, R.bit_length())
    keys = torch.empty(0, dtype=torch.int32 if 3 * bits < 31 else torch.int64, device=device)
    lattices = [_Lattice(r, bits, keys) for r in resolutions]
    opts = dict(resolution=R, bound=bound, chunk=int(chunk), like=like)
    known = _known_points(prior, lattices) if prior is not None else [None] * len(lattices)

    # The coarse lattice, queried in full (a prior has it all).
    top = _SparseLevel(lattices[0], dtype)
    if prior is None:
        k, j, i = _split_flat(torch.arange((n + 1) ** 3, device=device), n)
        _query_into(query, top, lattices[0].pack(k, j, i), **opts)
        count = top.keys.numel()
        base = top.alpha.view(n + 1, n + 1, n + 1)
    else:
        base, count = prior.base.to(device=device, dtype=dtype), 0
        top.add(lattices[0].pack(*_split_flat(torch.arange(base.numel(), device=device), n)), base.reshape(-1))
    cells = band_cells(base, band).nonzero()
    cells = lattices[0].pack(cells[:, 0], cells[:, 1], cells[:, 2])
    flat = lattices[0].dense(cells)[:, None] + lattices[0].steps(_CHILDREN, flat=True)
    corner_alpha = base.reshape(-1).index_select(0, flat.reshape(-1)).view(-1, 8)

    scratch = torch.empty((R + 1) ** 3, dtype=torch.int32, device=device)
    levels, out = [top], []
    for depth in range(1, len(lattices)):
        levels.append(_SparseLevel(lattices[depth], dtype))
        if known[depth] is not None:
            levels[-1].add(*known[depth])
        if margin:
            cells, corner_alpha = _dilate(cells, int(margin), lattices[depth - 1], scratch), None
        cells, corner_alpha, queried = _refine_level(query, levels, cells, corner_alpha, known[depth], band, scratch,
                                                     opts, corners=depth + 1 < len(lattices))
        count += queried
        out.append(GridLevel(resolution=lattices[depth].n, index=lattices[depth].dense(levels[-1].keys).long(),
                             alpha=levels[-1].alpha))
    recorded = None
    if record:
        recorded = query.values(prior.recorded if prior is not None and prior.recorded is not None
                                and set(record) <= set(prior.recorded.keys) else None)
    return OccupancyGrid(base=base, levels=tuple(out), band=band, bound=float(bound), margin=int(margin),
                         num_queries=count, recorded=recorded)
