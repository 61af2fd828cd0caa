"""Field outputs recorded at the lattice vertices a grid queried, so a mesh is coloured without new queries.

A field query answers every output at once (``refu.fields.FieldOutputs``: alpha, c, c', gamma, ...), but an
occupancy grid reads only alpha. :class:`Recorder` wraps the query while a grid is evaluated and keeps, per
queried vertex, the outputs named in ``keys``; :class:`VertexValues` then holds them by flat lattice index at
the grid's finest resolution. Marching cubes puts each mesh vertex on a lattice edge whose two ends are
corners of a cell the surface crosses, and the grid's contract queries every corner of such a cell (for any
threshold in its band). So :meth:`VertexValues.on_edges` interpolates each vertex's values linearly along
its edge, at the same fraction the alpha crossing sits at, and reports the (rare) vertices whose ends were
not recorded (a grid widened without recording) for the caller to query.

Against querying the field at each vertex (``refu.extraction.mesh.query_vertex_values``, the reference twin),
the values differ by the field's curvature along one voxel edge: on the demo checkpoint at 256^3 the mean
absolute colour difference was ~0.003 (``tests/extraction/test_recorded.py`` bounds it on an analytic field).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import torch

from refu.fields import query_like, read_output


def flat_index(ijk: torch.Tensor, resolution: int) -> torch.Tensor:
    """Flat (z, y, x) vertex index of integer lattice coordinates ``ijk (N, 3)`` given as (x, y, z)."""
    n = int(resolution) + 1
    return (ijk[:, 2] * n + ijk[:, 1]) * n + ijk[:, 0]


class Recorder:
    """A point query that also records ``keys`` of its answers at the lattice vertices it is asked about
    (world points on the ``resolution``^3 lattice over ``[-bound, bound]^3``)."""

    def __init__(self, query, keys: Sequence[str], *, resolution: int, bound: float) -> None:
        self.query, self.keys = query, tuple(keys)
        self.resolution, self.bound = int(resolution), float(bound)
        like = query_like(query)
        self.dtype, self.device = like.dtype, like.device  # what query_like reads off a wrapper
        self._flat: list[torch.Tensor] = []
        self._values: dict[str, list[torch.Tensor]] = {k: [] for k in self.keys}

    def __call__(self, points: torch.Tensor):
        out = self.query(points)
        B, N = points.shape[:2]
        if B != 1:
            raise ValueError(f"a recorded grid query holds one subject, got a batch of {B}")
        ijk = torch.round((points[0].double() + self.bound) * (self.resolution / (2.0 * self.bound))).long()
        self._flat.append(flat_index(ijk, self.resolution).cpu())
        for k in self.keys:
            self._values[k].append(read_output(out, k, batch=1, points=N)[0].detach().float().cpu())
        return out

    def values(self, prior: VertexValues | None = None) -> VertexValues:
        """What was recorded (merged with ``prior``'s vertices, which keep their values)."""
        flat = torch.cat(self._flat) if self._flat else torch.zeros(0, dtype=torch.long)
        vals = {k: torch.cat(v) if v else torch.zeros(0, 1) for k, v in self._values.items()}
        if prior is not None:
            flat = torch.cat([prior.flat, flat])
            vals = {k: torch.cat([prior.values[k], vals[k]]) for k in self.keys}
        flat, order = torch.sort(flat, stable=True)
        return VertexValues(flat=flat, values={k: v[order] for k, v in vals.items()}, resolution=self.resolution,
                            bound=self.bound)


@dataclass(frozen=True, eq=False)
class VertexValues:
    """Field outputs at queried lattice vertices, by flat (z, y, x) index at ``resolution``."""

    flat: torch.Tensor
    """``(M,)`` int64 flat vertex indices, sorted (CPU)."""
    values: Mapping[str, torch.Tensor]
    """Key -> ``(M, C)`` float32 (CPU), row ``m`` for vertex ``flat[m]``."""
    resolution: int
    """Cells per axis of the lattice."""
    bound: float = 1.0
    """The lattice spans ``[-bound, bound]^3``."""

    @property
    def keys(self) -> tuple[str, ...]:
        """The recorded outputs."""
        return tuple(self.values)

    def rows(self, flat: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(found (K,) bool, row (K,))`` of the vertices ``flat (K,)`` (row is meaningless where not found)."""
        if self.flat.numel() == 0:
            return torch.zeros_like(flat, dtype=torch.bool), torch.zeros_like(flat)
        row = torch.searchsorted(self.flat, flat).clamp_max(self.flat.numel() - 1)
        return self.flat[row] == flat, row

    def on_edges(self, index: np.ndarray, start: Sequence[int], keys: Sequence[str]
                 ) -> tuple[dict[str, np.ndarray], np.ndarray]:
        """Values of marching-cubes vertices: ``index (V, 3)`` positions in (z, y, x) index space of a box
        starting at vertex ``start`` -> ``(key -> (V, C) float32, missing (V,) bool)``: each vertex's values
        interpolated along its lattice edge; ``missing`` marks vertices whose edge ends were not recorded
        (their values are 0, to be queried)."""
        pos = torch.as_tensor(np.asarray(index, np.float64) + np.asarray(start, np.float64))  # (V, 3) z, y, x
        return self._interpolate(pos, keys)

    def at_world(self, vertices: np.ndarray, keys: Sequence[str]) -> tuple[dict[str, np.ndarray], np.ndarray]:
        """:meth:`on_edges` for world ``vertices (V, 3)`` (x, y, z) of a mesh marched on this lattice."""
        v = torch.as_tensor(np.asarray(vertices, np.float64))
        return self._interpolate((v.flip(1) + self.bound) * (self.resolution / (2.0 * self.bound)), keys)

    def _interpolate(self, pos: torch.Tensor, keys: Sequence[str]) -> tuple[dict[str, np.ndarray], np.ndarray]:
        # A marching-cubes vertex has two integer coordinates and one in between (its edge's axis); positions
        # from float32 world coordinates are integers only to ~1e-5, hence the snap.
        near = torch.round(pos)
        on_lattice = (pos - near).abs() < SNAP
        pos = torch.where(on_lattice, near, pos)
        low = torch.floor(pos)
        frac = pos - low
        axis = frac.argmax(1)  # the one fractional coordinate (0 for a vertex on a lattice point)
        t = frac.gather(1, axis[:, None])[:, 0]
        a = low.long()
        b = a.clone()
        b[torch.arange(len(b)), axis] += (t > 0).long()
        found_a, row_a = self.rows(flat_index(a.flip(1), self.resolution))
        found_b, row_b = self.rows(flat_index(b.flip(1), self.resolution))
        ok = found_a & found_b & (on_lattice.sum(1) >= 2)
        out = {}
        w = t.float()[:, None]
        for k in keys:
            v = self.values[k]
            mixed = v[row_a] * (1.0 - w) + v[row_b] * w
            out[k] = torch.where(ok[:, None], mixed, torch.zeros_like(mixed)).numpy().astype(np.float32)
        return out, (~ok).numpy()


SNAP = 1e-3
"""Distance (in lattice steps) within which a vertex coordinate counts as a lattice coordinate."""
