"""The one owner of a reconstruction's surfaces: it answers "mesh ``name`` at threshold ``tau``".

A :class:`Surfaces` holds, per field ("initial", "fusion"), the field's query, its occupancy grid (with its
band) and, once built, its :class:`refu.rendering.cached.CachedVolume`; and per mesh ("initial", "refined",
"fused") its :class:`MeshRule`: which field's geometry it has and how it is coloured. :meth:`Surfaces.mesh`
decides on its own how to answer:

- **cached** (no field query): tau inside the grid's band and a cached volume of that field built: marching
  cubes on the block of the grid that holds the crossings (:func:`refu.extraction.mesh.extract_region`),
  colours and gammas from the values the grid recorded at its vertices (interpolated along each vertex's
  edge, :mod:`refu.extraction.recorded`), else looked up in the cached volume
  (:func:`refu.rendering.cached.cached_values`);
- **field query**: otherwise: the grid is first widened to tau when tau leaves its band
  (``OccupancyGrid.refine``, which queries only the new shell), then :func:`extract_mesh` colours the
  vertices from the grid's record where it has one, else queries colours and gammas at the vertices. A
  reconstruction's own meshes come from it.

Then the mesh's colouring rule applies: a rule with ``views`` (the refined mesh: the source image and the
refined back view with their cameras) recolours every vertex a view sees from that view
(:func:`refu.extraction.views.colours_from_views`), keeping the field's colour elsewhere.

State: the grids and the cached volumes are memoised here and only here (a widened grid replaces the
narrower one; :meth:`build_cache` / :meth:`attach_cache` add a volume); everything else is fixed at
construction. Meshes are not kept: callers keep the ones they show.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, replace
from typing import Literal

import numpy as np
import torch

from refu.cameras import Camera
from refu.extraction.grid import DEFAULT_BAND, OccupancyGrid, evaluate_coarse_to_fine
from refu.extraction.mesh import ExtractedMesh, extract_mesh, extract_region, keep_large_components
from refu.extraction.views import colours_from_views
from refu.fields import PointQuery
from refu.rendering.cached import CachedVolume, cache_field, cached_values

MESH_NAMES = ("initial", "refined", "fused")
"""The meshes of a reconstruction, in the order they are shown."""
MESH_FIELDS = {"initial": "initial", "refined": "initial", "fused": "fusion"}
"""Mesh name -> the field whose geometry it has (written here once)."""
Route = Literal["cached", "field query"]


@dataclass(frozen=True, eq=False)
class MeshRule:
    """How one mesh is made: its field's geometry, coloured by the field or, where they see it, by views."""

    field: str
    """The field (and grid) whose surface the mesh is: "initial" or "fusion"."""
    views: tuple[tuple[torch.Tensor, Camera], ...] = ()
    """``(image (3, S, S) sRGB, camera)`` pairs that colour the vertices they see (the refined mesh: the
    source and the refined back view); empty: the field's colour everywhere."""


def reconstruction_rules(*, fusion: bool, views: Sequence[tuple[torch.Tensor, Camera]] | None
                         ) -> dict[str, MeshRule]:
    """The rules of ReFu's meshes: **initial** (initial field), **refined** (initial geometry coloured from
    ``views`` where they see it; only when ``views`` is given), **fused** (fusion field; when ``fusion``)."""
    rules = {"initial": MeshRule(field="initial")}
    if views is not None:
        rules["refined"] = MeshRule(field="initial", views=tuple(views))
    if fusion:
        rules["fused"] = MeshRule(field="fusion")
    return rules


class Surfaces:
    """Grids, band, cached volumes and colouring rule of each mesh; :meth:`mesh` answers "mesh at tau"."""

    def __init__(self, fields: Mapping[str, PointQuery], grids: Mapping[str, OccupancyGrid],
                 rules: Mapping[str, MeshRule], *, remove_floaters: bool = False) -> None:
        """``fields`` and ``grids`` by field name (the same names), ``rules`` by mesh name (each naming one of
        those fields); ``remove_floaters`` drops small disconnected components of every mesh."""
        missing = sorted({r.field for r in rules.values()} - set(fields)) + sorted(set(fields) ^ set(grids))
        if missing:
            raise ValueError(f"fields, grids and rules disagree about {missing}")
        self._fields = dict(fields)
        self._grids = dict(grids)
        self._rules = dict(rules)
        self._cached: dict[str, CachedVolume] = {}
        self._alpha: dict[str, np.ndarray] = {}  # each grid's dense values as numpy, for the cached route
        self.remove_floaters = bool(remove_floaters)

    @classmethod
    def build(cls, fields: Mapping[str, PointQuery], rules: Mapping[str, MeshRule], *, resolution: int = 256,
              band: tuple[float, float] = DEFAULT_BAND, remove_floaters: bool = False,
              progress: Callable[[float], None] | None = None,
              grids: Mapping[str, OccupancyGrid] | None = None, record: Sequence[str] = ()) -> Surfaces:
        """Evaluate each field's grid coarse-to-fine (``resolution`` cells per side, exact in ``band``; fields
        in ``grids`` keep the grid given there), recording ``record`` at the queried vertices (meshes are then
        coloured from them, :mod:`refu.extraction.recorded`); ``progress`` gets the fraction done after each
        field."""
        grids = dict(grids or {})
        for i, (name, query) in enumerate(fields.items()):
            if name not in grids:
                grids[name] = evaluate_coarse_to_fine(query, resolution=resolution, band=band, record=record)
            if progress is not None:
                progress((i + 0.5) / len(fields))
        return cls(fields, grids, rules, remove_floaters=remove_floaters)

    # ---------------------------------------------------------------------------------------- reading
    @property
    def names(self) -> tuple[str, ...]:
        """The meshes this owner can make, in :data:`MESH_NAMES` order."""
        return tuple(n for n in MESH_NAMES if n in self._rules) + tuple(n for n in self._rules if n not in MESH_NAMES)

    @property
    def grids(self) -> Mapping[str, OccupancyGrid]:
        """The current grid of each field (a copy of the mapping; widened grids replace narrower ones)."""
        return dict(self._grids)

    def rule(self, name: str) -> MeshRule:
        """The rule of mesh ``name`` (KeyError naming the meshes there are)."""
        if name not in self._rules:
            raise KeyError(f"no {name!r} mesh here (there are: {', '.join(self.names) or 'none'})")
        return self._rules[name]

    def field_for(self, name: str) -> PointQuery:
        """The field whose geometry mesh ``name`` has."""
        return self._fields[self.rule(name).field]

    def grid_for(self, name: str) -> OccupancyGrid:
        """The current grid of mesh ``name``'s field."""
        return self._grids[self.rule(name).field]

    def cached(self, field_name: str) -> CachedVolume | None:
        """The cached volume of field ``field_name``, None until one is built or attached."""
        return self._cached.get(field_name)

    def route(self, name: str, threshold: float) -> Route:
        """How :meth:`mesh` would answer: "cached" (no field query) or "field query"."""
        field_name = self.rule(name).field
        cached = field_name in self._cached and self._grids[field_name].covers(threshold)
        return "cached" if cached else "field query"

    # ---------------------------------------------------------------------------------------- caching
    def build_cache(self, field_name: str, *, resolution: int = 128) -> CachedVolume:
        """Cache field ``field_name`` on a ``resolution``^3 lattice (its grid's alpha is reused: only occupied
        vertices are queried), keep it for the cached route and return it."""
        volume = cache_field(self._fields[field_name], resolution=resolution, occupancy_grid=self._grids[field_name])
        self.attach_cache(field_name, volume)
        return volume

    def attach_cache(self, field_name: str, volume: CachedVolume) -> None:
        """Keep ``volume`` (cached from field ``field_name``, with ``rgb_composited``) for the cached route."""
        if field_name not in self._fields:
            raise KeyError(f"no {field_name!r} field here (there are: {', '.join(self._fields)})")
        if "rgb_composited" not in volume.keys:
            raise ValueError(f"the cached volume must hold 'rgb_composited', it holds {list(volume.keys)}")
        self._cached[field_name] = volume
        self._dense_alpha(field_name)  # the cached route's numpy copy of the grid now, not on the first slider move

    # ---------------------------------------------------------------------------------------- meshes
    def mesh(self, name: str, threshold: float) -> ExtractedMesh:
        """Mesh ``name`` at ``threshold``, by the route :meth:`route` names."""
        return self.meshes(threshold, (name,))[name]

    def meshes(self, threshold: float, names: Sequence[str] | None = None) -> dict[str, ExtractedMesh]:
        """The meshes ``names`` (default: all) at ``threshold``; meshes of one field share one extraction."""
        names = self.names if names is None else tuple(names)
        base: dict[str, ExtractedMesh] = {}
        out = {}
        for name in names:
            rule = self.rule(name)
            if rule.field not in base:
                base[rule.field] = self._extract(rule.field, float(threshold))
            out[name] = _coloured(base[rule.field], rule)
        return out

    def _extract(self, field_name: str, threshold: float) -> ExtractedMesh:
        grid, query = self._grids[field_name], self._fields[field_name]
        volume = self._cached.get(field_name)
        if volume is not None and grid.covers(threshold):
            return self._from_cache(field_name, threshold, volume)
        if not grid.covers(threshold):
            grid = grid.refine(query, (min(threshold, grid.band[0]), max(threshold, grid.band[1])))
            self._grids[field_name] = grid
            self._alpha.pop(field_name, None)
        return extract_mesh(grid, threshold, query=query, attributes=("gamma",), remove_floaters=self.remove_floaters)

    def _dense_alpha(self, field_name: str) -> np.ndarray:
        """Field ``field_name``'s grid values as a float32 numpy array (memoised until the grid is widened)."""
        if field_name not in self._alpha:
            alpha = self._grids[field_name].alpha.detach().to(device="cpu", dtype=torch.float32)
            self._alpha[field_name] = alpha.numpy()
        return self._alpha[field_name]

    def _from_cache(self, field_name: str, threshold: float, volume: CachedVolume) -> ExtractedMesh:
        grid = self._grids[field_name]
        vertices, faces = extract_region(grid, threshold, alpha=self._dense_alpha(field_name))
        if self.remove_floaters and len(faces):
            vertices, faces, _ = keep_large_components(vertices, faces, min_fraction=0.01)
        if len(faces) == 0:
            return ExtractedMesh(vertices=vertices, faces=faces, threshold=threshold)
        keys = ("rgb_composited",) + (("gamma",) if "gamma" in volume.keys else ())
        recorded = grid.recorded
        if recorded is not None and set(keys) <= set(recorded.keys) and recorded.resolution == grid.resolution:
            values, missing = recorded.at_world(vertices, keys)  # exact at the lattice, along each edge
        else:
            values, missing = {}, np.ones(len(vertices), bool)
        if missing.any():  # no record of them: the cached volume's trilinear values
            points = torch.from_numpy(vertices[missing])
            for key in keys:
                looked_up = cached_values(volume, key, points).float().cpu().numpy()
                if key not in values:
                    values[key] = np.zeros((len(vertices), looked_up.shape[1]), np.float32)
                values[key][missing] = looked_up
        values = {k: np.clip(v, 0.0, 1.0) for k, v in values.items()}
        attributes = {"gamma": values["gamma"]} if "gamma" in values else {}
        return ExtractedMesh(vertices=vertices, faces=faces, threshold=threshold,
                             vertex_colors=values["rgb_composited"], attributes=attributes)


def _coloured(mesh: ExtractedMesh, rule: MeshRule) -> ExtractedMesh:
    """``mesh`` under ``rule``'s colouring: recoloured from its views where they see it (when it has any)."""
    if not rule.views or mesh.is_empty:
        return mesh
    coloured = colours_from_views(mesh.vertices, mesh.faces, list(rule.views), mesh.vertex_colors)
    return replace(mesh, vertex_colors=coloured.colors)
