"""Inside/outside labels of query points against a closed (watertight or nearly) triangle mesh.

The occupancy targets alpha of the initial and fusion stages come from here. Two methods, because
real scans are rarely perfect: the generalised winding number (libigl's fast, Barnes-Hut
approximation, thresholded at 1/2) degrades gracefully on holes and gives the *union* of overlapping
closed shells (a garment over a body counts as inside wherever either is); ray parity (Embree,
crossings counted along a few rays, majority vote) needs no orientation but gives the *symmetric
difference* of overlapping shells (a region covered twice counts as outside). Use winding unless a
mesh has inconsistent face orientation. :func:`winding_number_bruteforce` is the exact, slow twin
(signed solid angles) the tests hold both against.
"""

from __future__ import annotations

from typing import Literal

import numpy as np

from refu.data.mesh import TexturedMesh
from refu.data.render import RayCaster

InsideMethod = Literal["winding", "parity"]

_PARITY_DIRECTIONS = np.array([[0.5773, 0.6614, 0.4789],
                               [-0.7071, 0.3162, -0.6325],
                               [0.2418, -0.8862, 0.3953],
                               [-0.4082, -0.4472, 0.7958],
                               [0.8166, 0.1826, -0.5477]])
"""Fixed ray directions for the parity vote (normalised on use): deliberately off every axis and
diagonal, so rays do not run along the faces of axis-aligned boxes or through their edges."""
_MAX_CROSSINGS = 1000
"""Safety bound on the crossings followed along one ray."""


def inside(mesh: TexturedMesh | tuple[np.ndarray, np.ndarray], points: np.ndarray, *,
           method: InsideMethod = "winding", parity_rays: int = 3,
           caster: RayCaster | None = None) -> np.ndarray:
    """``(N,)`` bool: which of ``points (N, 3)`` (the mesh's frame) lie inside ``mesh``.

    ``mesh`` is a :class:`TexturedMesh` or a ``(vertices (V, 3), faces (F, 3))`` pair with faces
    counter-clockwise seen from outside. ``method="winding"``: fast generalised winding number > 1/2.
    ``method="parity"``: a point is inside when an odd number of surface crossings lies along a ray
    from it, voted over ``parity_rays`` fixed directions (odd, at most 5); pass ``caster`` (a
    :class:`RayCaster` over the same geometry) to reuse an Embree scene across calls."""
    vertices, faces = _geometry(mesh)
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must be (N, 3), got {points.shape}")
    if len(points) == 0:
        return np.zeros(0, dtype=bool)
    if method == "winding":
        import igl

        w = igl.fast_winding_number(vertices, faces, np.ascontiguousarray(points))
        return np.asarray(w) > 0.5
    if method == "parity":
        if parity_rays not in (1, 3, 5):
            raise ValueError(f"parity_rays must be 1, 3 or 5 (odd, for a majority), got {parity_rays}")
        if caster is None:
            caster = RayCaster(vertices, faces)
        elif caster.num_faces != len(faces):
            raise ValueError(f"caster has {caster.num_faces} faces but the mesh has {len(faces)}")
        scale = float(np.linalg.norm(vertices.max(0) - vertices.min(0))) or 1.0
        votes = sum(_odd_crossings(caster, points, d / np.linalg.norm(d), step=1e-6 * scale)
                    for d in _PARITY_DIRECTIONS[:parity_rays])
        return votes * 2 > parity_rays
    raise ValueError(f"method must be 'winding' or 'parity', got {method!r}")


def winding_number_bruteforce(vertices: np.ndarray, faces: np.ndarray, points: np.ndarray, *,
                              chunk_elements: int = 4_000_000) -> np.ndarray:
    """Exact generalised winding number ``(N,)`` float64 of ``points (N, 3)`` with respect to the
    triangles ``vertices[faces]`` (``(V, 3)``, ``(F, 3)``, counter-clockwise seen from outside):
    the sum of the signed solid angles the triangles subtend, over 4 pi (Van Oosterom and
    Strackee's formula). 1 inside a closed outward mesh, 0 outside, 1/2 on it; O(N F) time and
    ``chunk_elements`` bounds the point-face pairs held at once."""
    vertices = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    points = np.asarray(points, dtype=np.float64)
    if vertices.ndim != 2 or vertices.shape[1] != 3:
        raise ValueError(f"vertices must be (V, 3), got {vertices.shape}")
    if faces.ndim != 2 or faces.shape[1] != 3:
        raise ValueError(f"faces must be (F, 3), got {faces.shape}")
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must be (N, 3), got {points.shape}")
    tri = vertices[faces]  # (F, 3 corners, 3)
    step = max(1, chunk_elements // max(1, len(faces)))
    out = np.empty(len(points), dtype=np.float64)
    for start in range(0, len(points), step):
        p = points[start:start + step]
        a = tri[None, :, 0] - p[:, None]  # (n, F, 3) corners relative to the point
        b = tri[None, :, 1] - p[:, None]
        c = tri[None, :, 2] - p[:, None]
        la, lb, lc = (np.linalg.norm(x, axis=-1) for x in (a, b, c))
        numerator = np.einsum("nfk,nfk->nf", a, np.cross(b, c))
        denominator = (la * lb * lc + np.einsum("nfk,nfk->nf", a, b) * lc
                       + np.einsum("nfk,nfk->nf", a, c) * lb + np.einsum("nfk,nfk->nf", b, c) * la)
        # tan(omega / 2) = numerator / denominator; atan2 keeps the quadrant (|omega| up to 2 pi).
        out[start:start + step] = 2.0 * np.arctan2(numerator, denominator).sum(axis=1) / (4.0 * np.pi)
    return out


def _geometry(mesh) -> tuple[np.ndarray, np.ndarray]:
    if isinstance(mesh, TexturedMesh):
        return mesh.vertices, mesh.faces
    if isinstance(mesh, tuple) and len(mesh) == 2:
        vertices = np.ascontiguousarray(mesh[0], dtype=np.float64)
        faces = np.ascontiguousarray(mesh[1], dtype=np.int64)
        if vertices.ndim != 2 or vertices.shape[1] != 3:
            raise ValueError(f"mesh vertices must be (V, 3), got {vertices.shape}")
        if faces.ndim != 2 or faces.shape[1] != 3 or len(faces) == 0:
            raise ValueError(f"mesh faces must be (F, 3) with F > 0, got {faces.shape}")
        return vertices, faces
    raise TypeError(f"mesh must be a TexturedMesh or a (vertices, faces) pair, got {type(mesh).__name__}")


def _odd_crossings(caster: RayCaster, points: np.ndarray, direction: np.ndarray, *,
                   step: float) -> np.ndarray:
    """(N,) bool: an odd number of surface crossings along ``points + t direction``, t > 0.

    Follows each ray hit by hit, restarting ``step`` past each hit (in float64, so restarts do not
    drift); a restart that lands on the face it just left is not counted twice."""
    n = len(points)
    count = np.zeros(n, dtype=np.int64)
    origins = points.copy()
    last_face = np.full(n, -1, dtype=np.int64)
    active = np.arange(n)
    directions = np.broadcast_to(direction, (n, 3))
    for _ in range(_MAX_CROSSINGS):
        if len(active) == 0:
            break
        hits = caster.cast(origins[active], directions[: len(active)])
        hit = hits.hit
        active, t, face = active[hit], hits.t[hit].astype(np.float64), hits.face_ids[hit]
        count[active] += face != last_face[active]
        last_face[active] = face
        origins[active] += (t + step)[:, None] * direction
    else:
        raise RuntimeError(f"a parity ray crossed the surface more than {_MAX_CROSSINGS} times")
    return count % 2 == 1
