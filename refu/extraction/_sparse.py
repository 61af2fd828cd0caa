"""The sparse machinery behind :func:`refu.extraction.grid.evaluate_coarse_to_fine` (private to
``refu.extraction``): vertices named by packed coordinates (:class:`_Lattice`), per-level stores read through
uninitialised index arrays (:class:`_SparseLevel`), probing through the coarser levels (:func:`_probe`), and
one doubling with its closure along the band (:func:`_refine_level`); see ``grid``'s module docstring for the
contract and the bookkeeping rules. Queries go through :func:`query_alpha` (``refu.fields.read_output``).
"""

from __future__ import annotations

import itertools
from typing import Any

import torch

from refu.fields import read_output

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


def _pairwise(v: torch.Tensor, op, start: int = 0) -> torch.Tensor:
    """(a+1, b+1, c+1) -> (a, b, c) over dims ``start .. start+2``: ``op`` of each cell's 8 corners."""
    for d in range(start, start + 3):
        v = op(v.narrow(d, 0, v.shape[d] - 1), v.narrow(d, 1, v.shape[d] - 1))
    return v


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


def _dilate(cells: torch.Tensor, margin: int, lattice: _Lattice, scratch: torch.Tensor) -> torch.Tensor:
    """Cells within ``margin`` cells (Chebyshev distance) of ``cells``, distinct."""
    k, j, i = lattice.unpack(cells)
    out, steps = [], range(-margin, margin + 1)
    for dz, dy, dx in itertools.product(steps, steps, steps):
        kk, jj, ii = k + dz, j + dy, i + dx
        ok = (kk >= 0) & (kk < lattice.n) & (jj >= 0) & (jj < lattice.n) & (ii >= 0) & (ii < lattice.n)
        out.append(lattice.pack(kk[ok], jj[ok], ii[ok]))
    return _unique(torch.cat(out), lattice, scratch)
