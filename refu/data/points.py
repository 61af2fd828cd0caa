"""3D training points of the implicit function (paper eq. 4): occupancy points and colour points.

As in PIFu and PaMIR, occupancy points concentrate in a band around the ground-truth surface (the
decision boundary is what must be learnt) with a share spread uniformly over the box so that empty
space far from the subject is seen too; colour points lie on the surface, pushed off it along the
normal by a small amount, and carry the colour of the surface point they came from (the paper
samples colour "only near the surface"). Everything is in the world box of :mod:`refu.cameras`,
where a subject is 1.8 units tall (:mod:`refu.body.frames`), so 0.01 units is about 1 cm. All
randomness comes from the ``np.random.Generator`` passed in; outputs are float32.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from refu.data.inside import InsideMethod, inside
from refu.data.mesh import TexturedMesh
from refu.data.render import RayCaster

DEFAULT_POINTS = 5000
"""Points per subject for each of occupancy and colour (paper, section 4): the ``n`` to pass."""


@dataclass(frozen=True, eq=False)
class SurfaceSamples:
    """Points drawn uniformly by area on a mesh surface."""

    points: np.ndarray
    """(n, 3) float32 positions in the mesh's frame."""
    face_ids: np.ndarray
    """(n,) int64 face each point lies on."""
    barycentrics: np.ndarray
    """(n, 3) float32 weights of that face's corners."""
    normals: np.ndarray
    """(n, 3) float32 unit outward normal of that face."""


@dataclass(frozen=True, eq=False)
class OccupancySamples:
    """Query points with their ground-truth occupancy."""

    points: np.ndarray
    """(n, 3) float32 world positions."""
    alpha: np.ndarray
    """(n,) float32 occupancy, 1 inside the mesh, 0 outside."""


@dataclass(frozen=True, eq=False)
class ColorSamples:
    """Near-surface query points with their ground-truth colour."""

    points: np.ndarray
    """(n, 3) float32 world positions."""
    colors: np.ndarray
    """(n, 3) float32 sRGB in [0, 1]."""


def sample_surface(mesh: TexturedMesh, n: int, rng: np.random.Generator) -> SurfaceSamples:
    """``n`` points uniform over the surface area of ``mesh`` (faces chosen with probability
    proportional to area, then a uniform point inside the triangle)."""
    _check(mesh, n, rng)
    tri_all = mesh.vertices[mesh.faces]
    # One cross product gives both the areas (for the face choice) and the normals (of chosen faces).
    cross = np.cross(tri_all[:, 1] - tri_all[:, 0], tri_all[:, 2] - tri_all[:, 0])
    double_area = np.linalg.norm(cross, axis=1)
    cdf = np.cumsum(double_area)
    if not cdf[-1] > 0:
        raise ValueError("mesh has zero surface area")
    cdf /= cdf[-1]  # ends at exactly 1, so a draw in [0, 1) never lands on a zero-area face
    face_ids = np.minimum(np.searchsorted(cdf, rng.random(n), side="right"), len(cdf) - 1)
    # Uniform in a triangle: fold the unit square's upper half back onto the lower one.
    r = rng.random((n, 2))
    flip = r.sum(axis=1) > 1.0
    r[flip] = 1.0 - r[flip]
    barycentrics = np.stack([1.0 - r[:, 0] - r[:, 1], r[:, 0], r[:, 1]], axis=1)
    points = np.einsum("nk,nkc->nc", barycentrics, tri_all[face_ids])
    normals = cross[face_ids] / double_area[face_ids, None]
    return SurfaceSamples(points=points.astype(np.float32), face_ids=face_ids.astype(np.int64),
                          barycentrics=barycentrics.astype(np.float32), normals=normals.astype(np.float32))


def sample_occupancy_points(mesh: TexturedMesh, n: int, rng: np.random.Generator, *,
                            sigma: Sequence[float] = (0.05, 0.015), uniform_fraction: float = 1 / 16,
                            bound: float = 1.0, method: InsideMethod = "winding",
                            caster: RayCaster | None = None) -> OccupancySamples:
    """``n`` occupancy training points: surface samples displaced by isotropic Gaussian offsets, plus
    ``round(n * uniform_fraction)`` uniform in the box [-bound, bound]^3; labels from
    :func:`refu.data.inside.inside` with ``method`` (``caster`` reused for parity).

    Each near-surface point draws its standard deviation from ``sigma`` (world units) with equal
    probability. The default mixes PIFu's 5 cm band (its sigma for a subject ~180 cm tall) with a
    1.5 cm one: the wide band teaches the coarse shape and keeps the field clean a few cm away, the
    narrow one puts samples where thin parts (fingers, ears, garment edges and wrinkles) only exist,
    which a 5 cm band mostly jumps over. ``uniform_fraction = 1/16`` is close to PIFu's mix (one
    uniform sample per 16 near-surface ones); the volume-rendering loss covers empty space as well.
    Inside and outside are not rebalanced (PIFu subsamples them to half and half): near-surface
    samples are about half inside already. Points stay unclipped (a near-surface sample may leave the
    box by a few sigma) and come near-surface first, uniform last."""
    _check(mesh, n, rng)
    sigmas = np.asarray(sigma, dtype=np.float64)
    if sigmas.ndim != 1 or len(sigmas) == 0 or (sigmas <= 0).any():
        raise ValueError(f"sigma must be a non-empty sequence of positive floats, got {sigma!r}")
    if not 0.0 <= uniform_fraction <= 1.0:
        raise ValueError(f"uniform_fraction must lie in [0, 1], got {uniform_fraction}")
    if bound <= 0:
        raise ValueError(f"bound must be positive, got {bound}")
    n_uniform = int(round(n * uniform_fraction))
    n_surface = n - n_uniform
    surface = sample_surface(mesh, n_surface, rng).points.astype(np.float64)
    scale = sigmas[rng.integers(0, len(sigmas), n_surface)]
    near = surface + rng.normal(size=(n_surface, 3)) * scale[:, None]
    uniform = rng.uniform(-bound, bound, size=(n_uniform, 3))
    points = np.concatenate([near, uniform], axis=0)
    alpha = inside(mesh, points, method=method, caster=caster).astype(np.float32)
    return OccupancySamples(points=points.astype(np.float32), alpha=alpha)


def sample_color_points(mesh: TexturedMesh, n: int, rng: np.random.Generator, *,
                        sigma_normal: float = 0.01) -> ColorSamples:
    """``n`` colour training points: surface samples moved along their face normal by a Gaussian
    offset of standard deviation ``sigma_normal`` (world units; 0.01 is about 1 cm), each with the
    colour of the surface point it came from, i.e. its closest surface point while the offset is
    smaller than the local feature size. The small band makes the colour field defined on both sides
    of the surface, where marching cubes will put vertices."""
    _check(mesh, n, rng)
    if sigma_normal < 0:
        raise ValueError(f"sigma_normal must be non-negative, got {sigma_normal}")
    surface = sample_surface(mesh, n, rng)
    offset = rng.normal(scale=sigma_normal, size=(n, 1)) if sigma_normal > 0 else np.zeros((n, 1))
    points = surface.points.astype(np.float64) + offset * surface.normals
    colors = mesh.colors_at(surface.face_ids, surface.barycentrics)
    return ColorSamples(points=points.astype(np.float32), colors=np.asarray(colors, dtype=np.float32))


def _check(mesh: TexturedMesh, n: int, rng: np.random.Generator) -> None:
    if not isinstance(mesh, TexturedMesh):
        raise TypeError(f"mesh must be a TexturedMesh, got {type(mesh).__name__}")
    if not isinstance(rng, np.random.Generator):
        raise TypeError(f"rng must be an np.random.Generator, got {type(rng).__name__}")
    if int(n) != n or n < 0:
        raise ValueError(f"n must be a non-negative integer, got {n}")
