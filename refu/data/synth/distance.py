"""Distance from points to a triangle mesh near its surface, fast enough for millions of voxels.

The closest point is searched among the triangles around each point's nearest vertex (its one-ring).
For points within a few vertex spacings of a smooth mesh that is the true closest point; farther out
or in tight creases it can be a slightly longer distance, which only perturbs a garment offset by a
fraction of a millimetre. `closest_points_bruteforce` is the obvious twin used in tests.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree


def vertex_rings(faces: np.ndarray, n_vertices: int) -> np.ndarray:
    """(V, K) indices of the faces around each vertex, padded with -1 (K = the largest valence)."""
    flat = faces.reshape(-1)
    order = np.argsort(flat, kind="stable")
    counts = np.bincount(flat, minlength=n_vertices)
    k = int(counts.max())
    start = np.concatenate([[0], np.cumsum(counts)[:-1]])
    rank = np.arange(len(flat)) - np.repeat(start, counts)
    rings = np.full((n_vertices, k), -1, dtype=np.int64)
    rings[flat[order], rank] = order // 3
    return rings


def closest_points_on_triangles(p: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Closest points (..., 3) on triangles (a, b, c) to points p, all (..., 3) (Voronoi regions)."""
    ab, ac, ap = b - a, c - a, p - a
    d1, d2 = _dot(ab, ap), _dot(ac, ap)
    bp = p - b
    d3, d4 = _dot(ab, bp), _dot(ac, bp)
    cp = p - c
    d5, d6 = _dot(ab, cp), _dot(ac, cp)
    va = d3 * d6 - d5 * d4
    vb = d5 * d2 - d1 * d6
    vc = d1 * d4 - d3 * d2
    denom = va + vb + vc
    safe = np.where(np.abs(denom) < 1e-30, 1e-30, denom)
    v, w = vb / safe, vc / safe
    out = a + ab * v[..., None] + ac * w[..., None]  # interior
    with np.errstate(divide="ignore", invalid="ignore"):
        t_ab = np.nan_to_num(d1 / (d1 - d3))
        t_ac = np.nan_to_num(d2 / (d2 - d6))
        t_bc = np.nan_to_num((d4 - d3) / ((d4 - d3) + (d5 - d6)))
    cases = [
        ((vc <= 0) & (d1 >= 0) & (d3 <= 0), a + ab * t_ab[..., None]),
        ((vb <= 0) & (d2 >= 0) & (d6 <= 0), a + ac * t_ac[..., None]),
        ((va <= 0) & ((d4 - d3) >= 0) & ((d5 - d6) >= 0), b + (c - b) * t_bc[..., None]),
        ((d6 >= 0) & (d5 <= d6), c),
        ((d3 >= 0) & (d4 <= d3), b),
        ((d1 <= 0) & (d2 <= 0), a),
    ]
    for mask, value in cases:  # later cases (vertices) take precedence over edges, as they should
        out = np.where(mask[..., None], value, out)
    return out


def _dot(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    return np.einsum("...i,...i->...", x, y)


def near_surface_distance(vertices: np.ndarray, faces: np.ndarray, points: np.ndarray, *,
                          refine_below: float = np.inf, chunk: int = 100_000) -> tuple[np.ndarray, np.ndarray]:
    """Unsigned distance (N,) from ``points (N, 3)`` to the mesh, and each point's nearest vertex (N,).

    Points whose nearest vertex is farther than ``refine_below`` keep that vertex distance (an upper
    bound whose error falls off as spacing^2 / distance, e.g. < 1 mm at 2 cm for a 1.2 cm mesh)."""
    rings = vertex_rings(faces, len(vertices))
    dist, nearest = cKDTree(vertices).query(points, workers=-1)
    todo = np.flatnonzero(dist < refine_below)
    for s in range(0, len(todo), chunk):
        sel = todo[s:s + chunk]
        p = points[sel]
        ring = rings[nearest[sel]]  # (n, K)
        valid = ring >= 0
        tri = vertices[faces[np.where(valid, ring, 0)]]  # (n, K, 3, 3)
        q = closest_points_on_triangles(p[:, None], tri[:, :, 0], tri[:, :, 1], tri[:, :, 2])
        d = np.linalg.norm(q - p[:, None], axis=-1)
        dist[sel] = np.where(valid, d, np.inf).min(1)
    return dist, nearest


def closest_points_bruteforce(vertices: np.ndarray, faces: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Unsigned distance (N,) from every point to every triangle (slow, obvious; tests only)."""
    tri = vertices[faces]
    out = np.empty(len(points))
    for i, p in enumerate(points):
        q = closest_points_on_triangles(np.broadcast_to(p, (len(tri), 3)), tri[:, 0], tri[:, 1], tri[:, 2])
        out[i] = np.linalg.norm(q - p, axis=1).min()
    return out


def grid_band_distance(vertices: np.ndarray, faces: np.ndarray, band: np.ndarray, occupancy: np.ndarray, *,
                       lower: np.ndarray, voxel_size: float, near: float = 0.012) -> tuple[np.ndarray, np.ndarray]:
    """Signed distance to the mesh (negative inside) at the voxel centres ``band (M, 3)`` (indices
    (iz, iy, ix) into ``occupancy (D, H, W)``, a grid whose first centre is ``lower + voxel_size / 2``),
    and each voxel's nearest vertex.

    Exact (one-ring) distances are computed on every other voxel, signed by the occupancy there and
    interpolated trilinearly (a signed distance is smooth across the surface, unlike an unsigned one),
    then recomputed exactly at full resolution wherever they are below ``near``, where the field bends
    and the skin's detail lives."""
    from scipy import ndimage

    h = float(voxel_size)
    lower = np.asarray(lower, dtype=np.float64)
    mark = np.zeros(tuple(band.max(0) // 2 + 2), dtype=bool)
    for d in np.ndindex(2, 2, 2):
        mark[tuple((band // 2 + d).T)] = True
    coarse_idx = np.argwhere(mark)
    coarse_pts = lower + 0.5 * h + 2.0 * h * coarse_idx[:, ::-1]
    coarse_d, _ = near_surface_distance(vertices, faces, coarse_pts)
    fine = np.minimum(2 * coarse_idx, np.array(occupancy.shape) - 1)
    coarse_d = np.where(occupancy[tuple(fine.T)], -coarse_d, coarse_d)
    coarse = np.zeros(mark.shape, dtype=np.float32)
    coarse[tuple(coarse_idx.T)] = coarse_d
    signed = ndimage.map_coordinates(coarse, (band / 2.0).T, order=1, mode="nearest").astype(np.float64)
    points = lower + 0.5 * h + h * band[:, ::-1]
    _, nearest = cKDTree(vertices).query(points, workers=-1)
    close = np.flatnonzero(np.abs(signed) < near)
    exact, nearest[close] = near_surface_distance(vertices, faces, points[close])
    inside = occupancy[tuple(band[close].T)]
    signed[close] = np.where(inside, -exact, exact)
    return signed, nearest
