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

import itertools
import math
from dataclasses import dataclass
from typing import Any, Literal

import torch

from refu.fields import query_like, read_output

Storage = Literal["float16", "float32", "float64"]

DEFAULT_BAND = (0.25, 0.75)
"""Thresholds a default grid re-extracts without any query: the range a threshold slider scrubs at once.
Leaving it costs one :meth:`OccupancyGrid.refine` to the union band (``Reconstruction.extract`` does it),
which queries only the new shell: 0.4% of the dense queries at 256^3 out to (0.1, 0.9) on a
person-shaped field with a one-voxel profile, where this band costs 1.5% and (0.1, 0.9) 2.0%."""

_STORAGE = {"float16": torch.float16, "float32": torch.float32, "float64": torch.float64}
_SLAB_ELEMENTS = 1 << 24  # grid values per slab of the dense cell-wise sweeps: bounds their temporaries


# ------------------------------------------------------------------------------------ query access
def query_alpha(query: Any, points: torch.Tensor, *, chunk: int) -> torch.Tensor:
    """alpha ``(N,)`` at world ``points (N, 3)``, ``chunk`` points per call, under ``torch.no_grad``.
    Raises ValueError naming a world point where the query gave NaN or infinite alpha."""
    out = []
    with torch.no_grad():
        for s in range(0, points.shape[0], chunk):
            p = points[s:s + chunk]
            a = read_output(query(p[None]), "alpha", batch=1, points=p.shape[0])[0, :, 0]
            bad = ~torch.isfinite(a)
            if bool(bad.any()):
                i = int(bad.nonzero()[0, 0])
                x, y, z = (float(c) for c in p[i])
                raise ValueError(f"query returned non-finite alpha ({float(a[i])}) at {int(bad.sum())} of "
                                 f"{p.shape[0]} points, e.g. world ({x:.4f}, {y:.4f}, {z:.4f})")
            out.append(a)
    return torch.cat(out) if out else points.new_zeros(0)


# ------------------------------------------------------------------------------ lattice arithmetic
class _Lattice:
    """The vertices of one level, named by packed coordinates ``k << 2b | j << b | i`` with the same ``b``
    bits per axis at every level (halving and doubling are shifts, steps are additions); :meth:`dense`
    gives the flat (z, y, x) index into the level's ``(n+1)^3`` vertices. A cell is named by its lowest
    corner."""

    def __init__(self, n: int, bits: int, like: torch.Tensor):
        self.n, self.N, self.b, self.like = n, n + 1, bits, like  # like: empty, of the key dtype and device
        self.field = (1 << bits) - 1
        self.even = sum(1 << (s * bits) for s in range(3))  # bit 0 of each axis
        self.halved = sum(((1 << (bits - 1)) - 1) << (s * bits) for s in range(3))
        self.corners = self.steps(itertools.product((0, 1), repeat=3))  # from a cell's lowest corner

    def steps(self, offsets, *, flat: bool = False) -> torch.Tensor:
        """Packed (or, with ``flat``, flat-index) steps of the ``(dz, dy, dx)`` ``offsets``."""
        out = [((dz * self.N + dy) * self.N + dx) if flat else (dz << 2 * self.b) | (dy << self.b) | dx
               for dz, dy, dx in offsets]
        return torch.tensor(out, dtype=self.like.dtype, device=self.like.device)

    def unpack(self, p: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        return p >> 2 * self.b, (p >> self.b) & self.field, p & self.field

    def pack(self, k: torch.Tensor, j: torch.Tensor, i: torch.Tensor) -> torch.Tensor:
        k, j, i = (c.to(self.like.dtype) for c in (k, j, i))
        return (k << 2 * self.b) | (j << self.b) | i

    def dense(self, p: torch.Tensor, pad: int = 0) -> torch.Tensor:
        """Flat (z, y, x) index; with ``pad``, into the lattice grown by ``pad`` vertices on every side."""
        k, j, i = self.unpack(p)
        N = self.N + 2 * pad
        return ((k + pad) * N + j + pad) * N + i + pad if pad else (k * N + j) * N + i

    def parent(self, p: torch.Tensor) -> torch.Tensor:
        """``(k, j, i) // 2`` on the level below: the lowest corner of the coarse element (vertex, edge,
        face or cell) a vertex lies in; for a cell, the coarse cell holding it."""
        return (p >> 1) & self.halved

    def cells_around(self, p: torch.Tensor) -> torch.Tensor:
        """The cells (with repeats) that have one of the vertices ``p`` as a corner."""
        valid = [((c < self.n), (c > 0)) for c in self.unpack(p)]  # a step back of 0 and of 1 per axis
        return torch.cat([p[valid[0][dz] & valid[1][dy] & valid[2][dx]] - self.corners[s]
                          for s, (dz, dy, dx) in enumerate(itertools.product((0, 1), repeat=3))])


def _unique(p: torch.Tensor, lattice: _Lattice, scratch: torch.Tensor) -> torch.Tensor:
    """The distinct vertices among ``p``, without sorting: each writes its ticket into the uninitialised
    ``scratch`` at its flat index, and the one whose ticket stayed is kept."""
    if p.numel() < 2:
        return p
    flat = lattice.dense(p)
    ticket = torch.arange(p.numel(), dtype=torch.int32, device=p.device)
    scratch.index_put_((flat,), ticket)
    return p[scratch.index_select(0, flat) == ticket]


def _take(mask: torch.Tensor, *tensors: torch.Tensor) -> list[torch.Tensor]:
    """``t[mask]`` for each of ``tensors`` (shaped like ``mask``), finding the True entries once."""
    index = mask.reshape(-1).nonzero().squeeze(1)
    return [t.reshape(-1).index_select(0, index) for t in tensors]


class _SparseLevel:
    """Vertex -> queried alpha of one level while it is built. ``pos`` (slot by flat index) stays
    uninitialised: a slot read from it counts only when the key stored there is the vertex itself."""

    def __init__(self, lattice: _Lattice, dtype: torch.dtype):
        self.lattice = lattice
        self.pos = torch.empty(lattice.N ** 3, dtype=torch.int32, device=lattice.like.device)
        self.keys = lattice.like.new_empty(0)
        self.alpha = torch.empty(0, dtype=dtype, device=lattice.like.device)

    def add(self, p: torch.Tensor, alpha: torch.Tensor, flat: torch.Tensor | None = None) -> None:
        """Store ``alpha`` at the distinct, not yet stored vertices ``p`` (flat indices ``flat``)."""
        n = self.keys.numel()
        flat = self.lattice.dense(p) if flat is None else flat
        self.pos.index_put_((flat,), torch.arange(n, n + p.numel(), dtype=torch.int32, device=p.device))
        self.keys = torch.cat([self.keys, p])
        self.alpha = torch.cat([self.alpha, alpha.to(self.alpha.dtype)])

    def lookup(self, p: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(stored, alpha)`` at vertices ``p``; alpha is meaningful where stored."""
        if self.keys.numel() == 0:
            return torch.zeros_like(p, dtype=torch.bool), self.alpha.new_zeros(p.shape)
        slot = self.pos.index_select(0, self.lattice.dense(p)).clamp_(0, self.keys.numel() - 1)
        return self.keys.index_select(0, slot) == p, self.alpha.index_select(0, slot)


def _probe(levels: list[_SparseLevel], p: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``(alpha, queried)`` at vertices ``p`` of the finest of ``levels`` (the first holds its whole
    lattice). An unqueried vertex gets the value of the lowest corner of the coarser element it
    interpolates, recursively: not its interpolated value, but on the same side of the band (the element
    lies in cells outside the band), which is all a band test needs."""
    alpha = torch.empty(p.shape, dtype=levels[0].alpha.dtype, device=p.device)
    queried = torch.empty(p.shape, dtype=torch.bool, device=p.device)
    pending = torch.arange(p.numel(), device=p.device)
    vertex = torch.ones_like(p, dtype=torch.bool)  # still a vertex of the coarser levels so far
    for level in reversed(levels):
        hit, got = level.lookup(p)
        at, got, on = _take(hit, pending, got, vertex)
        alpha[at], queried[at] = got, on
        pending, p, vertex = _take(~hit, pending, p, vertex)
        if not p.numel():
            break
        vertex &= (p & level.lattice.even) == 0
        p = level.lattice.parent(p)
    return alpha, queried


# ------------------------------------------------------------------------------- dense operations
def _pairwise(v: torch.Tensor, op, start: int = 0) -> torch.Tensor:
    """(a+1, b+1, c+1) -> (a, b, c) over dims ``start .. start+2``: ``op`` of each cell's 8 corners."""
    for d in range(start, start + 3):
        v = op(v.narrow(d, 0, v.shape[d] - 1), v.narrow(d, 1, v.shape[d] - 1))
    return v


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
               chunk: int = 65536) -> OccupancyGrid:
        """A grid of the same lattice covering ``band`` (pass the union with ``self.band`` to keep both),
        rerunning the coarse-to-fine pass with every value this grid holds taken as given; the result's
        ``num_queries`` counts only the new queries. A grid that covers ``band`` already (a dense one
        covers every band) is returned as is."""
        if self.covers(band[0]) and self.covers(band[1]):
            return self
        return _coarse_to_fine(query, resolution=self.resolution, coarse=self.coarse, band=band,
                               margin=self.margin if margin is None else margin, bound=self.bound, chunk=chunk,
                               storage=self.base.dtype, prior=self)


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


def _world(kji: tuple[torch.Tensor, ...], stride: int, resolution: int, bound: float, like: torch.Tensor
           ) -> torch.Tensor:
    """World points ``(M, 3)`` (x, y, z) of level indices ``(k, j, i)``: one formula on the finest-level
    index ``stride * i``, so a vertex gets the same point (bit for bit) at every level and in the dense twin."""
    work = torch.promote_types(like.dtype, torch.float32)  # a half-precision query still gets exact indices
    idx = torch.stack(kji[::-1], dim=-1).to(work) * stride
    return (idx * (2.0 * bound / resolution) - bound).to(device=like.device, dtype=like.dtype)


def _query_into(query: Any, level: _SparseLevel, p: torch.Tensor, *, resolution: int, bound: float,
                chunk: int, like: torch.Tensor, flat: torch.Tensor | None = None) -> torch.Tensor:
    """Query the distinct, new vertices ``p`` (flat indices ``flat``) of ``level``; store and return alpha."""
    points = _world(level.lattice.unpack(p), resolution // level.lattice.n, resolution, bound, like)
    alpha = query_alpha(query, points, chunk=chunk).to(level.alpha.dtype)
    level.add(p, alpha, flat=flat)
    return alpha


def evaluate_dense(query: Any, resolution: int, *, bound: float = 1.0, chunk: int = 65536,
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
                            chunk: int = 65536, storage: Storage = "float32") -> OccupancyGrid:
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

    Returns an :class:`OccupancyGrid` whose ``num_queries`` says how many points were queried.
    """
    return _coarse_to_fine(query, resolution=resolution, coarse=coarse, band=band, margin=margin, bound=bound,
                           chunk=chunk, storage=storage, prior=None)


_OFFSETS = tuple(itertools.product(range(3), repeat=3))  # the 27 fine vertices (a, b, c) of a coarse cell
_ODD = tuple(o for o in _OFFSETS if (o[0] | o[1] | o[2]) & 1)  # the 19 that are not coarse vertices
_CHILDREN = tuple(itertools.product((0, 1), repeat=3))  # its 8 fine cells by lowest corner; its corners / 2
_DIRECTIONS = tuple(itertools.product((-1, 0, 1), repeat=3))  # a coarse cell and its 26 neighbours


def _shared_bits(earlier: bool) -> list[int]:
    """Per odd offset, bits over ``_DIRECTIONS``: the neighbour there (one earlier in flat order, if
    ``earlier``) holds that fine vertex too."""
    def shared(o, d):
        return d != (0, 0, 0) and all(e == 0 or (e == -1 and x == 0) or (e == 1 and x == 2) for x, e in zip(o, d))
    return [sum(1 << s for s, d in enumerate(_DIRECTIONS) if shared(o, d) and (d < (0, 0, 0) or not earlier))
            for o in _ODD]


_COLUMNS = {name: [_OFFSETS.index(o) for o in offsets] for name, offsets in (
    ("odd", _ODD), ("corners", [(2 * a, 2 * b, 2 * c) for a, b, c in _CHILDREN]),
    # per fine cell of a block and per corner of it, that vertex
    ("cell corners", [(a + x, b + y, c + z) for a, b, c in _CHILDREN for x, y, z in _CHILDREN]),
    # per odd vertex, the lowest corner of the coarse element (edge, face, cell) it lies in
    ("lowest", [tuple(2 if x == 2 else 0 for x in o) for o in _ODD]))}


def _triggers(alpha: torch.Tensor, side: torch.Tensor, lo: float, hi: float) -> torch.Tensor:
    """Queried fine vertices that bring the fine cells around them into the band, given the value
    ``side`` of the coarse element they lie in (outside the band wherever this is asked)."""
    return ((alpha >= lo) & (alpha <= hi)) | ((alpha < lo) & (side > hi)) | ((alpha > hi) & (side < lo))


def _refine_level(query: Any, levels: list[_SparseLevel], marked: torch.Tensor, corner_alpha: torch.Tensor | None,
                  prior: tuple[torch.Tensor, torch.Tensor] | None, band: tuple[float, float], scratch: torch.Tensor,
                  opts: dict, *, corners: bool) -> tuple[torch.Tensor, torch.Tensor | None, int]:
    """One doubling into ``levels[-1]`` (which holds ``prior`` = (vertices, alpha) already, if any).
    ``marked``: distinct cells of the level below to expand, with their corners' alpha ``(m, 8)`` when
    all are queried. Returns the new level's cells that reach into ``band`` (distinct), their corners'
    alpha when ``corners``, and the number of queries."""
    lo, hi = band
    level, below = levels[-1], levels[-2].lattice
    fine, dev = level.lattice, marked.device
    # The marked neighbours of each marked cell, as 27 bits.
    padded = below.N + 2
    flags = torch.zeros(padded ** 3, dtype=torch.bool, device=dev)
    at = below.dense(marked, pad=1)
    flags[at] = True
    steps = torch.tensor([(dz * padded + dy) * padded + dx for dz, dy, dx in _DIRECTIONS], device=dev)
    weights = torch.tensor([1 << d for d in range(27)], dtype=torch.int32, device=dev)
    near = (flags.index_select(0, (at[:, None] + steps).reshape(-1)).view(-1, 27) * weights).sum(1, dtype=torch.int32)
    owned = (near[:, None] & torch.tensor(_shared_bits(True), dtype=torch.int32, device=dev)) == 0  # (m, 19)
    border = (~near[:, None] & torch.tensor(_shared_bits(False), dtype=torch.int32, device=dev)) != 0
    # Query every fine vertex inside or on a marked cell (each by the first marked cell holding it): the
    # 19 that are not coarse vertices, and the coarse vertices not queried yet (only a dilated cell has any).
    origin = marked << 1
    odd = origin[:, None] + fine.steps(_ODD)
    flat = fine.dense(origin)[:, None] + fine.steps(_ODD, flat=True)
    todo, at = _take(owned, odd, flat)
    extra = None
    if corner_alpha is None:
        corner_alpha, known = _probe(levels[:-1], (marked[:, None] + below.corners).reshape(-1))
        if not bool(known.all()):
            extra = _unique((origin[:, None] + 2 * fine.corners).reshape(-1)[~known], fine, scratch)
            todo, at = torch.cat([todo, extra]), torch.cat([at, fine.dense(extra)])
    if prior is not None:
        fresh = ~level.lookup(todo)[0]
        todo, at = todo[fresh], at[fresh]
    count = todo.numel()
    _query_into(query, level, todo, flat=at, **opts)
    if extra is not None:
        hit, got = level.lookup((origin[:, None] + 2 * fine.corners).reshape(-1))
        corner_alpha = torch.where(hit, got, corner_alpha)
    odd_alpha = level.alpha.index_select(0, level.pos.index_select(0, flat.reshape(-1))).view(flat.shape)
    alpha = torch.empty((marked.numel(), 27), dtype=level.alpha.dtype, device=dev)
    alpha[:, _COLUMNS["odd"]] = odd_alpha
    alpha[:, _COLUMNS["corners"]] = corner_alpha.view(-1, 8)
    # The marked cells' fine cells have all corners queried: which reach into the band.
    cube = alpha.view(-1, 3, 3, 3)
    inside = ((_pairwise(cube, torch.maximum, 1) >= lo) & (_pairwise(cube, torch.minimum, 1) <= hi)).view(-1, 8)
    found = _take(inside, origin[:, None] + fine.corners)
    found_alpha = []
    if corners:
        cell_corners = alpha.index_select(1, torch.tensor(_COLUMNS["cell corners"], device=dev))
        found_alpha = _take(inside[:, :, None].expand(-1, 8, 8), cell_corners)
    # Closure. Outside the marked cells every unqueried vertex is on the side of the band of the coarse
    # cells it lies in (they are outside the band), so a fine cell there reaches into the band exactly
    # when one of its queried corners is in the band or on the other side: each such corner looks at its
    # cells once, when it is new. First those on the rim of the marked cells, and what the prior brought.
    # (A prior's vertex on a marked cell is on the rim or has no unmarked cell around it.)
    side = alpha.index_select(1, torch.tensor(_COLUMNS["lowest"], device=dev))
    new = _take(owned & border & _triggers(odd_alpha, side, lo, hi), odd)
    if prior is not None:
        prior = prior[0][~_on_marked(prior[0], fine, flags)]
        new.append(prior[_triggers(level.lookup(prior)[1], _probe(levels[:-1], fine.parent(prior))[0], lo, hi)])
    if extra is not None:  # a dilated cell's corners queried here
        new.append(extra[_triggers(level.lookup(extra)[1], _probe(levels[:-1], fine.parent(extra))[0], lo, hi)])
    new, traced = torch.cat(new), []
    while new.numel():
        cells = fine.cells_around(new)
        cells = _unique(cells[~flags.index_select(0, below.dense(fine.parent(cells), pad=1))], fine, scratch)
        traced.append(cells)
        around = (cells[:, None] + fine.corners).reshape(-1)
        todo = _unique(around[~_probe(levels, around)[1]], fine, scratch)
        count += todo.numel()
        a = _query_into(query, level, todo, **opts)
        new = todo[_triggers(a, _probe(levels[:-1], fine.parent(todo))[0], lo, hi)]
    if traced:
        found.append(_unique(torch.cat(traced), fine, scratch))
        if corners:
            found_alpha.append(_probe(levels, (found[-1][:, None] + fine.corners).reshape(-1))[0])
    return torch.cat(found), (torch.cat(found_alpha).view(-1, 8) if corners else None), count


def _on_marked(p: torch.Tensor, fine: _Lattice, flags: torch.Tensor) -> torch.Tensor:
    """Whether fine vertices lie in or on a marked coarse cell (``flags``: marked, padded by one cell)."""
    out = torch.zeros_like(p, dtype=torch.bool)
    k, j, i = fine.unpack(p)
    padded = fine.n // 2 + 3
    for dz, dy, dx in _CHILDREN:  # an even coordinate lies on the coarse cells on both sides
        kk, jj, ii = ((c >> 1) - (d & ~c & 1) + 1 for c, d in ((k, dz), (j, dy), (i, dx)))
        out |= flags.index_select(0, (kk * padded + jj) * padded + ii)
    return out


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


def _dilate(cells: torch.Tensor, margin: int, lattice: _Lattice, scratch: torch.Tensor) -> torch.Tensor:
    """Cells within ``margin`` cells (Chebyshev distance) of ``cells``, distinct."""
    k, j, i = lattice.unpack(cells)
    out, steps = [], range(-margin, margin + 1)
    for dz, dy, dx in itertools.product(steps, steps, steps):
        kk, jj, ii = k + dz, j + dy, i + dx
        ok = (kk >= 0) & (kk < lattice.n) & (jj >= 0) & (jj < lattice.n) & (ii >= 0) & (ii < lattice.n)
        out.append(lattice.pack(kk[ok], jj[ok], ii[ok]))
    return _unique(torch.cat(out), lattice, scratch)


def _coarse_to_fine(query: Any, *, resolution: int, coarse: int, band: tuple[float, float], margin: int,
                    bound: float, chunk: int, storage: Storage | torch.dtype,
                    prior: OccupancyGrid | None) -> OccupancyGrid:
    _check_common(resolution, bound, chunk)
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
    return OccupancyGrid(base=base, levels=tuple(out), band=band, bound=float(bound), margin=int(margin),
                         num_queries=count)
