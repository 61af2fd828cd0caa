"""Meshes from occupancy grids: marching cubes at a threshold tau (paper 4.2: tau = 0.5), vertices in the
world frame, faces wound outward, vertex colours and any other per-point value (gamma) queried from the
field at the vertices, optional removal of floating components, and export through trimesh.

:func:`extract_mesh` takes an :class:`refu.extraction.grid.OccupancyGrid` and refuses a threshold the
grid does not cover (:class:`ThresholdOutsideBandError`; ``grid.refine`` widens the band) rather than
return a mesh built from interpolated values. The level set is scikit-image's Lewiner marching cubes on
the grid's ``(z, y, x)`` values over the box of the cells the surface can cross (:func:`surface_volume`:
the same box and values for a dense and a coarse-to-fine grid, so the same mesh, and at 256^3 a
fraction of the volume); vertices are mapped to world ``(x, y, z)`` (``-bound + index * spacing``)
and faces wound counter-clockwise seen from outside, so face normals point towards decreasing occupancy.
No crossing at tau gives an empty :class:`ExtractedMesh` (``is_empty``), never an error from inside
scikit-image. Colours (``rgb_composited``, c', by default) are clipped to [0, 1]; attributes are the
field's raw values. Export: ``.ply`` (binary; colours as uint8 RGBA, each attribute channel a float
vertex property ``name`` or ``name_<c>``, readable back from trimesh's ``metadata["_ply_raw"]``),
``.obj`` (colours as the common ``v x y z r g b`` extension; attributes are not stored) and ``.glb``
(colours as ``COLOR_0``; attributes as application-specific accessors ``_NAME``, e.g. ``_GAMMA``, which
trimesh reads back into ``vertex_attributes``).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from refu.extraction.grid import OccupancyGrid, band_cells
from refu.fields import QUERY_CHUNK, query_like, read_output

EXPORT_FORMATS = (".ply", ".obj", ".glb")


class ThresholdOutsideBandError(ValueError):
    """The grid is exact only inside its band; this threshold needs ``grid.refine(query, band)`` first."""


class EmptyMeshError(ValueError):
    """The mesh has no faces (no crossing at its threshold), so there is nothing to export."""


@dataclass(frozen=True, eq=False)
class ExtractedMesh:
    """A triangle mesh in the world frame (box [-bound, bound]^3, +Y up), with per-vertex values."""

    vertices: np.ndarray
    """``(V, 3)`` float32 world positions."""
    faces: np.ndarray
    """``(F, 3)`` int64 vertex indices, counter-clockwise seen from outside (normals point outward)."""
    threshold: float
    """The occupancy level tau the surface was extracted at."""
    vertex_colors: np.ndarray | None = None
    """``(V, 3)`` float32 sRGB in [0, 1], or None when no colour was queried."""
    attributes: Mapping[str, np.ndarray] = field(default_factory=dict)
    """Name -> ``(V, C)`` float32 per-vertex field values (e.g. ``gamma``: C = 1 initial, 3 fusion)."""

    def __post_init__(self) -> None:
        v = np.ascontiguousarray(self.vertices, dtype=np.float32)
        f = np.ascontiguousarray(self.faces, dtype=np.int64)
        if v.ndim != 2 or v.shape[1] != 3:
            raise ValueError(f"vertices must be (V, 3), got {v.shape}")
        if f.ndim != 2 or f.shape[1] != 3:
            raise ValueError(f"faces must be (F, 3), got {f.shape}")
        if f.size and (f.min() < 0 or f.max() >= len(v)):
            raise ValueError(f"faces index vertices 0..{len(v) - 1}, got {f.min()}..{f.max()}")
        object.__setattr__(self, "vertices", v)
        object.__setattr__(self, "faces", f)
        object.__setattr__(self, "threshold", float(self.threshold))
        if self.vertex_colors is not None:
            c = np.ascontiguousarray(self.vertex_colors, dtype=np.float32)
            if c.shape != v.shape:
                raise ValueError(f"vertex_colors must be (V, 3) = {v.shape}, got {c.shape}")
            if c.size and not (c.min() >= 0.0 and c.max() <= 1.0):
                raise ValueError(f"vertex_colors must lie in [0, 1], got {c.min()}..{c.max()}")
            object.__setattr__(self, "vertex_colors", c)
        attrs = {}
        for name, a in self.attributes.items():
            a = np.ascontiguousarray(a, dtype=np.float32)
            if a.ndim == 1:
                a = a[:, None]
            if a.ndim != 2 or a.shape[0] != len(v):
                raise ValueError(f"attribute {name!r} must be (V, C) with V = {len(v)}, got {a.shape}")
            attrs[str(name)] = a
        object.__setattr__(self, "attributes", attrs)

    @property
    def is_empty(self) -> bool:
        """No faces: the field has no crossing at ``threshold`` (or every component was removed)."""
        return len(self.faces) == 0

    def to_trimesh(self) -> Any:
        """A ``trimesh.Trimesh`` (not processed: vertex order kept) with uint8 RGBA vertex colours and the
        attributes ``(V, C)`` in ``vertex_attributes`` under their own names."""
        return self._trimesh(self.attributes)

    def export(self, path: str | Path) -> Path:
        """Write ``.ply``, ``.obj`` or ``.glb`` (see the module docstring for what each keeps); returns the
        path. Raises :class:`EmptyMeshError` for an empty mesh and ValueError for another suffix."""
        path = Path(path)
        suffix = path.suffix.lower()
        if suffix not in EXPORT_FORMATS:
            raise ValueError(f"{path}: unsupported mesh format {suffix!r} (use one of {EXPORT_FORMATS})")
        if self.is_empty:
            raise EmptyMeshError(f"{path}: the mesh at threshold {self.threshold} has no faces; nothing to export")
        stored: dict[str, np.ndarray] = {}
        for name, a in self.attributes.items():
            if suffix == ".ply":  # one scalar property per channel: what PLY readers understand
                stored.update({name if a.shape[1] == 1 else f"{name}_{c}": a[:, c] for c in range(a.shape[1])})
            elif suffix == ".glb":  # glTF: application-specific accessors start with "_", hold <= 4 components
                key = "_" + name.upper()
                if a.shape[1] <= 4:
                    stored[key] = a
                else:
                    stored.update({f"{key}_{c}": a[:, c] for c in range(a.shape[1])})
        path.parent.mkdir(parents=True, exist_ok=True)
        self._trimesh(stored).export(file_obj=str(path), file_type=suffix[1:])
        return path

    def _trimesh(self, attributes: Mapping[str, np.ndarray]) -> Any:
        import trimesh

        colors = None if self.vertex_colors is None else _to_uint8_rgba(self.vertex_colors)
        mesh = trimesh.Trimesh(vertices=self.vertices, faces=self.faces, vertex_colors=colors, process=False)
        for name, a in attributes.items():
            mesh.vertex_attributes[name] = a
        return mesh


def _to_uint8_rgba(colors: np.ndarray) -> np.ndarray:
    rgb = np.round(np.clip(colors, 0.0, 1.0) * 255.0).astype(np.uint8)
    return np.concatenate([rgb, np.full((len(rgb), 1), 255, np.uint8)], axis=1)


# ------------------------------------------------------------------------------------- pure helpers
def grid_to_world(index: np.ndarray, grid: OccupancyGrid, start: tuple[int, int, int] = (0, 0, 0)) -> np.ndarray:
    """Marching-cubes positions ``(V, 3)`` in grid index order (z, y, x), relative to the vertex ``start``
    of the box they were extracted from -> world ``(V, 3)`` (x, y, z)."""
    index = np.asarray(index, dtype=np.float64) + np.asarray(start, dtype=np.float64)
    return (index[:, ::-1] * grid.spacing - grid.bound).astype(np.float32)


def surface_volume(grid: OccupancyGrid, threshold: float) -> tuple[tuple[int, int, int], torch.Tensor] | None:
    """``(start, alpha)``: the dense alpha of the smallest vertex box (first vertex ``start``, z, y, x)
    holding every cell whose corners reach ``threshold`` (max >= tau >= min), the only cells marching
    cubes can emit anything for; None when there is none. For tau in a coarse-to-fine grid's band those
    cells are all queried, so the box and its values there are the dense grid's: both meshes come out of
    the same marching-cubes call, vertex order included."""
    box = grid.band_box()
    if box is None:
        return None
    alpha = grid.volume(*box)[0]
    cells = band_cells(alpha, (threshold, threshold))
    extent = [cells.any(dim=d).nonzero()[:, 0] for d in ((1, 2), (0, 2), (0, 1))]
    if extent[0].numel() == 0:
        return None
    first, last = [int(e[0]) for e in extent], [int(e[-1]) + 2 for e in extent]
    start = tuple(s + f for s, f in zip(box[0], first))
    return start, alpha[first[0]:last[0], first[1]:last[1], first[2]:last[2]]


def crossing_block(alpha: np.ndarray, threshold: float) -> tuple[slice, slice, slice] | None:
    """Index ranges ``(z, y, x)`` of the smallest block of ``alpha (D, H, W)`` holding every cell that crosses
    ``threshold`` (None when no vertex is above it, or every vertex is): the box of the vertices above tau,
    grown by one vertex, since every crossing cell has a corner above tau."""
    above = alpha > threshold
    if not above.any() or above.all():
        return None
    block = []
    for axis in range(3):
        others = tuple(a for a in range(3) if a != axis)
        hit = np.flatnonzero(above.any(axis=others))
        block.append(slice(max(int(hit[0]) - 1, 0), min(int(hit[-1]) + 2, alpha.shape[axis])))
    return tuple(block)


def extract_region(grid: OccupancyGrid, threshold: float, *, alpha: np.ndarray | None = None
                   ) -> tuple[np.ndarray, np.ndarray]:
    """World ``vertices (V, 3)`` float32 and ``faces (F, 3)`` int64 of ``alpha = threshold`` (outward winding,
    as :func:`extract_mesh`, its reference twin), marching only the :func:`crossing_block` of the grid's
    dense values; no query. ``alpha``: those values as float32 numpy (pass it to convert them once)."""
    if not grid.covers(threshold):
        raise ThresholdOutsideBandError(f"threshold {threshold} is outside the grid's band {grid.band}")
    a = grid.alpha.detach().to(device="cpu", dtype=torch.float32).numpy() if alpha is None else alpha
    block = crossing_block(a, threshold)
    empty = np.zeros((0, 3), np.float32), np.zeros((0, 3), np.int64)
    if block is None or min(s.stop - s.start for s in block) < 2:
        return empty
    from skimage.measure import marching_cubes

    index, faces, _, _ = marching_cubes(a[block], level=float(threshold), allow_degenerate=False)
    if len(faces) == 0:
        return empty
    index = index + np.array([s.start for s in block], dtype=index.dtype)  # as the viewer did: same vertices
    return grid_to_world(index, grid), faces.astype(np.int64)


def keep_large_components(vertices: np.ndarray, faces: np.ndarray, *, min_fraction: float
                          ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Drop connected components (sharing vertices) with fewer faces than ``min_fraction`` times the
    largest one's. Returns ``(vertices, faces, kept)`` with ``kept`` the ``(V',)`` indices of the kept
    vertices in the input (the order is kept, faces are renumbered)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    n = len(vertices)
    if len(faces) == 0:
        return vertices[:0], faces, np.zeros(0, np.int64)
    rows = np.concatenate([faces[:, 0], faces[:, 1], faces[:, 2]])
    cols = np.concatenate([faces[:, 1], faces[:, 2], faces[:, 0]])
    graph = coo_matrix((np.ones(len(rows), np.int8), (rows, cols)), shape=(n, n))
    _, label = connected_components(graph, directed=False)
    face_label = label[faces[:, 0]]
    sizes = np.bincount(face_label)
    keep_face = sizes[face_label] >= min_fraction * sizes.max()
    faces = faces[keep_face]
    used = np.zeros(n, bool)
    used[faces.reshape(-1)] = True
    kept = np.flatnonzero(used)
    remap = np.full(n, -1, np.int64)
    remap[kept] = np.arange(len(kept))
    return vertices[kept], remap[faces], kept


def _vertex_values(grid: OccupancyGrid, query: Any, index: np.ndarray, start: tuple[int, int, int],
                   vertices: np.ndarray, keys: Sequence[str], *, chunk: int) -> dict[str, np.ndarray]:
    """Per-vertex values of a mesh just extracted from ``grid``: interpolated along each vertex's lattice edge
    from the values the grid recorded (``grid.recorded``), the vertices it lacks queried; else all queried."""
    recorded = grid.recorded
    if recorded is None or not set(keys) <= set(recorded.keys) or recorded.resolution != grid.resolution:
        return query_vertex_values(query, vertices, keys, chunk=chunk)
    values, missing = recorded.on_edges(index, start, keys)
    if missing.any():
        queried = query_vertex_values(query, vertices[missing], keys, chunk=chunk)
        for k in keys:
            values[k][missing] = queried[k]
    return values


def query_vertex_values(query: Any, vertices: np.ndarray, keys: Sequence[str], *, chunk: int
                        ) -> dict[str, np.ndarray]:
    """Per-vertex values: world ``vertices (V, 3)`` -> key -> ``(V, C)`` float32, queried in chunks of
    ``(1, chunk, 3)`` under ``torch.no_grad`` on the query's dtype/device. Non-finite values are an error."""
    like = query_like(query)
    out: dict[str, list[np.ndarray]] = {k: [] for k in keys}
    with torch.no_grad():
        for s in range(0, len(vertices), chunk):
            p = torch.as_tensor(vertices[s:s + chunk]).to(dtype=like.dtype, device=like.device)
            outputs = query(p[None])
            for k in keys:
                v = read_output(outputs, k, batch=1, points=p.shape[0])[0].float().cpu().numpy()
                if not np.isfinite(v).all():
                    raise ValueError(f"query returned non-finite {k!r} at {int((~np.isfinite(v)).any(1).sum())} "
                                     f"mesh vertices")
                out[k].append(v)
    return {k: np.concatenate(v) for k, v in out.items()}


# --------------------------------------------------------------------------------------- extraction
def extract_mesh(grid: OccupancyGrid, threshold: float = 0.5, *, query: Any = None,
                 color: str | None = "rgb_composited", attributes: Sequence[str] = ("gamma",),
                 remove_floaters: bool = False, min_component_fraction: float = 0.01,
                 chunk: int = QUERY_CHUNK) -> ExtractedMesh:
    """The surface ``alpha = threshold`` of ``grid`` as a world-frame mesh.

    Args:
        grid: an occupancy grid (``evaluate_coarse_to_fine`` or ``evaluate_dense``).
        threshold: tau; must be covered by ``grid.band`` (else :class:`ThresholdOutsideBandError`).
        query: the field (points ``(1, N, 3)`` -> outputs), asked only for per-vertex values; with None the
            mesh has no colours and no attributes, whatever ``color`` and ``attributes`` say.
        color: output key read as the vertex colour (clipped to [0, 1]); None for no colour.
        attributes: further output keys stored per vertex (the initial and fusion fields' ``gamma``).
        remove_floaters: drop components with fewer than ``min_component_fraction`` times the largest
            component's faces (off by default: a thin wrist may separate a hand at coarse resolutions).
        min_component_fraction: see ``remove_floaters``, in [0, 1].
        chunk: vertices per query call.

    Returns an :class:`ExtractedMesh`; empty (``is_empty``, no colours or attributes) when nothing crosses
    the threshold.
    """
    if not isinstance(grid, OccupancyGrid):
        raise TypeError(f"grid must be an OccupancyGrid, got {type(grid).__name__}")
    threshold = float(threshold)
    if not np.isfinite(threshold):
        raise ValueError(f"threshold must be finite, got {threshold}")
    if not grid.covers(threshold):
        raise ThresholdOutsideBandError(
            f"threshold {threshold} is outside the grid's band {grid.band}: the grid is exact only there; "
            f"call grid.refine(query, band=({min(grid.band[0], threshold)}, {max(grid.band[1], threshold)})) first")
    if not 0.0 <= min_component_fraction <= 1.0:
        raise ValueError(f"min_component_fraction must be in [0, 1], got {min_component_fraction}")
    if int(chunk) != chunk or chunk < 1:
        raise ValueError(f"chunk must be a positive integer, got {chunk!r}")
    empty = ExtractedMesh(vertices=np.zeros((0, 3), np.float32), faces=np.zeros((0, 3), np.int64),
                          threshold=threshold)
    found = surface_volume(grid, threshold)
    if found is None:
        return empty
    start, volume = found
    volume = volume.detach().to(device="cpu", dtype=torch.float32).numpy()
    if not (volume.min() < threshold < volume.max()):
        return empty
    from skimage.measure import marching_cubes

    index, faces, _, _ = marching_cubes(volume, level=threshold, allow_degenerate=False)
    if len(faces) == 0:
        return empty
    # Reversing the axes (z, y, x) -> (x, y, z) mirrors the frame, which turns scikit-image's winding
    # (normals up the gradient's descent in index space) into counter-clockwise seen from outside.
    vertices = grid_to_world(index, grid, start)
    faces = faces.astype(np.int64)
    kept = None
    if remove_floaters:
        vertices, faces, kept = keep_large_components(vertices, faces, min_fraction=min_component_fraction)
    if query is None:
        return ExtractedMesh(vertices=vertices, faces=faces, threshold=threshold)
    keys = ([color] if color is not None else []) + [k for k in attributes if k != color]
    values = _vertex_values(grid, query, index[kept] if kept is not None else index, start, vertices, keys,
                            chunk=int(chunk)) if keys else {}
    colors = None
    if color is not None:
        colors = values[color]
        if colors.shape[1] != 3:
            raise ValueError(f"colour key {color!r} must have 3 channels, got {colors.shape[1]}")
        colors = np.clip(colors, 0.0, 1.0)
    return ExtractedMesh(vertices=vertices, faces=faces, threshold=threshold, vertex_colors=colors,
                         attributes={k: values[k] for k in attributes})
