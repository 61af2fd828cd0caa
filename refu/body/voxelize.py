"""Voxelisation of a closed triangle mesh into an occupancy volume aligned with the world box.

This builds the body occupancy volume V_O that the volume encoder reads (128^3 by default) and the
solid volumes the synthetic-subject builder works on. Method: a winding count along voxel columns.
Every triangle is rasterised onto the (x, y) grid of column centres; where a column pierces it, the
crossing's z and the triangle's facing (+1 entering, -1 leaving for a ray going +z) are recorded; a
cumulative sum along z then gives each voxel centre's winding number, and a voxel is inside when it is
at least 1. That is exact for watertight meshes, counts overlapping closed parts as their union (Anny's
eyes inside its head, limbs pushed into the torso by a pose), and costs O(crossings + voxels) instead
of a winding-number query per voxel (~1.7 s at 128^3). Column positions carry a tiny irrational offset
so that no column passes exactly through a shared edge or vertex.

Index order: volumes are (D, H, W) = (z, y, x) with voxel centres at ``-bound + (2 i + 1) bound / n``
(``grid_sample`` with ``align_corners=False`` and grid (x, y, z) in [-1, 1]^3 when bound = 1). +Y of the
world is +H: the volume is indexed by world coordinates, not image rows.
"""

from __future__ import annotations

import numpy as np

_JITTER = (1.1e-6 * np.pi, 0.7e-6 * np.e)  # fractions of a voxel, irrational so ties are improbable


def voxel_centres(resolution: int, bound: float = 1.0) -> np.ndarray:
    """(n,) voxel-centre coordinates along one axis of the box [-bound, bound]."""
    return -bound + (2.0 * np.arange(resolution) + 1.0) * bound / resolution


def winding_volume(vertices: np.ndarray, faces: np.ndarray, *, resolution: int | tuple[int, int, int] = 128,
                   lower: np.ndarray | None = None, voxel_size: float | None = None,
                   bound: float = 1.0) -> np.ndarray:
    """Winding number (int32) at every voxel centre of a grid, shape (D, H, W) = (z, y, x).

    The grid is either the box [-bound, bound]^3 at ``resolution`` (int) or, when ``lower`` and
    ``voxel_size`` are given, ``resolution = (nz, ny, nx)`` voxels whose first centre is at
    ``lower + voxel_size / 2`` (metric grids around a body)."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3:
        raise ValueError(f"vertices must be (V, 3) and faces (F, 3), got {v.shape} and {f.shape}")
    if lower is None:
        n = int(resolution)
        nz = ny = nx = n
        h = 2.0 * bound / n
        origin = np.full(3, -bound + 0.5 * h)
    else:
        if voxel_size is None:
            raise ValueError("a grid given by `lower` also needs `voxel_size`")
        nz, ny, nx = (int(r) for r in resolution)
        h = float(voxel_size)
        origin = np.asarray(lower, dtype=np.float64) + 0.5 * h
    # Grid index coordinates (voxel centres at integers), jittered columns.
    g = (v - origin) / h
    g[:, 0] -= _JITTER[0]
    g[:, 1] -= _JITTER[1]
    tri = g[f]  # (F, 3, 3)
    ix0 = np.ceil(tri[..., 0].min(1)).astype(np.int64).clip(0, nx)
    ix1 = np.floor(tri[..., 0].max(1)).astype(np.int64).clip(-1, nx - 1)
    iy0 = np.ceil(tri[..., 1].min(1)).astype(np.int64).clip(0, ny)
    iy1 = np.floor(tri[..., 1].max(1)).astype(np.int64).clip(-1, ny - 1)
    cx = np.maximum(ix1 - ix0 + 1, 0)
    cy = np.maximum(iy1 - iy0 + 1, 0)
    count = cx * cy
    keep = count > 0
    tri, ix0, iy0, cx, count = tri[keep], ix0[keep], iy0[keep], cx[keep], count[keep]
    total = int(count.sum())
    acc = np.zeros((ny, nx, nz + 1), dtype=np.int32)
    if total:
        owner = np.repeat(np.arange(len(count)), count)
        local = np.arange(total) - np.repeat(np.cumsum(count) - count, count)
        px = (ix0[owner] + local % cx[owner]).astype(np.float64)
        py = (iy0[owner] + local // cx[owner]).astype(np.float64)
        a, b, c = tri[owner, 0], tri[owner, 1], tri[owner, 2]
        # Signed areas in the xy plane: barycentric weights of the column centre.
        det = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (c[:, 0] - a[:, 0]) * (b[:, 1] - a[:, 1])
        w1 = ((px - a[:, 0]) * (c[:, 1] - a[:, 1]) - (c[:, 0] - a[:, 0]) * (py - a[:, 1]))
        w2 = ((b[:, 0] - a[:, 0]) * (py - a[:, 1]) - (px - a[:, 0]) * (b[:, 1] - a[:, 1]))
        safe = np.where(det == 0, 1.0, det)
        w1, w2 = w1 / safe, w2 / safe
        w0 = 1.0 - w1 - w2
        hit = (det != 0) & (w0 >= 0) & (w1 >= 0) & (w2 >= 0)
        z = np.where(hit, w0 * a[:, 2] + w1 * b[:, 2] + w2 * c[:, 2], 0.0)
        # det > 0: counter-clockwise seen from +z, the normal points +z: a +z ray leaves the solid.
        sign = np.where(det > 0, -1, 1).astype(np.int32)
        k = np.clip(np.ceil(z), 0, nz).astype(np.int64)
        px_i, py_i = px.astype(np.int64), py.astype(np.int64)
        flat = (py_i[hit] * nx + px_i[hit]) * (nz + 1) + k[hit]
        acc = np.bincount(flat, weights=sign[hit], minlength=acc.size).astype(np.int32).reshape(acc.shape)
    winding = np.cumsum(acc[..., :nz], axis=2, dtype=np.int32)
    return np.ascontiguousarray(winding.transpose(2, 0, 1))


def voxelize(vertices: np.ndarray, faces: np.ndarray, *, resolution: int = 128,
             bound: float = 1.0) -> np.ndarray:
    """Occupancy volume (D, H, W) = (z, y, x), float32 in {0, 1}, of a closed mesh in the box."""
    return (winding_volume(vertices, faces, resolution=resolution, bound=bound) >= 1).astype(np.float32)


def voxelize_reference(vertices: np.ndarray, faces: np.ndarray, *, resolution: int = 32,
                       bound: float = 1.0) -> np.ndarray:
    """Slow obvious twin of :func:`voxelize`: a fast winding-number query at every voxel centre."""
    import igl

    c = voxel_centres(resolution, bound)
    z, y, x = np.meshgrid(c, c, c, indexing="ij")
    q = np.stack([x, y, z], -1).reshape(-1, 3)
    w = igl.fast_winding_number(np.asarray(vertices, dtype=np.float64), np.asarray(faces, dtype=np.int64), q)
    return (w.reshape(resolution, resolution, resolution) >= 0.5).astype(np.float32)
